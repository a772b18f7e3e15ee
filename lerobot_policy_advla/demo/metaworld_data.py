"""Record scripted MetaWorld demonstrations into a local LeRobotDataset, in lerobot-eval's conventions.

A policy trained on these frames sees, at eval time, what it saw in training (exactly, up to the video encoding):

- ``observation.image``: lerobot's own ``MetaworldEnv`` render path (``lerobot.sim.integrations.metaworld``:
  ``corner2`` camera with lerobot's camera tweak, metaworld's ``env.render()`` at default quality, flipped on both
  axes), then lerobot-eval's observation path (the integration's ``canonical_observation``, then
  ``prepare_canonical_observation``: uint8 HWC -> float32 CHW in [0, 1]), then :func:`resize_image` to
  ``image_size`` (bilinear, antialias), rounded to uint8. At eval the policy must apply :func:`resize_image` to the 480 px frame itself. Stored as ``video`` by
  default (LeRobot's default: MP4, AV1, g=2, crf 30): lossy, a loaded frame is ~3/255 from the eval frame on
  average (4% of pixels by more than 10/255, at 128 px). ``use_videos=False`` stores PNG images (``image`` dtype)
  instead: exact, within 0.5/255 of the eval frame (the rounding).
- ``observation.state``: the 4-D ``agent_pos`` (``raw_obs[:4]``: hand xyz, gripper opening), float32.
- ``action``: the scripted expert's action clipped to the action space [-1, 1]. This is also what is executed, and it
  moves the robot exactly as the unclipped action would (metaworld clips xyz to [-1, 1] and MuJoCo clamps the gripper
  ctrl to its ctrlrange [-1, 1]).
- ``task``: ``MetaworldEnv.task_description`` (lerobot's ``TASK_DESCRIPTIONS``, e.g. "Press a button from the top"),
  the string ``lerobot_eval.rollout`` puts in ``observation["task"]``.

Episodes. Seeds ``seed_start, seed_start + 1, ...`` are tried in order; each is seeded like ``MetaworldEnv.reset`` does
(``env.seed(s)`` and ``env.reset(seed=s)``). Only seeds where the expert succeeds within ``max_steps`` are recorded,
until ``n_episodes`` are kept; the kept and the skipped seeds are in the :class:`RecordSummary` (and in
``meta/advla_recording.json`` inside the dataset). Each seed is screened first without rendering (a physics step
costs a small fraction of a rendered frame, and rendering does not change the trajectory), so a failing seed
costs nothing to speak of. A kept episode holds the frames up to and including the one whose action produced the
first success, plus ``frames_after_success`` more (capped at the env's 500-step limit).

Why not step lerobot's ``MetaworldEnv`` itself: its ``step`` renders every frame, and the screening must not. The
recorder steps the raw metaworld env (``MetaworldEnv._env``, reset and seeded as ``MetaworldEnv.reset`` does) and
renders through ``MetaworldEnv._format_raw_obs``, the same call ``reset``/``step`` make.

Speed: rendering at 480 px dominates the cost of a recorded frame (preprocessing, resizing and writing the
image or video are small beside it; default quality: 4096 px shadow map, 4x MSAA). Eval renders the same way, so
the fast render flags must not be used here. llvmpipe's thread count (LP_NUM_THREADS) does not change the pixels.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from tqdm.auto import tqdm

from ..video_backend import quiet_video_encoding

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.sim.integrations.metaworld import MetaworldEnv

# Without a GL platform MetaWorld's renderer fails ("an OpenGL platform library has not been loaded"); EGL works
# headless. This only takes effect if mujoco has not been imported yet.
os.environ.setdefault("MUJOCO_GL", "egl")

IMAGE_KEY = "observation.image"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "grip_effort"]
EVAL_IMAGE_SIZE = 480  # MetaworldEnv's observation size; lerobot-eval cannot change it
SUMMARY_FILE = "meta/advla_recording.json"
_MAX_SEEDS_PER_EPISODE = 10  # give up after 10 * n_episodes + 10 seeds (the experts succeed on 90-100% of seeds)


# ---- image conventions ---------------------------------------------------------------------------------------


def resize_image(image: torch.Tensor, size: int) -> torch.Tensor:
    """Resize float [0, 1] CHW images, (C, H, W) or (B, C, H, W), to (size, size): the demo's one resize function."""
    if image.shape[-2:] == (size, size):
        return image
    batched = image if image.ndim == 4 else image.unsqueeze(0)
    out = F.interpolate(batched, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return out if image.ndim == 4 else out.squeeze(0)


def policy_image(pixels: np.ndarray, image_size: int) -> torch.Tensor:
    """What lerobot-eval feeds the policy for one raw env frame (H, W, 3) uint8, resized: float32 (3, s, s)."""
    from lerobot.envs.utils import prepare_canonical_observation
    from lerobot.sim.integrations.utils import canonical_observation

    obs = canonical_observation({"pixels": pixels})  # what LocalVectorEnv returns for one env, (H, W, 3) uint8
    image = prepare_canonical_observation({IMAGE_KEY: obs[IMAGE_KEY][None]})[IMAGE_KEY]  # (1, 3, H, W) in [0, 1]
    return resize_image(image, image_size)[0]


def to_uint8_hwc(image: torch.Tensor) -> np.ndarray:
    """float [0, 1] (3, H, W) -> uint8 (H, W, 3), rounded (LeRobot's image writer would truncate a float image)."""
    return (image * 255).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def dataset_features(image_size: int, use_videos: bool = True) -> dict[str, dict]:
    """The LeRobotDataset feature spec: the keys and shapes `lerobot-eval --env.type=metaworld` gives a policy."""
    return {
        IMAGE_KEY: {
            "dtype": "video" if use_videos else "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channel"],
        },
        STATE_KEY: {"dtype": "float32", "shape": (4,), "names": STATE_NAMES},
        ACTION_KEY: {"dtype": "float32", "shape": (4,), "names": ACTION_NAMES},
    }


