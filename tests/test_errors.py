"""Errors that tell a bug from bad input: only input and option errors are one line.

Bad input (``InputError``), bad options (``ConfigError``) and a missing extra (``MissingExtra``),
all ``mftraj.config.UserError``, print ``error: ...`` and exit with status 2. Anything else is a
bug in mftraj: its traceback, a line asking to report it, exit status 1; an internal ``ValueError``
(a shape mismatch) must not read like a fault in the user's files.
"""

import pytest
from mftraj.cli import app
from mftraj.config import ConfigError, UserError
from mftraj.optional import MissingExtra
from mftraj.pipeline.schema import InputError
from mftraj.pipeline.stages import manifest
from typer.testing import CliRunner


def test_the_user_errors_share_one_base():
    for cls in (InputError, ConfigError, MissingExtra):
        assert issubclass(cls, UserError) and issubclass(cls, ValueError)  # callers catching ValueError still do


def test_a_planted_internal_error_shows_its_traceback_and_asks_for_a_report(monkeypatch, tmp_path):
    def broken(out_dir):
        raise ValueError("operands could not be broadcast together with shapes (32,6) (32,5)")

    monkeypatch.setattr(manifest, "verify", broken)
    r = CliRunner().invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 1, r.output
    assert "Traceback (most recent call last)" in r.output and "in broken" in r.output
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("internal error (ValueError): this is a bug in mftraj") and "please report it" in last
    assert "error: operands" not in r.output  # not dressed up as bad input


@pytest.mark.parametrize("exc", [KeyError("feat"), IndexError("index 7 is out of bounds"), RuntimeError("boom")])
def test_any_other_exception_is_a_bug_too(monkeypatch, tmp_path, exc):
    def broken(out_dir):
        raise exc

    monkeypatch.setattr(manifest, "verify", broken)
    r = CliRunner().invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 1 and "Traceback" in r.output and f"internal error ({type(exc).__name__})" in r.output


@pytest.mark.parametrize("exc", [InputError("a.csv: line 3, column X: not a number"), ConfigError("--radius-m must be > 0"),
                                 MissingExtra("--executor ray needs ray; install it with: pip install \"mftraj[ray]\"")])
def test_input_and_option_errors_stay_one_line(monkeypatch, tmp_path, exc):
    def bad(out_dir):
        raise exc

    monkeypatch.setattr(manifest, "verify", bad)
    r = CliRunner().invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 2 and r.output.strip().splitlines() == [f"error: {exc}"], r.output


def test_an_internal_missing_file_is_a_bug(monkeypatch, tmp_path):
    """A FileNotFoundError raised inside mftraj (a cache array it wrote itself, say) is not the
    user's: the paths a user names are checked where they are read, as InputError."""
    def broken(out_dir):
        raise FileNotFoundError(2, "No such file or directory", str(tmp_path / "reader" / "0a1b" / "s_nb.npy"))

    monkeypatch.setattr(manifest, "verify", broken)
    r = CliRunner().invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 1 and "Traceback" in r.output, r.output
    assert r.output.strip().splitlines()[-1].startswith("internal error (FileNotFoundError): this is a bug")


@pytest.mark.parametrize("args, words", [
    (["preprocess", "ngsim", "{x}", "{x}-out"], "{x}: raw folder does not exist"),
    (["evaluate", "{x}"], "{x}/manifest.json: no complete manifest"),
    (["predict", "{x}/best.pt", "{x}", "-o", "{x}/p.parquet"], "{x}/best.pt: no such checkpoint file"),
    (["train", "{x}", "--config", "{x}.json"], "{x}.json: no such config file"),
])
def test_a_missing_path_the_user_names_is_still_one_line(tmp_path, args, words):
    x = str(tmp_path / "nowhere")
    r = CliRunner().invoke(app, [a.format(x=x) for a in args])
    assert r.exit_code == 2 and r.output.strip().splitlines() == [r.output.strip()], r.output
    assert r.output.startswith(f"error: {words.format(x=x)}"), r.output


def test_a_real_bad_folder_is_one_line(tmp_path):
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and r.output.startswith("error: "), r.output


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback_of_bad_input_too(tmp_path, monkeypatch, how):
    monkeypatch.delenv("MFTRAJ_DEBUG", raising=False)
    args = ["evaluate", str(tmp_path / "nowhere")]
    if how == "flag":
        args = ["--debug", *args]
    else:
        monkeypatch.setenv("MFTRAJ_DEBUG", "1")
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "Traceback" in r.output and "InputError" in r.output, r.output
    assert r.output.strip().splitlines()[-1].startswith("error: ")
