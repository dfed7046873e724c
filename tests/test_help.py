"""Help that helps: every command's help opens with one line and an example, a misspelt option is
answered with the right spelling, and `mftraj info` ends with the next command to run."""

import re

import pytest
import typer
from mftraj import cli
from mftraj.flows.report import next_command
from typer.testing import CliRunner

GROUP = typer.main.get_command(cli.app)
COMMANDS = sorted(GROUP.commands)


def _help(*args: str) -> str:
    res = CliRunner().invoke(cli.app, [*args, "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
    assert res.exit_code == 0, res.output
    return res.output


def test_the_app_help_opens_with_one_line_and_an_example():
    out = _help()
    assert re.search(r"Example: mftraj demo\b", out) and "mftraj info mftraj-demo/out" in out


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_help_opens_with_one_line_and_an_example_of_itself(name):
    cmd = GROUP.commands[name]
    first, _, rest = cmd.help.partition("\n\n")
    assert first.strip() and "\n" not in first.strip(), f"{name}: the help's first paragraph is one line"
    m = re.match(r"\s*Example: (mftraj \S+.*)", rest)
    assert m, f"{name}: the help's second paragraph is `Example: mftraj {name} ...`"
    example = m.group(1).split()
    assert example[1] == name, f"{name}: its example runs {example[1]}"
    # the example's options are the command's own, so that it does not drift from them
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
    assert {a for a in example if a.startswith("-")} <= known, (name, example)
    out = _help(name)
    assert first.strip()[:40] in " ".join(out.split()) and f"Example: {' '.join(example)}" in " ".join(out.split())


@pytest.mark.parametrize("args, typed, meant", [
    (["preprocess", "ngsim", "raw", "out", "--radius", "5"], "--radius", "--radius-m"),
    (["train", "out", "--epoch", "3"], "--epoch", "--epochs"),
    (["evaluate", "out", "--splt", "val"], "--splt", "--split"),
])
def test_a_misspelt_option_is_answered_with_the_right_spelling(tmp_path, args, typed, meant):
    res = CliRunner().invoke(cli.app, args, env={"COLUMNS": "200"})
    assert res.exit_code == 2
    assert f"No such option: {typed}. Did you mean {meant}?" in " ".join(res.output.split())


def test_an_option_like_none_gets_no_suggestion():
    res = CliRunner().invoke(cli.app, ["train", "out", "--xyzzy"], env={"COLUMNS": "200"})
    assert res.exit_code == 2 and "No such option: --xyzzy" in res.output and "Did you mean" not in res.output


def test_info_ends_with_the_next_command():
    base = {"folder": "out dir", "runs": [], "evaluations": []}
    assert next_command(base).startswith("next: mftraj train 'out dir' --run first")
    runs = [{"run": "a"}, {"run": "b"}]
    assert next_command({**base, "runs": runs, "evaluations": [{"name": "a-best"}]}) == "next: mftraj evaluate 'out dir' --run b"
    assert next_command({**base, "runs": runs, "evaluations": [{"name": "a-best"}, {"name": "b-last"}]}).startswith(
        "next: mftraj report 'out dir'")


def test_mftraj_info_prints_the_next_command_last(tmp_path):
    import dataclasses

    from mftraj.config import PreprocessConfig, SamplesConfig
    from mftraj.pipeline.stages.preprocess import run_preprocess
    from mftraj.pipeline.synth import PRESETS, run_synth

    run_synth("ngsim", tmp_path / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=20.0, seed=2))
    run_preprocess("ngsim", tmp_path / "raw", tmp_path / "out", PreprocessConfig(samples=SamplesConfig(stride=15)),
                   workers=1, progress=False)
    res = CliRunner().invoke(cli.app, ["info", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1].startswith(f"next: mftraj train {tmp_path / 'out'} --run first")