# ---- recording -----------------------------------------------------------------------------------------------


@dataclass
class RecordSummary:
    """What :func:`record_metaworld_dataset` did. All episodes kept are expert successes."""

    task: str  # metaworld env name, e.g. "reach-v3" (what `--env.task` takes)
    task_description: str  # the `task` string stored with every frame
    repo_id: str
    root: str
    fps: int
    image_size: int
    episodes: int  # episodes kept (== n_episodes)
    frames: int
    successes: int  # seeds where the expert succeeded (== episodes: only successes are recorded)
    attempts: int  # seeds tried
    seeds: list[int] = field(default_factory=list)  # seed of each kept episode, in episode order
    failed_seeds: list[int] = field(default_factory=list)  # seeds skipped: no success within max_steps
    episode_lengths: list[int] = field(default_factory=list)  # frames per kept episode
    steps_to_success: list[int] = field(default_factory=list)  # env steps until the first success, per episode
    wall_s: float = 0.0  # whole call, dataset creation and finalize included
    render_s: float = 0.0  # rendering + preprocessing + resize of the recorded frames
    write_s: float = 0.0  # add_frame + save_episode + finalize (PNG or video encoding)
    screen_s: float = 0.0  # physics-only screening of the seeds
    use_videos: bool | None = None  # cameras as MP4 video (True) or PNG images (False)

    @property
    def expert_success_rate(self) -> float:
        return self.successes / max(self.attempts, 1)

    @property
    def seconds_per_frame(self) -> float:
        return self.wall_s / max(self.frames, 1)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "seconds_per_frame": self.seconds_per_frame}


def _make_recording_env(task: str) -> MetaworldEnv:
    try:
        from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS, MetaworldEnv
    except ImportError as err:
        raise ImportError(
            "Recording MetaWorld demos needs metaworld: pip install 'lerobot_policy_advla[sim]'"
        ) from err
    if task not in TASK_DESCRIPTIONS:
        raise ValueError(
            f"Unknown MetaWorld task {task!r}; metaworld 3 has only v3 tasks, e.g. 'reach-v3', "
            f"'button-press-topdown-v3'. Known: {sorted(TASK_DESCRIPTIONS)}"
        )
    # Same class and kwargs as lerobot-eval (`MetaworldEnv` config: obs_type pixels_agent_pos, rgb_array, corner2).
    env = MetaworldEnv(task=task, obs_type="pixels_agent_pos", render_mode="rgb_array")
    env._ensure_env()
    return env


