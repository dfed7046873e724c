"""The byte parser of NGSIM's original whitespace ``trajectories-*.txt`` layout.

This module owns one thing: turning the bytes of an 18-column, header-less, ragged-spaced NGSIM
file into float64 columns plus the physical line number of every row, fast and with exact
values. It knows nothing of the canonical table, units or scenes (that is
:mod:`mftraj.pipeline.adapters.ngsim`); it never prints and only raises
:class:`~mftraj.pipeline.schema.InputError` for bytes that are not 18 numbers a line.

polars cannot split runs of spaces, so the file is read in blocks of a few MiB (never all at
once: peak memory stays at the kept columns plus one block per thread) and each block goes
through one numba kernel pass; a large file is cut into byte ranges of whole lines that threads
parse at the same time (the kernel releases the GIL). Numbers of the common shape ``[+-]digits[.digits]`` whose integer mantissa
is below 2**53 and which have at most 22 fraction digits are computed as ``mantissa / 10**k``:
both operands are exact doubles and IEEE division rounds correctly, so the result is bit-identical
to Python's ``float()`` (Clinger's fast path). Every other token (exponents, long mantissas,
``nan``, garbage) is handed back to Python and parsed with ``float()`` itself, which also decides
whether the field is numeric at all.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numba
import numpy as np

from ..formats import NGSIM_TXT_COLUMNS as TXT_COLUMNS
from ..rawio import BOM, BadLine, describe_bad_line
from ..schema import InputError

N_FIELDS = len(TXT_COLUMNS)
_KINDS = ("float",) * N_FIELDS  # what every field must hold, for the messages
# The columns the adapter needs (the other fields are parsed and checked, not kept).
KEPT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width", "v_Class", "Lane_ID",
)  # fmt: skip
_COL_SLOT = np.array([KEPT_COLUMNS.index(c) if c in KEPT_COLUMNS else -1 for c in TXT_COLUMNS], np.int64)
# 10**k is an exact double for k <= 22: the precondition of the exact fast path.
_POW10 = np.array([10.0**k for k in range(23)], np.float64)

BLOCK_BYTES = 1 << 22  # bytes read per kernel call: memory holds one block per thread, not the file
MIN_RANGE_BYTES = 1 << 23  # smaller files (or ranges) are not split over threads
_FB_CAP = 4096  # fallback tokens buffered per kernel call before Python must resolve them

# kernel return status
_NEED_INPUT, _OUT_FULL, _FB_FULL, _BAD_COUNT = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True)
def _parse_block(buf, n, final, pos, line, step, col_slot, pow10, out, out_line, n_out, fb, n_fb):
    """Parse the complete lines of ``buf[pos:n]`` into ``out``; stop early when a buffer fills.

    Parameters
    ----------
    buf : uint8[:]
        the bytes; ``buf[pos:n]`` is unparsed input.
    n : int
        number of valid bytes in ``buf``.
    final : bool
        ``buf[n]`` is the end of the file: a last line without newline is complete.
    pos, line : int
        byte offset and 1-based physical line number of the first unparsed line.
    step : int
        rows whose Frame_ID (if parsed on the fast path) is not a multiple of ``step`` are not
        stored: downsampling here keeps only the rows the adapter keeps.
    col_slot : int64[18]
        row of ``out`` each field goes to, -1 for fields that are only validated.
    pow10 : float64[23]
        exact powers of ten.
    out : tuple of K float64[cap]
        the kept columns; ``out_line`` int64[cap] the line of each row.
    n_out : int
        rows already in ``out``.
    fb : int64[cap_fb, 5]
        tokens Python must parse with ``float()``: (start, end, line, field, out row or -1).
    n_fb : int
        entries already in ``fb``.

    Returns
    -------
    (pos, line, n_out, n_fb, status, count) : tuple of int
        where parsing stopped (always at a line start), the new fill levels, why it stopped
        (need input / output full / fallback buffer full / wrong field count) and, for the last,
        the field count of line ``line``.
    """
    cap = out_line.shape[0]
    cap_fb = fb.shape[0]
    nf_max = col_slot.shape[0]
    vals = np.empty(nf_max, np.float64)
    while pos < n:
        if n_out >= cap:
            return pos, line, n_out, n_fb, 1, 0
        if n_fb + nf_max > cap_fb:
            return pos, line, n_out, n_fb, 2, 0
        start = pos
        fb0 = n_fb
        nf = 0
        frame_exact = False
        complete = False
        i = pos
        while True:
            # skip blanks between fields (space, tab, CR of CRLF files)
            while i < n and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
                i += 1
            if i >= n:
                complete = final
                break
            if buf[i] == 10:
                complete = True
                break
            s = i
            while i < n and buf[i] != 32 and buf[i] != 9 and buf[i] != 13 and buf[i] != 10:
                i += 1
            if i >= n and not final:
                break  # the token may continue in the next block
            # exact fast path: [+-]digits[.digits], mantissa < 2**53, <= 22 fraction digits
            j = s
            neg = False
            if buf[j] == 45:
                neg = True
                j += 1
            elif buf[j] == 43:
                j += 1
            m = 0
            nd = 0
            nfrac = 0
            dot = False
            ok = True
            while j < i:
                c = buf[j]
                if c >= 48 and c <= 57:
                    nd += 1
                    if nd > 18:
                        ok = False  # int64 would overflow: let float() do it
                        break
                    m = m * 10 + (c - 48)
                    if dot:
                        nfrac += 1
                elif c == 46 and not dot:
                    dot = True
                else:
                    ok = False
                    break
                j += 1
            if ok and (nd == 0 or m >= 9007199254740992 or nfrac > 22):  # 2**53
                ok = False
            if nf < nf_max:
                if ok:
                    v = m / pow10[nfrac]
                    vals[nf] = -v if neg else v
                    if nf == 1:
                        frame_exact = True
                else:
                    vals[nf] = np.nan
                    fb[n_fb, 0] = s
                    fb[n_fb, 1] = i
                    fb[n_fb, 2] = line
                    fb[n_fb, 3] = nf
                    fb[n_fb, 4] = n_out
                    n_fb += 1
            nf += 1
        if not complete:
            if final:
                break
            return start, line, n_out, fb0, 0, 0  # incomplete line: wait for more bytes
        if nf == 0:
            pass  # blank line: nothing to keep or check
        elif nf != nf_max:
            return start, line, n_out, fb0, 3, nf
        else:
            keep = True
            if frame_exact:
                f = vals[1]
                # a non-integer frame is kept so that the caller reports it
                keep = f != np.floor(f) or (np.int64(f) % step) == 0
            if keep:
                for k in range(nf_max):
                    sl = col_slot[k]
                    if sl >= 0:
                        out[sl][n_out] = vals[k]
                out_line[n_out] = line
                n_out += 1
            else:
                for q in range(fb0, n_fb):
                    fb[q, 4] = -1
        # past the newline (or the end of the file)
        pos = i + 1 if i < n else n
        line += 1
    return pos, line, n_out, n_fb, 0, 0


class _LineError(Exception):
    """A bad line of one byte range, its line number local to the range."""

    def __init__(self, bad: BadLine):
        super().__init__(bad)
        self.bad = bad


def _grow(out: tuple, out_line: np.ndarray, n: int) -> tuple[tuple, np.ndarray]:
    cap = max(1024, int(out_line.shape[0] * 1.5))
    new = tuple(np.empty(cap) for _ in out)
    new_line = np.empty(cap, np.int64)
    for a, b in zip(new, out):
        a[:n] = b[:n]
    new_line[:n] = out_line[:n]
    return new, new_line


def _resolve_fallbacks(buf: np.ndarray, fb: np.ndarray, n_fb: int, out: tuple) -> None:
    """Parse the tokens the kernel could not with ``float()``; raise for a non-numeric one."""
    for s, e, line, field, row in fb[:n_fb].tolist():
        token = bytes(buf[s:e])
        try:
            value = float(token)
        except ValueError:
            raise _LineError(BadLine(line, N_FIELDS, field, token.decode("utf-8", "replace"))) from None
        slot = _COL_SLOT[field]
        if row >= 0 and slot >= 0:
            out[slot][row] = value


def _parse_range(path: Path, start: int, end: int, step: int) -> tuple[list, np.ndarray, int]:
    """Parse the whole lines in bytes ``[start, end)`` of ``path``; line numbers start at 1 there.

    Returns the kept columns (list of float64 arrays), their local line numbers and the number
    of lines in the range; raises :class:`_LineError` with a local line number.
    """
    cap = max(1024, (end - start) // (60 * step))  # NGSIM lines are ~140 bytes; grown if needed
    out = tuple(np.empty(cap) for _ in KEPT_COLUMNS)
    out_line = np.empty(cap, np.int64)
    fb = np.empty((_FB_CAP, 5), np.int64)
    buf = np.empty(BLOCK_BYTES, np.uint8)
    n_out, line, filled, left, first = 0, 1, 0, end - start, start == 0
    with open(path, "rb", buffering=0) as f:
        f.seek(start)
        while True:
            if left:
                if filled == buf.shape[0]:  # one line longer than the block: widen the block
                    buf = np.concatenate([buf, np.empty_like(buf)])
                got = f.readinto(memoryview(buf)[filled : filled + left])
                left = 0 if got == 0 else left - got
                filled += got
            pos = 0
            if first:
                first = False
                if bytes(buf[:3]) == BOM:
                    pos = 3
            final = left == 0
            while True:
                pos, line, n_out, n_fb, status, count = _parse_block(
                    buf, filled, final, pos, line, step, _COL_SLOT, _POW10, out, out_line, n_out, fb, 0
                )
                _resolve_fallbacks(buf, fb, n_fb, out)
                if status == _OUT_FULL:
                    out, out_line = _grow(out, out_line, n_out)
                elif status == _BAD_COUNT:
                    raise _LineError(BadLine(line, count, -1, ""))
                elif status == _NEED_INPUT:
                    break
            if final:
                break
            # keep the unparsed tail (an incomplete line) at the front of the block
            rest = filled - pos
            buf[:rest] = buf[pos:filled]
            filled = rest
    return [a[:n_out] for a in out], out_line[:n_out], line - 1


def _ranges(path: Path, size: int, threads: int) -> list[tuple[int, int]]:
    """Split the file into up to ``threads`` byte ranges of whole lines."""
    k = max(1, min(threads, size // MIN_RANGE_BYTES))
    cuts = [0]
    with open(path, "rb") as f:
        for i in range(1, k):
            f.seek(max(cuts[-1], i * size // k))
            f.readline()  # the range ends after a newline
            cuts.append(f.tell())
    cuts.append(size)
    return [(a, b) for a, b in itertools.pairwise(cuts) if b > a]


def read_txt_columns(
    path: Path, step: int = 1, threads: int | None = None
) -> tuple[dict[str, np.ndarray], int]:
    """Read an NGSIM ``trajectories-*.txt`` file into float64 columns, in file order.

    Files above :data:`MIN_RANGE_BYTES` are cut into byte ranges of whole lines parsed at the same
    time on ``threads`` threads (the kernel releases the GIL); line numbers are made global after.

    Parameters
    ----------
    path : Path
        the file: 18 numeric fields a line separated by any run of spaces/tabs, CR or LF line ends,
        no header, optional UTF-8 BOM, a last line with or without newline; blank lines are skipped.
    step : int
        keep only rows whose Frame_ID is a multiple of ``step`` (rows whose Frame_ID needed the
        slow path are kept whatever their frame, and must be filtered by the caller).
    threads : int, optional
        parallel ranges; default the CPUs this process may use.

    Returns
    -------
    columns : dict of str to ndarray
        :data:`KEPT_COLUMNS` as float64 arrays of shape (R,) and ``line`` (int64, 1-based physical
        line of each row).
    n_lines : int
        number of lines in the file.

    Raises
    ------
    InputError
        a line whose field count is not 18 (a truncated last line included) or a field that
        ``float()`` rejects; the message names the file, line and column.
    """
    size = path.stat().st_size
    if threads is None:
        threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    ranges = _ranges(path, size, threads)
    with ThreadPoolExecutor(len(ranges)) as pool:
        futures = [pool.submit(_parse_range, path, a, b, step) for a, b in ranges]
        parts, offset = [], 0
        for fut in futures:  # in file order, so that the first bad line is the one reported
            try:
                cols, lines, n_lines = fut.result()
            except _LineError as e:
                bad = dataclasses.replace(e.bad, line=e.bad.line + offset)
                raise InputError(describe_bad_line(path, bad, TXT_COLUMNS, _KINDS, numbered=True)) from None
            lines += offset
            parts.append((cols, lines))
            offset += n_lines
    if len(parts) == 1:
        cols, lines = parts[0]
        out = dict(zip(KEPT_COLUMNS, cols))
    else:  # column by column, freeing each range's piece once it is copied
        out = {}
        for k, name in enumerate(KEPT_COLUMNS):
            out[name] = np.concatenate([p[0][k] for p in parts])
            for p in parts:
                p[0][k] = None
        lines = np.concatenate([p[1] for p in parts])
    out["line"] = lines
    return out, offset
