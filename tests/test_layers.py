"""The dependency rule of docs/architecture.md, checked on the imports (AST) of every module.

pipeline/ never imports torch, model/ or flows/; model/ never imports a stage runner
(pipeline.stages.preprocess / make_missing, pipeline.synth) or flows/; only cli.py imports
flows/; nothing imports cli. Imports inside functions count too: a lazy import is still a
dependency.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "mftraj"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE, *parts])


def _modules() -> list[Path]:
    skip = {"tests", "bench", "docs", "data_manifests", "build"}
    return sorted(p for p in ROOT.rglob("*.py")
                  if not p.relative_to(ROOT).parts[0].startswith(".") and p.relative_to(ROOT).parts[0] not in skip)


def imports_of(path: Path, name: str | None = None) -> set[str]:
    """Absolute names of every module ``path`` (module ``name``) imports, relative imports resolved."""
    name = name or _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            # `from . import store` imports the module mftraj.pipeline.stages.store
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def _hits(imported: set[str], forbidden: list[str]) -> list[str]:
    return sorted(i for i in imported for f in forbidden if i == f or i.startswith(f + "."))


RULES = [
    # (modules the rule is about, what they may not import)
    (r"mftraj\.pipeline(\..*)?", ["torch", "mftraj.model", "mftraj.flows", "mftraj.cli"]),
    (r"mftraj\.model(\..*)?", ["mftraj.pipeline.stages.preprocess", "mftraj.pipeline.stages.make_missing",
                               "mftraj.pipeline.synth", "mftraj.flows", "mftraj.cli"]),
    (r"mftraj\.flows(\..*)?", ["mftraj.cli"]),
    (r"mftraj(\.config|\.__init__)?", ["mftraj.flows", "mftraj.cli", "mftraj.model", "mftraj.pipeline", "torch"]),
]


def test_the_walk_sees_every_layer():
    names = {_module_name(p) for p in _modules()}
    for expected in ("mftraj.cli", "mftraj.config", "mftraj.pipeline.stages.preprocess", "mftraj.model.reader",
                     "mftraj.flows.run"):
        assert expected in names
    # and resolves relative imports: the reader reads the manifest module of the stages
    assert "mftraj.pipeline.stages.manifest" in imports_of(ROOT / "model" / "reader.py")
    assert "mftraj.pipeline.stages.preprocess" in imports_of(ROOT / "flows" / "run.py")


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_one_way(path):
    name = _module_name(path)
    imported = imports_of(path)
    for pattern, forbidden in RULES:
        if re.fullmatch(pattern, name):
            bad = _hits(imported, forbidden)
            assert not bad, f"{path.relative_to(ROOT)} imports {', '.join(bad)} (see docs/architecture.md)"
    if name != "mftraj.cli":
        assert not _hits(imported, ["mftraj.flows"]) or name.startswith("mftraj.flows"), \
            f"{path.relative_to(ROOT)} imports flows/: only cli.py calls the compositions"


def test_the_rule_catches_a_violation(tmp_path):
    # the checker itself: a model module that runs a stage, even lazily, is caught
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from ..pipeline.stages.preprocess import run_preprocess\n")
    assert _hits(imports_of(probe, "mftraj.model.probe"), RULES[1][1]) == ["mftraj.pipeline.stages.preprocess",
                                                                           "mftraj.pipeline.stages.preprocess.run_preprocess"]
    probe.write_text("import torch.nn\nfrom .. import model\n")
    assert _hits(imports_of(probe, "mftraj.pipeline.probe"), RULES[0][1]) == ["mftraj.model", "torch.nn"]


DOC = ROOT / "docs" / "architecture.md"


def test_architecture_doc_names_files_that_exist():
    text = DOC.read_text()
    # source paths (outputs such as manifest.json are not files of the repository)
    sources = r"(?:config\.py|cli\.py|(?:pipeline|model|flows|tests|docs|data_manifests|bench)/[\w./-]+)"
    named = set(re.findall(rf"`({sources})`", text))
    assert len(named) >= 20, "the recipes name the files they touch"
    # a module or its package (pipeline/kernels: one module or a folder of them)
    missing = sorted(n for n in named if not (ROOT / n).exists() and not (ROOT / f"{n}.py").exists())
    assert not missing, f"docs/architecture.md names files that do not exist: {', '.join(missing)}"
