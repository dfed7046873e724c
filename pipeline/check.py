"""Raw-folder validation: what is wrong with a user's raw files, reported line by line, not raised.

:func:`run_check` checks a raw folder against its data manifest (``mftraj/data_manifests/<name>.json``:
expected files, headers) and then against its adapter (every scene read through the adapter
contract), and returns every problem found as one line of text instead of stopping at the first.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..config import ParseConfig, from_dict
from .adapters import canonical_name, get_adapter
from .rawio import BOM, HEAD_BYTES, check_columns, identify_header, load_manifest, manifest_names, walk_raw  # noqa: F401
from .schema import InputError

# ---------------------------------------------------------------------------------------------
# The folder check
# ---------------------------------------------------------------------------------------------


def _glob_regex(pattern: str) -> re.Pattern:
    # Manifest globs are "**/<name pattern>": matched against the file name at any depth.
    name = pattern.rsplit("/", 1)[-1]
    return re.compile(re.escape(name).replace(r"\*", "[^/]*").replace(r"\?", "[^/]") + r"\Z")


def _group_key(f: str, group: re.Pattern) -> str:
    # A group (a highD recording) is the name prefix the manifest's regex captures, per folder.
    folder, _, name = f.rpartition("/")
    m = group.match(name)
    key = m.group(1) if m else name
    return f"{folder}/{key}" if folder else key


def _header_problem(path: Path, spec: dict, label: str, own: frozenset[str]) -> str | None:
    """One line describing what is wrong with the start of ``path`` against ``spec``, or None."""
    if spec.get("format", "text") != "text":
        return None  # binary or JSON files (Argoverse 2): their adapter reads and checks the schema
    try:
        with open(path, "rb") as fh:
            # Read only as far as the header and the start of a data row: at 200k+ files, whole
            # files would cost as much I/O as parsing them.
            head = fh.read(HEAD_BYTES)
            while not head.partition(b"\n")[2].strip() and len(head) % HEAD_BYTES == 0:
                more = fh.read(HEAD_BYTES)
                if not more:
                    break
                head += more
    except OSError as e:
        return f"{path}: cannot read ({e.strerror})"
    head = head.removeprefix(BOM)
    lines = head.splitlines()
    if not head.strip():
        return f"{path}: empty file"
    first = lines[0].decode("utf-8", "replace")
    expected = [c["name"] for c in spec["columns"]]
    if not spec.get("header", True):
        n = len(first.split())
        return (
            None
            if n == len(expected)
            else f"{path}: line 1: {n} fields, expected {len(expected)} ({' '.join(expected)})"
        )
    if len(lines) < 2 or not any(ln.strip() for ln in lines[1:]):
        return f"{path}: no data rows after the header"
    got = [c.strip() for c in first.split(spec.get("delimiter", ","))]
    fold = (lambda s: s) if spec.get("case_sensitive", True) else str.lower
    got = [fold(c) for c in got]
    if spec.get("extra_columns") == "ignored":  # the adapter reads what it needs and ignores the rest
        known = {fold(c) for c in expected}
        got = [c for c in got if c in known]
    optional = {fold(c["name"]) for c in spec["columns"] if c.get("optional")}
    # Optional columns (NGSIM's Location) count as expected only where the file has them.
    want = [fold(c) for c in expected if fold(c) not in optional or fold(c) in got]
    try:
        check_columns(path, got, want, label, own)
    except InputError as e:
        return str(e)
    return None


def run_check(dataset: str, raw_dir: Path, cfg: ParseConfig | None = None) -> list[str]:
    """Check a raw folder against its data manifest and its adapter; return the problems found.

    Parameters
    ----------
    dataset : a manifest name (``ngsim``, ``highd``, ``argoverse1``, ``mocad``) or an alias.
    raw_dir : the raw folder, searched recursively (hidden files and folders skipped).
    cfg : parse options; default: the manifest's ``parse_config`` (MoCAD turns the US-101 lane
        merge off).

    Returns
    -------
    One line per problem, in this order: no expected files, a file group (e.g. a highD
    recording) lacking a member, empty files and wrong headers, then every
    :class:`InputError` raised while listing and reading the scenes, and the rows each scene
    dropped (``<scene>: duplicates dropped: 3``). An empty list means the folder is usable.
    """
    raw_dir = Path(raw_dir)
    man = load_manifest(dataset)
    adapter_name = man.get("adapter", man["dataset"])
    if cfg is None:
        cfg = from_dict(ParseConfig, {"dataset": canonical_name(adapter_name), **man.get("parse_config", {})})
    only = None
    if raw_dir.is_file() and hasattr(get_adapter(adapter_name), "from_raw"):  # one table (the tracks table)
        only = raw_dir.name
        raw_dir, cfg = get_adapter(adapter_name).from_raw(raw_dir, cfg)
    if not raw_dir.is_dir():
        return [f"{raw_dir}: raw folder does not exist"]
    files = [only] if only else walk_raw(raw_dir)
    if not files:
        return [f"{raw_dir}: raw folder is empty"]

    # A bring-your-own layout (MoCAD) is told apart from its adapter's own files by columns only.
    family = frozenset(
        f"{m['title']} {spec['role']}"
        for m in (man, load_manifest(adapter_name))
        for lay in m["layouts"]
        for spec in lay["files"]
    )
    problems, flagged, matched_any = _layout_problems(raw_dir, man, files, family)
    if not matched_any:
        globs = sorted({s["glob"] for lay in man["layouts"] for s in lay["files"]})
        return problems + [
            f"{raw_dir}: no {man['title']} files (expected {', '.join(globs)}); found e.g. {files[0]!r}"
        ]
    try:
        adapter = get_adapter(adapter_name)
    except ImportError as e:
        return problems + [f"{man['title']}: adapter {adapter_name!r} is not available ({e})"]
    return problems + _scene_problems(adapter, raw_dir, cfg, flagged)


def _layout_problems(raw_dir: Path, man: dict, files: list[str], family: frozenset) -> tuple[list[str], set[str], bool]:
    """The manifest's layouts against the folder's files: missing files or group members, wrong headers.

    Returns the problems, the files whose header is wrong (not read again) and whether any layout
    matched a file at all.
    """
    problems: list[str] = []
    flagged: set[str] = set()
    matched_any = False
    for layout in man["layouts"]:
        specs = [(spec, _glob_regex(spec["glob"])) for spec in layout["files"]]
        hits = {spec["role"]: [f for f in files if rx.match(f.rsplit("/", 1)[-1])] for spec, rx in specs}
        if not any(hits.values()):
            continue
        matched_any = True
        if layout.get("group"):
            group = re.compile(layout["group"])
            keys: dict[str, set[str]] = {}
            for role, fs in hits.items():
                for f in fs:
                    keys.setdefault(_group_key(f, group), set()).add(role)
            for key, roles in sorted(keys.items()):
                for spec, _ in specs:
                    if spec["role"] not in roles:
                        problems.append(
                            f"{raw_dir}: {layout['group_label']} {key!r} has no {spec['glob'].rsplit('/', 1)[-1]} file"
                        )
        else:
            for spec, _ in specs:
                if not hits[spec["role"]] and spec.get("required", True):
                    problems.append(f"{raw_dir}: no file matches {spec['glob']} ({layout['name']} layout)")
        for spec, _ in specs:
            for f in hits[spec["role"]]:
                msg = _header_problem(raw_dir / f, spec, f"{man['title']} {spec['role']}", family)
                if msg:
                    problems.append(msg)
                    flagged.add(f)
    return problems, flagged, matched_any


def _scene_problems(adapter, raw_dir: Path, cfg: ParseConfig, flagged: set[str]) -> list[str]:
    """What the adapter finds listing and reading every scene (its InputErrors, the rows each dropped)."""
    try:
        scenes = adapter.list_scenes(raw_dir, cfg)
    except InputError as e:
        return [str(e)]
    problems = []
    for ref in scenes:
        if flagged.intersection(ref.files):
            continue  # already reported from its header; reading it would repeat the message
        try:
            _, stats = adapter.read_scene(raw_dir, ref, cfg)
        except InputError as e:
            problems.append(str(e))
            continue
        problems += [
            f"{ref.name}: {k.replace('_', ' ')}: {v}"
            for k, v in stats.items()
            if k.endswith("_dropped") and v
        ]
    return problems