def _reset(env: MetaworldEnv, seed: int) -> np.ndarray:
    """Seed and reset the raw env exactly as `MetaworldEnv.reset(seed=seed)` does; returns the 39-D state."""
    env._env.seed(seed)
    raw_obs, _ = env._env.reset(seed=seed)
    return raw_obs


def _expert_action(env: MetaworldEnv, raw_obs: np.ndarray) -> np.ndarray:
    action = env.expert_policy.get_action(raw_obs)
    return np.clip(action, env.action_space.low, env.action_space.high).astype(np.float32)


def _steps_to_success(env: MetaworldEnv, seed: int, max_steps: int) -> int | None:
    """Run the expert without rendering; the number of steps until the first success, or None."""
    raw_obs = _reset(env, seed)
    for step in range(max_steps):
        raw_obs, _, _, _, info = env._env.step(_expert_action(env, raw_obs))
        if info["success"]:
            return step + 1
    return None


def record_metaworld_dataset(
    task: str,
    root: Path,
    *,
    n_episodes: int,
    seed_start: int = 0,
    image_size: int = 128,
    fps: int = 80,
    frames_after_success: int = 10,
    max_steps: int = 500,
    repo_id: str | None = None,
    progress: bool = True,
    use_videos: bool = True,
    workers: int = 1,
) -> RecordSummary:
    """Record `n_episodes` successful scripted-expert episodes of `task` into a new LeRobotDataset at `root`.

    `root` must not exist; if anything fails (or is interrupted) the half-written dataset is removed. `max_steps`
    (at most 500, the env's limit) bounds the expert's steps to success; seeds that do not succeed are skipped.
    `fps` is only the dataset's timestamp rate (80 = MetaworldEnv's render_fps). `use_videos`: cameras as MP4
    video (default, LeRobot's) or PNG images (exact pixels). `workers` > 1 screens and renders the seeds in that
    many processes (one llvmpipe thread each; the dataset is frame for frame the one `workers=1` writes). See the
    module docstring.
    `meta/advla_recording.json` holds the summary itself (`record_metaworld_multitask` for several tasks).
    """
    start = time.perf_counter()
    (summary,) = _record_tasks(
        [task], root, n_episodes=n_episodes, seed_start=seed_start, image_size=image_size, fps=fps,
        frames_after_success=frames_after_success, max_steps=max_steps, repo_id=repo_id or f"local/metaworld_{task}",
        progress=progress, use_videos=use_videos, summary_json=lambda summaries: summaries[0].to_dict(),
        wall_start=start, workers=workers,
    )
    return summary

