"""The one raw-file I/O module: folder walking, checked CSV reading, and the bad-line locator.

Every adapter and ``check`` reads raw folders and files through these helpers, so that bad input
becomes one :class:`~mftraj.pipeline.schema.InputError` line naming the file, the 1-based physical
line and the column, worded the same way everywhere:

* :func:`walk_tree` / :func:`walk_raw`: the folders and files of a raw folder (hidden ones skipped),
  and :class:`SceneRef`, one scene of it as an adapter lists it;
* :func:`read_csv_checked`: a whole small CSV with an exact header and schema (highD, Argoverse);
* :func:`read_csv_blocks`: a large CSV in blocks of whole lines (NGSIM's export, gigabytes);
* :func:`find_bad_line` / :func:`line_error`: the slow path both readers take after polars
  failed, naming the first malformed line;
* :func:`raise_at_row`: a value check on a table as read, naming the line of the first failure;
* the data-manifest lookups (:func:`load_manifest`, :func:`identify_header`) that name the
  dataset a foreign header belongs to.

Nothing here knows one dataset's layout: that lives in :mod:`~mftraj.pipeline.formats`, the
manifests and the adapters. (The NGSIM whitespace layout has its own byte parser, a numba kernel
in :mod:`~mftraj.pipeline.adapters.ngsim_txt`.)
"""

from __future__ import annotations

import functools
import importlib.resources
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import polars as pl

from ..config import DATASET_REGISTRY, canonical_name
from .schema import InputError

BOM = b"\xef\xbb\xbf"
HEAD_BYTES = 8192  # bytes read per file by the header check (a header is a few hundred)
CSV_BLOCK_BYTES = 1 << 22  # bytes parsed per polars call by read_csv_blocks: memory holds a block or two
# What a field must hold, per column, for find_bad_line: "int", "float", "float?" (a number or
# empty), "str" (not empty), "any" (an ignored extra column), or a tuple of the allowed values.
Kind = str | tuple[str, ...]


# ---------------------------------------------------------------------------------------------
# Raw folders
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneRef:
    """One scene of a raw folder: its name, the raw files it reads, and how to select its rows."""

    name: str  # unique within the raw folder, safe as a file name
    files: tuple[str, ...]  # paths relative to the raw folder
    select: tuple = ()  # adapter-specific row selector (JSON-able), e.g. ("us-101", 0) for a CSV period


