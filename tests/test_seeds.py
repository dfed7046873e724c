"""The summary over seeds of ``train --seeds`` (flows/seeds.py), by hand; the command itself is
tested in test_train.py."""

import math

import pytest
from mftraj.flows.seeds import best_line, markdown, seed_summary
from mftraj.model.train import TrainResult


def test_seed_summary_by_hand():
    """val minFDE 1, 2, 4 m: mean 7/3, sample sd sqrt(((4/3)^2 + (1/3)^2 + (5/3)^2) / 2) = sqrt(7/3);
    a key one run lacks is left out; one seed has no spread."""
    lines = [{"val_minFDE": 1.0, "val_MR": 0.5}, {"val_minFDE": 2.0, "val_MR": 0.25}, {"val_minFDE": 4.0}]
    s = seed_summary(lines)
    assert set(s) == {"val_minFDE"}
    assert s["val_minFDE"]["mean"] == pytest.approx(7 / 3) and s["val_minFDE"]["sd"] == pytest.approx(math.sqrt(7 / 3))
    assert (s["val_minFDE"]["min"], s["val_minFDE"]["max"], s["val_minFDE"]["values"]) == (1.0, 4.0, [1.0, 2.0, 4.0])
    one = seed_summary(lines[:1])
    assert one["val_minFDE"]["sd"] is None and one["val_MR"]["mean"] == 0.5
    md = markdown("r", [0, 1], seed_summary(lines[:2]))
    assert "| val_MR | 37.500 | 17.678 | 25.000 | 50.000 | 50.000, 25.000 |" in md  # per cent
    assert "| val_minFDE | 1.500 | 0.707 |" in md


def test_best_line_is_the_epoch_best_pt_holds():
    """best["epoch"] counts from 1: epoch 2 is the second line; no validated epoch: the last."""
    lines = [{"epoch": 1, "val_minFDE": 3.0}, {"epoch": 2, "val_minFDE": 2.0}, {"epoch": 3, "val_minFDE": 2.5}]
    assert best_line(TrainResult("r", None, lines, {"epoch": 2, "val_minFDE": 2.0})) is lines[1]
    assert best_line(TrainResult("r", None, lines, {"epoch": -1, "val_minFDE": math.inf})) is lines[2]
