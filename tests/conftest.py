"""Shared fixtures: the real data folders (never copied into the repository) and one
preprocessed copy of the real Argoverse scenarios that several test files read.

The real-data paths are defined here once, under one setting: ``MFTRAJ_DATA``, the folder holding
``argoverse1/``, ``argoverse2-scenario/`` and ``ngsim/`` (default: ``../shared/data`` beside the
repository). Test files import them (``from conftest import ...``: pytest puts this folder on
sys.path, as the tests folder has no ``__init__.py``). A test that reads one of them, directly, by
a module-level path derived from one, through a helper of its module or through a fixture, is
marked ``real_data`` at collection and skipped, with a reason naming ``MFTRAJ_DATA``, where that
path does not exist; with ``MFTRAJ_REQUIRE_DATA=1`` (``.ci/run``) it fails instead, so that the
real-data tests never stop running unnoticed."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does: BLAS threads fight numba's
# The suite runs on one pytest-xdist worker per core (pyproject's addopts), so each worker's torch
# gets one thread: two OpenMP threads per worker on 2 cores made a 9 s training test take 14-60 s.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import shutil
import types
from pathlib import Path

import pytest
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.model.reader import ShardReader
from mftraj.pipeline.stages.preprocess import run_preprocess

# Licensed data, read only: by default shared/ beside the repository (the worktree, or CI's clone).
DATA_SETTING = "MFTRAJ_DATA"
SHARED_DATA = Path(os.environ.get(DATA_SETTING) or Path(__file__).resolve().parents[2] / "shared" / "data").expanduser().absolute()
REQUIRE_DATA = os.environ.get("MFTRAJ_REQUIRE_DATA", "") not in ("", "0")
ARGO_REAL = SHARED_DATA / "argoverse1"
NGSIM_REAL = SHARED_DATA / "ngsim"
# The 1,200 real scenarios sit in one flat folder: the documented split is the first 1,000 in
# sorted order for training, the next 200 for validation.
ARGO_SPLIT = SamplesConfig(split="ordered", split_counts=(1000, 200))


def pytest_sessionstart(session):
    """From a cold numba cache, compile the kernels once, in two processes side by side, before the
    workers start (``warm_kernels.py``): otherwise every xdist worker compiles them itself."""
    if hasattr(session.config, "workerinput"):  # an xdist worker: the controller has done it
        return
    from mftraj.pipeline.kernels import refresh_caches
    from warm_kernels import cold_kernels, warm

    refresh_caches()  # the suite's own step, as the feature commands': importing the kernels drops no cache
    cold = cold_kernels()
    if cold:
        term = session.config.pluginmanager.get_plugin("terminalreporter")
        echo = term.write_line if term else print
        echo(f"{len(cold)} numba kernels have no valid cache (e.g. {cold[0]}): compiling them first, two processes at once")
        try:
            warm(echo)
        except RuntimeError as e:  # only a head start: the workers then compile what they use themselves
            echo(f"{str(e).splitlines()[0]} (last line: {str(e).strip().splitlines()[-1]}); the workers compile the kernels themselves")


def pytest_collection_modifyitems(config, items):
    """Preprocessing the full real folder takes minutes on 2 cores: whatever reads it is ``slow``,
    so that ``-m "not slow"`` never builds it."""
    unmarked = [it.nodeid for it in items
                if {"argo_out", "argo_out_copy"} & set(getattr(it, "fixturenames", ())) and not it.get_closest_marker("slow")]
    if unmarked:
        raise pytest.UsageError(f"tests reading the full real Argoverse folder must be marked slow: {unmarked}")
    # pytest-xdist (--dist loadgroup) sends each group to one worker, so that a module- or
    # session-scoped fixture is built once, not once per worker: the real folder's preprocessing
    # alone is ~45 s of CPU, a module's training set or Ray cluster 10-20 s.
    for it in items:
        uses_real = {"argo_out", "argo_out_copy"} & set(getattr(it, "fixturenames", ()))
        it.add_marker(pytest.mark.xdist_group("argo_real" if uses_real else it.path.stem))
        mark_real_data(it)


def _data_paths(obj, module: str, seen: set) -> set[Path]:
    """The real-data paths a function's code reaches: global names (in its module) bound to a path under
    ``SHARED_DATA``, and those of the module's own functions it calls, nested code included."""
    code = getattr(obj, "__code__", None)
    if code is None or id(obj) in seen:
        return set()
    seen.add(id(obj))
    names, stack = set(), [code]
    while stack:
        c = stack.pop()
        names |= set(c.co_names)
        stack += [k for k in c.co_consts if isinstance(k, types.CodeType)]
    found = set()
    for name in names:
        value = obj.__globals__.get(name)
        if isinstance(value, Path) and value.is_relative_to(SHARED_DATA):
            found.add(value)
        elif isinstance(value, types.FunctionType) and value.__module__ == module:
            found |= _data_paths(value, module, seen)
    return found


def mark_real_data(item) -> None:
    """Mark ``item`` ``real_data(*paths)`` if its test or any fixture it uses reads real data."""
    funcs = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info else ()):
        funcs += [d.func for d in defs]
    seen: set = set()
    paths = set().union(*(_data_paths(f, f.__module__, seen) for f in funcs if f is not None))
    if paths:
        item.add_marker(pytest.mark.real_data(*sorted(paths)))


def require_real(*paths: Path) -> None:
    """Skip the running test (fail it under ``MFTRAJ_REQUIRE_DATA=1``) unless every real-data path exists."""
    absent = [p for p in paths if not p.exists()]
    if absent:
        why = (f"real data {absent[0]} not found: set {DATA_SETTING} to the folder holding argoverse1/, "
               f"argoverse2-scenario/ and ngsim/ (now {SHARED_DATA})")
        if REQUIRE_DATA:
            pytest.fail(f"MFTRAJ_REQUIRE_DATA is set and the {why}", pytrace=False)
        pytest.skip(why)


def pytest_runtest_setup(item):
    marker = item.get_closest_marker("real_data")
    require_real(*(marker.args if marker else ()))


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def argo_out(tmp_path_factory) -> Path:
    """The real scenarios preprocessed once, read by many tests: READ ONLY. A test that writes into
    a preprocessed folder (evaluate, train, make-missing) takes ``argo_out_copy`` instead; at the
    end of the session this fixture fails if anything in the folder was added, changed or removed
    (running as root, file modes cannot enforce that)."""
    require_real(ARGO_REAL)  # also where a test asks for this fixture by name (request.getfixturevalue)
    out = tmp_path_factory.mktemp("argo-real-out")
    run_preprocess("argoverse1", ARGO_REAL, out, PreprocessConfig(samples=ARGO_SPLIT), progress=False)
    ShardReader(out)  # builds the reader's cache now, not in whichever test reads first
    before = _snapshot(out)
    yield out
    after = _snapshot(out)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"a test wrote into the shared argo_out folder {out}: {changed[:10]}"


@pytest.fixture
def argo_out_copy(argo_out, tmp_path) -> Path:
    """A private copy of ``argo_out`` for a test that writes into it."""
    return Path(shutil.copytree(argo_out, tmp_path / "argo-out"))
