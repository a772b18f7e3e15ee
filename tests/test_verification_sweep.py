"""The sweep's held-out analysis tells an informative score from an inverted one (synthetic arrays, no model)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import studylib as sl  # noqa: E402
import verification_sweep as vs  # noqa: E402

pytestmark = pytest.mark.slow  # a study, not the product: the heavy tier (`pytest -m slow`)


def _arrays(aligned: bool, n: int = 64, m: int = 8, h: int = 5, a: int = 2, t: int = 12, seed: int = 0) -> dict:
    """Frames whose drafts are the target plus noise of growing size; the score follows (or inverts) the error."""
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n, h, a))
    scale = rng.permutation(np.tile(np.linspace(0.1, 1.0, m), (n, 1)).T).T  # (n, m) noise size per draft
    drafts = target[:, None] + scale[..., None, None] * rng.normal(size=(n, m, h, a))
    is_pad = np.zeros((n, h), bool)
    errors = sl.chunk_mse(drafts.reshape(n * m, h, a), np.repeat(target, m, 0), np.repeat(is_pad, m, 0)).reshape(n, m)
    per_token = (-errors if aligned else errors)[..., None] / t  # (n, m, 1): the same log-prob on every token
    return {
        "drafts": drafts, "target": target, "is_pad": is_pad, "errors": errors,
        "lp_full": np.broadcast_to(per_token, (n, m, t)).copy(), "lp_grammar": np.broadcast_to(per_token, (n, m, t)).copy(),
        "tok_mask": np.ones((n, m, t)), "tok_number": np.tile(np.arange(t) // 2, (n, m, 1)),
        "text_len": np.full((n, m), t), "ar_actions": target.copy(), "ar_valid": np.ones(n, bool),
        "ar_error": np.zeros(n), "ar_lp_full": np.zeros(n), "task": np.arange(n) % 2, "episode": np.arange(n) // 8,
        "task_names": np.array(["task a", "task b"]),
    }


@pytest.mark.parametrize("aligned", [True, False])
def test_heldout_summary_separates_an_informative_score_from_an_inverted_one(aligned):
    summary = vs.summarize_heldout(_arrays(aligned))
    paper = summary["rules"]["mean (paper)"]
    if aligned:  # the score is minus the error: it picks the oracle
        assert paper["rank_corr_with_error"] > 0.99 and paper["ci95_episodes"][1] < 0
        assert paper["share_of_oracle_gap"] == pytest.approx(1.0)
    else:  # the score is the error: it picks the worst draft, and the summary must say so
        assert paper["rank_corr_with_error"] < -0.99 and paper["ci95_episodes"][0] > 0
    # rules that ignore the score do not move with it
    other = vs.summarize_heldout(_arrays(not aligned))["rules"]["consensus (no VLM)"]
    assert summary["rules"]["consensus (no VLM)"]["mse"] == pytest.approx(other["mse"])
    # the mean of the drafts is never worse than a random draft (convexity): reported, but not as a win rate
    assert summary["rules"]["draft_mean (no VLM; not a draft)"]["beats_random_rate"] == 1.0


def test_episode_split_holds_out_the_last_episodes_of_every_task():
    train, held = sl.episode_split(n_tasks=2, per_task=4, held_out=1)
    assert held == [3, 7] and train == [0, 1, 2, 4, 5, 6]


def test_adaptive_replay_stops_on_its_quantile_share_and_counts_drafts():
    a = _arrays(True)
    rows = vs.adaptive_rows(a, sl.rule_scores(a)["mean (paper)"])
    assert [r["quantile"] for r in rows] == [0.5, 0.67, 0.8, 0.9]
    assert all(abs(r["stopped"] - r["quantile"]) < 0.05 for r in rows)
    assert all(r["drafts_per_chunk"] == pytest.approx(2 * r["stopped"] + 8 * (1 - r["stopped"])) for r in rows)


def test_held_out_measurement_runs_on_a_real_checkpoint(tiny_checkpoint, tmp_path, monkeypatch):
    """The model path of the sweep (drafts, full and grammar-only token log-probs, token->number map, AR decode)
    on the session's tiny lerobot-train checkpoint; the analysis of its arrays has every rule and finite errors."""
    import argparse

    out = tmp_path / "sweep"
    (out / "train" / "checkpoints" / "000030").mkdir(parents=True)
    (out / "dataset").symlink_to(tiny_checkpoint["dataset"])
    (out / "train" / "checkpoints" / "000030" / "pretrained_model").symlink_to(tiny_checkpoint["ckpt"])
    monkeypatch.setattr(sl, "REPO_ID", "local/advla_tiny")
    monkeypatch.setattr(sl, "episode_split", lambda: ([0, 1, 2], [3]))
    args = argparse.Namespace(max_frames=6, batch_size=3, num_drafts=3, seed=0, max_tokens=4096)
    arrays = vs.measure_checkpoint(sl.checkpoint_dir(out, 30), out, args)
    assert arrays["errors"].shape == (6, 3) and np.isfinite(arrays["errors"]).all()
    mask = arrays["tok_mask"].astype(bool)
    # grammar-only log-probs renormalize over fewer tokens: never below the full-vocabulary ones
    assert (arrays["lp_grammar"][mask] >= arrays["lp_full"][mask] - 1e-5).all()
    assert (arrays["tok_number"][mask] >= -1).all() and (arrays["tok_number"][~mask] == -1).all()
    summary = vs.summarize_heldout(arrays)
    assert set(vs.SUMMARY_RULES) <= set(summary["rules"])
    assert all(np.isfinite(r["mse"]) for r in summary["rules"].values())


