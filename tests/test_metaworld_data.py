"""Recording scripted MetaWorld demos: dataset layout, frames identical to lerobot-eval's, cleanup on failure.

Records 2 short handle-press-v3 episodes once per module. With metaworld 3.0.0 its expert needs 24, 36 and 20 steps
on seeds 22, 23, 24, so `max_steps=30` from seed 22 skips seed 23 and keeps two short episodes (48 frames).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gc  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

pytest.importorskip("metaworld")

from lerobot_policy_advla.demo import metaworld_data as md  # noqa: E402

TASK = "handle-press-v3"
IMAGE_SIZE = 128


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw") / "ds"
    summary = md.record_metaworld_dataset(
        TASK,
        root,
        n_episodes=2,
        seed_start=22,
        max_steps=30,
        image_size=IMAGE_SIZE,
        frames_after_success=2,
        progress=False,
        use_videos=False,  # PNG images: the exact-pixel path (the video default is tested below)
    )
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return summary, LeRobotDataset(summary.repo_id, root=root)


def test_summary(recorded):
    summary, _ = recorded
    assert summary.episodes == 2 and summary.successes == 2
    assert summary.attempts == len(summary.seeds) + len(summary.failed_seeds)
    assert summary.failed_seeds == [23] and summary.seeds == [22, 24]
    assert summary.steps_to_success == [24, 20]
    assert summary.episode_lengths == [n + 2 for n in summary.steps_to_success]
    assert summary.frames == sum(summary.episode_lengths)
    assert summary.wall_s > summary.render_s > 0
    on_disk = json.loads((Path(summary.root) / md.SUMMARY_FILE).read_text())
    assert on_disk["seeds"] == summary.seeds and on_disk["task"] == TASK


def test_dataset_layout(recorded):
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

    summary, ds = recorded
    assert ds.fps == 80
    assert ds.num_episodes == 2 and ds.num_frames == summary.frames
    assert list(ds.meta.episodes["length"]) == summary.episode_lengths
    assert ds.features[md.IMAGE_KEY]["dtype"] == "image"
    assert tuple(ds.features[md.IMAGE_KEY]["shape"]) == (IMAGE_SIZE, IMAGE_SIZE, 3)
    item = ds[0]
    assert item[md.IMAGE_KEY].shape == (3, IMAGE_SIZE, IMAGE_SIZE) and item[md.IMAGE_KEY].dtype == torch.float32
    assert item[md.STATE_KEY].shape == (4,) and item[md.STATE_KEY].dtype == torch.float32
    assert item[md.ACTION_KEY].shape == (4,) and item[md.ACTION_KEY].dtype == torch.float32
    assert item["task"] == TASK_DESCRIPTIONS[TASK] == "Press a handle down"
    actions = torch.stack([ds[i][md.ACTION_KEY] for i in range(summary.episode_lengths[0])])
    assert actions.abs().max() <= 1.0


def test_frames_and_state_match_lerobot_eval(recorded):
    """Stored frames == make_env + prepare_canonical_observation + resize_image for the same seed and actions."""
    summary, ds = recorded
    # episode 0: first 3 frames, driven by the stored actions
    assert md.frame_match_error(ds, 0, n_frames=3) <= 0.5 + 1e-3
    # episode 1 was recorded after episode 0 on the same env: seeding must make its reset independent of history
    second = summary.episode_lengths[0]
    expected = md.eval_env_observations(TASK, summary.seeds[1], np.zeros((0, 4)), IMAGE_SIZE)
    assert (ds[second][md.IMAGE_KEY] - expected[md.IMAGE_KEY][0]).abs().max() * 255 <= 0.5 + 1e-3
    assert torch.equal(ds[second][md.STATE_KEY], expected[md.STATE_KEY][0])


def test_root_must_not_exist(tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError):
        md.record_metaworld_dataset(TASK, tmp_path, n_episodes=1, progress=False)
    assert (tmp_path / "keep.txt").exists()


def test_failure_mid_episode_removes_dataset(tmp_path, monkeypatch):
    calls = []
    real = md.policy_image

    def flaky(pixels, image_size):
        calls.append(1)
        if len(calls) > 2:
            raise OSError("disk full")
        return real(pixels, image_size)

    monkeypatch.setattr(md, "policy_image", flaky)
    root = tmp_path / "ds"
    with pytest.raises(OSError, match="disk full"):
        md.record_metaworld_dataset(TASK, root, n_episodes=1, progress=False)
    gc.collect()  # the dataset writer's __del__ must not recreate the directory
    assert not root.exists()


def test_no_successful_seed_raises_and_cleans(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="succeeded on only 0 of 20 seeds"):
        md.record_metaworld_dataset(TASK, root, n_episodes=1, max_steps=2, progress=False)
    assert not root.exists()


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="v3 tasks"):
        md.record_metaworld_dataset("push-v2", tmp_path / "a", n_episodes=1, progress=False)
    with pytest.raises(ValueError, match="max_steps"):
        md.record_metaworld_dataset(TASK, tmp_path / "b", n_episodes=1, max_steps=501, progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_resize_image_is_the_interpolate_call():
    x = torch.rand(3, 480, 480)
    want = torch.nn.functional.interpolate(
        x[None], size=(128, 128), mode="bilinear", antialias=True, align_corners=False
    )[0]
    assert torch.equal(md.resize_image(x, 128), want)
    assert torch.equal(md.resize_image(x[None], 128)[0], want)
    assert md.resize_image(x, 480) is x


def test_multitask_recording_keeps_each_task_contiguous_with_its_own_instruction(tmp_path):
    """Two tasks into one dataset: task i holds episodes i*n .. (i+1)*n - 1, every frame labelled with its task."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

    tasks = [TASK, "coffee-button-v3"]
    summaries = md.record_metaworld_multitask(tasks, tmp_path / "mt", n_episodes=1, seed_start=22, max_steps=60,
                                              image_size=32, frames_after_success=0, progress=False)
    assert [s.task for s in summaries] == tasks and all(s.episodes == 1 for s in summaries)
    ds = LeRobotDataset(summaries[0].repo_id, root=tmp_path / "mt")
    assert ds.meta.total_episodes == 2 and ds.num_frames == sum(s.frames for s in summaries)
    first, last = ds[0], ds[len(ds) - 1]
    assert int(first["episode_index"]) == 0 and first["task"] == TASK_DESCRIPTIONS[TASK]
    assert int(last["episode_index"]) == 1 and last["task"] == TASK_DESCRIPTIONS["coffee-button-v3"]
    on_disk = json.loads((tmp_path / "mt" / md.SUMMARY_FILE).read_text())
    assert [t["task"] for t in on_disk["tasks"]] == tasks
    with pytest.raises(ValueError, match="distinct"):
        md.record_metaworld_multitask([TASK, TASK], tmp_path / "dup", n_episodes=1, progress=False)
    assert not (tmp_path / "dup").exists()


