"""A `chunk_relative` checkpoint deployed through LeRobot's own loaders and `lerobot-rollout`'s sync engine.

The checkpoint is untrained and saved the way `lerobot-train` leaves one (policy + processors' `save_pretrained`),
7-D end-effector layout [x, y, z, roll, pitch, yaw, gripper] with `n_action_steps=4`, the cameras of the simulated
arm (`lerobot_policy_advla.testing`, `--robot.num_joints=7`). It is then run with `--policy.n_action_steps=2`,
the override docs/deployment.md advertises: every per-step action must be made absolute against the state of the
observation its chunk was predicted from, whatever `n_action_steps` the processors were saved with.

Per tick the sync engine does preprocess -> `select_action` -> postprocess; `select_action` returns the
normalized delta it popped, so a test can make it absolute by hand (`relative_actions.to_chunk_absolute`) and
compare. The CLI run (`lerobot-rollout` as a subprocess) is in the heavy tier; the same context and engine are
driven in process here.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import CAMERAS, TINY_OVERRIDES, cli, run_cli
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.relative_actions import to_chunk_absolute

DIM = 7  # x, y, z, roll, pitch, yaw, gripper
SAVED_N, RUN_N = 4, 2
TASK = "follow the sine"
# Raw delta units: small, so absolute targets stay inside the sim arm's joint limits (it clips to +-1).
DELTA_LO, DELTA_HI = -0.05, 0.05


def _box(lo: float, hi: float) -> dict[str, torch.Tensor]:
    lo_t, hi_t = torch.full((DIM,), lo), torch.full((DIM,), hi)
    return {"min": lo_t, "max": hi_t, "q01": lo_t, "q99": hi_t, "mean": (lo_t + hi_t) / 2, "std": (hi_t - lo_t) / 4}


def unnormalize_delta(a: torch.Tensor) -> torch.Tensor:
    """The quantile unnormalizer of the checkpoint's action stats (q01..q99 -> [-1, 1]), by hand."""
    return (a.double() + 1.0) / 2.0 * (DELTA_HI - DELTA_LO) + DELTA_LO