def _record_seeds(env: MetaworldEnv, dataset: LeRobotDataset, summary: RecordSummary, *, n_episodes: int,
                  seed_start: int, max_steps: int, frames_after_success: int, limit: int, bar,
                  workers: int = 1) -> None:
    """Screen seeds from `seed_start` on and record the expert's successful ones until `n_episodes` are kept.
    `workers` > 1 screens and renders seeds in that many processes (in seed order, so the dataset is the one a
    single process writes); the frames are written here."""
    task = summary.task
    max_attempts = _MAX_SEEDS_PER_EPISODE * n_episodes + 10
    with warnings.catch_warnings(), contextlib.ExitStack() as stack:
        # every expert warns "Constant(s) may be too high. Environments clip response to [-1, 1]"
        warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
        if workers > 1:
            import multiprocessing

            pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(workers, _worker_init, (task,)))
            jobs = ((seed, max_steps, frames_after_success, summary.image_size, task)
                    for seed in range(seed_start, seed_start + max_attempts))
            results = pool.imap(_worker_episode, jobs)  # in seed order; the pool is terminated on exit
        else:
            def sequential():
                for seed in range(seed_start, seed_start + max_attempts):
                    t0 = time.perf_counter()
                    n_success = _steps_to_success(env, seed, max_steps)
                    screen_s = time.perf_counter() - t0
                    if n_success is None:
                        yield seed, None, [], 0.0, screen_s
                        continue
                    frames, render_s = _render_episode(env, seed, n_success, frames_after_success, limit,
                                                       summary.image_size, task)
                    yield seed, n_success, frames, render_s, screen_s

            results = sequential()
        for seed, n_success, frames, render_s, screen_s in results:
            summary.attempts += 1
            summary.screen_s += screen_s
            if n_success is None:
                summary.failed_seeds.append(seed)
                continue
            summary.successes += 1
            summary.render_s += render_s
            summary.write_s += _write_episode(dataset, frames, summary.task_description)
            summary.seeds.append(seed)
            summary.steps_to_success.append(n_success)
            summary.episode_lengths.append(len(frames))
            summary.episodes += 1
            summary.frames += len(frames)
            bar.update(1)
            bar.set_postfix(seed=seed, frames=summary.frames, render_s_per_frame=summary.render_s / summary.frames)
            if summary.episodes == n_episodes:
                return
    raise RuntimeError(
        f"{task}: the expert succeeded on only {summary.successes} of {summary.attempts} seeds "
        f"within max_steps={max_steps}; wanted {n_episodes} episodes"
    )


def record_metaworld_multitask(
    tasks: list[str],
    root: Path,
    *,
    n_episodes: int,
    seed_start: int = 0,
    image_size: int = 128,
    fps: int = 80,
    frames_after_success: int = 10,
    max_steps: int = 500,
    repo_id: str | None = None,
    progress: bool = True,
    use_videos: bool = True,
    workers: int = 1,
) -> list[RecordSummary]:
    """`n_episodes` expert episodes of each of `tasks`, one task after the other, into one new LeRobotDataset.

    Episode indices: task i holds episodes i*n_episodes .. (i+1)*n_episodes - 1, each frame labelled with its
    task's description (what `lerobot-eval` puts in `observation["task"]`), so one policy trains on all of them
    and the language says which task to do. Same conventions, checks and clean-up as `record_metaworld_dataset`;
    `meta/advla_recording.json` holds {"tasks": [one summary per task]}.
    """
    if not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be a non-empty list of distinct MetaWorld tasks, got {tasks!r}")
    return _record_tasks(
        list(tasks), root, n_episodes=n_episodes, seed_start=seed_start, image_size=image_size, fps=fps,
        frames_after_success=frames_after_success, max_steps=max_steps,
        repo_id=repo_id or "local/metaworld_multitask", progress=progress, use_videos=use_videos, workers=workers,
        summary_json=lambda summaries: {"tasks": [x.to_dict() for x in summaries]},
    )