def test_default_recording_is_video_close_to_the_eval_frames(tmp_path):
    """The default (LeRobot's): cameras as MP4 video, with stats lerobot-train needs; lossy, ~3/255 on average."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary = md.record_metaworld_dataset(TASK, tmp_path / "vid", n_episodes=1, seed_start=22, max_steps=30,
                                          image_size=IMAGE_SIZE, frames_after_success=2, progress=False)
    ds = LeRobotDataset(summary.repo_id, root=tmp_path / "vid", video_backend="pyav")
    assert ds.features[md.IMAGE_KEY]["dtype"] == "video" and ds.meta.video_keys == [md.IMAGE_KEY]
    assert md.IMAGE_KEY in ds.meta.stats
    assert ds[0][md.IMAGE_KEY].shape == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert 0.5 < md.frame_match_error(ds, 0, n_frames=3, reduce="mean") <= 6.0  # measured ~3; a wrong frame: tens


def test_video_convert_keeps_what_lerobot_train_needs(recorded, tmp_path):
    """LeRobot's convert_image_to_video drops the camera stats (lerobot-train then raises KeyError); ours restores
    them and the recording summary; the numbers are the same, the frames close."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_advla.video_convert import convert_to_video

    summary, image_ds = recorded
    out = convert_to_video(Path(summary.root), tmp_path / "video")
    ds = LeRobotDataset("local/dataset", root=out, video_backend="pyav")
    assert ds.features[md.IMAGE_KEY]["dtype"] == "video" and ds.num_frames == image_ds.num_frames
    for stat in ("mean", "std", "min", "max"):
        assert np.array_equal(ds.meta.stats[md.IMAGE_KEY][stat], image_ds.meta.stats[md.IMAGE_KEY][stat])
    assert json.loads((out / md.SUMMARY_FILE).read_text()) == json.loads((Path(summary.root) / md.SUMMARY_FILE).read_text())
    for i in (0, len(ds) - 1):
        assert torch.equal(ds[i][md.ACTION_KEY], image_ds[i][md.ACTION_KEY])
        assert (ds[i][md.IMAGE_KEY] - image_ds[i][md.IMAGE_KEY]).abs().mean() * 255 <= 6.0
    with pytest.raises(FileExistsError):
        convert_to_video(Path(summary.root), out)


