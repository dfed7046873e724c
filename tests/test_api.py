"""`import mftraj`: the face for Python users (docs/api.md), light to import and the one the CLI calls."""

import json
import re
import subprocess
import sys
from pathlib import Path

import mftraj
import numpy as np
import pytest
import torch
from mftraj.config import EvaluateConfig, PreprocessConfig, SamplesConfig, UseConfig
from mftraj.model.baselines import predict_cv
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    import dataclasses

    root = tmp_path_factory.mktemp("api")
    run_synth("ngsim", root / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    mftraj.preprocess("ngsim", root / "raw", root / "out", PreprocessConfig(samples=SamplesConfig(stride=15)),
                      mftraj.ExecutionConfig(workers=1), progress=False)
    return root / "out"


def _loaded_after(code: str) -> set[str]:
    res = subprocess.run([sys.executable, "-c", f"import sys\n{code}\nprint(sorted(sys.modules))"], capture_output=True,
                         text=True, check=True)
    return set(eval(res.stdout.strip().splitlines()[-1]))


def test_import_mftraj_loads_no_torch_and_the_names_load_on_first_use():
    mods = _loaded_after("import mftraj")
    assert "torch" not in mods and "typer" not in mods and "mftraj.model" not in mods
    # a preprocessing script reads the functions and the configs without paying for torch
    assert "torch" not in _loaded_after("import mftraj\nmftraj.preprocess, mftraj.PreprocessConfig, mftraj.train")
    assert "torch" in _loaded_after("import mftraj\nmftraj.Folder")
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        mftraj.nonsense  # noqa: B018


def test_every_name_of_all_resolves_and_docs_api_lists_exactly_all():
    for name in mftraj.__all__:
        assert getattr(mftraj, name) is not None
    text = (ROOT / "docs" / "api.md").read_text()
    # the names in the first column of the page's tables (a call's name before its parenthesis)
    listed = {re.match(r"\w+", cell).group() for cell in re.findall(r"^\| `([^`]+)`", text, re.M)}
    listed |= set(re.findall(r"`(\w+Config)`", text))
    assert listed - {"__version__"} == set(mftraj.__all__) - {"__version__"}, (listed ^ set(mftraj.__all__))
    assert "__version__" in mftraj.__all__ and mftraj.__version__ == mftraj.version.__version__


def test_folder_score_gives_the_numbers_and_table_of_mftraj_evaluate(out):
    folder = mftraj.Folder(out)
    assert folder.splits["train"] > 0 and folder.protocol.future == folder.future_steps
    res = mftraj.evaluate(out, progress=False)  # the baselines' report, as `mftraj evaluate OUT`
    scores = folder.score({}, progress=False)
    assert scores.table() == (res.folder / "metrics.md").read_text() == scores._repr_markdown_()
    assert json.loads(json.dumps(scores.to_dict())) == json.loads((res.folder / "metrics.json").read_text())


def test_a_torch_predictor_is_scored_beside_the_baselines_with_its_paired_interval(out):
    folder = mftraj.Folder(out)
    seen = []

    def cv_in_torch(b):  # constant velocity through tensors: the numbers of the numpy baseline
        seen.append(set(b))
        assert isinstance(b["hist"], torch.Tensor) and not torch.is_grad_enabled()
        return torch.from_numpy(predict_cv({k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in b.items()}))

    s = folder.score({"mine": cv_in_torch}, split="val", progress=False)
    assert s.split == "val" and not ({"fut", "fut_mask"} & set.union(*seen))
    assert s["mine"]["minFDE"] == pytest.approx(s["baseline_cv"]["minFDE"])
    np.testing.assert_allclose(s["mine"]["per_sample_FDE"], s["baseline_cv"]["per_sample_FDE"])
    assert "vs_linear_minFDE" in s["mine"] and "mine: linear minus model minFDE" in s.table()
    assert s.to_dict()["model"] == "mine" and "per_sample_FDE" not in s.to_dict()


def test_batches_is_an_iterable_dataset_of_the_batch_contract(out):
    batches = mftraj.Folder(out).batches("train", 4)
    assert isinstance(batches, torch.utils.data.IterableDataset) and isinstance(batches, mftraj.Batches)
    assert set(next(iter(batches))) == set(mftraj.Batch.__annotations__)


def test_the_cli_calls_the_face(out, monkeypatch):
    from mftraj import api, cli

    calls = []
    real = api.evaluate
    monkeypatch.setattr(api, "evaluate", lambda *a, **k: calls.append((a, k)) or real(*a, **k))
    res = CliRunner().invoke(cli.app, ["evaluate", str(out), "--baseline", "cv", "--split", "val", "--no-progress"])
    assert res.exit_code == 0, res.output
    (path, cfg, use), kw = calls[0]
    assert cfg == EvaluateConfig(baseline="cv") and use == UseConfig(split="val") and kw == {"progress": False}


def test_progress_bars_render_in_notebooks():
    # tqdm.auto picks the notebook widget under Jupyter and the terminal bar elsewhere
    sources = [p for p in ROOT.rglob("*.py") if ".venv" not in p.parts and "tests" not in p.parts]
    plain = [str(p.relative_to(ROOT)) for p in sources if re.search(r"^from tqdm import|^import tqdm", p.read_text(), re.M)]
    assert not plain, f"use `from tqdm.auto import tqdm` in {plain}"
    assert any("from tqdm.auto import tqdm" in p.read_text() for p in sources)
