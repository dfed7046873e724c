"""The shell and Python blocks of README.md and docs/*.md: each is marked, and those marked run still run.

A ```bash / ```sh / ```python fence is preceded (blank lines aside) by a marker line of its own:
``<!-- test: run -->`` (run here, sized to seconds) or ``<!-- test: skip (reason) -->`` (needs data
or time CI lacks). The blocks of one file marked run are executed in order, in a folder of their own
holding ``raw/`` (a generated 30 s NGSIM recording), ``out/`` (it, preprocessed) and ``../shared/data``
(the real data, ``MFTRAJ_DATA``); bash blocks under ``set -euo pipefail`` with this venv's ``mftraj``
first on PATH, Python blocks with this interpreter. A block that drifts from the code fails here.
"""

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REQUIRE_DATA, SHARED_DATA, require_real
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.model.reader import ShardReader
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

ROOT = Path(__file__).resolve().parents[1]
LANGS = {"bash", "sh", "python"}
MARKER = re.compile(r"^<!-- test: (run|skip \((?P<why>[^)]*\S[^)]*)\)) -->$")
BLOCK_TIMEOUT_S = 300  # seconds on an idle machine; minutes when the cores are shared


@dataclasses.dataclass(frozen=True)
class Block:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    marker: str | None  # "run", "skip", or None (unmarked or malformed)
    code: str

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(path: Path) -> list[Block]:
    """Every fenced block of a markdown file with its language and the marker line before it."""
    lines, found, i = path.read_text().splitlines(), [], 0
    while i < len(lines):
        m = re.match(r"^(\s*)(`{3,})\s*([\w+-]*)", lines[i])
        if not m:
            i += 1
            continue
        fence, lang, start = m.group(2), m.group(3).lower(), i
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == fence), len(lines))
        prev = next((lines[j].strip() for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        mm = MARKER.match(prev)
        found.append(Block(path, start + 1, lang, mm and mm.group(1).split()[0], "\n".join(lines[start + 1 : end])))
        i = end + 1
    return found


def test_the_block_parser_reads_markers_languages_and_code(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("<!-- test: run -->\n```bash\necho 1\n```\n\n<!-- test: skip (needs the full dataset) -->\n\n"
                   "```python\nprint(2)\n```\n```sh\nls\n```\n<!-- test: skip () -->\n```bash\n```\n```\nplain\n```\n")
    got = [(b.lang, b.marker, b.code) for b in blocks(doc)]
    assert got == [("bash", "run", "echo 1"), ("python", "skip", "print(2)"), ("sh", None, "ls"), ("bash", None, ""),
                   ("", None, "plain")]


def test_every_shell_and_python_block_is_marked_run_or_skip_with_a_reason():
    unmarked = [b.where() for p in doc_files() for b in blocks(p) if b.lang in LANGS and b.marker is None]
    assert not unmarked, ("each ```bash/sh/python fence needs `<!-- test: run -->` or `<!-- test: skip (reason) -->` "
                          f"on the line before it: {unmarked}")


def test_the_readme_and_the_api_page_have_blocks_that_run():
    for name in ("README.md", "docs/api.md"):
        assert any(b.marker == "run" for b in blocks(ROOT / name)), name


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """What every file's run blocks start from: raw/, out/ and ../shared/data."""
    root = tmp_path_factory.mktemp("docs")
    work = root / "work"
    run_synth("ngsim", work / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    run_preprocess("ngsim", work / "raw", work / "out", PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1,
                   progress=False)
    ShardReader(work / "out")  # the reader's arrays, built once and copied with the folder
    (root / "shared").mkdir()
    (root / "shared" / "data").symlink_to(SHARED_DATA, target_is_directory=True)
    return work


def _run(block: Block, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "MPLBACKEND": "Agg"}
    if block.lang == "python":
        cmd = [sys.executable, "-c", block.code]
    else:
        cmd = ["bash", "-euo", "pipefail", "-c", block.code]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S)


RUN_FILES = [p for p in doc_files() if any(b.marker == "run" and b.lang in LANGS for b in blocks(p))]


@pytest.mark.parametrize("path", RUN_FILES, ids=[str(p.relative_to(ROOT)) for p in RUN_FILES])
def test_the_blocks_marked_run_run(path, workspace, tmp_path):
    cwd = tmp_path / "work"
    shutil.copytree(workspace, cwd, symlinks=True)
    (tmp_path / "shared").symlink_to(workspace.parent / "shared", target_is_directory=True)
    needs_data = []
    for b in (b for b in blocks(path) if b.marker == "run" and b.lang in LANGS):
        if "../shared" in b.code and not SHARED_DATA.exists():
            needs_data.append(b.where())
            continue
        try:
            res = _run(b, cwd)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{b.where()} ran past {BLOCK_TIMEOUT_S} s: a block marked run must take seconds", pytrace=False)
        assert res.returncode == 0, f"{b.where()} exited {res.returncode}:\n{b.code}\n--- output:\n{res.stdout[-3000:]}{res.stderr[-3000:]}"
    if needs_data:
        require_real(SHARED_DATA)  # skips (fails under MFTRAJ_REQUIRE_DATA=1) naming MFTRAJ_DATA
    assert not (needs_data and REQUIRE_DATA)
