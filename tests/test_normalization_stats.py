"""Degenerate aggregated quantiles (a dimension constant per episode, different across episodes) must not blow up."""

from __future__ import annotations

import numpy as np
import torch
from helpers import ACTION_DIM, tiny_config

from lerobot_policy_advla.processor_advla import make_advla_pre_post_processors, widen_degenerate_quantiles


def _stats(lo_hi_collapsed: bool):
    A = ACTION_DIM
    q01, q99 = -0.9 * np.ones(A, np.float32), 0.9 * np.ones(A, np.float32)
    mn, mx = -np.ones(A, np.float32), np.ones(A, np.float32)
    if lo_hi_collapsed:  # LeRobot's mean of per-episode quantiles for a gripper at -1 in some episodes, +1 in others
        q01[-1] = q99[-1] = 0.22
    mn[0] = mx[0] = q01[0] = q99[0] = 0.5  # a truly constant dimension: left alone
    return {"action": {"min": mn, "max": mx, "q01": q01, "q99": q99, "mean": np.zeros(A, np.float32),
                       "std": np.ones(A, np.float32)}}


def _normalized_action(cfg, stats, value: float) -> torch.Tensor:
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=stats)
    norm = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    action = torch.full((1, ACTION_DIM), value)
    action[0, 0] = 0.5
    return norm._normalize_action(action, inverse=False)


def test_collapsed_quantiles_of_a_varying_dimension_do_not_blow_up_normalized_actions(caplog):
    cfg = tiny_config()
    with caplog.at_level("WARNING"):
        out = _normalized_action(cfg, _stats(True), 1.0)
    assert torch.isfinite(out).all() and out.abs().max() < 2.0, out  # 1.0 is a bit past q99 = 0.9 on dims 1..2
    assert out[0, -1] == 1.0  # the gripper by min/max
    assert out[0, 0] == -1.0  # the truly constant dimension: LeRobot's own handling, untouched
    assert sum("collapse to one value" in r.message for r in caplog.records) == 1
    # mutation: LeRobot's own steps on the same stats (no widening) give the ~1e8 values this guards against
    from lerobot.processor.factory import make_default_policy_processor_steps

    raw = make_default_policy_processor_steps(cfg, _stats(True)).normalize._normalize_action(
        torch.full((1, ACTION_DIM), 1.0), inverse=False)
    assert raw[0, -1].abs() > 1e6


def test_healthy_stats_are_returned_unchanged():
    cfg = tiny_config()
    stats = _stats(False)
    out = widen_degenerate_quantiles(stats, cfg)
    for k, v in stats["action"].items():
        np.testing.assert_array_equal(out["action"][k], v)
    assert widen_degenerate_quantiles(None, cfg) is None
