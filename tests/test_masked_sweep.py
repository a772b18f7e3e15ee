"""experiments/masked_sweep.py's analysis on synthetic arrays: drafter views, fused vs argmin, who wins in `both`."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import masked_sweep as ms  # noqa: E402

pytestmark = pytest.mark.slow  # a study, not the product: the heavy tier (`pytest -m slow`)


def _arrays(confidence_aligned: bool, n: int = 48, m: int = 4, seed: int = 0) -> dict:
    """Flow drafts (error ~0.1) and masked drafts (error ~0.3) whose verifier score is noise; the masked drafts'
    own confidence follows (or inverts) their error."""
    rng = np.random.default_rng(seed)
    err_flow = 0.1 + 0.05 * rng.random((n, m))
    err_masked = 0.3 + 0.2 * rng.random((n, m))
    errors = np.concatenate([err_flow, err_masked], 1)
    scores = -1.0 + 0.01 * rng.normal(size=(n, 2 * m))
    confidence = (-err_masked if confidence_aligned else err_masked) * 10
    return {"flow": np.zeros((n, m, 3, 2)), "masked": np.zeros((n, m, 3, 2)), "scores": scores,
            "confidence": confidence, "errors": errors, "episode": np.arange(n) // 6, "task": np.arange(n) % 2,
            "task_names": np.array(["a", "b"])}


def test_drafter_views_are_the_policys_split():
    a = _arrays(True)
    views = ms.drafter_views(a)
    np.testing.assert_array_equal(views["both"]["errors"], a["errors"][:, [0, 1, 4, 5]])  # ceil(4/2) + floor(4/2)
    assert views["both"]["is_masked"].tolist() == [False, False, True, True]
    assert np.isnan(views["flow"]["confidence"]).all() and np.isfinite(views["masked"]["confidence"]).all()


@pytest.mark.parametrize("aligned", [True, False])
def test_fused_follows_an_informative_confidence_and_weight_zero_is_argmin(aligned):
    s = ms.summarize_drafters(_arrays(aligned))
    masked = s["drafters"]["masked"]
    assert masked["fused"]["0"]["minus_argmin"]["mean"] == 0 and masked["fused"]["0"]["same_as_argmin_rate"] == 1
    heavy = masked["fused"]["4"]["minus_argmin"]
    if aligned:  # confidence tracks error: fusion picks better masked drafts than the (noise) verifier
        assert heavy["mean"] < 0 and heavy["ci95_episodes"][1] < 0
    else:
        assert heavy["mean"] > 0 and heavy["ci95_episodes"][0] > 0
    assert s["drafters"]["both"]["masked_is_best_draft_rate"] == 0  # flow drafts are always the better ones
    assert s["comparisons"]["masked - flow (argmin)"]["mean"] > 0
    assert "fused" not in s["drafters"]["flow"]
