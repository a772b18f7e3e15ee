"""`advla-demo --quick`: the README's main job end to end (record -> lerobot-train -> lerobot-eval x2 -> report).

Slow (a few minutes on 2 cores: recording, 150 training steps, two evaluations whose episodes are capped at 100
steps through `--env.type=advla_metaworld`), but it is the one test that shows the whole method through LeRobot's
own tools, so CI runs it.
"""

from __future__ import annotations

import json
import math

import pytest
from helpers import cli, run_cli

pytestmark = pytest.mark.slow


def test_quick_demo_writes_a_complete_report(tmp_path):
    out = tmp_path / "demo"
    run_cli([cli("advla-demo"), "--quick", "--quiet", "--output-dir", str(out)], cwd=tmp_path, timeout=1800)
    report = json.loads((out / "report.json").read_text())
    assert set(report["eval"]) == {"adv", "diffusion"}
    for mode, ev in report["eval"].items():
        assert ev["n_episodes"] == report["plan"]["eval_episodes"], mode
        assert 0.0 <= ev["pc_success"] <= 100.0
        assert (out / f"eval_{mode}" / "eval_info.json").exists()
    losses = report["losses"]
    assert len(losses) >= 2 and all(math.isfinite(r["loss"]) for r in losses)
    assert losses[-1]["loss"] < losses[0]["loss"], losses
    v = report["verifier"]
    assert v["frames"] > 0 and len(v["perplexity_rejected"]) == v["frames"] * (v["num_drafts"] - 1)
    k = v["num_drafts"] - 1  # argmin selection: each frame's chosen draft has the lowest perplexity of its M
    assert all(c <= min(v["perplexity_rejected"][i * k : (i + 1) * k]) for i, c in enumerate(v["perplexity_chosen"]))
    for name in ("record", "train", "eval_adv", "eval_diffusion"):
        assert name in report["commands"]
    assert "lerobot-train" in report["commands"]["train"] and "lerobot-eval" in report["commands"]["eval_adv"]
    cap = report["plan"]["eval_episode_length"]
    assert f"--env.episode_length={cap}" in report["commands"]["eval_adv"] and cap < 500
    md = (out / "report.md").read_text()
    assert "| adv |" in md and "| diffusion |" in md and "report.png" in md
    assert f"after {cap} steps" in md  # the report says which episode cap its success rates were taken with
    assert "## What this run shows" in md and "cannot show task success" in md  # a quick run's 0% is expected
    h = report["heldout"]  # the signal a 150-step run does have: held-out chunk error vs a constant action
    assert h["frames"] > 0 and 0 <= h["mse_best_constant"] <= h["mse_zero_action"] and math.isfinite(h["mse_policy"])
    assert (out / "report.png").stat().st_size > 10_000
    assert (out / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()