def test_verify_mean_summary_scores_the_mean_as_a_candidate_and_pairs_every_rule_per_frame():
    """experiments/verify_mean.py: candidates = M drafts + their mean + the one-step draft. A score that favours
    the mean must pick it (and then equal draft_mean exactly); one that ignores it must not; every rule's
    difference to draft_mean is paired frame by frame. In-test mutation: the one-step draft's errors taken from
    other frames (same values, broken pairing) must change its interval against draft_mean."""
    import verify_mean

    rng = np.random.default_rng(0)
    n, m = 40, 4
    errors = rng.uniform(0.1, 1.0, size=(n, m + 2))  # (n, M + 2): drafts, mean, one-step
    episode = np.arange(n) // 5
    favour_mean = np.where(np.arange(m + 2) == m, 10.0, rng.normal(size=(n, m + 2)))
    ignore_mean = np.where(np.arange(m + 2) >= m, -10.0, rng.normal(size=(n, m + 2)))
    common = {"errors": errors, "episode": episode, "num_drafts": np.array(m)}
    fav = verify_mean.summarize({**common, "scores": favour_mean})["rules"]
    ign = verify_mean.summarize({**common, "scores": ignore_mean})["rules"]
    with_mean, paper, mean_rule = verify_mean.RULES[1], verify_mean.RULES[0], verify_mean.RULES[3]
    assert fav[with_mean]["picked_mean"] == 1.0 and fav[with_mean]["minus_draft_mean"] == 0.0
    assert fav[with_mean]["ci95_minus_draft_mean"] == [0.0, 0.0]
    assert ign[with_mean]["picked_mean"] == 0.0 and ign[with_mean]["mse"] == ign[paper]["mse"]
    assert fav[mean_rule]["mse"] == pytest.approx(errors[:, m].mean())
    shuffled = errors[rng.permutation(n)]  # the mutation: candidates' errors of other frames
    mutated = verify_mean.summarize({**common, "errors": np.concatenate([errors[:, :m + 1], shuffled[:, m + 1:]], 1),
                                     "scores": favour_mean})["rules"]
    assert mutated[verify_mean.RULES[4]]["ci95_minus_draft_mean"] != fav[verify_mean.RULES[4]]["ci95_minus_draft_mean"]


def _sim_run(seeds: list[int], succ: dict[str, list[bool]]) -> dict:
    per_task = {t: {n: {"successes": list(v), "seeds": list(seeds), "wall_s": 1.0} for n, v in succ.items()}
                for t in sl.TASKS}
    return {"modes": {n: {} for n in succ}, "per_task": per_task}


def test_pool_sim_adds_later_seeds_pairs_per_episode_and_refuses_a_seed_counted_twice():
    base = _sim_run([0, 1], {"adv": [True, False], "diffusion": [False, False], "smolvla": [True, True]})
    extra = _sim_run([2, 3], {"adv": [True, True], "diffusion": [True, False]})
    pooled = vs.pool_sim(base, extra)
    assert set(pooled["modes"]) == {"adv", "diffusion"}  # smolvla ran on the first seeds only: left out
    n = 4 * len(sl.TASKS)
    assert pooled["modes"]["adv"]["episodes"] == n and pooled["modes"]["adv"]["successes"] == 3 * len(sl.TASKS)
    d = pooled["paired_differences"]["adv - diffusion"]
    assert d["n"] == n and d["points"] == pytest.approx(50.0)
    with pytest.raises(ValueError, match="in both runs"):
        vs.pool_sim(base, _sim_run([1, 2], {"adv": [True, True], "diffusion": [True, False]}))
