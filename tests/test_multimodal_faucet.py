"""experiments/multimodal_faucet.py's task: the premise of the benchmark (either expert solves it, the mean of the
two does not), its success rule against MetaWorld's own, the labels of both modes, and the report's pairing."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import multimodal_faucet as mf  # noqa: E402

# a study, not the product: the heavy tier (`pytest -m slow`)
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore:Constant:UserWarning")]


@pytest.fixture(scope="module")
def menv():
    env = mf.make_env()
    yield env
    env.close()


def _run(menv, seed: int, act, steps: int) -> tuple[int | None, dict]:
    from lerobot_policy_advla.demo.metaworld_data import _reset

    obs = _reset(menv, seed)
    for t in range(steps):
        obs, _, _, _, info = menv._env.step(np.clip(act(obs), -1, 1).astype(np.float32))
        if info["success"]:
            return t + 1, info
    return None, info


def test_each_seeds_expert_solves_the_two_way_faucet_and_the_mean_of_both_experts_does_not(menv):
    """The benchmark's premise, measured: seed 0's expert turns the handle open, seed 1's closed, each within 100
    steps; executing the average of the two experts' actions from the same states solves neither seed in 150
    (it pushes the handle from above and turns it neither way). A success rule that counted one mode only, or
    an expert that ignored the seed's mode, fails the first two asserts."""
    expert = menv.expert_policy
    for seed, mode in ((0, "open"), (1, "close")):
        steps, info = _run(menv, seed, expert.get_action, 100)
        assert menv._env.mode == mode and steps is not None and steps < 100
        assert min(info["open_to_goal"], info["close_to_goal"]) <= mf.SUCCESS_RADIUS
        assert info[f"{mode}_to_goal"] < info[f"{mf.MODES[1 - mf.MODES.index(mode)]}_to_goal"]

    def mean_of_modes(obs):
        out = []
        for m in mf.MODES:
            expert.mode = m
            out.append(np.clip(expert.get_action(obs), -1, 1))
        expert.mode = None
        return np.mean(out, 0)

    for seed in (0, 1):
        assert _run(menv, seed, mean_of_modes, 150)[0] is None


