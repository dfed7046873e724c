"""Shared fixtures: the real data folders (read from ../shared/data, never copied) and one
preprocessed copy of the real Argoverse scenarios that several test files read."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does: BLAS threads fight numba's

from pathlib import Path

import pytest
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.pipeline.stages.preprocess import run_preprocess

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
ARGO_REAL = SHARED / "argoverse1"
# The 1,200 real scenarios sit in one flat folder: the documented split is the first 1,000 in
# sorted order for training, the next 200 for validation.
ARGO_SPLIT = SamplesConfig(split="ordered", split_counts=(1000, 200))


@pytest.fixture(scope="session")
def argo_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("argo-real-out")
    run_preprocess("argoverse1", ARGO_REAL, out, PreprocessConfig(samples=ARGO_SPLIT), progress=False)
    return out
