"""The dependency rule of docs/architecture.md, checked on the imports (AST) of every module.

The allow-list is the doc's own layer table: each row names a layer's files or folder and, in its
``imports`` column, the package files and folders (in backticks) and the third-party packages
(after the ``;``) that the layer may import. A module may import its own layer and the standard
library; anything else it imports must be in its row. Imports inside functions count too: a lazy
import is still a dependency. Nor may the modules import each other in a cycle, lazy or not, where
a package that loads its modules by name (``importlib.import_module(f"{__name__}.{name}")``)
imports each of them.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "mftraj"
DOC = ROOT / "docs" / "architecture.md"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE, *parts])


def _modules() -> list[Path]:
    skip = {"tests", "bench", "docs", "data_manifests", "build"}
    return sorted(p for p in ROOT.rglob("*.py")
                  if not p.relative_to(ROOT).parts[0].startswith(".") and p.relative_to(ROOT).parts[0] not in skip)


MODULES = {_module_name(p): p for p in _modules()}


def _import_nodes(tree: ast.AST, package: str):
    """(imported module, names taken from it) of every import statement, relative ones resolved."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, tuple(a.name for a in node.names)


def imports_of(path: Path, name: str | None = None) -> set[str]:
    """Absolute names of every module ``path`` (module ``name``) imports, relative imports resolved."""
    name = name or _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for mod, names in _import_nodes(ast.parse(path.read_text(), str(path)), package):
        out.add(mod)
        # `from . import store` imports the module mftraj.pipeline.stages.store
        out |= {f"{mod}.{n}" for n in names}
    return out


def module_edges(path: Path, name: str | None = None, modules: dict[str, Path] = MODULES) -> set[str]:
    """The package's modules that ``path`` imports: ``from X import a`` is the module ``X.a`` where there
    is one, else ``X`` (whose ``__init__`` defines ``a``); a package that imports its modules by name
    (``importlib.import_module(f"{__name__}.{...}")``) imports all of them."""
    name = name or _module_name(path)
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for mod, names in _import_nodes(tree, package):
        subs = {f"{mod}.{n}" for n in names if f"{mod}.{n}" in modules}
        out |= subs
        if mod in modules and (not names or len(subs) < len(names)):
            out.add(mod)
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
                and node.args and isinstance(node.args[0], ast.JoinedStr) and node.args[0].values
                and isinstance(node.args[0].values[0], ast.FormattedValue)
                and isinstance(node.args[0].values[0].value, ast.Name) and node.args[0].values[0].value.id == "__name__"):
            out |= {m for m in modules if is_package and m.startswith(name + ".")}
    return out - {name}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` (a list of nodes, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state and (found := visit(n)):
            return found
    return None


# ------------------------------------------------------------------------------------ the doc's table


def layer_table(text: str) -> list[dict]:
    """The rows of the doc's layer table: name, the files or folders of the layer, and what it may import
    (``internal``: files and folders of the package; ``external``: third-party top-level packages)."""
    rows = []
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if re.match(r"\|\s*layer\s*\|", line))
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        layer, where, imports = cells[0], cells[1], cells[-1]
        internal_part, _, external_part = imports.partition(";")
        external = {w for w in re.split(r"[,\s]+", re.sub(r"\([^)]*\)", "", external_part)) if w}
        rows.append({"layer": layer, "files": re.findall(r"`([^`]+)`", where),
                     "internal": re.findall(r"`([^`]+)`", internal_part), "external": external})
    return rows


LAYERS = layer_table(DOC.read_text())


def _rel(module: str) -> str:
    return MODULES[module].relative_to(ROOT).as_posix()


def _covers(entry: str, rel: str) -> bool:
    """Whether a table entry (``config.py``, ``pipeline/``, ``pipeline/stages/store.py``) names this file."""
    return rel.startswith(entry) if entry.endswith("/") else rel == entry


def row_of(rel: str) -> dict | None:
    matches = [(max(len(f) for f in r["files"] if _covers(f, rel)), r) for r in LAYERS if any(_covers(f, rel) for f in r["files"])]
    return max(matches, key=lambda m: m[0])[1] if matches else None


def disallowed(module: str, rel: str, imported: set[str]) -> list[str]:
    """What ``module`` (file ``rel``) imports that its row of the table does not allow."""
    row = row_of(rel)
    bad = []
    for imp in sorted(imported):
        top = imp.split(".")[0]
        if top == PACKAGE:
            target = next((m for m in (imp, imp.rsplit(".", 1)[0]) if m in MODULES), None)
            if target is None or target == module:
                continue
            t = _rel(target)
            # a package's __init__ runs before any module in it: the parents of an allowed file are allowed
            ok = any(_covers(f, t) for f in row["files"] + row["internal"]) or (
                t.endswith("__init__.py") and any(e.startswith(t[: -len("__init__.py")]) for e in row["internal"]))
            if not ok:
                bad.append(t)
        elif top and top not in sys.stdlib_module_names and top not in row["external"]:
            bad.append(top)
    return sorted(set(bad))


