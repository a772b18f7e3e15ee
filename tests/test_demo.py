"""`advla-demo --quick`: the README's main job end to end (record -> lerobot-train -> lerobot-eval x2 -> report).

The verifier statistics of the report are checked on their own first, fast, on hand-made drafts. The end-to-end
run is slow (a few minutes on 2 cores: recording, 150 training steps, two evaluations whose episodes are capped at 100
steps through `--eval.max_episode_steps`), but it is the one test that shows the whole method through LeRobot's
own tools, so CI runs it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from helpers import cli, run_cli

from lerobot_policy_advla.demo.report import _markdown, upgrade_legacy_verifier
from lerobot_policy_advla.demo.verifier_analysis import selection_summary


def _frames(n=40, M=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    error = torch.rand(n, M, generator=g) * 0.01  # (N, M) draft MSE
    return error, error + 0.002 * torch.rand(n, M, generator=g)  # perplexity that tracks the error, with noise


def test_verifier_report_tells_an_informative_verifier_from_an_inverted_one():
    """The report's verifier numbers must be able to say "verification hurts". The old headline, "the chosen
    draft's perplexity is below the rejected ones'", holds for any scores under argmin, so it cannot: here it holds
    for a perplexity that tracks the error and for its inverse, while chosen - random, the oracle gap and the rank
    correlation flip."""
    error, ppl = _frames()
    verdicts = {}
    for name, p in (("tracks error", ppl), ("inverted", -ppl)):
        chosen = p.argmin(1)  # what argmin selection executes
        rejected = p.masked_fill(torch.nn.functional.one_hot(chosen, p.shape[1]).bool(), float("inf"))
        assert bool((p.gather(1, chosen[:, None])[:, 0] <= rejected.min(1).values).all())  # true by construction
        verdicts[name] = selection_summary(p, error, chosen)
    good, bad = verdicts["tracks error"], verdicts["inverted"]
    assert good["chosen_minus_random"]["ci95"][1] < 0 < bad["chosen_minus_random"]["ci95"][0]
    assert good["spearman_ppl_vs_error"]["mean"] > 0.5 > -0.5 > bad["spearman_ppl_vs_error"]["mean"]
    assert good["chosen_minus_oracle"]["mean"] < bad["chosen_minus_oracle"]["mean"]
    for s in (good, bad):  # each value sits inside its own interval
        for key in ("chosen_minus_random", "chosen_minus_oracle", "spearman_ppl_vs_error"):
            lo, hi = s[key]["ci95"]
            assert lo <= s[key]["mean"] <= hi, key


def test_random_baseline_is_the_mean_over_the_drafts_not_draft_0():
    """One definition of "random": the expected error of a uniformly random draft (mean over the M drafts). With
    draft 0 made the worst of every frame, the draft-0 baseline of the old report would call any choice a gain."""
    error, ppl = _frames()
    error[:, 0] = 1.0  # draft 0: always the worst
    chosen = ppl.argmin(1)
    s = selection_summary(ppl, error, chosen)
    assert s["mse_random"] == pytest.approx(float(error.mean()), rel=1e-6)
    err_chosen = error[torch.arange(error.shape[0]), chosen]
    assert s["chosen_minus_random"]["mean"] == pytest.approx(float((err_chosen - error.mean(1)).mean()), rel=1e-5)
    assert s["chosen_minus_random"]["mean"] > float((err_chosen - error[:, 0]).mean())  # draft 0 flatters argmin
    assert s["mse_oracle"] <= s["mse_chosen"] and s["mse_oracle"] <= s["mse_random"]


def test_legacy_report_upgrade_keeps_every_number():
    """The committed demo report predates the per-frame format: its chosen/rejected lists convert losslessly."""
    error, ppl = _frames(n=5, M=4)
    chosen = ppl.argmin(1)
    others = [[m for m in range(4) if m != int(c)] for c in chosen]
    legacy = {"frames": 5, "num_drafts": 4, "perplexity_chosen": ppl[torch.arange(5), chosen].tolist(),
              "perplexity_rejected": [float(ppl[i, m]) for i, o in enumerate(others) for m in o],
              "error_chosen": error[torch.arange(5), chosen].tolist(),
              "error_rejected": [float(error[i, m]) for i, o in enumerate(others) for m in o]}
    upgraded, direct = upgrade_legacy_verifier(legacy)["summary"], selection_summary(ppl, error, chosen)
    for key in ("mse_chosen", "mse_random", "mse_oracle", "chosen_beats_random_rate"):
        assert upgraded[key] == pytest.approx(direct[key], rel=1e-6), key
    for key in ("chosen_minus_random", "chosen_minus_oracle", "spearman_ppl_vs_error"):
        assert upgraded[key]["mean"] == pytest.approx(direct[key]["mean"], rel=1e-5, abs=1e-12), key
    result = {"plan": {"task": "t", "held_out": 1, "steps": 1, "batch_size": 1}, "eval": {},
              "verifier": upgrade_legacy_verifier(legacy), "timings_s": {}, "total_s": 0.0, "commands": {},
              "losses": [], "recording": {"episodes": 1, "frames": 1, "seeds": [0]}}
    md = _markdown(result, "report.png")
    assert "| chosen - random (< 0: verification helps) |" in md and "perplexity, rejected" not in md


@pytest.mark.slow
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
    v, s = report["verifier"], report["verifier"]["summary"]
    assert v["frames"] > 0 and len(v["error"]) == len(v["perplexity"]) == len(v["chosen"]) == v["frames"]
    assert all(len(row) == v["num_drafts"] for row in v["error"] + v["perplexity"])
    err = torch.tensor(v["error"])
    assert s["mse_random"] == pytest.approx(float(err.mean()), rel=1e-5)  # random = the mean over the M drafts
    assert s["mse_oracle"] <= min(s["mse_chosen"], s["mse_random"]) + 1e-12
    assert s["chosen_minus_random"]["mean"] == pytest.approx(s["mse_chosen"] - s["mse_random"], rel=1e-4, abs=1e-9)
    for key in ("chosen_minus_random", "chosen_minus_oracle", "spearman_ppl_vs_error"):
        lo, hi = s[key]["ci95"]
        assert lo <= s[key]["mean"] <= hi, key
    for name in ("record", "train", "eval_adv", "eval_diffusion"):
        assert name in report["commands"]
    assert "lerobot-train" in report["commands"]["train"] and "lerobot-eval" in report["commands"]["eval_adv"]
    cap = report["plan"]["eval_episode_length"]
    assert f"--eval.max_episode_steps={cap}" in report["commands"]["eval_adv"] and cap < 500
    assert "--env.type=metaworld" in report["commands"]["eval_adv"]
    md = (out / "report.md").read_text()
    assert "| adv |" in md and "| diffusion |" in md and "report.png" in md and "chosen - random" in md
    assert f"after {cap} steps" in md  # the report says which episode cap its success rates were taken with
    assert "## What this run shows" in md and "cannot show task success" in md  # a quick run's 0% is expected
    h = report["heldout"]  # the signal a 150-step run does have: held-out chunk error vs a constant action
    assert h["frames"] > 0 and 0 <= h["mse_best_constant"] <= h["mse_zero_action"] and math.isfinite(h["mse_policy"])
    assert (out / "report.png").stat().st_size > 10_000
    assert (out / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()


def test_readme_demo_table_is_the_committed_report():
    """Bug: the README's demo table typed by hand drifted from the run it describes (33 min and 0.5 s/step stayed
    after the report changed). It must be exactly `readme_table` of docs/demo_report/report.json; in-test
    mutation: one number changed in the report must change the table."""
    from lerobot_policy_advla.demo.report import README_BEGIN, README_END, readme_table

    root = Path(__file__).resolve().parent.parent
    result = json.loads((root / "docs/demo_report/report.json").read_text())
    readme = (root / "README.md").read_text()
    block = readme.split(README_BEGIN, 1)[1].split(README_END, 1)[0].strip()
    assert block == readme_table(result), ("README's demo table differs from the committed report; regenerate it: "
                                          "python -m lerobot_policy_advla.demo.report docs/demo_report/report.json "
                                          "--readme README.md")
    result["timings_s"]["train_s"] += 60.0
    assert readme_table(result) != block


def test_cheap_rules_are_paired_with_the_executed_draft_and_absent_from_old_reports():
    """What verification must beat (mean of the drafts, one Euler step), minus the *executed* draft per frame.
    In-test mutation: pairing with draft 0 instead of the chosen one must change the difference. A report
    written before these were measured (no per-frame lists) has neither key, so its table renders as before."""
    from lerobot_policy_advla.demo.verifier_analysis import VerifierStats, cheap_rules_summary

    error, ppl = _frames()
    chosen = ppl.argmin(1)
    mean_err = (error.mean(1) * 0.5).tolist()  # a mean that is better than the average draft
    s = cheap_rules_summary(error, chosen, mean_err, None)
    err_chosen = error[torch.arange(error.shape[0]), chosen]
    assert s["draft_mean_minus_chosen"]["mean"] == pytest.approx(float((torch.tensor(mean_err) - err_chosen).mean()),
                                                                 rel=1e-5)
    assert "one_step_minus_chosen" not in s
    wrong = cheap_rules_summary(error, torch.zeros_like(chosen), mean_err, None)  # the mutation: draft 0
    assert wrong["draft_mean_minus_chosen"]["mean"] != pytest.approx(s["draft_mean_minus_chosen"]["mean"], rel=1e-3)
    old = VerifierStats(frames=error.shape[0], num_drafts=error.shape[1], perplexity=ppl.tolist(),
                        error=error.tolist(), chosen=chosen.tolist()).summary()
    assert not {"draft_mean_minus_chosen", "one_step_minus_chosen"} & set(old)


# ---- adv against diffusion, paired (the demo's informative comparison) -------------------------------------


def test_adv_vs_diffusion_interval_resamples_episodes_not_frames():
    """Bug: a frame bootstrap over correlated frames. Two episodes whose 100 frames each differ by a constant
    (+1 and -1): the mean is 0 and only two independent units exist, so the interval must span most of
    [-1, 1]; the frame bootstrap (the mutation, computed beside it) claims a narrow one."""
    from lerobot_policy_advla.demo.verifier_analysis import adv_vs_diffusion_summary, bootstrap_mean_ci

    n = 100
    error = torch.zeros(2 * n, 2)
    error[:n, 0], error[n:, 1] = 2.0, 2.0  # chosen = 0: episode 0 chosen - mean = +1, episode 1 = -1
    chosen = torch.zeros(2 * n, dtype=torch.long)
    episodes = torch.tensor([3] * n + [7] * n)
    d = adv_vs_diffusion_summary(error, chosen, episodes)["adv_minus_diffusion"]
    diff = error[torch.arange(2 * n), chosen] - error.mean(1)
    assert d["mean"] == pytest.approx(0.0) and d["episodes"] == 2
    lo, hi = d["ci95"]
    assert lo <= -0.9 and hi >= 0.9
    flo, fhi = bootstrap_mean_ci(diff)
    assert fhi - flo < 0.4  # what resampling frames would have said


def test_adv_vs_diffusion_is_chosen_minus_one_drafts_expected_error():
    from lerobot_policy_advla.demo.verifier_analysis import VerifierStats

    g = torch.Generator().manual_seed(0)
    error = torch.rand(40, 4, generator=g)
    chosen = error.argmin(1)  # a verifier that always picks the best: adv must come out better
    stats = VerifierStats(frames=40, num_drafts=4, perplexity=torch.rand(40, 4, generator=g).tolist(),
                          error=error.tolist(), chosen=chosen.tolist(), episodes=[i // 10 for i in range(40)])
    d = stats.summary()["adv_minus_diffusion"]
    assert d["mean"] == pytest.approx(float((error.min(1).values - error.mean(1)).mean()), rel=1e-6)
    assert d["ci95"][1] < 0 and d["episodes"] == 4
    old = VerifierStats(frames=40, num_drafts=4, perplexity=stats.perplexity, error=stats.error, chosen=stats.chosen)
    assert "adv_minus_diffusion" not in old.summary()  # a report.json written before the field


def test_paired_success_counts_by_eval_seed_and_the_console_line():
    from lerobot_policy_advla.demo.cli import paired_line, paired_success

    evals = {"adv": {"successes": [True, True, False, False, True]},
             "diffusion": {"successes": [True, False, True, False, True]}}
    assert paired_success(evals) == {"both": 2, "only_adv": 1, "only_diffusion": 1, "neither": 1}
    assert paired_success({"adv": {"successes": [True]}, "diffusion": {"successes": None}}) is None
    result = {"verifier": {"summary": {"adv_minus_diffusion": {"mean": -0.002, "ci95": [-0.003, -0.001],
                                                                "episodes": 6}}},
              "paired_success": paired_success(evals)}
    line = paired_line(result)
    assert "-0.0020" in line and "over 6 episodes" in line and "(adv better)" in line and "only adv 1" in line
    result["verifier"]["summary"]["adv_minus_diffusion"]["ci95"] = [-0.003, 0.001]
    assert "(no difference resolved)" in paired_line(result)
    result["verifier"]["summary"]["adv_minus_diffusion"]["episodes"] = 1  # --quick holds out one episode
    assert "no interval" in paired_line(result)


def test_side_by_side_evals_report_progress_walls_and_a_failure(tmp_path):
    """wait_logged: the episodes done come from lerobot-eval's own progress line in each log; each process's wall
    is its own; a failing process raises with its log's tail (and the other is stopped), never a silent result."""
    import sys

    from lerobot_policy_advla.demo.cli import _episodes_done, start_logged, wait_logged

    line = "Stepping through eval batches:  40%|####      | 2/5 [00:10<00:15, running_success_rate=100.0%]"
    ok = [sys.executable, "-c", f"import sys; sys.stdout.write({line!r} + '\\r'); sys.stdout.flush()"]
    procs = {"adv": start_logged(ok, tmp_path / "a.log"), "diffusion": start_logged(ok, tmp_path / "d.log")}
    walls = wait_logged(procs, total=5, quiet=True)
    assert set(walls) == {"adv", "diffusion"} and all(w > 0 for w in walls.values())
    assert _episodes_done(tmp_path / "a.log") == 2
    (tmp_path / "empty.log").write_bytes(b"no progress yet")
    assert _episodes_done(tmp_path / "empty.log") == 0
    bad = [sys.executable, "-c", "import sys; print('the eval broke'); sys.exit(3)"]
    slow = [sys.executable, "-c", "import time; time.sleep(60)"]
    procs = {"adv": start_logged(bad, tmp_path / "b.log"), "diffusion": start_logged(slow, tmp_path / "s.log")}
    with pytest.raises(RuntimeError, match=r"(?s)lerobot-eval \(adv\) failed \(exit 3\).*the eval broke"):
        wait_logged(procs, total=5, quiet=True)
    assert procs["diffusion"].wait(timeout=10) is not None  # stopped, not left running
