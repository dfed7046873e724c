"""Datasets of other packages: the entry-point group ``mftraj.datasets`` (``config.load_plugins``).

A fake distribution (a ``*.dist-info`` folder with ``entry_points.txt``, which is all
``importlib.metadata`` reads) on ``PYTHONPATH`` registers a dataset in a fresh interpreter, so these
tests need no installation; the example package of ``docs/examples/plugin`` is tested end to end in
``tests/test_plugin_example.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SPEC = '''
from dataclasses import dataclass
from typing import ClassVar, Literal

from mftraj.config import DatasetSpec, Scenario, check_fields, option


@dataclass(frozen=True)
class FakeOptions:
    SECTION: ClassVar[str] = "fakeds"

    fake_scale: float = option(1.0, "metres per unit of the files", gt=0)
    fake_mode: Literal["a", "b"] = option("a", "a or b")

    def __post_init__(self):
        check_fields(self)


DATASET = DatasetSpec(aliases=("fk",), chunk_scenes=8, scenario=Scenario(1.0, 2.0, "agent", 9, 30),
                      options=FakeOptions, adapter="fakeds.adapter")
'''


def fake_dist(root: Path, entries: dict[str, str], spec: str = SPEC) -> Path:
    """A package ``fakeds`` and a distribution declaring ``entries`` (name -> module:attr) under ``root``."""
    (root / "fakeds").mkdir(parents=True)
    (root / "fakeds" / "__init__.py").write_text("")
    (root / "fakeds" / "spec.py").write_text(spec)
    (root / "fakeds" / "adapter.py").write_text("RATE_HZ = 10.0\n")
    info = root / "fakeds-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fakeds\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entries.items())
    (info / "entry_points.txt").write_text(f"[mftraj.datasets]\n{lines}")
    return root


def python(root: Path, code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                          timeout=300)


def test_entry_point_registers_dataset_with_typed_options(tmp_path):
    root = fake_dist(tmp_path, {"fakeds": "fakeds.spec:DATASET"})
    r = python(root, """
        import dataclasses
        from mftraj import config as c
        from mftraj.pipeline.adapters import get_adapter
        spec = c.DATASET_REGISTRY["fakeds"]
        print(c.DATASETS.index("fakeds") >= 4, spec.plugin, c.canonical_name("FK"), get_adapter("fk").__name__)
        p = c.ParseConfig(dataset="fakeds")
        print(p.options)
        q = c.from_dict(c.ParseConfig, c.to_dict(dataclasses.replace(p, options=dataclasses.replace(p.options, fake_scale=2.0))))
        print(q.options.fake_scale, c.config_hash(p) != c.config_hash(q))
        try:
            c.ParseConfig(dataset="fakeds", options={"fake_mode": "z"})
        except c.ConfigError as e:
            print("error:", e)
        # the built-in datasets' records and keys carry no options
        print(c.key_form(c.ParseConfig(dataset="ngsim")).get("options", "absent"))
    """)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0] == "True fakeds fakeds fakeds.adapter"  # after the built-in datasets
    assert out[1] == "FakeOptions(fake_scale=1.0, fake_mode='a')"
    assert out[2] == "2.0 True"  # an option of the plugin is in the parse key
    assert out[3] == "error: fakeds: fake_mode (--fake-mode) must be one of a, b, got 'z'"
    assert out[4] == "absent"


def test_plugin_options_are_command_line_options(tmp_path):
    root = fake_dist(tmp_path, {"fakeds": "fakeds.spec:DATASET"})
    r = python(root, """
        import sys
        from typer.testing import CliRunner
        from mftraj.cli import app
        res = CliRunner().invoke(app, ["preprocess", "--help"], terminal_width=200)
        print("--fake-scale" in res.output, "--fake-mode" in res.output)
        res = CliRunner().invoke(app, ["preprocess", "ngsim", "nowhere", "out", "--fake-scale", "2"])
        print(res.exit_code, res.output.strip().splitlines()[-1])
        res = CliRunner().invoke(app, ["preprocess", "fakeds", "nowhere", "out", "--fake-scale", "-1"])
        print(res.exit_code, res.output.strip().splitlines()[-1])
    """)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0] == "True True"
    assert out[1] == "2 error: --fake-scale is an option of the dataset fakeds, not ngsim"
    assert out[2] == "2 error: fakeds: fake_scale (--fake-scale) must be > 0, got -1.0"


def test_broken_plugin_warns_and_leaves_the_others(tmp_path):
    root = fake_dist(tmp_path, {"fakeds": "fakeds.spec:DATASET", "gone": "fakeds.nothere:DATASET",
                                "ngsim": "fakeds.spec:DATASET", "notspec": "fakeds.spec:FakeOptions"})
    r = python(root, """
        from mftraj import config as c
        print(c.DATASETS)
        try:
            c.canonical_name("gone")
        except c.ConfigError as e:
            print(e)
    """)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    names = eval(out[0])  # noqa: S307 (a tuple of str printed by the child)
    assert names[:4] == ("ngsim", "highd", "argoverse1", "argoverse2") and "fakeds" in names[4:]
    assert "gone" not in names and "notspec" not in names
    assert "the plugin gone (fakeds.nothere:DATASET, from fakeds) did not load: ModuleNotFoundError" in out[1]
    assert "dataset plugin ngsim" in r.stderr and "taken by ngsim" in r.stderr
    assert "not a mftraj.config.DatasetSpec" in r.stderr


@pytest.mark.parametrize("name", ["Bad-Name", "argoverse"])
def test_register_refuses_bad_or_taken_names(name):
    from mftraj.config import ConfigError, DatasetSpec, register_dataset

    with pytest.raises(ConfigError, match="lower-case identifier|taken by argoverse1"):
        register_dataset(name, DatasetSpec(adapter="x"))