def test_the_table_is_read():
    names = [r["layer"] for r in LAYERS]
    assert {"configuration", "data", "model", "compositions", "command line"} <= set(names), names
    model = next(r for r in LAYERS if r["layer"] == "model")
    assert "torch" in model["external"] and "pipeline/stages/store.py" in model["internal"]
    assert "pipeline/" not in model["internal"]  # named files only: no stage runner
    data = next(r for r in LAYERS if r["layer"] == "data")
    assert data["files"] == ["pipeline/"] and "torch" not in data["external"]


def test_the_walk_sees_every_layer():
    for expected in ("mftraj.cli", "mftraj.config", "mftraj.pipeline.stages.preprocess", "mftraj.model.reader",
                     "mftraj.flows.run"):
        assert expected in MODULES
    # and resolves relative imports: the reader reads the manifest module of the stages
    assert "mftraj.pipeline.stages.manifest" in imports_of(ROOT / "model" / "reader.py")
    assert "mftraj.pipeline.stages.preprocess" in imports_of(ROOT / "flows" / "run.py")


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_are_what_the_doc_allows(path):
    rel = path.relative_to(ROOT).as_posix()
    assert row_of(rel), f"{rel} is in no layer of the table in docs/architecture.md: add it to a row"
    bad = disallowed(_module_name(path), rel, imports_of(path))
    assert not bad, f"{rel} imports {', '.join(bad)}, which its row of docs/architecture.md does not allow"


def test_the_rule_catches_a_violation(tmp_path):
    # the checker itself: a model module that runs a stage, even lazily, is caught, and so is torch in pipeline/
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from ..pipeline.stages.preprocess import run_preprocess\n")
    assert disallowed("mftraj.model.probe", "model/probe.py", imports_of(probe, "mftraj.model.probe")) == [
        "pipeline/stages/preprocess.py"]
    probe.write_text("import torch.nn\nfrom .. import model\nfrom ..model import reader\n")
    assert disallowed("mftraj.pipeline.probe", "pipeline/probe.py", imports_of(probe, "mftraj.pipeline.probe")) == [
        "model/__init__.py", "model/reader.py", "torch"]
    probe.write_text("import os, numpy\nfrom . import schema\nfrom ..config import DATASETS\n")
    assert disallowed("mftraj.pipeline.probe", "pipeline/probe.py", imports_of(probe, "mftraj.pipeline.probe")) == []
    # only cli.py imports flows/, and nothing imports cli.py
    probe.write_text("from ..flows.run import run_chain\nfrom .. import cli\n")
    assert disallowed("mftraj.model.probe", "model/probe.py", imports_of(probe, "mftraj.model.probe")) == [
        "cli.py", "flows/run.py"]


def test_no_import_cycles():
    edges = {name: module_edges(path) for name, path in MODULES.items()}
    assert "mftraj.pipeline.adapters.highd" in edges["mftraj.pipeline.adapters"]  # loaded by name: still an edge
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle (imports inside functions count): " + " -> ".join(cycle)