@pytest.mark.parametrize("task", ["faucet-open-v3", "faucet-close-v3"])
def test_goal_distances_are_each_faucet_envs_own_success_distance(task):
    """`goal_distances` restates the two envs' success rules (different handle sites and offsets); after 30 expert
    steps (the handle moving) each mode's distance equals MetaWorld's `obj_to_target` in that mode's own env to
    1e-9, against a signal of centimetres. Swapping the sites or dropping the open env's offset breaks it by > 1 cm."""
    from lerobot_policy_advla.demo.metaworld_data import _expert_action, _make_recording_env, _reset

    env = _make_recording_env(task)
    obs = _reset(env, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(30):
            obs, _, _, _, info = env._env.step(_expert_action(env, obs))
    mode = "open" if "open" in task else "close"
    d = mf.goal_distances(env._env)
    assert info["obj_to_target"] > 0.02
    assert d[mode] == pytest.approx(info["obj_to_target"], abs=1e-9)
    env.close()


def test_labels_of_both_modes_differ_and_leave_the_state_unchanged(menv):
    """From one state the two experts' next 20 actions point opposite ways in x; labelling twice gives the same
    chunks (the snapshot restores the state) and the expert is back on the seed's mode afterwards."""
    from lerobot_policy_advla.demo.metaworld_data import _reset

    obs = _reset(menv, 4)
    for _ in range(5):
        obs, *_ = menv._env.step(menv.expert_policy.get_action(obs))
    first = mf.label_chunks(menv, obs, 20)
    second = mf.label_chunks(menv, obs, 20)
    for m in mf.MODES:
        np.testing.assert_array_equal(first[m], second[m])
    assert np.sign(first["open"][0, 0]) == -np.sign(first["close"][0, 0])
    assert menv.expert_policy.mode is None and menv._env.mode == "open"


def _run_file(follow: str, seeds: list[int], success: list[bool]) -> dict:
    eps = [{"seed": s, "success": ok, "turned": "open" if ok else None, "mode_switches": 0, "steps": 10, "chunks": 1}
           for s, ok in zip(seeds, success, strict=True)]
    rows = [{"episode": i, "step": 0, "random": 1.0, "open_share": 0.5, **{r: 1.0 for r in mf.FOLLOW}}
            for i in range(len(seeds))]
    return {"follow": follow, "episodes": eps, "rows": rows, "seconds": 1.0}


def test_report_pairs_rules_by_seed_not_by_position():
    """`paper` ran its seeds in reverse order and solved exactly the seeds `first` solved: paired by seed the
    difference is 0 with a point interval; by position (the bug) it would be -1/0/+1 per seed."""
    seeds = [1000, 1001, 1002]
    runs = {"first": _run_file("first", seeds, [True, False, False]),
            "paper": _run_file("paper", seeds[::-1], [False, False, True])}
    b = mf.budget_summary(runs)
    d = b["paired"]["paper - first"]
    assert d["n"] == 3 and d["points"] == 0 and d["ci95_points"] == [0, 0]
    assert b["success"]["paper"]["successes"] == 1


def test_runs_on_later_seeds_pool_into_one_row_and_refuse_a_seed_twice():
    a = {**_run_file("first", [1000, 1001], [True, False]), "budget": 2000, "successes": 1, "chunks": 2}
    b = {**_run_file("first", [1060, 1061], [True, True]), "budget": 2000, "successes": 2, "chunks": 2}
    pooled = mf.pool_runs(a, b)
    assert [e["seed"] for e in pooled["episodes"]] == [1000, 1001, 1060, 1061] and pooled["successes"] == 3
    assert [x["episode"] for x in pooled["rows"]] == [0, 1, 2, 3]  # b's episodes after a's: clusters stay apart
    with pytest.raises(ValueError, match="in two eval files"):
        mf.pool_runs(a, a)


# ~15 s: a policy, 3 chunk boundaries with rendering and 6 expert labels
def test_one_closed_loop_episode_scores_every_rule_on_the_same_drafts(menv):
    """The eval loop end to end with a tiny random-init policy (the recorder's camera key and 128 px frames):
    every chunk boundary scores every rule, the executed rule's chunk is the one stepped, and the episode stops
    at --max-steps. (A rule missing from a row would leave the report's ranking without it.)"""
    import argparse

    import torch
    from helpers import randomize_expert
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_advla import make_advla_pre_post_processors
    from lerobot_policy_advla.configuration_advla import ADVLAConfig
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    torch.manual_seed(0)
    cfg = ADVLAConfig(device="cpu", chunk_size=8, n_action_steps=4, num_drafts=4, tiny_hidden_size=64,
                      tiny_num_layers=2, tiny_num_heads=2, tiny_vision_hidden_size=32, tiny_vision_layers=1,
                      tiny_image_size=32, expert_hidden_size=64, expert_num_layers=2, expert_num_heads=2,
                      input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 128, 128)),
                                      "observation.state": PolicyFeature(FeatureType.STATE, (4,))},
                      output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    policy = ADVLAPolicy(cfg).eval()
    randomize_expert(policy.model.expert, std=0.3)
    pre, post = make_advla_pre_post_processors(cfg, dataset_stats=None)
    policy.config.adaptive_drafts = 1  # as stage_eval sets it, with one calibrated threshold per adaptive rule
    args = argparse.Namespace(num_drafts=4, image_size=128, max_steps=12, follow="coherent_a1",
                              coherence_thresholds={name: 0.05 for name in mf.ADAPTIVE_RULES})
    rows, ep = mf.rollout(policy, pre, post, menv, 1000, args)
    assert len(rows) == 3 and ep["steps"] == 12 and not ep["success"]  # 3 chunks of 4 steps
    assert "tail_d" not in rows[0] and rows[0]["drafted coherent_a1"] == 4  # the first chunk: M drafts, verified
    assert all(len(r["tail_d"]) == 4 and r["drafted coherent_a1"] in (1, 4) for r in rows[1:])
    for r in rows:
        assert {*mf.FOLLOW} - {"head"} <= set(r) and r["oracle"] <= min(r["first"], r["paper"], r["coherent"])
        assert r["oracle"] <= r["random"] and 0 <= r["open_share"] <= 1
    executed = [r[f"mode {args.follow}"] for r in rows]
    assert ep["mode_switches"] == sum(a != b for a, b in zip(executed, executed[1:], strict=False))