def _record_tasks(tasks: list[str], root: Path, *, n_episodes: int, seed_start: int, image_size: int, fps: int,
                  frames_after_success: int, max_steps: int, repo_id: str, progress: bool, use_videos: bool,
                  summary_json, wall_start: float | None = None,
                  make_env=None, workers: int = 1) -> list[RecordSummary]:
    """Both recorders: one dataset, the tasks one after the other; `summary_json(summaries)` is written to
    SUMMARY_FILE. On any failure the half-written dataset is removed. A single task's `wall_s` counts from
    `wall_start` to the end (dataset creation and finalize included); with several, each task's own loop.
    `make_env(task) -> MetaworldEnv` (default `_make_recording_env`) builds each task's env: its `expert_policy`
    acts, its `task_description` labels the frames and its raw env's `info["success"]` ends an episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} already exists; LeRobotDataset.create needs a new directory")
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if image_size < 1:
        raise ValueError(f"image_size must be >= 1, got {image_size}")
    if frames_after_success < 0:
        raise ValueError(f"frames_after_success must be >= 0, got {frames_after_success}")
    if workers < 1 or (workers > 1 and make_env is not None):
        raise ValueError(f"workers must be >= 1, and 1 with a custom make_env (the workers build LeRobot's "
                         f"MetaworldEnv); got workers={workers}, make_env={make_env!r}")
    envs = []
    dataset: LeRobotDataset | None = None
    summaries: list[RecordSummary] = []
    bar = tqdm(total=n_episodes * len(tasks), desc="record " + ",".join(tasks), unit="ep", disable=not progress)
    quiet = contextlib.ExitStack()
    quiet.enter_context(quiet_video_encoding())  # the encoder's banners and libav's INFO lines, per episode
    try:
        for task in tasks:
            envs.append((make_env or _make_recording_env)(task))
            limit = envs[-1]._env.max_path_length  # 500: stepping further raises in metaworld
            if not 1 <= max_steps <= limit:
                raise ValueError(f"max_steps must be in [1, {limit}], got {max_steps}")
        dataset = LeRobotDataset.create(
            repo_id=repo_id, fps=fps, features=dataset_features(image_size, use_videos), root=root,
            robot_type="sawyer", use_videos=use_videos,
            # only the reading backend; naming it skips the torchcodec probe (tracebacks without system FFmpeg)
            video_backend="pyav",
        )
        for task, env in zip(tasks, envs, strict=True):
            start = time.perf_counter()
            summary = RecordSummary(task=task, task_description=env.task_description, repo_id=repo_id,
                                    root=str(root), fps=fps, image_size=image_size, episodes=0, frames=0,
                                    successes=0, attempts=0, use_videos=use_videos)
            _record_seeds(env, dataset, summary, n_episodes=n_episodes, seed_start=seed_start, max_steps=max_steps,
                          frames_after_success=frames_after_success, limit=env._env.max_path_length, bar=bar,
                          workers=workers)
            summary.wall_s = time.perf_counter() - start
            summaries.append(summary)
        t0 = time.perf_counter()
        dataset.finalize()
        summaries[-1].write_s += time.perf_counter() - t0
        if wall_start is not None and len(summaries) == 1:
            summaries[0].wall_s = time.perf_counter() - wall_start
        (root / SUMMARY_FILE).write_text(json.dumps(summary_json(summaries), indent=2))
    except BaseException:
        if dataset is not None:
            # Close the parquet writers first: their __del__ would otherwise flush metadata into `root` after
            # it has been removed, recreating it.
            with contextlib.suppress(Exception):
                dataset.finalize()
        shutil.rmtree(root, ignore_errors=True)
        raise
    finally:
        bar.close()
        quiet.close()
        for env in envs:
            env.close()
    return summaries

def _render_episode(env: MetaworldEnv, seed: int, n_success: int, frames_after_success: int, limit: int,
                    image_size: int, task: str) -> tuple[list[dict], float]:
    """Replay the screened seed with rendering: its frames (image uint8 (s, s, 3), state, action) and the render
    seconds (rendering + preprocessing + resize)."""
    length = min(n_success + frames_after_success, limit)
    raw_obs = _reset(env, seed)
    frames, render_s = [], 0.0
    for step in range(length):
        t0 = time.perf_counter()
        pixels = env._format_raw_obs(raw_obs)["pixels"]  # lerobot's render call + corner2 flip, (480, 480, 3)
        image = to_uint8_hwc(policy_image(pixels, image_size))
        render_s += time.perf_counter() - t0
        action = _expert_action(env, raw_obs)
        frames.append({IMAGE_KEY: image, STATE_KEY: raw_obs[:4].astype(np.float32), ACTION_KEY: action})
        raw_obs, _, _, _, info = env._env.step(action)
        if step + 1 == n_success and not info["success"]:
            # Physics is deterministic given the seed, so this means the screening and the replay diverged.
            raise RuntimeError(f"{task} seed {seed}: replay did not succeed at step {n_success}")
    return frames, render_s


def _write_episode(dataset: LeRobotDataset, frames: list[dict], task_description: str) -> float:
    """add_frame every frame (labelled with the task) and save the episode; returns the seconds it took."""
    t0 = time.perf_counter()
    for frame in frames:
        dataset.add_frame({**frame, "task": task_description})
    dataset.save_episode()
    return time.perf_counter() - t0


# ---- recording in worker processes (workers > 1) ---------------------------------------------------------------

_WORKER_ENV: dict[str, Any] = {}


def _worker_init(task: str) -> None:
    """A recording worker: one llvmpipe thread (the workers are the parallelism; it does not change the pixels),
    then its own env (the GL context is created after the variable is set)."""
    os.environ["LP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
    _WORKER_ENV["env"] = _make_recording_env(task)


def _worker_episode(job: tuple) -> tuple[int, int | None, list[dict], float, float]:
    """One seed in a worker: (seed, steps to success or None, frames, render_s, screen_s)."""
    seed, max_steps, frames_after_success, image_size, task = job
    env = _WORKER_ENV["env"]
    t0 = time.perf_counter()
    n_success = _steps_to_success(env, seed, max_steps)
    screen_s = time.perf_counter() - t0
    if n_success is None:
        return seed, None, [], 0.0, screen_s
    frames, render_s = _render_episode(env, seed, n_success, frames_after_success, env._env.max_path_length,
                                       image_size, task)
    return seed, n_success, frames, render_s, screen_s


# ---- checking against lerobot-eval ---------------------------------------------------------------------------


def eval_env_observations(
    task: str, seed: int, actions: np.ndarray | torch.Tensor, image_size: int
) -> dict[str, torch.Tensor]:
    """The observations lerobot-eval would feed a policy that takes `actions` from `seed`, image resized.

    Built the way `lerobot-eval --env.type=metaworld --env.task=<task>` builds them (`make_env` with the env config,
    LeRobot's `LocalVectorEnv`, `reset(seed=[seed])`, `prepare_canonical_observation`), then :func:`resize_image`.
    Returns `observation.image` (n, 3, s, s) and `observation.state` (n, 4), float32, n = len(actions) + 1: the
    observation after reset, then after each action. Actions past the episode's end (success) are not executed:
    the vector env keeps its last observation until the next reset.
    """
    from lerobot.envs.configs import MetaworldEnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import prepare_canonical_observation

    envs = make_env(MetaworldEnvConfig(task=task), n_envs=1, use_async_envs=False)  # {task: {0: vec_env}}
    vec_env = envs[task][0]
    try:
        observation, _ = vec_env.reset(seed=[seed])
        observations = [prepare_canonical_observation(observation)]
        for action in np.asarray(actions, dtype=np.float32):
            observation, *_ = vec_env.step(action[None])
            observations.append(prepare_canonical_observation(observation))
    finally:
        vec_env.close()
    return {
        IMAGE_KEY: resize_image(torch.cat([o[IMAGE_KEY] for o in observations]), image_size),
        STATE_KEY: torch.cat([o[STATE_KEY] for o in observations]),
    }


def frame_match_error(dataset: LeRobotDataset, episode_index: int = 0, n_frames: int = 1, reduce: str = "max") -> float:
    """Largest (`reduce="max"`) or mean (`"mean"`) |stored - eval| pixel difference, in units of 1/255, over an
    episode's first `n_frames` frames.

    `dataset` is one this module recorded (task and seeds come from its `meta/advla_recording.json`); the eval
    frames come from :func:`eval_env_observations` driven by the stored actions. For an image-stored dataset
    rounding to uint8 alone gives up to 0.5; a render, camera or flip mismatch gives tens. Video encoding alone
    gives tens at a few pixels and ~3 on average (compare the mean there).
    """
    if reduce not in ("max", "mean"):
        raise ValueError(f"reduce must be 'max' or 'mean'. Got {reduce!r}.")
    recording = json.loads((Path(dataset.root) / SUMMARY_FILE).read_text())
    start = int(dataset.meta.episodes["dataset_from_index"][episode_index])
    items = [dataset[start + i] for i in range(n_frames)]
    stored = torch.stack([item[IMAGE_KEY] for item in items])
    actions = torch.stack([item[ACTION_KEY] for item in items[:-1]]) if n_frames > 1 else np.zeros((0, 4))
    seed = recording["seeds"][episode_index]
    expected = eval_env_observations(recording["task"], seed, actions, stored.shape[-1])[IMAGE_KEY]
    diff = (stored - expected).abs() * 255
    return float(diff.max() if reduce == "max" else diff.mean())
