"""TFRecord files without TensorFlow: the record framing, both CRCs checked, read one record at a time.

A TFRecord file is a sequence of records, each framed as::

    uint64 length (little-endian) | uint32 masked CRC-32C of those 8 bytes | length bytes | uint32 masked CRC-32C of them

with ``mask(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8`` (mod 2^32), TensorFlow's
``tsl/lib/hash/crc32c.h``. The CRC-32C (Castagnoli) itself comes from ``google-crc32c`` (the C
library behind Google's own storage clients, hardware-accelerated where the CPU has it), not
from code written here. A corrupt or truncated record is one :class:`InputError` line naming the
file, the record's index and its byte offset. Records are read one at a time from an open file:
memory holds one record, whatever the file's size (an official Waymo shard is ~1.5 GB).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import google_crc32c

from .schema import InputError

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")  # length, masked crc of the length
_FOOTER = struct.Struct("<I")  # masked crc of the data


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC-32C of ``data``."""
    crc = google_crc32c.value(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def frame(data: bytes) -> bytes:
    """One record, framed."""
    n = struct.pack("<Q", len(data))
    return n + struct.pack("<I", masked_crc(n)) + data + struct.pack("<I", masked_crc(data))


def write_records(path: Path, records: Iterable[bytes]) -> int:
    """Write ``records`` to ``path`` (framed, as TensorFlow's writer does, no compression), atomically
    (a temporary name in the same folder, then renamed); their count."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    n = 0
    try:
        with open(tmp, "wb") as f:
            for r in records:
                f.write(frame(r))
                n += 1
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return n


def iter_records(path: Path, offset: int = 0, index: int = 0) -> Iterator[tuple[int, int, bytes]]:
    """(index, byte offset, data) of each record of ``path`` from byte ``offset`` on (the record
    numbered ``index`` there), both CRCs checked; :class:`InputError` at the first bad record."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    with f:
        f.seek(offset)
        while True:
            where = f"{path}: record {index} (byte {offset})"
            head = f.read(_HEADER.size)
            if not head:
                return
            if len(head) < _HEADER.size:
                raise InputError(f"{where}: truncated record header ({len(head)} of {_HEADER.size} bytes)")
            length, crc = _HEADER.unpack(head)
            if masked_crc(head[:8]) != crc:
                raise InputError(f"{where}: bad CRC of the record length: corrupt file, or not a TFRecord file")
            data = f.read(length)
            if len(data) < length:
                raise InputError(f"{where}: truncated record ({len(data)} of {length} bytes)")
            foot = f.read(_FOOTER.size)
            if len(foot) < _FOOTER.size:
                raise InputError(f"{where}: truncated record (its data CRC is missing)")
            if masked_crc(data) != _FOOTER.unpack(foot)[0]:
                raise InputError(f"{where}: bad CRC of the record data: corrupt record")
            yield index, offset, data
            offset += _HEADER.size + length + _FOOTER.size
            index += 1
