"""The comparators of tests/tolerance.py (what test_golden.py and test_checkpoint_061.py trust): a difference inside
the tolerance passes, one outside fails with a message that names it, a differing decision fails unless its stored
margin is a near-tie (then it is skipped, never passed)."""

from __future__ import annotations

import pytest
import torch
from tolerance import (
    BITWISE, RTOL, TIE_RTOL, NearTie, assert_close_to_signal, assert_decision, assert_json_close, skip_near_tie,
)

pytestmark = pytest.mark.skipif(BITWISE, reason="ADVLA_BITWISE=1: every tolerance is 0")


def test_a_difference_is_judged_against_its_own_samples_signal():
    want = torch.tensor([[1.0, -2.0], [1e6, 3e6]])  # sample 1 is huge: it must not loosen sample 0
    assert_close_to_signal(want + torch.tensor([[1e-6, 0.0], [1.0, 0.0]]), want, "inside")  # 5e-7 / 3.3e-7 of each
    with pytest.raises(AssertionError, match=r"inside\.0: 1 of 4 values differ beyond rtol=1e-05.*at \(0, 0\)"):
        assert_close_to_signal(want + torch.tensor([[1e-4, 0.0], [0.0, 0.0]]), want, "inside.0")
    with pytest.raises(AssertionError, match="NaN/inf pattern differs"):
        assert_close_to_signal(torch.tensor([[float("nan"), -2.0], [1e6, 3e6]]), want, "nan")
    assert_close_to_signal(torch.tensor([3, 4]), torch.tensor([3, 4]), "ints")
    with pytest.raises(AssertionError, match="ints: expected"):
        assert_close_to_signal(torch.tensor([3, 5]), torch.tensor([3, 4]), "ints")


@pytest.mark.parametrize("signal", [torch.tensor([2.0, 2.0]), 2.0])
def test_a_differing_decision_fails_unless_its_stored_margin_is_a_near_tie(signal):
    """A (B,) signal or one number for all: a choice that differs where the margin is wide is an AssertionError
    naming the margins (once an AttributeError on a float signal), on a near-tie a NearTie, which the test skips."""
    want = torch.tensor([3, 1])
    assert_decision(torch.tensor([3, 1]), want, "same", torch.tensor([0.5, 0.5]), signal)
    with pytest.raises(AssertionError, match=r"wide: expected \[3, 1\], got \[0, 1\].*not a near-tie"):
        assert_decision(torch.tensor([0, 1]), want, "wide", torch.tensor([0.5, 1e-9]), signal)
    with pytest.raises(NearTie, match=r"tight: samples \[1\] decided \[2\] instead of \[1\]"):
        assert_decision(torch.tensor([3, 2]), want, "tight", torch.tensor([0.5, 0.5 * TIE_RTOL]), signal)
    with pytest.raises(pytest.skip.Exception, match="near-tie, not a failure"):
        skip_near_tie(lambda: assert_decision(torch.tensor([3, 2]), want, "tight", torch.tensor([0.5, 0.0]), signal))
    with pytest.raises(AssertionError, match="not a near-tie"):  # one wide sample among the differing: a failure
        assert_decision(torch.tensor([0, 2]), want, "mixed", torch.tensor([0.5, 0.0]), signal)


def test_diagnostics_floats_within_their_keys_scale_and_everything_else_exact():
    want = {"score": [-3.0, -1e-3], "mode": "adv", "n": 4}
    assert_json_close({"score": [-3.0 * (1 + 5e-5), -1e-3 + 1e-4], "mode": "adv", "n": 4}, want, "diag")
    with pytest.raises(AssertionError, match=r"diag\.score\[0\]"):
        assert_json_close({"score": [-3.01, -1e-3], "mode": "adv", "n": 4}, want, "diag")
    with pytest.raises(AssertionError, match=r"diag\.n"):
        assert_json_close({"score": [-3.0, -1e-3], "mode": "adv", "n": 5}, want, "diag")
    assert RTOL == 1e-5
