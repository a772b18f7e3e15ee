"""Deployment end to end on a simulated arm: lerobot-record -> lerobot-train -> lerobot-rollout (sync, RTC,
episodic recording) -> lerobot-train on the rollout's own dataset. Plus RTC guidance of the drafts, in process.

The rollouts drive the session checkpoint (conftest.py `tiny_checkpoint`: its dataset has the arm's cameras,
state and action widths). The fast tier runs the RTC rollout and RTC guidance in process; recording with the
teleoperator, training on that recording, the episodic sync rollout with the dataset it records and fine-tuning
on it are in the heavy tier (`slow`): lerobot-train itself is fast through the session checkpoint and
test_train_cli.py.

Every CLI is LeRobot's own console script run as a subprocess; the robot and the teleoperator are
`lerobot_policy_advla.testing` (`advla_sim_arm`, `advla_sim_leader`), made visible to each CLI with
`--robot.discover_packages_path=lerobot_policy_advla.testing`. Nothing is mocked. The arm logs every action it
executes (`--robot.action_log`), which is what recorded datasets are checked against.

Subprocesses run with OMP_NUM_THREADS=1: on a shared 2-core machine a 2-thread torch spends most of its time
spinning (one tiny-model chunk: ~2 s with 2 threads under load, ~10 ms with 1).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ACTION_DIM, cli, raw_batch, run_cli, tiny_config
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.inference.rtc import supports_rtc_inference

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.testing.sim_robot import SimArmConfig, joint_names, render_frame

TASK = "follow the sine"
JOINTS = joint_names(4)
GAIN = SimArmConfig.gain  # the arm's default first-order lag
SIM_ARM = ["--robot.discover_packages_path=lerobot_policy_advla.testing", "--robot.type=advla_sim_arm"]
QUIET = ["--play_sounds=false"]
RECORD_FPS, RECORD_EPISODE_S = 20, 1.5  # lerobot-record: 2 episodes of <= 30 frames
ROLLOUT_FPS = 10
TINY_POLICY = [
    "--policy.chunk_size=8",
    "--policy.n_action_steps=4",
    "--policy.num_drafts=4",
    "--policy.tiny_hidden_size=64",
    "--policy.tiny_num_layers=2",
    "--policy.tiny_image_size=32",
    "--policy.expert_hidden_size=64",
    "--policy.expert_num_layers=2",
]


@pytest.fixture(scope="module", autouse=True)
def _cli_env(tmp_path_factory):
    """One torch thread per CLI, and LeRobot's home (calibration folders) inside the test's tmp dir."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OMP_NUM_THREADS", "1")
        mp.setenv("HF_LEROBOT_HOME", str(tmp_path_factory.mktemp("lerobot_home")))
        yield


def train_args(repo_id: str, root: Path, out: Path, policy: list[str]) -> list[str]:
    return [
        cli("lerobot-train"), *policy, "--policy.device=cpu", f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}", "--steps=2", "--batch_size=4", "--num_workers=0", "--save_freq=2",
        "--log_freq=1", f"--output_dir={out}", "--trackio.enable=false", "--seed=1000",
    ]


