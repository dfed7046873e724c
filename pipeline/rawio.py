"""Reading raw CSV files so that bad input becomes one line naming the file, line and column.

The helpers every adapter uses (:func:`read_csv_checked`, :func:`raise_at_row`) and the
data-manifest lookups they need (:func:`load_manifest`, :func:`identify_header`, to name the
dataset a foreign header belongs to). A malformed file becomes one
:class:`~mftraj.pipeline.schema.InputError` with the 1-based physical line and the column.
Nothing here knows one dataset's layout: that lives in the manifests and the adapters.
"""

from __future__ import annotations

import csv
import functools
import importlib.resources
import io
import json
from collections.abc import Mapping
from pathlib import Path

import polars as pl

from .adapters import canonical_name
from .schema import InputError

BOM = b"\xef\xbb\xbf"
HEAD_BYTES = 8192  # bytes read per file by the header check (a header is a few hundred)
_NUMERIC = (pl.Int64, pl.Int32, pl.Int16, pl.Float64, pl.Float32)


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
    """The data manifest of ``dataset`` (a manifest name such as ``mocad``, or an adapter alias)."""
    name = dataset.lower()
    if name not in manifest_names():
        name = canonical_name(dataset)  # aliases such as "argoverse"; raises for unknown names
    return json.loads(_load_manifest_text(name))


def identify_header(columns: list[str]) -> str | None:
    """Which known raw file a header belongs to, e.g. ``"NGSIM CSV export"``; None if none fits.

    A header is recognised when it holds at least 80 % of a manifest file's columns (compared
    without case), so a file with one column missing is still named for what it is.
    """
    got = {c.strip().lower() for c in columns}
    best, best_share = None, 0.0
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
                if share >= 0.8 and share > best_share:
                    best, best_share = f"{man['title']} {spec['role']}", share
    return best


# ---------------------------------------------------------------------------------------------
# Raw-CSV helpers shared by the adapters
# ---------------------------------------------------------------------------------------------


def check_columns(
    path: Path, columns: list[str], expected: list[str], label: str, own: frozenset[str] = frozenset()
) -> None:
    """Raise one-line :class:`InputError` unless ``columns`` are ``expected`` (any order, exact case).

    A header that :func:`identify_header` recognises as another file than ``label`` (and not one
    of ``own``, the related layouts) is reported as the wrong dataset; else the missing, extra
    and duplicated columns are listed.
    """
    if sorted(columns) == sorted(expected) and len(set(columns)) == len(columns):
        return
    seen = identify_header(columns)
    if seen is not None and seen.lower() != label.lower() and seen not in own:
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
    raise InputError(f"{path}: line 1: {'; '.join(parts)} (the {label} header is {','.join(expected)})")


def _locate_bad_field(
    path: Path, data: bytes, columns: list[str], schema: Mapping[str, pl.DataType]
) -> str | None:
    """The first malformed line of a CSV, as an error message; None if every line looks fine.

    Runs only after the fast polars read failed, so a per-line Python loop is acceptable here.
    """
    text = data.decode("utf-8", "replace")
    reader = csv.reader(io.StringIO(text, newline=""))
    next(reader, None)  # the header was checked already
    n = len(columns)
    numeric = [isinstance(schema[c], _NUMERIC) for c in columns]
    ints = [schema[c].is_integer() for c in columns]
    # Only a last line without its newline can be a cut-off write; elsewhere a short line is short.
    cut_line = None if text.endswith("\n") else text.count("\n") + 1
    for fields in reader:
        line = reader.line_num
        if not fields:
            return f"{path}: line {line}: empty line"
        if len(fields) != n:
            if len(fields) < n and line == cut_line:
                return f"{path}: line {line}: truncated last line ({len(fields)} of {n} fields)"
            return f"{path}: line {line}: {len(fields)} fields, expected {n}"
        for col, val, num, is_int in zip(columns, fields, numeric, ints):
            if val == "":
                return f"{path}: line {line}, column {col}: empty field"
            if num:
                try:
                    int(val) if is_int else float(val)
                except ValueError:
                    kind = "an integer" if is_int else "a number"
                    return f"{path}: line {line}, column {col}: {val[:40]!r} is not {kind}"
    return None


def read_csv_checked(
    path: Path, schema: Mapping[str, pl.DataType], label: str, *, final_newline: bool = False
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
    check_columns(path, columns, list(schema), label)
    if nl < 0 or not data[nl + 1 :].strip():
        raise InputError(f"{path}: no data rows after the header")
    if final_newline and not data.endswith(b"\n"):
        last = data.count(b"\n") + 1
        raise InputError(f"{path}: line {last}: truncated last line (no final newline)")
    try:
        df = pl.read_csv(data, schema={c: schema[c] for c in columns})
    except pl.exceptions.PolarsError as e:
        msg = _locate_bad_field(path, data, columns, schema)
        raise InputError(msg or f"{path}: not a valid {label} CSV ({str(e).splitlines()[0]})") from None
    # Short lines, empty fields and blank lines all come back as nulls: find the line in Python.
    if any(s.null_count() for s in df.get_columns()):
        msg = _locate_bad_field(path, data, columns, schema)
        raise InputError(msg or f"{path}: empty fields")
    return df if columns == list(schema) else df.select(list(schema))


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