def test_calibrate_thresholds_the_executed_drafts_distance_and_checks_the_plans_mode(tmp_path):
    """The threshold is a quantile of the *executed* (nearest) draft's distance to the plan, label-free; the
    open-loop check counts an accepted first draft on the other mode than the chunk whose tail is the plan (the
    previous row's). Thresholding the first draft's own distance, or reading the plan's mode from the same row,
    gives other numbers (the asserts below)."""
    import json

    def row(ep, tail_d, modes, plan):
        return {"episode": ep, "draft_modes": modes, "mode coherent": plan, **({"tail_d": tail_d} if tail_d else {})}

    rows = []
    for ep in range(2):  # per episode: a first chunk (no tail), then two later chunks
        rows += [row(ep, None, ["open", "close"], "open"),
                 row(ep, [0.1, 0.2], ["close", "open"], "close"),  # the nearest (draft 0) is on the other mode
                 row(ep, [0.9, 0.3], ["open", "open"], "open")]
    run = {"rows": rows, "episodes": [{"seed": 2000}, {"seed": 2001}], "machine": {"git_commit": "abc"}}
    path = mf.eval_path(tmp_path, 2000, "coherent", mf.CALIBRATION_SEED, calibration=True)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(run))
    r = mf.stage_calibrate(tmp_path, argparse.Namespace(budget=2000, steps=2000))
    executed = [0.1, 0.3, 0.1, 0.3]  # min over each later chunk's drafts
    assert r["later_chunks"] == 4 and r["threshold"] == pytest.approx(np.quantile(executed, mf.CALIBRATION_QUANTILE))
    t = next(x for x in r["table"] if x["quantile"] == 0.5)  # threshold 0.2: the 0.1 first drafts are accepted
    assert t["first_accepted"] == 0.5 and t["drafts_per_later_chunk"] == 0.5 * 1 + 0.5 * 2
    assert t["accepted_on_other_mode"] == 1.0  # accepted drafts are "close", the plan (previous row) "open"
    assert json.loads(mf.threshold_path(tmp_path, 2000).read_text())["threshold"] == r["threshold"]
    assert mf.eval_path(tmp_path, 2000, "coherent", mf.CALIBRATION_SEED).name == "coherent_from2000.json"


def test_episode_latency_counts_the_verified_first_chunk_once_per_episode():
    """Per executed chunk over an episode of k = 4 chunks: the first chunk costs a verified `adv` chunk (50 ms),
    the other 3 a later chunk (coherent: 30; adaptive: accepted 10 / not 40 at the run's 50% rate). Pricing
    every chunk as a later one, or the first as a later one too (k instead of k - 1), gives other numbers."""
    v = {"diffusion": 10.0, "adv (paper)": 50.0, "adv coherent (a later chunk)": 30.0,
         "adv coherent_a1 accepted (a later chunk)": 10.0, "adv coherent_a1 not accepted (a later chunk)": 40.0}
    r = {"latency": {"budget": 2000, "variants": {k: {"median_ms": ms} for k, ms in v.items()}},
         "budgets": {2000: {"modes": {"coherent": {"chunks_per_episode": 4.0},
                                      "coherent_a1": {"chunks_per_episode": 4.0, "later_first_accepted": 0.5}}}}}
    e = mf.episode_latency(r)
    assert e["coherent"]["ms"] == pytest.approx((50 + 3 * 30) / 4) and e["coherent"]["vs_diffusion"] == pytest.approx(3.5)
    assert e["coherent_a1"]["ms"] == pytest.approx((50 + 3 * (0.5 * 10 + 0.5 * 40)) / 4)
    assert "coherent_m4" not in e  # no latency row for it: left out, not priced as something else