def train_losses(log: str) -> list[float]:
    return [float(m) for m in re.findall(r"step:\S+ .*? loss:([0-9.]+)", log)]


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def load_dataset(repo_id: str, root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def episode_columns(ds) -> list[dict[str, np.ndarray]]:
    """Per episode: state (T, N), action (T, N) and frame_index (T,) read from the dataset's table."""
    table = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(table["episode_index"])
    out = []
    for e in range(ds.num_episodes):
        rows = np.flatnonzero(ep == e)
        out.append({
            "rows": rows,
            "state": np.stack(table[rows]["observation.state"]),
            "action": np.stack(table[rows]["action"]),
            "frame_index": np.asarray(table[rows]["frame_index"]),
        })
    return out


def assert_arm_dynamics(state: np.ndarray, action: np.ndarray) -> None:
    """state[t+1] = state[t] + gain * (clip(action[t]) - state[t]): the frames are the arm's, in order."""
    pred = state[:-1] + GAIN * (np.clip(action[:-1], -1, 1) - state[:-1])
    np.testing.assert_allclose(state[1:], pred, atol=1e-5, err_msg="recorded states do not follow the recorded actions")


def check_sim_dataset(ds, *, fps: int, episodes: int, max_frames: int) -> list[dict[str, np.ndarray]]:
    """Keys, shapes, names, task and the arm's dynamics of a dataset recorded from `advla_sim_arm`."""
    feats = ds.meta.features
    assert ds.fps == fps and ds.num_episodes == episodes
    assert feats["observation.state"]["names"] == JOINTS and feats["action"]["names"] == JOINTS
    assert tuple(feats["observation.images.front"]["shape"]) == (48, 64, 3)
    assert tuple(feats["observation.images.wrist"]["shape"]) == (32, 32, 3)
    assert list(ds.meta.tasks.index) == [TASK]
    cols = episode_columns(ds)
    for c in cols:
        T = len(c["rows"])
        # the loops are timed: a loaded machine drops frames, it never adds any
        assert max_frames // 3 <= T <= max_frames + 1, f"episode of {T} frames, expected about {max_frames}"
        assert np.array_equal(c["frame_index"], np.arange(T))
        assert np.isfinite(c["action"]).all() and c["action"].shape == (T, 4)
        assert_arm_dynamics(c["state"], c["action"])
    # the cameras are the arm's synthetic frames of the recorded state
    item = ds[int(cols[-1]["rows"][-1])]
    state = item["observation.state"].numpy()
    for k, (cam, (h, w)) in enumerate({"front": (48, 64), "wrist": (32, 32)}.items()):
        expected = torch.from_numpy(render_frame(state, h, w, k)).permute(2, 0, 1).float() / 255
        torch.testing.assert_close(item[f"observation.images.{cam}"], expected, atol=1 / 255 + 1e-6, rtol=0)
        assert item["task"] == TASK
    return cols


# ---- record with a (simulated) teleoperator, train the tiny checkpoint on it ---------------------------------


@pytest.fixture(scope="module")
def teleop_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("record") / "sim_teleop"
    proc = run_cli([
        cli("lerobot-record"), *SIM_ARM, "--teleop.type=advla_sim_leader", "--dataset.repo_id=local/sim_teleop",
        f"--dataset.root={root}", f"--dataset.single_task={TASK}", "--dataset.num_episodes=2",
        f"--dataset.episode_time_s={RECORD_EPISODE_S}", "--dataset.reset_time_s=0", f"--dataset.fps={RECORD_FPS}",
        "--dataset.video=false", "--dataset.push_to_hub=false", "--dataset.no_stamp=true", *QUIET,
    ], cwd=root.parent)
    return {"root": root, "log": proc.stdout + proc.stderr}


@pytest.fixture(scope="module")
def checkpoint(teleop_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train_teleop") / "out"
    policy = ["--policy.type=advla", "--policy.vlm_model_name=tiny", *TINY_POLICY]
    proc = run_cli(train_args("local/sim_teleop", teleop_dataset["root"], out, policy), cwd=out.parent)
    return {"path": out / "checkpoints" / "000002" / "pretrained_model", "log": proc.stdout + proc.stderr}


@pytest.fixture(scope="module")
def session_checkpoint(tiny_checkpoint):
    """The session's lerobot-train checkpoint, in this module's `checkpoint` layout."""
    return {"path": tiny_checkpoint["ckpt"], "log": tiny_checkpoint["log"]}


@pytest.mark.slow  # heavy tier (lerobot-record, ~25 s): the fast episodic rollout below checks a recorded dataset
def test_lerobot_record_with_the_sim_teleop_records_its_trajectory(teleop_dataset):
    ds = load_dataset("local/sim_teleop", teleop_dataset["root"])
    cols = check_sim_dataset(ds, fps=RECORD_FPS, episodes=2, max_frames=int(RECORD_FPS * RECORD_EPISODE_S))
    # one leader step per recorded frame, no reset loop in between (reset_time_s=0): frame n carries call n
    actions = np.concatenate([c["action"] for c in cols])
    n, k = np.arange(len(actions))[:, None], np.arange(4)[None, :]
    np.testing.assert_allclose(actions, 0.8 * np.sin(2 * math.pi * n / 40 + 0.9 * k), atol=1e-6)


@pytest.mark.slow  # heavy tier (lerobot-record + lerobot-train, ~45 s); lerobot-train is fast in test_train_cli.py
def test_advla_trains_unchanged_on_the_lerobot_record_dataset(checkpoint):
    losses = train_losses(checkpoint["log"])
    assert len(losses) == 2 and all(math.isfinite(x) for x in losses), checkpoint["log"][-2000:]
    cfg = json.loads((checkpoint["path"] / "config.json").read_text())
    assert cfg["type"] == "advla"
    assert set(cfg["input_features"]) == {"observation.images.front", "observation.images.wrist", "observation.state"}
    assert cfg["output_features"]["action"]["shape"] == [ACTION_DIM]


# ---- lerobot-rollout ------------------------------------------------------------------------------------------


def rollout(checkpoint, tmp: Path, *extra: str) -> tuple[list[dict], str]:
    """Run lerobot-rollout on the sim arm; return the actions the arm executed and the CLI's log."""
    log = tmp / "actions.jsonl"
    proc = run_cli([
        cli("lerobot-rollout"), f"--policy.path={checkpoint['path']}", *SIM_ARM, f"--robot.action_log={log}",
        f"--fps={ROLLOUT_FPS}", f"--task={TASK}", "--device=cpu", "--return_to_initial_position=false", *QUIET,
        *extra,
    ], cwd=tmp)
    assert "Rollout finished" in proc.stderr + proc.stdout
    return (read_log(log) if log.exists() else []), proc.stdout + proc.stderr


def check_executed(actions: list[dict], *, min_count: int, max_count: int) -> np.ndarray:
    assert min_count <= len(actions) <= max_count, f"the arm executed {len(actions)} actions"
    a = np.array([e["action"] for e in actions], dtype=np.float64)
    assert a.shape[1] == ACTION_DIM and np.isfinite(a).all()
    assert np.ptp(a, axis=0).max() > 1e-3, "the policy's actions never change"
    return a


def test_rtc_rollout_guides_the_drafts(session_checkpoint, tmp_path):
    duration = 3
    actions, log = rollout(
        session_checkpoint, tmp_path, "--inference.type=rtc", "--inference.rtc.execution_horizon=4",
        "--inference.queue_threshold=4", f"--duration={duration}",
    )
    assert "RTC inference error" not in log and "Fatal error in RTC thread" not in log, log[-3000:]
    # set by ADVLAPolicy the first time a chunk is drafted with the previous chunk's leftover
    assert re.search(r"ADVLA RTC guidance active: 4 draft\(s\) guided .*execution_horizon=4", log), log[-3000:]
    check_executed(actions, min_count=duration * ROLLOUT_FPS // 3, max_count=duration * ROLLOUT_FPS + 1)


@pytest.fixture(scope="module")
def both_checkpoint(teleop_dataset, tmp_path_factory):
    """The same tiny recipe trained with `--policy.drafter=both` (flow expert + masked head)."""
    out = tmp_path_factory.mktemp("train_teleop_both") / "out"
    policy = ["--policy.type=advla", "--policy.vlm_model_name=tiny", *TINY_POLICY, "--policy.drafter=both",
              "--policy.mdm_num_bins=32", "--policy.mdm_steps=4"]
    proc = run_cli(train_args("local/sim_teleop", teleop_dataset["root"], out, policy), cwd=out.parent)
    return {"path": out / "checkpoints" / "000002" / "pretrained_model", "log": proc.stdout + proc.stderr}


@pytest.mark.slow  # heavy tier (40 s): RTC rollout of a flow checkpoint stays in the fast suite
def test_rtc_rollout_of_a_both_checkpoint_with_fused_selection(both_checkpoint, tmp_path):
    """`lerobot-rollout` (RTC engine) runs flow + masked drafts with `selection=fused` set on the command line:
    the flow drafts are guided, the masked drafts get the leftover's first inference_delay steps fixed."""
    duration = 3
    actions, log = rollout(
        both_checkpoint, tmp_path, "--inference.type=rtc", "--inference.rtc.execution_horizon=4",
        "--inference.queue_threshold=4", f"--duration={duration}", "--policy.selection=fused",
        "--policy.fusion_weight=0.5",
    )
    assert "RTC inference error" not in log and "Fatal error in RTC thread" not in log, log[-3000:]
    assert json.loads((both_checkpoint["path"] / "config.json").read_text())["drafter"] == "both"
    # ceil(4/2) flow drafts guided, floor(4/2) masked drafts with >= 1 fixed step (the delay is >= 1 after call 1)
    assert re.search(r"ADVLA RTC guidance active: 2 draft\(s\) guided towards the previous chunk's leftover; "
                     r"2 masked draft\(s\) with their first [1-4] step\(s\) fixed to it .*execution_horizon=4", log), \
        log[-3000:]
    check_executed(actions, min_count=duration * ROLLOUT_FPS // 3, max_count=duration * ROLLOUT_FPS + 1)


@pytest.fixture(scope="module")
def rollout_dataset(session_checkpoint, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rollout_rec")
    root = tmp / "rollout_test"
    actions, log = rollout(
        session_checkpoint, tmp, "--inference.type=sync", "--strategy.type=episodic",
        "--strategy.reset_to_initial_position=false", "--dataset.repo_id=local/rollout_test",
        f"--dataset.root={root}", f"--dataset.single_task={TASK}", "--dataset.num_episodes=2",
        "--dataset.episode_time_s=1.5", "--dataset.reset_time_s=0", f"--dataset.fps={ROLLOUT_FPS}",
        "--dataset.video=false", "--dataset.push_to_hub=false", "--dataset.no_stamp=true",
    )
    return {"root": root, "actions": actions, "log": log, "tmp": tmp}


@pytest.mark.slow  # heavy tier (~22 s): lerobot-rollout is fast above (RTC); the sync engine's policy call is
# lerobot-eval's (select_action), fast in test_eval_cli.py
def test_episodic_rollout_records_the_policy_actions(rollout_dataset):
    """The sync engine driving the arm (the episodic strategy runs it) and the dataset it records."""
    assert "SyncInferenceEngine initialized" in rollout_dataset["log"]
    ds = load_dataset("local/rollout_test", rollout_dataset["root"])
    cols = check_sim_dataset(ds, fps=ROLLOUT_FPS, episodes=2, max_frames=int(ROLLOUT_FPS * 1.5))
    # no teleop and no return-to-start moves: the arm executed exactly the recorded (policy) actions, in order
    executed = np.array([e["action"] for e in rollout_dataset["actions"]], dtype=np.float32)
    recorded = np.concatenate([c["action"] for c in cols])
    assert executed.shape == recorded.shape, (executed.shape, recorded.shape)
    np.testing.assert_allclose(executed, np.clip(recorded, -1, 1), atol=1e-6)
    check_executed(rollout_dataset["actions"], min_count=len(recorded), max_count=len(recorded))


@pytest.mark.slow  # heavy tier (~20 s): a lerobot-train fine-tune from a checkpoint is fast in test_train_cli.py
def test_advla_fine_tunes_on_its_own_rollout_dataset(rollout_dataset, session_checkpoint):
    out = rollout_dataset["tmp"] / "finetune"
    proc = run_cli(train_args("local/rollout_test", rollout_dataset["root"], out,
                              [f"--policy.path={session_checkpoint['path']}"]), cwd=rollout_dataset["tmp"])
    losses = train_losses(proc.stdout + proc.stderr)
    assert len(losses) == 2 and all(math.isfinite(x) for x in losses)
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()


# ---- RTC guidance of the drafts, in process -------------------------------------------------------------------

DELAY, HORIZON = 3, 6  # inference_delay, rtc execution_horizon (chunk_size is 8)


@pytest.fixture(scope="module")
def rtc_policy():
    """A tiny policy wired for RTC exactly as `lerobot-rollout --inference.type=rtc` does (rollout/context.py)."""
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    assert supports_rtc_inference(policy)  # LeRobot's own gate for the RTC engine
    policy.config.rtc_config = RTCConfig(execution_horizon=HORIZON)
    policy.init_rtc_processor()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(1, cfg.chunk_size, seed=1))
    inputs = policy.prepare_inputs(batch)
    H, M = cfg.chunk_size, cfg.num_drafts
    noise = torch.randn(1, M, H, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    # what the engine hands over: (execution_horizon, A) normalized actions left from the previous chunk
    steps = torch.arange(HORIZON, dtype=torch.float32)[:, None]
    prev = 0.6 * torch.sin(0.5 * steps + torch.arange(ACTION_DIM)[None])  # (6, A)
    return policy, batch, inputs, noise, prev


def _prefix_error(drafts: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
    """Mean |draft - leftover| over the first DELAY steps, per draft: (B, M, H, A) -> (M,)."""
    return (drafts[:, :, :DELAY] - prev[:DELAY]).abs().mean(dim=(0, 2, 3))


@torch.no_grad()
def test_rtc_guided_drafts_honour_the_prefix_and_are_verified(rtc_policy):
    policy, batch, inputs, noise, prev = rtc_policy
    model = policy.model
    free = model.sample_actions(*inputs, noise=noise)
    guided = model.sample_actions(*inputs, noise=noise, inference_delay=DELAY, prev_chunk_left_over=prev)
    err_free, err_guided = _prefix_error(free.drafts, prev), _prefix_error(guided.drafts, prev)
    # every draft (not just the first) is pulled onto the leftover, far closer than without guidance
    assert (err_guided < 0.05).all() and (err_guided < 0.1 * err_free).all(), (err_guided, err_free)
    # past the execution horizon the drafts stay diverse: verification has a real choice to make
    assert guided.drafts[0, :, HORIZON:].std(dim=0).mean() > 0.05
    # the scores are those of the guided drafts, and the executed chunk is the best-scored guided draft
    torch.testing.assert_close(guided.scores, model.verify(model.prefill(*inputs), guided.drafts), atol=1e-5, rtol=0)
    assert torch.equal(guided.chosen, guided.scores.argmax(-1))
    assert torch.equal(guided.actions, guided.drafts[0, guided.chosen])
    # the policy entry point the RTC engine calls returns that same chunk
    out = policy.predict_action_chunk(batch, noise=noise, inference_delay=DELAY, prev_chunk_left_over=prev)
    assert torch.equal(out, guided.actions) and policy.last_diagnostics["rtc_guided"] is True


@torch.no_grad()
def test_rtc_leftover_shapes_and_switches(rtc_policy):
    policy, batch, inputs, noise, prev = rtc_policy
    model = policy.model
    prefix = model.prefill(*inputs)
    H = policy.config.chunk_size

    def draft(leftover, **kw):
        return model.draft(prefix, noise.shape[1], noise=noise, inference_delay=DELAY, prev_chunk_left_over=leftover, **kw)

    reference = draft(prev)
    assert torch.equal(draft(prev[None]), reference)  # (T, A) as the engine passes it == (B, T, A)
    # a leftover longer than the chunk (LeRobot's default execution_horizon=10 > chunk_size=8) is cut to H
    longer = torch.cat([prev, torch.zeros(10 - HORIZON, ACTION_DIM)])
    assert torch.isfinite(draft(longer, execution_horizon=10)).all()
    assert _prefix_error(draft(longer[:H]), prev).max() < 0.05
    with pytest.raises(ValueError, match=r"prev_chunk_left_over` must be \(T, 4\)"):
        draft(torch.zeros(HORIZON, ACTION_DIM + 1))
    # rtc_config.enabled=False: the leftover is ignored, the drafts are the unguided ones, bit for bit
    unguided = model.draft(prefix, noise.shape[1], noise=noise)
    policy.config.rtc_config = RTCConfig(execution_horizon=HORIZON, enabled=False)
    policy.init_rtc_processor()
    try:
        assert torch.equal(draft(prev), unguided)
        policy.predict_action_chunk(batch, noise=noise, inference_delay=DELAY, prev_chunk_left_over=prev)
        assert policy.last_diagnostics["rtc_guided"] is False
    finally:
        policy.config.rtc_config = RTCConfig(execution_horizon=HORIZON)
        policy.init_rtc_processor()