def test_the_cycle_check_sees_lazy_and_by_name_imports(tmp_path):
    pkg = tmp_path / "adapters"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('import importlib\ndef get(n):\n    return importlib.import_module(f"{__name__}.{n}")\n'
                                     "class SceneRef: ...\n")
    (pkg / "one.py").write_text("from . import SceneRef\n")
    (tmp_path / "stage.py").write_text("def run():\n    from .runner import go\n")
    (tmp_path / "runner.py").write_text("from .stage import run\ndef go(): ...\n")
    mods = {"p.adapters": pkg / "__init__.py", "p.adapters.one": pkg / "one.py", "p.stage": tmp_path / "stage.py",
            "p.runner": tmp_path / "runner.py"}
    edges = {n: module_edges(p, n, mods) for n, p in mods.items()}
    assert edges == {"p.adapters": {"p.adapters.one"}, "p.adapters.one": {"p.adapters"}, "p.stage": {"p.runner"},
                     "p.runner": {"p.stage"}}
    assert find_cycle(edges) == ["p.adapters", "p.adapters.one", "p.adapters"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_architecture_doc_names_files_that_exist():
    text = DOC.read_text()
    # source paths (outputs such as manifest.json are not files of the repository)
    sources = r"(?:config\.py|cli\.py|api\.py|version\.py|optional\.py|__init__\.py|(?:pipeline|model|flows|tests|docs|data_manifests|bench)/[\w./-]+)"
    named = set(re.findall(rf"`({sources})`", text))
    assert len(named) >= 20, "the recipes name the files they touch"
    # a module or its package (pipeline/kernels: one module or a folder of them)
    missing = sorted(n for n in named if not (ROOT / n).exists() and not (ROOT / f"{n}.py").exists())
    assert not missing, f"docs/architecture.md names files that do not exist: {', '.join(missing)}"


# --------------------------------------------------------------------------------- one dataset registry

# Where dataset names may appear as data: the registry itself, each adapter (its own name), synth
# (which datasets it has a generator for, and their seeds, is its own business) and the reader of
# Argoverse 2's released test annotations (a file format of that one dataset, like an adapter).
REGISTRY_HOMES = ("config.py", "pipeline/adapters/", "pipeline/synth/", "model/annotations.py")
# literals that spell a dataset's name but mean something else there
HOMONYMS = {"model/model.py": {"'interaction'"}}  # MFTraj's interaction module (GCN), not the dataset


def dataset_literals(path: Path, names: set[str]) -> list[str]:
    """Dataset names used as data in ``path``: compared with, tested for membership, or listed as a key
    or element of a literal (``dataset in ("argoverse1", "argoverse2")``, ``{"ngsim": 1, ...}``)."""
    hits = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Compare):
            parts = [node.left, *node.comparators]
        elif isinstance(node, ast.Dict):
            parts = [k for k in node.keys if k is not None]
        elif isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            parts = node.elts
        else:
            continue
        for part in parts:
            for c in ([part] if not isinstance(part, (ast.Tuple, ast.List, ast.Set)) else part.elts):
                if isinstance(c, ast.Constant) and isinstance(c.value, str) and c.value.lower() in names:
                    hits[(c.lineno, c.col_offset)] = f"line {c.lineno}: {c.value!r}"
    return [hits[k] for k in sorted(hits)]


def _registry() -> ast.Dict:
    # read from config.py's source, as this test imports nothing of the package
    tree = ast.parse((ROOT / "config.py").read_text())
    return next(n.value for n in ast.walk(tree) if isinstance(n, ast.AnnAssign)
                and getattr(n.target, "id", "") == "DATASET_REGISTRY")


def _registered() -> dict[str, ast.Call]:
    """Every dataset config.py registers, name -> its DatasetSpec call: the registry's entries and the
    ``register_dataset(name, DatasetSpec(...))`` calls after it (the tracks table's)."""
    reg = _registry()
    out = {k.value: v for k, v in zip(reg.keys, reg.values)}
    for n in ast.walk(ast.parse((ROOT / "config.py").read_text())):
        if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "register_dataset" and isinstance(n.args[0], ast.Constant):
            out[n.args[0].value] = n.args[1]
    return out


def _registry_names() -> set[str]:
    """The registered names and their aliases."""
    names = set()
    for name, call in _registered().items():
        names.add(name)
        for kw in call.keywords:
            if kw.arg == "aliases":
                names |= {e.value for e in kw.value.elts}
    return names


def test_datasets_are_registered_in_one_place():
    # "tracks" names the plain tracks table and the stage (its folder, its cache key) alike; as data
    # outside the registry it is the stage's, so it is not looked for
    names = _registry_names() - {"tracks"}
    assert {"ngsim", "highd", "argoverse1", "argoverse2", "av2", "argoverse"} <= names
    found = {}
    for path in _modules():
        rel = path.relative_to(ROOT).as_posix()
        hits = [h for h in dataset_literals(path, names) if h.split(": ", 1)[1] not in HOMONYMS.get(rel, ())]
        if not rel.startswith(REGISTRY_HOMES) and hits:
            found[rel] = hits
    assert not found, f"dataset names used as data outside DATASET_REGISTRY (config.py): {found}"


def test_the_registry_check_sees_a_second_list(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text('CHUNKS = {"ngsim": 1}\nper = dataset in ("argoverse1", "x")\nok = f(dataset="highd")\n')
    assert dataset_literals(probe, {"ngsim", "argoverse1", "highd"}) == ["line 1: 'ngsim'", "line 2: 'argoverse1'"]


def test_every_registered_dataset_has_its_adapter_and_manifest():
    assert "tracks" in _registered()  # register_dataset's too
    for name in _registered():
        key = ast.Constant(name)
        adapter = ROOT / "pipeline" / "adapters" / f"{key.value}.py"
        assert adapter.exists(), f"{key.value} is registered but has no adapter {adapter.relative_to(ROOT)}"
        body = ast.parse(adapter.read_text()).body
        defined = {n.name for n in body if isinstance(n, ast.FunctionDef)} | {
            t.id for n in body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
        assert {"RATE_HZ", "list_scenes", "read_scene"} <= defined, f"{adapter.name} lacks the adapter contract"
        assert (ROOT / "data_manifests" / f"{key.value}.json").exists(), f"{key.value} has no data manifest"