@pytest.fixture(scope="module")
def relative_checkpoint(tmp_path_factory) -> Path:
    from lerobot.policies.factory import make_policy_config, make_pre_post_processors

    out = tmp_path_factory.mktemp("chunk_relative_ckpt")
    cfg = make_policy_config(
        "advla", device="cpu", action_frame="chunk_relative",
        input_features={**{k: PolicyFeature(FeatureType.VISUAL, s) for k, s in CAMERAS.items()},
                        "observation.state": PolicyFeature(FeatureType.STATE, (DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (DIM,))},
        **{**TINY_OVERRIDES, "n_action_steps": SAVED_N},
    )
    torch.manual_seed(0)
    ADVLAPolicy(cfg).save_pretrained(out)
    pre, post = make_pre_post_processors(
        cfg, dataset_stats={"observation.state": _box(-1.0, 1.0), "action": _box(DELTA_LO, DELTA_HI)})
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def runtime_config(ckpt: Path, *overrides: str) -> PreTrainedConfig:
    """The policy config as LeRobot's CLIs build it from `--policy.path=ckpt --policy.<field>=...`."""
    cfg = PreTrainedConfig.from_pretrained(ckpt, cli_overrides=list(overrides))
    cfg.pretrained_path = ckpt
    return cfg


def observation(state: torch.Tensor) -> dict:
    g = torch.Generator().manual_seed(0)
    obs = {k: torch.rand(1, *s, generator=g) for k, s in CAMERAS.items()}
    return {**obs, "observation.state": state[None].float(), "task": [TASK]}


def moving_states(ticks: int) -> list[torch.Tensor]:
    """A state that moves every tick (positions and angles), so a stale anchor shows in every dimension."""
    s0 = torch.tensor([0.1, -0.2, 0.3, 0.2, -0.1, 0.4, 0.5], dtype=torch.float64)
    return [s0 + 0.07 * t * torch.tensor([1.0, -1.0, 0.5, 1.0, 0.5, -1.0, 0.0], dtype=torch.float64)
            for t in range(ticks)]


def run_ticks(policy, pre, post, states) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The sync engine's tick, by hand: (normalized delta popped, absolute action out) per state."""
    deltas, actions = [], []
    for s in states:
        batch = pre(observation(s))
        delta = policy.select_action(batch)
        deltas.append(delta)
        actions.append(post(delta))
    return deltas, actions


def expected_absolute(deltas, states, n: int) -> torch.Tensor:
    """Each chunk's n deltas made absolute against the state at its first tick: (T, A)."""
    out = []
    for start in range(0, len(deltas), n):
        chunk = unnormalize_delta(torch.stack(deltas[start:start + n], dim=1))  # (1, n, A)
        out.append(to_chunk_absolute(chunk, states[start][None])[0])
    return torch.cat(out)


def test_n_action_steps_override_reanchors_every_runtime_chunk(relative_checkpoint):
    """Saved with n_action_steps=4, run with 2 (LeRobot's loaders: config from the checkpoint with the CLI
    override, processors from `make_pre_post_processors(config, pretrained_path=...)`): tick 2 starts a chunk
    predicted at s2, so its action is that chunk's first delta made absolute against s2, not s0."""
    from lerobot.policies.factory import make_pre_post_processors

    cfg = runtime_config(relative_checkpoint, f"--n_action_steps={RUN_N}")
    policy = ADVLAPolicy.from_pretrained(relative_checkpoint, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(relative_checkpoint))
    states = moving_states(4)
    torch.manual_seed(3)
    deltas, actions = run_ticks(policy, pre, post, states)

    tick2 = to_chunk_absolute(unnormalize_delta(deltas[2])[:, None], states[2][None])[0, 0]
    torch.testing.assert_close(actions[2][0].double(), tick2, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.cat(actions).double(), expected_absolute(deltas, states, RUN_N),
                               atol=1e-5, rtol=0)
    stale = to_chunk_absolute(unnormalize_delta(deltas[2])[:, None], states[0][None])[0, 0]
    assert (actions[2][0].double() - stale).abs().max() > 0.05  # the two anchors are far apart


def test_processors_loaded_without_the_policy_config_refuse_another_queue_length(relative_checkpoint):
    """Processors loaded from the checkpoint alone keep its n_action_steps (4). Bound to a policy queue of 2
    (lerobot-rollout's `bind_relative_anchor`), the first action raises with expected / received / fix instead
    of making the next chunk's actions absolute against a stale state."""
    from lerobot.processor import bind_relative_anchor
    from lerobot.processor.factory import load_pretrained_policy_processors

    cfg = runtime_config(relative_checkpoint, f"--n_action_steps={RUN_N}")
    policy = ADVLAPolicy.from_pretrained(relative_checkpoint, config=cfg).eval()
    pre, post = load_pretrained_policy_processors(str(relative_checkpoint))
    assert bind_relative_anchor(policy, pre) is not None
    batch = pre(observation(moving_states(1)[0]))
    with pytest.raises(ValueError, match=r"n_action_steps=4 actions, but the policy's queue holds 2 per chunk.*"
                                         r"Fix: .*'n_action_steps': 2"):
        post(policy.select_action(batch))


def test_bound_queue_reanchors_after_dropped_actions(relative_checkpoint):
    """Where the queue is bound, a chunk refilled after `drop_queued_actions` (a new instruction, a text query)
    is made absolute against the state it was predicted from, although the step's own count is mid-chunk."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import bind_relative_anchor

    cfg = runtime_config(relative_checkpoint)
    policy = ADVLAPolicy.from_pretrained(relative_checkpoint, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(relative_checkpoint))
    bind_relative_anchor(policy, pre)
    states = moving_states(3)
    torch.manual_seed(4)
    run_ticks(policy, pre, post, states[:2])  # ticks 0, 1 of a chunk of 4
    policy.drop_queued_actions()
    (delta,), (action,) = run_ticks(policy, pre, post, states[2:])
    want = to_chunk_absolute(unnormalize_delta(delta)[:, None], states[2][None])[0, 0]
    torch.testing.assert_close(action[0].double(), want, atol=1e-5, rtol=0)


# ---- lerobot-rollout's sync engine ------------------------------------------------------------------------------


def rollout_config(ckpt: Path, tmp: Path, *policy_overrides: str):
    from lerobot.rollout.configs import RolloutConfig

    from lerobot_policy_advla.testing.sim_robot import SimArmConfig

    return RolloutConfig(
        robot=SimArmConfig(num_joints=DIM, action_log=tmp / "actions.jsonl"),
        policy=runtime_config(ckpt, *policy_overrides), fps=10, task=TASK, device="cpu", play_sounds=False,
        return_to_initial_position=False,
    )


def test_sync_rollout_runs_a_chunk_relative_checkpoint(relative_checkpoint, tmp_path):
    """lerobot-rollout's sync path in process (`build_rollout_context`, the base strategy's engine set-up and
    its `send_next_action` per tick, on the simulated arm): nothing refuses a chunk-relative policy, the
    context binds the policy's queue to ADVLA's relative step, and every executed target is its chunk's delta
    made absolute against the arm's state when the chunk was predicted (run with --policy.n_action_steps=2
    on a checkpoint saved with 4)."""
    from lerobot.lerobot_types import TransitionKey
    from lerobot.rollout.context import build_rollout_context
    from lerobot.rollout.strategies import create_strategy
    from lerobot.rollout.strategies.core import send_next_action

    cfg = rollout_config(relative_checkpoint, tmp_path, f"--n_action_steps={RUN_N}")
    ctx = build_rollout_context(cfg, threading.Event())
    policy = ctx.policy.policy
    (rel,) = [s for s in ctx.policy.preprocessor.steps if type(s).__name__ == "ChunkRelativeActionsStep"]
    assert rel._count_queued_actions is not None  # bind_relative_anchor found ADVLA's step

    chunks: list[torch.Tensor] = []  # what each predict_action_chunk call returned (normalized deltas)
    predict = policy.predict_action_chunk

    def recording_predict(*args, **kwargs):
        out = predict(*args, **kwargs)
        chunks.append(out.detach().clone())
        return out

    policy.predict_action_chunk = recording_predict
    strategy = create_strategy(cfg.strategy)
    strategy.setup(ctx)
    states, executed = [], []
    try:
        robot = ctx.hardware.robot_wrapper
        for _ in range(6):
            obs = robot.get_observation()
            obs_processed = strategy._process_observation_and_notify(ctx.processors, obs)
            step = send_next_action(obs_processed, obs, ctx, strategy._require_interpolator())
            if step is None:
                continue
            action = step[TransitionKey.ACTION]
            states.append(torch.tensor([obs[f"joint_{i}.pos"] for i in range(DIM)], dtype=torch.float64))
            executed.append(torch.tensor([action[f"joint_{i}.pos"] for i in range(DIM)], dtype=torch.float64))
    finally:
        strategy.teardown(ctx)
    assert len(executed) >= 4, f"the engine sent {len(executed)} actions in 6 ticks"
    assert len(chunks) == -(-len(executed) // RUN_N)  # one chunk every RUN_N executed actions
    want = []
    for c, chunk in enumerate(chunks):
        start = c * RUN_N
        deltas = unnormalize_delta(chunk[:, :RUN_N])  # (1, RUN_N, A)
        want.append(to_chunk_absolute(deltas, states[start][None])[0])
    want = torch.cat(want)[: len(executed)]
    np.testing.assert_allclose(torch.stack(executed).numpy(), want.numpy(), atol=1e-5, rtol=0)


@pytest.mark.slow  # heavy tier: one lerobot-rollout subprocess (~15-30 s on a loaded 2-core box)
def test_lerobot_rollout_sync_cli_runs_a_chunk_relative_checkpoint(relative_checkpoint, tmp_path, monkeypatch):
    """`lerobot-rollout --inference.type=sync` on the chunk-relative checkpoint, with --policy.n_action_steps=2:
    it runs to the end on the 7-joint simulated arm and the arm executes finite, changing targets."""
    import json

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot_home"))
    log = tmp_path / "actions.jsonl"
    duration, fps = 2, 10
    proc = run_cli([
        cli("lerobot-rollout"), f"--policy.path={relative_checkpoint}", f"--policy.n_action_steps={RUN_N}",
        "--robot.discover_packages_path=lerobot_policy_advla.testing", "--robot.type=advla_sim_arm",
        f"--robot.num_joints={DIM}", f"--robot.action_log={log}", "--inference.type=sync", f"--fps={fps}",
        f"--duration={duration}", f"--task={TASK}", "--device=cpu", "--return_to_initial_position=false",
        "--play_sounds=false",
    ], cwd=tmp_path)
    assert "Rollout finished" in proc.stdout + proc.stderr
    actions = np.array([json.loads(line)["action"] for line in log.read_text().splitlines()])
    # the loop is paced by the wall clock, so a slower CPU executes fewer of the duration * fps frames: ask only for
    # a second chunk (more than RUN_N actions: the queue was refilled and re-anchored once)
    assert RUN_N < len(actions) <= duration * fps + 1, f"the arm executed {len(actions)} actions"
    assert actions.shape[1] == DIM and np.isfinite(actions).all() and np.ptp(actions, axis=0).max() > 1e-3
