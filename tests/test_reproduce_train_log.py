"""The pre-training loss curve read from a real lerobot-train log (the committed cpu-mt10 planner's), and the
flattening rule on curves made to sit either side of it."""

from __future__ import annotations

from pathlib import Path

import pytest

from eval.reproduce_lib.train_log import FLAT_TOLERANCE, flattening, loss_curve, step_log

PLANNER_STEP = Path(__file__).parents[1] / "eval/results/cpu-mt10/steps/pretrain_multi_first0.5_s20000"


def test_loss_curve_of_a_real_lerobot_train_log():
    curve = loss_curve(step_log(PLANNER_STEP))
    assert [step for step, _ in curve] == list(range(2000, 20001, 2000))
    assert curve[0] == (2000, pytest.approx(0.398)) and curve[1] == (4000, pytest.approx(0.359))
    assert loss_curve("INFO step:1.5M smpl:96M loss:0.125 grdn:0.5\nINFO eval done") == [(1_500_000, 0.125)]


def test_flattening_compares_the_last_fifth_with_the_fifth_before():
    falling = [(i, 1.0 - 0.05 * i) for i in range(10)]  # the last two points 11% below the two before
    out = flattening(falling)
    assert out["change"] == pytest.approx((0.575 - 0.675) / 0.675) and out["flattened"] is False
    flat = [(i, 1.0) for i in range(8)] + [(8, 0.99), (9, 0.98)]
    assert flattening(flat)["flattened"] is True and flattening(flat)["change"] == pytest.approx(-0.015)
    edge = [(i, 1.0) for i in range(8)] + [(8, 1.0 - FLAT_TOLERANCE * 1.5), (9, 1.0 - FLAT_TOLERANCE * 1.5)]
    assert flattening(edge)["flattened"] is False and flattening(edge, tolerance=0.05)["flattened"] is True
    assert flattening(falling[:9]) is None