def walk_tree(raw_dir: Path) -> Iterator[tuple[PurePosixPath, list[str], list[str]]]:
    """``os.walk`` of ``raw_dir`` without hidden entries: (folder, its sub-folders, its files) per folder.

    The folder is relative to ``raw_dir`` (``.`` for ``raw_dir`` itself); sub-folders and files are
    sorted, and folders are visited in that order. A name starting with ``.`` is hidden at any
    depth (editor swap files, ``.cache`` of a previous run, macOS ``._*`` twins): this is the one
    place that rule lives. Uses ``os.walk`` (no ``stat()`` per file: at 200k+ scenarios that
    matters) and does not follow symlinked folders; symlinked files are listed.
    """
    for root, dirs, files in os.walk(raw_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        rel = PurePosixPath(Path(root).relative_to(raw_dir).as_posix())
        yield rel, dirs, sorted(f for f in files if not f.startswith("."))


def walk_raw(raw_dir: Path, tree: list | None = None) -> list[str]:
    """The files under ``raw_dir`` as sorted relative POSIX paths, hidden ones skipped (:func:`walk_tree`,
    or the ``tree`` it already gave)."""
    return sorted(str(rel / f) for rel, _, files in (tree if tree is not None else walk_tree(raw_dir)) for f in files)


# ---------------------------------------------------------------------------------------------
# Manifests
# ---------------------------------------------------------------------------------------------


def manifest_names() -> list[str]:
    """The datasets that ship a data manifest (``ngsim``, ``highd``, ``argoverse1``, ``mocad``)."""
    folder = importlib.resources.files("mftraj").joinpath("data_manifests")
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


@functools.cache
def _load_manifest_text(name: str) -> str:
    return importlib.resources.files("mftraj").joinpath("data_manifests", f"{name}.json").read_text("utf-8")


def load_manifest(dataset: str) -> dict:
    """The data manifest of ``dataset`` (a manifest name such as ``mocad``, or an adapter alias); a
    dataset of another package has its own (``DatasetSpec.manifest``, ``package:file.json``)."""
    name = dataset.lower()
    if name not in manifest_names():
        name = canonical_name(dataset)  # aliases such as "argoverse"; raises for unknown names
        own = DATASET_REGISTRY[name].manifest
        if own:
            package, _, file = own.partition(":")
            return json.loads(importlib.resources.files(package).joinpath(file).read_text("utf-8"))
    return json.loads(_load_manifest_text(name))


def identify_header(columns: list[str]) -> str | None:
    """Which known raw file a header belongs to, e.g. ``"NGSIM CSV export"``; None if none fits.

    A header is recognised when it holds at least 80 % of a manifest file's columns (compared
    without case), so a file with one column missing is still named for what it is.
    """
    matches = header_matches(columns)
    return matches[0] if matches else None


def header_matches(columns: list[str]) -> list[str]:
    """Every known raw file that fits a header best (several where datasets share a layout, as
    inD, rounD and uniD do), in manifest order; see :func:`identify_header`."""
    got = {c.strip().lower() for c in columns}
    best, best_share = [], 0.0
    for name in manifest_names():
        man = json.loads(_load_manifest_text(name))
        if man.get("adapter", name) != name:
            continue  # bring-your-own layouts (MoCAD) reuse another dataset's files
        for layout in man["layouts"]:
            for spec in layout["files"]:
                if not spec.get("header", True):
                    continue
                want = {c["name"].lower() for c in spec["columns"]}
                share = len(got & want) / len(want)
                label = f"{man['title']} {spec['role']}"
                if share >= 0.8 and share > best_share:
                    best, best_share = [label], share
                elif share >= 0.8 and share == best_share and label not in best:
                    best.append(label)
    return best


# ---------------------------------------------------------------------------------------------
# Raw-file helpers shared by the adapters (CSV, and the column check of Parquet files)
# ---------------------------------------------------------------------------------------------


def _one_name(labels: list[str]) -> str:
    """Several datasets' files of one layout as one name: ``exiD, inD, rounD or uniD tracksMeta``."""
    titles, roles = zip(*(label.split(" ", 1) for label in labels))
    if len(labels) == 1 or len(set(roles)) > 1:
        return labels[0]
    return f"{', '.join(titles[:-1])} or {titles[-1]} {roles[0]}"


def check_columns(
    path: Path, columns: list[str], expected: list[str], label: str, own: frozenset[str] = frozenset(),
    *, parquet: bool = False,
) -> None:  # fmt: skip
    """Raise one-line :class:`InputError` unless ``columns`` are ``expected`` (any order, exact case).

    A header that :func:`identify_header` recognises as another file than ``label`` (and not one
    of ``own``, the related layouts) is reported as the wrong dataset; else the missing, extra
    and duplicated columns are listed. ``parquet``: the columns are a Parquet file's schema, which
    has no line 1 to point at, so the message says the file is not a ``label`` file instead.
    """
    if sorted(columns) == sorted(expected) and len(set(columns)) == len(columns):
        return
    matches = header_matches(columns)
    seen = _one_name(matches) if matches else None
    if seen is not None and label.lower() not in {m.lower() for m in matches} and not own.intersection(matches):
        if parquet:
            raise InputError(f"{path}: not an {label} file: its columns are those of the {seen} layout")
        raise InputError(
            f"{path}: line 1: wrong dataset: the header matches the {seen} layout, not the {label} layout"
        )
    dup = sorted({c for c in columns if columns.count(c) > 1})
    missing = [c for c in expected if c not in columns]
    extra = [c for c in columns if c not in expected]
    parts = ([f"missing columns {missing}"] if missing else []) + (
        [f"extra columns {extra}"] if extra else []
    )
    parts += [f"duplicated columns {dup}"] if dup else []
    if parquet:
        raise InputError(f"{path}: not an {label} file: {'; '.join(parts)} "
                         f"(an {label} file has the columns {', '.join(expected)})")
    raise InputError(f"{path}: line 1: {'; '.join(parts)} (the {label} header is {','.join(expected)})")


def _kind(dtype: pl.DataType) -> Kind:
    return "int" if dtype.is_integer() else "float" if dtype.is_numeric() else "str"


@dataclass(frozen=True)
class BadLine:
    """The first malformed line of a file, as :func:`find_bad_line` finds it."""

    line: int  # 1-based physical line
    fields: int  # its number of comma-separated fields (0 for a blank line)
    column: int  # index of the bad field; -1: wrong field count, -2: blank line
    value: str  # the bad field, quotes stripped ("" for the whole-line cases)


def find_bad_line(
    source: Path | bytes, names: Sequence[str], kinds: Sequence[Kind], *, skip_blank: bool,
    upto_line: int | None = None,
) -> BadLine | None:  # fmt: skip
    """The first line after the header whose fields do not fit ``kinds``; None if every line fits.

    The slow path after a fast polars read failed: the file is re-read as text lines (streamed
    for a path, so a gigabyte file is not held whole) and every field is tested with vectorised
    casts. ``names`` is the header's column order, ``kinds`` what each column must hold;
    ``skip_blank`` passes blank lines instead of reporting them; ``upto_line`` stops the scan
    there. Fields are split at every comma (the raw formats quote nothing; quotes around a field
    are stripped). Bytes that are not UTF-8 are replaced, so they show as a bad value.
    """
    opts = {"has_header": False, "separator": "\x1f", "quote_char": None, "schema": {"text": pl.String()},
            "row_index_name": "row", "encoding": "utf8-lossy"}  # fmt: skip
    lf = pl.scan_csv(source, **opts) if isinstance(source, Path) else pl.read_csv(source, **opts).lazy()
    text = pl.col("text")  # null for a blank line; polars drops the CR of a CRLF line end
    lf = lf.filter(pl.col("row") > 0)
    if skip_blank:
        lf = lf.filter(text.str.strip_chars().str.len_bytes() > 0)
    if upto_line is not None:
        lf = lf.filter(pl.col("row") < upto_line)
    fields = text.str.split(",")
    checks = [] if skip_blank else [pl.when(text.is_null() | (text == "")).then(pl.lit(-2))]
    checks.append(pl.when(fields.list.len() != len(names)).then(pl.lit(-1)))
    for k, kind in enumerate(kinds):
        f = fields.list.get(k, null_on_oob=True).str.strip_chars('"')
        if isinstance(kind, tuple):
            bad = f.is_null() | ~f.is_in(kind)
        elif kind == "any":
            continue
        elif kind == "str":
            bad = f.is_null() | (f == "")
        else:
            num = f.cast(pl.Int64 if kind == "int" else pl.Float64, strict=False).is_null()
            bad = ((f != "") & num) if kind == "float?" else (f.is_null() | (f == "") | num)
        checks.append(pl.when(bad).then(pl.lit(k)))
    first = (
        lf.with_columns(col=pl.coalesce(checks), n=fields.list.len())
        .filter(pl.col("col").is_not_null())
        .head(1)
        .collect(engine="streaming")
    )
    if first.height == 0:
        return None
    row = first.row(0, named=True)
    k = row["col"]
    value = row["text"].split(",")[k].strip('"') if k >= 0 else ""
    return BadLine(row["row"] + 1, row["n"] or 0, k, value)


def describe_bad_line(
    path: Path, bad: BadLine, names: Sequence[str], kinds: Sequence[Kind], *, numbered: bool,
    cut_line: int | None = None,
) -> str:  # fmt: skip
    """The one-line message for ``bad``.

    ``numbered`` names a column by position and name (``column 5 (Local_X)``, for NGSIM, whose
    txt layout has no header to look names up in) instead of by name (``column X``);
    ``cut_line`` is the last line of a file without a final newline, where a short line is
    reported as truncated.
    """
    n = len(names)
    at = f"{path}: line {bad.line}"
    if bad.column == -2:
        return f"{at}: empty line"
    if bad.column == -1:
        if numbered:
            return f"{at}: {bad.fields} fields, expected {n} ({'truncated line?' if bad.fields < n else 'extra fields'})"
        if bad.fields < n and bad.line == cut_line:
            return f"{at}: truncated last line ({bad.fields} of {n} fields)"
        return f"{at}: {bad.fields} fields, expected {n}"
    name, kind, value = names[bad.column], kinds[bad.column], bad.value
    where = f"{at}, column {bad.column + 1} ({name})" if numbered else f"{at}, column {name}"
    if isinstance(kind, tuple):
        return f"{where}: unknown {name} {value!r}; expected one of {', '.join(kind)}"
    if value == "":
        return f"{where}: empty field"
    return f"{where}: {value[:40]!r} is not {'an integer' if kind == 'int' else 'a number'}"


def line_error(
    path: Path, names: Sequence[str], kinds: Sequence[Kind], *, source: Path | bytes | None = None,
    numbered: bool = False, skip_blank: bool = False, upto_line: int | None = None,
    cut_line: int | None = None, fallback: str | None = None,
) -> InputError:  # fmt: skip
    """The :class:`InputError` naming the first bad line of ``path`` (or of ``source``, its bytes).

    ``fallback`` is the message where the line scan finds nothing (the fast reader failed for a
    reason no single field shows).
    """
    try:
        bad = find_bad_line(path if source is None else source, names, kinds, skip_blank=skip_blank,
                            upto_line=upto_line)  # fmt: skip
    except pl.exceptions.PolarsError as e:
        return InputError(f"{path}: unreadable CSV: {str(e).splitlines()[0]}")
    if bad is None:
        return InputError(fallback or f"{path}: unreadable CSV (no bad line found by the line scan)")
    return InputError(describe_bad_line(path, bad, names, kinds, numbered=numbered, cut_line=cut_line))


def read_csv_checked(
    path: Path, schema: Mapping[str, pl.DataType], label: str, *, final_newline: bool = False,
    ignored: list[str] | None = None,
) -> pl.DataFrame:
    """Read one raw CSV with exactly the columns of ``schema``, or raise a one-line :class:`InputError`.

    Parameters
    ----------
    path : the file; a UTF-8 BOM is tolerated.
    schema : column name -> dtype, in the order the returned table has (the file may order the
        columns differently; names are compared exactly).
    label : what the file should be, for messages (``"Argoverse 1 scenario"``).
    final_newline : if true, a missing final newline is a truncated last line (use only where
        every real file of the format ends with one).
    ignored : if a list, columns beyond ``schema`` are allowed (when none of ``schema`` is missing),
        not converted, and their names appended to it; else they are an error.

    Returns
    -------
    The rows in file order; row ``i`` is physical line ``i + 2``: blank lines, which would break
    that, are errors, and the raw formats read with this quote no field (a quoted field holding
    a newline would shift the line numbers of later messages, not the values).
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    data = data.removeprefix(BOM)
    if not data.strip():
        raise InputError(f"{path}: empty file")
    nl = data.find(b"\n")
    header = (data if nl < 0 else data[:nl]).decode("utf-8", "replace").rstrip("\r")
    columns = header.split(",")
    extra = [c for c in columns if c not in schema] if ignored is not None and set(schema) <= set(columns) else []
    check_columns(path, [c for c in columns if c not in extra], list(schema), label)
    if nl < 0 or not data[nl + 1 :].strip():
        raise InputError(f"{path}: no data rows after the header")
    if final_newline and not data.endswith(b"\n"):
        last = data.count(b"\n") + 1
        raise InputError(f"{path}: line {last}: truncated last line (no final newline)")
    # Only a last line without its newline can be a cut-off write; elsewhere a short line is short.
    bad = functools.partial(
        line_error, path, columns, [_kind(schema[c]) if c in schema else "any" for c in columns], source=data,
        cut_line=None if data.endswith(b"\n") else data.count(b"\n") + 1,
    )  # fmt: skip
    try:
        df = pl.read_csv(data, schema={c: schema.get(c, pl.String()) for c in columns})
    except pl.exceptions.PolarsError as e:
        raise bad(fallback=f"{path}: not a valid {label} CSV ({str(e).splitlines()[0]})") from None
    # Short lines, empty fields and blank lines all come back as nulls: find the line.
    if has_nulls(df, list(schema)):
        raise bad(fallback=f"{path}: empty fields")
    if extra:
        ignored.extend(extra)
    return df if columns == list(schema) else df.select(list(schema))


def has_nulls(df: pl.DataFrame, columns: Sequence[str] | None = None) -> bool:
    """Whether any of ``columns`` (default all) holds a null; null counts are stored, no pass over the data."""
    return any(df[c].null_count() for c in (df.columns if columns is None else columns))


def read_csv_blocks(
    path: Path, schema: Mapping[str, pl.DataType], columns: Sequence[str], on_bad: Callable[[int], Exception]
) -> Iterator[tuple[pl.DataFrame, int]]:
    """Yield ``(block, line)``: ``columns`` of successive runs of whole lines, and the first one's line.

    For files too large to hold whole (NGSIM's export): the file is read :data:`CSV_BLOCK_BYTES` at a
    time, each block parsed with the explicit ``schema`` (column -> dtype in header order; no
    inference) and only the asked-for columns converted. The header line (checked by the
    caller) is skipped. polars returns one row per physical line (a blank line is a row of
    nulls), which numbers the lines. Every non-blank line must have one comma fewer than the
    schema has columns: this catches short and long lines in the columns that are not
    converted; a block that fails it raises ``on_bad(last line of the block)``. Assumes no
    quoted newlines (the raw formats quote nothing).
    """
    names = list(schema)
    idx = [names.index(c) for c in columns]
    size = CSV_BLOCK_BYTES
    with open(path, "rb", buffering=0) as f:
        f.readline()  # the header (and BOM)
        line = 2
        while data := f.read(size):
            cut = data.rfind(b"\n") + 1
            if 0 < cut < len(data):  # leave the incomplete last line to the next read
                f.seek(cut - len(data), os.SEEK_CUR)
                data = data[:cut]
            elif cut == 0 and len(data) == size:  # a line longer than the block
                f.seek(-len(data), os.SEEK_CUR)
                size *= 2
                continue
            # missing_columns="insert": a block may start with a short or a blank line
            block = pl.read_csv(data, has_header=False, schema=dict(schema), columns=idx, missing_columns="insert")
            blank = 0
            if has_nulls(block, columns):
                blank = block.select(pl.all_horizontal(pl.all().is_null()).sum()).item()
            commas = np.count_nonzero(np.frombuffer(data, np.uint8) == 44)  # 5x faster than bytes.count
            if commas != (block.height - blank) * (len(names) - 1):
                raise on_bad(line + block.height - 1)
            yield block, line
            line += block.height


def raise_at_row(path: Path, df: pl.DataFrame, mask: pl.Expr, column: str, what: str) -> None:
    """Raise ``path: line L, column C: <what>`` for the first row of ``df`` where ``mask`` holds.

    Row ``i`` of ``df`` is physical line ``i + 2`` (as :func:`read_csv_checked` returns it) unless
    ``df`` carries a ``row`` column (0-based data row, from ``with_row_index("row")``) because it
    was filtered. ``what`` may use ``{value}``, the offending field. Returns if no row matches.
    """
    if "row" not in df.columns:
        df = df.with_row_index("row")
    hit = df.filter(mask).head(1)
    if hit.height:
        value = hit[column][0] if column in hit.columns else None
        raise InputError(f"{path}: line {hit['row'][0] + 2}, column {column}: {what.format(value=value)}")