_RECORD_SCRIPT = """
import contextlib, os, sys
os.environ["MUJOCO_GL"] = "egl"
from lerobot_policy_advla.demo import metaworld_data as md
if sys.argv[2] == "unquieted":  # the bug: recording without the quiet block
    md.quiet_video_encoding = contextlib.nullcontext
md.record_metaworld_dataset("handle-press-v3", sys.argv[1], n_episodes=2, seed_start=22, max_steps=30,
                            image_size=32, frames_after_success=2, progress=False)
print("recorded", flush=True)
"""


def _record_output(root: Path, variant: str) -> str:
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "SVT_LOG"}  # a user's own SVT_LOG would hide the bug
    proc = subprocess.run([sys.executable, "-c", _RECORD_SCRIPT, str(root), variant], capture_output=True,
                          text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout + proc.stderr


@pytest.mark.slow  # two recordings in fresh interpreters (SVT reads SVT_LOG once per process): ~60 s idle
def test_video_recording_does_not_print_encoder_banners_per_episode(tmp_path):
    """Bug: with cameras as video, every saved episode printed SVT-AV1's ~22-line banner, libav's
    "[mp4 @ 0x...] Starting second pass" line and a `datasets` "Map" bar (~800 lines in a default demo).
    The same recording run without `quiet_video_encoding` (in-test mutation) must show them, so the check bites."""
    noisy = _record_output(tmp_path / "noisy", "unquieted")
    assert "Svt[info]" in noisy and "Starting second pass" in noisy  # what the bug looks like
    quiet = _record_output(tmp_path / "quiet", "quiet")
    assert "recorded" in quiet
    for marker in ("Svt[", "Starting second pass", "Map:"):
        assert marker not in quiet, f"{marker!r} printed while recording:\n{quiet[-2000:]}"


def test_two_workers_write_the_dataset_one_process_writes(recorded, tmp_path):
    """workers=2 (seeds screened and rendered in two processes, frames written here in seed order) gives the same
    episodes, seeds, failed seeds and frames, pixel for pixel, as the sequential recorder (the module fixture)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary, ds = recorded
    par = md.record_metaworld_dataset(TASK, tmp_path / "par", n_episodes=2, seed_start=22, max_steps=30,
                                      image_size=IMAGE_SIZE, frames_after_success=2, progress=False,
                                      use_videos=False, workers=2)
    assert (par.seeds, par.failed_seeds, par.episode_lengths) == (summary.seeds, summary.failed_seeds,
                                                                   summary.episode_lengths)
    assert par.attempts == summary.attempts == 3  # seeds 22, 23 (fails), 24: the pool's later seeds are not counted
    pds = LeRobotDataset(par.repo_id, root=tmp_path / "par")
    assert pds.num_frames == ds.num_frames
    for i in range(ds.num_frames):
        a, b = ds[i], pds[i]
        assert int(a["episode_index"]) == int(b["episode_index"]) and a["task"] == b["task"]
        for key in (md.IMAGE_KEY, md.STATE_KEY, md.ACTION_KEY):
            assert torch.equal(a[key], b[key]), (i, key)
    with pytest.raises(ValueError, match="workers"):
        md.record_metaworld_dataset(TASK, tmp_path / "bad", n_episodes=1, workers=0, progress=False)
