"""End-to-end tests of the raw xArm path: recorder -> advla_xarm_raw -> pipeline -> LeRobotDataset.

The synthetic episodes are what an xArm7 + DaHuan AG-95 logger produces: get_position in mm/degrees at a
jittered ~50 Hz whose roll crosses +-180 deg (reported wrapped, as the controller does), get_servo_angle
in degrees, the DaHuan position register 0..1000 at ~30 Hz, two ~10 Hz cameras (one stored BGR) with a
dropped frame (so one 10 fps grid step must reuse the previous frame), and in one episode the commanded pose targets.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lerobot_policy_advla.xarm.pipeline import ConversionConfig, ConversionError, convert, load_sidecar
from lerobot_policy_advla.xarm.readers.xarm_raw import STREAMS_FILE, XArmRawSource
from lerobot_policy_advla.xarm.recorder import XArmRecorder

FPS = 10
DURATION = 3.0
T_START = 1000.0  # monotonic clocks do not start at 0
POS_ATOL = 1e-6  # m; float32 storage of ~0.3 m values
ANG_ATOL = 1e-6  # rad
GRIP_ATOL = 1e-6
IMAGE_SHAPE = (24, 32)
DROPPED_FRAME = 17  # camera frame index never written


def true_pose_mm_deg(t: np.ndarray) -> np.ndarray:
    """Ground truth, continuous: roll runs from 175 deg through 180 deg to ~205 deg."""
    s = t - T_START
    return np.stack(
        [
            300 + 50 * np.sin(0.8 * s),
            -40 + 20 * s,
            250 + 30 * np.cos(s),
            175 + 10 * s,
            5 * np.sin(s),
            30 + 20 * s,
        ],
        axis=-1,
    )


def true_gripper(t: np.ndarray) -> np.ndarray:
    return 1000 * (0.5 + 0.5 * np.cos(1.5 * (t - T_START)))


def wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180) % 360 - 180


def jittered(rate: float, rng: np.random.Generator, jitter: float) -> np.ndarray:
    n = int(DURATION * rate) + 1
    return T_START + np.arange(n) / rate + rng.uniform(-jitter, jitter, n)


def frame_image(index: int) -> np.ndarray:
    """RGB frame whose colour encodes its index (survives video compression)."""
    image = np.zeros((*IMAGE_SHAPE, 3), dtype=np.uint8)
    image[..., 0] = (index * 9) % 250
    image[..., 1] = 200
    image[..., 2] = 40
    return image


def record_episode(rec: XArmRecorder, seed: int, commanded: bool, task: str = "pick up the red cube") -> dict:
    rng = np.random.default_rng(seed)
    rec.start_episode(task)
    pose_t, grip_t, cam_t = jittered(50, rng, 0.004), jittered(30, rng, 0.005), jittered(10, rng, 0.004)
    events = [(t, "pose") for t in pose_t] + [(t, "grip") for t in grip_t]
    events += [(t, "cam") for i, t in enumerate(cam_t) if i != DROPPED_FRAME]
    cmd_t = jittered(20, rng, 0.003) if commanded else np.array([])
    events += [(t, "cmd") for t in cmd_t]
    cam_index = iter([i for i in range(len(cam_t)) if i != DROPPED_FRAME])
    for t, kind in sorted(events):
        if kind == "pose":
            pose = true_pose_mm_deg(np.array([t]))[0]
            pose[3:] = wrap_deg(pose[3:])  # the controller reports +-180 wrapped
            rec.log_pose(pose, t=t)
            rec.log_joints(np.array([10, -20, 5, 40, 0, 60, 15]) + (t - T_START), t=t + 1e-4)
        elif kind == "grip":
            rec.log_gripper(true_gripper(np.array([t]))[0], t=t)
        elif kind == "cmd":
            target = true_pose_mm_deg(np.array([t + 0.05]))[0]
            target[3:] = wrap_deg(target[3:])
            rec.log_pose_command(target, t=t)
        else:
            i = next(cam_index)
            rec.log_frame("front", frame_image(i), t=t)
            rec.log_frame("wrist", frame_image(i)[..., ::-1], t=t)  # an OpenCV camera: BGR
    folder = rec.end_episode(success=True)
    return {"folder": folder, "pose_t": pose_t, "grip_t": grip_t, "cam_t": np.delete(cam_t, DROPPED_FRAME), "cmd_t": cmd_t}


def make_recording(root: Path, n_episodes: int = 2) -> list[dict]:
    rec = XArmRecorder(
        root,
        robot="xarm7",
        is_radian=False,
        gripper={"model": "dh_permille", "name": "DH AG-95"},
        cameras={"front": "rgb", "wrist": "bgr"},
        tcp_offset=[0, 0, 172, 0, 0, 0],
    )
    return [record_episode(rec, seed=i, commanded=(i == 1)) for i in range(n_episodes)]


def expected_episode(info: dict) -> dict[str, np.ndarray]:
    """What the converter must produce, from the definitions in its docstring (hold resampling)."""
    joints_t = info["pose_t"] + 1e-4
    t0 = max(info["pose_t"][0], info["grip_t"][0], info["cam_t"][0], joints_t[0])
    t_end = min(info["pose_t"][-1], info["grip_t"][-1], info["cam_t"][-1], joints_t[-1])
    grid = t0 + np.arange(int(math.floor((t_end - t0) * FPS + 1e-6)) + 1) / FPS

    def held(t):
        return info_t[np.searchsorted(t, grid + 1e-6, side="right") - 1]

    info_t = info["pose_t"]
    pose = true_pose_mm_deg(held(info["pose_t"]))
    info_t = info["grip_t"]
    grip = true_gripper(held(info["grip_t"])) / 1000
    state = np.concatenate([pose[:, :3] / 1000, np.deg2rad(pose[:, 3:]), grip[:, None]], axis=1)
    if len(info["cmd_t"]):
        info_t = info["pose_t"]
        cutoff = held(info["pose_t"])[1:]  # the pose sample the next state holds
        idx = np.searchsorted(info["cmd_t"], cutoff - 1e-6, side="left") - 1
        target = true_pose_mm_deg(info["cmd_t"][idx] + 0.05)
        action_pose = np.concatenate([target[:, :3] / 1000, np.deg2rad(target[:, 3:])], axis=1)
    else:
        action_pose = state[1:, :6]
    action = np.concatenate([action_pose, state[1:, 6:]], axis=1)
    cam_index = np.searchsorted(info["cam_t"], grid[:-1] + 1e-6, side="right") - 1
    source_frame = np.array([i if i < DROPPED_FRAME else i + 1 for i in cam_index])
    return {"state": state[:-1], "action": action, "frame": source_frame, "grid": grid[:-1]}


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    base = tmp_path_factory.mktemp("xarm")
    infos = make_recording(base / "raw")
    plan, root = convert(XArmRawSource(base / "raw"), ConversionConfig(fps=FPS), "local/xarm_synthetic", base / "ds")
    return {"infos": infos, "plan": plan, "root": root, "base": base}


def test_recorder_writes_the_documented_format(converted):
    folder = converted["infos"][0]["folder"]
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["format"] == "advla_xarm_raw" and meta["units"] == {"position": "mm", "angle": "deg"}
    assert meta["gripper"]["model"] == "dh_permille" and meta["cameras"]["wrist"]["color_order"] == "bgr"
    with np.load(folder / STREAMS_FILE) as npz:
        assert {"pose_t", "pose", "pose_code", "gripper_t", "gripper", "joints", "camera_front_t"} <= set(npz.files)
        assert npz["pose"].shape[1] == 6 and npz["joints"].shape[1] == 7
    assert len(list((folder / "cameras" / "front").glob("*.png"))) == len(converted["infos"][0]["cam_t"])
    assert not list(folder.parent.glob("*.partial"))


def test_converted_dataset_matches_ground_truth(converted):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/xarm_synthetic", root=converted["root"], video_backend="pyav")
    table = ds.hf_dataset.with_format("numpy")
    assert ds.meta.robot_type == "xarm7_dh_ag95" and ds.fps == FPS
    assert ds.meta.features["observation.state"]["names"] == ["ee.x", "ee.y", "ee.z", "ee.roll", "ee.pitch", "ee.yaw", "gripper"]
    assert ds.meta.features["observation.images.front"]["dtype"] == "video"
    for ep, info in enumerate(converted["infos"]):
        expected = expected_episode(info)
        rows = np.flatnonzero(np.asarray(table["episode_index"]) == ep)
        state = np.stack(table[rows]["observation.state"])
        action = np.stack(table[rows]["action"])
        assert len(rows) == len(expected["state"])
        np.testing.assert_allclose(state[:, :3], expected["state"][:, :3], atol=POS_ATOL, rtol=0)
        np.testing.assert_allclose(state[:, 3:6], expected["state"][:, 3:6], atol=ANG_ATOL, rtol=0)
        np.testing.assert_allclose(state[:, 6], expected["state"][:, 6], atol=GRIP_ATOL, rtol=0)
        np.testing.assert_allclose(action, expected["action"], atol=ANG_ATOL, rtol=0)
        # roll crossed +-pi in the raw data (it is reported wrapped) and is continuous here
        assert state[:, 3].max() > math.pi > state[:, 3].min()
        assert np.abs(np.diff(state[:, 3])).max() < 0.1
        # uniform timestamps
        np.testing.assert_allclose(np.asarray(table[rows]["timestamp"]), np.arange(len(rows)) / FPS, atol=1e-6)
        joints = np.stack(table[rows]["observation.state.joints"])
        assert joints.shape[1] == 7 and np.abs(joints).max() < 2.0  # degrees -> rad
        raw_grip = np.asarray(table[rows]["observation.state.gripper_raw"]).reshape(-1)
        np.testing.assert_allclose(raw_grip / 1000, state[:, 6], atol=1e-5)
    commanded = converted["plan"].episodes[1].report["action_source"]
    assert commanded.startswith("commanded") and converted["plan"].episodes[0].report["action_source"] == "next_state"


def test_frames_hold_the_latest_frame_and_are_rgb(converted):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/xarm_synthetic", root=converted["root"], video_backend="pyav")
    expected = expected_episode(converted["infos"][0])
    held = np.flatnonzero(np.diff(expected["frame"]) == 0)
    assert len(held) >= 1 and DROPPED_FRAME - 1 in expected["frame"][held]  # the drop forced a repeat
    assert converted["plan"].episodes[0].report["held_camera_frames"]["front"] == len(held)
    for k in sorted({0, len(expected["frame"]) - 1, *held, *(held + 1)}):
        item = ds[int(k)]
        for cam in ("front", "wrist"):
            image = (item[f"observation.images.{cam}"].numpy() * 255).round()
            truth = frame_image(int(expected["frame"][k])).transpose(2, 0, 1)
            assert np.abs(image.mean(axis=(1, 2)) - truth.mean(axis=(1, 2))).max() < 8, (cam, k)


def test_sidecar_records_units_offsets_and_gripper(converted):
    side = load_sidecar(converted["root"])
    assert side["units"]["position"] == "mm" and side["units"]["angle"] == "deg"
    assert side["units"]["position_declared"] == "mm"
    assert side["tcp_offset"] == [0, 0, 172, 0, 0, 0]
    assert side["gripper"]["model"] == "dh_permille" and side["gripper"]["open_value"] == 1000
    assert side["source"]["kind"] == "xarm_raw" and len(side["episodes"]) == 2
    assert "front" in converted["plan"].summary()


def test_auto_units_are_detected_recorded_and_warned(tmp_path, caplog):
    make_recording(tmp_path / "raw", n_episodes=1)
    meta_path = next((tmp_path / "raw").glob("episode_*/meta.json"))
    meta = json.loads(meta_path.read_text())
    meta["units"] = {"position": "auto", "angle": "auto"}
    meta_path.write_text(json.dumps(meta))
    with caplog.at_level("WARNING"):
        plan, _ = convert(XArmRawSource(tmp_path / "raw"), ConversionConfig(fps=FPS), "local/x", tmp_path / "ds", dry_run=True)
    assert plan.episodes[0].units["position"] == "mm" and plan.episodes[0].units["angle"] == "deg"
    assert any("auto-detected as mm" in r.message for r in caplog.records)
    assert any("auto-detected as deg" in w for w in plan.warnings)
    assert not (tmp_path / "ds").exists()  # dry run writes nothing


def _break(folder: Path, how: str) -> None:
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    if how in ("missing_stream", "nan"):
        with np.load(folder / STREAMS_FILE) as npz:
            arrays = {k: npz[k] for k in npz.files}
        if how == "missing_stream":
            del arrays["gripper"], arrays["gripper_t"], arrays["gripper_code"]
        else:
            arrays["pose"][12, 3] = np.nan
        np.savez(folder / STREAMS_FILE, **arrays)
    elif how == "unknown_units":
        meta["units"] = {"position": "inch", "angle": "deg"}
    elif how == "empty_task":
        meta["task"] = "   "
    elif how == "missing_camera":
        meta["cameras"]["side"] = {"color_order": "rgb"}
    meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("how", "message"),
    [
        ("missing_stream", "missing stream 'gripper'"),
        ("nan", "non-finite values"),
        ("unknown_units", "Unknown position unit 'inch'"),
        ("empty_task", "empty task"),
        ("missing_camera", "missing camera stream 'side'"),
    ],
)
def test_bad_input_fails_clearly_and_writes_nothing(converted, tmp_path, how, message):
    raw = tmp_path / "raw"
    raw.mkdir()
    import shutil

    for info in converted["infos"]:
        shutil.copytree(info["folder"], raw / info["folder"].name)
    _break(raw / converted["infos"][1]["folder"].name, how)  # the second episode: the first one is fine
    with pytest.raises(ConversionError, match=message) as err:
        convert(XArmRawSource(raw), ConversionConfig(fps=FPS), "local/bad", tmp_path / "out" / "ds")
    assert "episode_000001" in str(err.value)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_failure_while_writing_leaves_no_half_written_dataset(converted, tmp_path):
    import shutil

    raw = tmp_path / "raw"
    shutil.copytree(converted["infos"][1]["folder"], raw / "episode_000000")
    frames = sorted((raw / "episode_000000" / "cameras" / "front").glob("*.png"))
    for frame in frames[1:]:
        frame.write_bytes(b"not a png")  # planning only opens the first frame; writing fails later
    out = tmp_path / "out"
    with pytest.raises(Exception, match="cannot identify image file"):
        convert(XArmRawSource(raw), ConversionConfig(fps=FPS), "local/bad", out / "ds")
    assert not out.exists() or list(out.iterdir()) == []


def test_cli_dry_run_then_write_with_chunk_relative_stats(converted, tmp_path, capsys):
    from scipy.spatial.transform import Rotation

    from lerobot_policy_advla.xarm.cli import main
    from lerobot_policy_advla.xarm.stats import write_action_stats

    raw = str(converted["infos"][0]["folder"].parent)
    args = ["--source", "xarm_raw", "--input", raw, "--repo-id", "local/cli", "--root", str(tmp_path / "ds"), "--fps", str(FPS), "--no-progress"]
    assert main([*args, "--dry-run"]) == 0
    assert "dry run: nothing written" in capsys.readouterr().out and not (tmp_path / "ds").exists()

    chunk = 4
    assert main([*args, "--action-stats", "chunk_relative", "--chunk-size", str(chunk)]) == 0
    root = tmp_path / "ds"
    stats = json.loads((root / "meta" / "stats.json").read_text())["action"]
    # Independent check with scipy: deltas of action[t + h] against state[t], truncated at episode ends.
    import pandas as pd

    data = pd.concat(pd.read_parquet(f) for f in sorted((root / "data").glob("*/*.parquet")))
    deltas = []
    for _, ep in data.groupby("episode_index"):
        a, s = np.stack(ep["action"].to_numpy()).astype(np.float64), np.stack(ep["observation.state"].to_numpy()).astype(np.float64)
        for h in range(chunk):
            rot = (Rotation.from_euler("xyz", s[: len(a) - h, 3:6]).inv() * Rotation.from_euler("xyz", a[h:, 3:6])).as_rotvec()
            deltas.append(np.concatenate([a[h:, :3] - s[: len(a) - h, :3], rot, a[h:, 6:]], axis=1))
    deltas = np.concatenate(deltas)
    np.testing.assert_allclose(stats["mean"], deltas.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["max"], deltas.max(axis=0), atol=1e-6)
    assert int(np.asarray(stats["count"]).reshape(-1)[0]) == len(deltas)
    assert load_sidecar(root)["action_stats"] == {"frame": "chunk_relative", "chunk_size": chunk, "position_frame": "base"}

    absolute = write_action_stats(root, "absolute")
    assert np.asarray(absolute["max"])[0] == pytest.approx(data["action"].apply(lambda v: v[0]).max(), abs=1e-6)


def test_cli_reports_bad_input_with_exit_status_2(tmp_path, capsys):
    from lerobot_policy_advla.xarm.cli import main

    code = main(["--source", "xarm_raw", "--input", str(tmp_path / "nope"), "--repo-id", "local/x", "--fps", "10"])
    assert code == 2 and "does not exist" in capsys.readouterr().err
    assert main(["--source", "xarm_raw", "--repo-id", "local/x"]) == 2
    assert "--input --fps" in capsys.readouterr().err


def _advla_registered() -> bool:
    import importlib.util

    return importlib.util.find_spec("lerobot_policy_advla.configuration_advla") is not None


def _chunk_relative_wired() -> bool:
    """Whether processor_advla inserts the steps of lerobot_policy_advla.relative_actions yet."""
    import importlib.util

    spec = importlib.util.find_spec("lerobot_policy_advla.processor_advla")
    return spec is not None and "make_relative_action_steps" in Path(spec.origin).read_text()


RECIPE = Path(__file__).resolve().parents[1] / "configs" / "xarm_advla.json"
TINY_POLICY = [  # the recipe's policy, shrunk to the offline tiny backbone
    "--policy.vlm_model_name=tiny",
    "--policy.load_vlm_weights=false",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
    "--policy.dtype=float32",
    "--policy.chunk_size=4",
    "--policy.n_action_steps=4",
    "--policy.num_drafts=2",
    "--policy.tiny_hidden_size=32",
    "--policy.tiny_num_layers=1",
    "--policy.tiny_num_heads=2",
    "--policy.tiny_vision_hidden_size=32",
    "--policy.tiny_vision_layers=1",
    "--policy.tiny_image_size=32",
    "--policy.expert_hidden_size=32",
    "--policy.expert_num_layers=1",
    "--policy.expert_num_heads=2",
]


@pytest.mark.slow
@pytest.mark.skipif(not _advla_registered(), reason="the core ADVLA policy (configuration_advla) is not in the package yet")
def test_converted_dataset_trains_advla_with_lerobot_train(converted, tmp_path):
    """A few `lerobot-train` steps of the configs/xarm_advla.json recipe on the converted synthetic dataset
    (with chunk-relative actions once processor_advla inserts the relative_actions steps)."""
    import re
    import shutil
    import subprocess
    import sys

    from lerobot_policy_advla.xarm.stats import write_action_stats

    frame = "chunk_relative" if _chunk_relative_wired() else "absolute"
    root = tmp_path / "ds"
    shutil.copytree(converted["root"], root)
    if frame == "chunk_relative":
        write_action_stats(root, "chunk_relative", chunk_size=4)
    out = tmp_path / "train"
    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        f"--config_path={RECIPE}",
        "--dataset.repo_id=local/xarm_synthetic",
        f"--dataset.root={root}",
        "--dataset.video_backend=pyav",
        *TINY_POLICY,
        f"--policy.action_frame={frame}",
        "--steps=3",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=3",
        "--log_freq=1",
        "--trackio.enable=false",
        f"--output_dir={out}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    losses = [float(v) for v in re.findall(r" loss:([-\d.e+]+|nan|inf)", log)]
    assert len(losses) == 3 and np.isfinite(losses).all(), log[-2000:]
    pretrained = out / "checkpoints" / "000003" / "pretrained_model"
    assert (pretrained / "model.safetensors").is_file()
    if frame == "chunk_relative":
        pre = json.loads((pretrained / "policy_preprocessor.json").read_text())
        steps = {s.get("registry_name"): s.get("config", {}) for s in pre["steps"]}
        assert steps["advla_chunk_relative_actions"]["enabled"] is True


def test_recorder_poll_arm_keeps_sdk_codes_and_the_converter_drops_invalid_samples(tmp_path):
    from lerobot_policy_advla.xarm.readers.xarm_raw import read_episode

    class FakeArm:  # the two XArmAPI calls poll_arm uses
        calls = 0

        def get_position(self, is_radian=False):
            self.calls += 1
            return (9 if self.calls == 3 else 0), [300.0 + self.calls, 0.0, 200.0, 180.0, 0.0, 0.0]

        def get_servo_angle(self, is_radian=False):
            return 0, [0.0] * 7

    ticks = iter(np.arange(0, 100, 0.01))
    rec = XArmRecorder(tmp_path, robot="xarm6", gripper={"model": "dh_permille"}, clock=lambda: float(next(ticks)))
    rec.start_episode("wave")
    arm = FakeArm()
    for _ in range(5):
        rec.poll_arm(arm, read_gripper=lambda: (0, 500.0))
    folder = rec.end_episode()
    with np.load(folder / STREAMS_FILE) as npz:
        np.testing.assert_array_equal(npz["pose_code"], [0, 0, 9, 0, 0])
    raw = read_episode(folder)
    assert raw.pose.valid.tolist() == [True, True, False, True, True]
    assert raw.robot_type == "xarm6" and raw.units.angle == "deg"


def test_linear_resampling_interpolates_state(converted):
    info = converted["infos"][0]
    the_plan, _ = convert(XArmRawSource(info["folder"]), ConversionConfig(fps=FPS, resample="linear"), "local/x", "unused", dry_run=True)
    (ep,) = the_plan.episodes
    grid = expected_episode(info)["grid"]
    truth = true_pose_mm_deg(grid)
    np.testing.assert_allclose(ep.state[:, :3], truth[:, :3] / 1000, atol=2e-5)  # lerp error of a 50 Hz sine
    np.testing.assert_allclose(ep.state[:, 3:6], np.deg2rad(truth[:, 3:]), atol=2e-4)  # slerp, branch kept
