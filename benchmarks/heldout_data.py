"""The datasets of `heldout_accuracy.py`: small, deterministic LeRobotDatasets generated here, and their episode split.

Each dataset is a `DatasetSpec`: how to build it (`build(root, episodes, seed)`), which episodes are held out, its
chunk and image size, and the per-dataset knowledge a held-out comparison needs and a policy never sees:

- `no_motion(state, H)`: the chunk that keeps the robot where it is, in the action space (zero deltas for a delta
  action space; the current end-effector position for an absolute one);
- `counterfactual(frames, H)` (language-conditioned data only): the other instruction and the ground-truth chunk an
  expert would have recorded under it from the same state;
- `first_motion_target(frames, chunk)`: which of the named / the other target the chunk's first step moves towards
  (the instruction-following rate).

Datasets (all PNG images, no video, `LeRobotDataset.create`, the same bytes for the same arguments):

- `metaworld`: the multi-task MetaWorld set of `experiments/verification_sweep.py` (`record_metaworld_multitask`:
  faucet-open/-close, coffee-button, handle-press; scripted experts, 128 px, 4-D state, 4-D delta action); the
  last `held_out` episodes of each task are held out. Needs MetaWorld (minutes of rendering); an already recorded
  dataset of the sweep can be passed instead (`--metaworld-root`).
- `two_targets`: a point in the plane and two targets, red and blue, both drawn in one 64 px camera and both in the
  state (point xy, red xy, blue xy); the instruction ("reach the red target" / "... blue ...", drawn per episode)
  alone says which one to reach. Action: the point's 2-D displacement per step (delta). The last `held_out`
  episodes are held out.
- `two_cameras`: a 2-link planar arm reaching a green dot seen only by the cameras: a 48x64 top view (arm and dot)
  and a 32x32 wrist view (a window around the gripper). State: the joint angles and their last change (4-D, joint
  space); action: the gripper's absolute xy target (Cartesian, not the state's space). One instruction.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

FPS = 10
COLORS = {"red": (230, 40, 40), "blue": (40, 90, 240), "green": (40, 200, 60), "white": (240, 240, 240)}


# ---- drawing -------------------------------------------------------------------------------------------------


def _canvas(h: int, w: int) -> np.ndarray:
    return np.full((h, w, 3), 30, dtype=np.uint8)


def _to_px(xy: np.ndarray, h: int, w: int, lo: float = -1.0, hi: float = 1.0) -> tuple[float, float]:
    """Plane coordinates in [lo, hi]^2 -> (row, col) pixel centres; y points up."""
    u = (np.asarray(xy, float) - lo) / (hi - lo)
    return (1.0 - u[1]) * (h - 1), u[0] * (w - 1)


def _disc(img: np.ndarray, rc: tuple[float, float], radius: float, color) -> None:
    h, w, _ = img.shape
    rr, cc = np.mgrid[0:h, 0:w]
    img[(rr - rc[0]) ** 2 + (cc - rc[1]) ** 2 <= radius**2] = color


def _segment(img: np.ndarray, a, b, radius: float, color) -> None:
    for t in np.linspace(0.0, 1.0, 12):
        _disc(img, (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])), radius, color)


# ---- the LeRobotDataset writer -------------------------------------------------------------------------------


def _image_feature(h: int, w: int) -> dict:
    return {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}


def _write(root: Path, repo_id: str, features: dict, episodes: list[list[dict]], meta: dict) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} already exists; LeRobotDataset.create needs a new directory")
    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, root=root, features=features, use_videos=False)
    for frames in tqdm(episodes, desc=f"write {repo_id}", unit="ep", leave=False):
        for frame in frames:
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    (root / "meta" / "advla_heldout_dataset.json").write_text(json.dumps(meta, indent=2))
    return root


# ---- two_targets: the instruction picks the target -----------------------------------------------------------

TT_SIZE = 64
TT_SPEED = 0.12  # largest displacement per step (plane units)
TT_LENGTH = 16  # frames per episode
TT_TASK = "reach the {} target"


def _tt_action(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    d = target - pos
    n = float(np.linalg.norm(d))
    return (d * min(1.0, TT_SPEED / n) if n > 1e-9 else np.zeros(2)).astype(np.float32)


def _tt_image(pos, red, blue) -> np.ndarray:
    img = _canvas(TT_SIZE, TT_SIZE)
    for xy, color, r in ((red, "red", 4.0), (blue, "blue", 4.0), (pos, "white", 2.5)):
        _disc(img, _to_px(xy, TT_SIZE, TT_SIZE), r, COLORS[color])
    return img


def _tt_episode(rng: np.random.Generator) -> list[dict]:
    while True:  # two distinct targets, the start far from both and in clearly different directions
        red, blue, pos = rng.uniform(-0.8, 0.8, (3, 2))
        dr, db = red - pos, blue - pos
        cos = float(dr @ db / (np.linalg.norm(dr) * np.linalg.norm(db)))
        if np.linalg.norm(red - blue) > 0.8 and min(np.linalg.norm(dr), np.linalg.norm(db)) > 0.9 and cos < 0.5:
            break
    name = "red" if rng.random() < 0.5 else "blue"
    target = red if name == "red" else blue
    frames = []
    for _ in range(TT_LENGTH):
        action = _tt_action(pos, target)
        frames.append({"observation.image": _tt_image(pos, red, blue),
                       "observation.state": np.concatenate([pos, red, blue]).astype(np.float32),
                       "action": action, "task": TT_TASK.format(name)})
        pos = pos + action
    return frames


def build_two_targets(root: Path, episodes: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    features = {"observation.image": _image_feature(TT_SIZE, TT_SIZE),
                "observation.state": {"dtype": "float32", "shape": (6,),
                                      "names": ["x", "y", "red_x", "red_y", "blue_x", "blue_y"]},
                "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}}
    return _write(root, "local/heldout_two_targets", features, [_tt_episode(rng) for _ in range(episodes)],
                  {"dataset": "two_targets", "episodes": episodes, "seed": seed})


def _tt_named(tasks: list[str]) -> np.ndarray:
    """(N,) True where the instruction names the red target."""
    return np.array(["red" in t for t in tasks])


def tt_counterfactual(frames: dict, horizon: int) -> tuple[list[str], np.ndarray]:
    """The other target's instruction and the expert's chunk (N, H, 2) towards it from the same state."""
    state = np.asarray(frames["observation.state"], float)
    red_named = _tt_named(frames["task"])
    tasks = [TT_TASK.format("blue" if r else "red") for r in red_named]
    chunks = np.zeros((len(state), horizon, 2), np.float32)
    for i, s in enumerate(state):
        pos, target = s[:2].copy(), (s[4:6] if red_named[i] else s[2:4])
        for t in range(horizon):
            chunks[i, t] = _tt_action(pos, target)
            pos = pos + chunks[i, t]
    return tasks, chunks


def tt_first_motion_target(frames: dict, chunk: np.ndarray, tasks: list[str]) -> dict[str, np.ndarray]:
    """For each frame: does the chunk's first displacement point at the target `tasks` names (closer in angle to it
    than to the other one)? `eligible`: frames where the point is still away from both targets (more than one
    step), so a direction is defined. Returns {"named": (N,) bool, "eligible": (N,) bool}."""
    state = np.asarray(frames["observation.state"], float)
    pos, red, blue = state[:, :2], state[:, 2:4], state[:, 4:6]
    red_named = _tt_named(tasks)
    named = np.where(red_named[:, None], red, blue) - pos
    other = np.where(red_named[:, None], blue, red) - pos
    step = np.asarray(chunk, float)[:, 0, :2]

    def cos(a, b):
        return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)).clip(min=1e-12)

    eligible = (np.linalg.norm(named, axis=1) > TT_SPEED) & (np.linalg.norm(other, axis=1) > TT_SPEED)
    eligible &= np.linalg.norm(step, axis=1) > 0
    return {"named": cos(step, named) > cos(step, other), "eligible": eligible}


def tt_no_motion(state: np.ndarray, horizon: int) -> np.ndarray:
    return np.zeros((len(state), horizon, 2), np.float32)  # a delta action space: stand still


# ---- two_cameras: joint-space state, Cartesian action, the goal only in the cameras ---------------------------

TC_LINKS = (0.5, 0.4)
TC_SPEED = 0.08
TC_LENGTH = 16
TC_TOP = (48, 64)  # (H, W) of the top view
TC_WRIST = 32  # side of the wrist view
TC_WRIST_SPAN = 0.6  # half-width of the plane window the wrist view shows around the gripper
TC_TASK = "move the gripper to the green dot"


def tc_fk(q: np.ndarray) -> np.ndarray:
    """Gripper xy of joint angles q (..., 2)."""
    l1, l2 = TC_LINKS
    a, b = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([l1 * np.cos(a) + l2 * np.cos(b), l1 * np.sin(a) + l2 * np.sin(b)], -1)


def _tc_ik(xy: np.ndarray, elbow: float) -> np.ndarray:
    l1, l2 = TC_LINKS
    r2 = float(xy @ xy)
    c2 = np.clip((r2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    q2 = elbow * math.acos(c2)
    q1 = math.atan2(xy[1], xy[0]) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def _tc_images(q: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = TC_TOP
    top = _canvas(h, w)
    l1 = TC_LINKS[0]
    base, elbow_xy, tip = np.zeros(2), np.array([l1 * math.cos(q[0]), l1 * math.sin(q[0])]), tc_fk(q)
    _disc(top, _to_px(goal, h, w), 3.0, COLORS["green"])
    _segment(top, _to_px(base, h, w), _to_px(elbow_xy, h, w), 1.2, COLORS["white"])
    _segment(top, _to_px(elbow_xy, h, w), _to_px(tip, h, w), 1.2, (180, 180, 180))
    wrist = _canvas(TC_WRIST, TC_WRIST)
    rel = (goal - tip) / TC_WRIST_SPAN  # the window [-span, span]^2 around the gripper -> [-1, 1]^2
    if np.abs(rel).max() <= 1.2:
        _disc(wrist, _to_px(rel, TC_WRIST, TC_WRIST), 4.0, COLORS["green"])
    _disc(wrist, _to_px(np.zeros(2), TC_WRIST, TC_WRIST), 1.5, COLORS["white"])
    return top, wrist


def _tc_episode(rng: np.random.Generator) -> list[dict]:
    while True:
        q = np.array([rng.uniform(-math.pi, math.pi), rng.uniform(0.4, 2.4) * rng.choice([-1.0, 1.0])])
        radius, angle = rng.uniform(0.3, 0.85), rng.uniform(-math.pi, math.pi)
        goal = radius * np.array([math.cos(angle), math.sin(angle)])
        if np.linalg.norm(goal - tc_fk(q)) > 0.5:
            break
    elbow = float(np.sign(q[1]))
    dq = np.zeros(2)
    frames = []
    for _ in range(TC_LENGTH):
        tip = tc_fk(q)
        d = goal - tip
        n = float(np.linalg.norm(d))
        nxt = tip + (d * min(1.0, TC_SPEED / n) if n > 1e-9 else 0.0)
        r = float(np.linalg.norm(nxt))
        nxt = nxt * (np.clip(r, 0.15, 0.88) / r)  # inside the reachable annulus
        top, wrist = _tc_images(q, goal)
        frames.append({"observation.images.top": top, "observation.images.wrist": wrist,
                       "observation.state": np.concatenate([q, dq]).astype(np.float32),
                       "action": nxt.astype(np.float32), "task": TC_TASK})
        q_next = _tc_ik(nxt, elbow)
        dq, q = q_next - q, q_next
    return frames


def build_two_cameras(root: Path, episodes: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    features = {"observation.images.top": _image_feature(*TC_TOP),
                "observation.images.wrist": _image_feature(TC_WRIST, TC_WRIST),
                "observation.state": {"dtype": "float32", "shape": (4,), "names": ["q1", "q2", "dq1", "dq2"]},
                "action": {"dtype": "float32", "shape": (2,), "names": ["gripper_x", "gripper_y"]}}
    return _write(root, "local/heldout_two_cameras", features, [_tc_episode(rng) for _ in range(episodes)],
                  {"dataset": "two_cameras", "episodes": episodes, "seed": seed})


def tc_no_motion(state: np.ndarray, horizon: int) -> np.ndarray:
    """Hold the gripper where it is: the forward kinematics of the current joint angles, every step."""
    tip = tc_fk(np.asarray(state, float)[:, :2]).astype(np.float32)
    return np.repeat(tip[:, None], horizon, axis=1)


# ---- metaworld: the verification sweep's multi-task set ------------------------------------------------------

MW_TASKS = ("faucet-open-v3", "faucet-close-v3", "coffee-button-v3", "handle-press-v3")
MW_REPO_ID = "local/metaworld_multitask"


def build_metaworld(root: Path, episodes: int, seed: int = 0) -> Path:
    """`episodes` scripted episodes per task (seeds from `seed` on), PNG images, the sweep's repo id."""
    from lerobot_policy_advla.demo.metaworld_data import record_metaworld_multitask

    record_metaworld_multitask(list(MW_TASKS), root, n_episodes=episodes, seed_start=seed, repo_id=MW_REPO_ID,
                               use_videos=False)
    return Path(root)


def mw_no_motion(state: np.ndarray, horizon: int) -> np.ndarray:
    return np.zeros((len(state), horizon, 4), np.float32)  # zero xyz deltas (and zero grip effort)


# ---- the specs -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the benchmark. `episodes`/`held_out`: totals of the synthetic sets, per task for MetaWorld."""

    name: str
    repo_id: str
    build: Callable[[Path, int, int], Path]
    episodes: int
    held_out: int
    chunk_size: int
    image_size: int  # the side both policies resize every camera to (padded)
    no_motion: Callable[[np.ndarray, int], np.ndarray]
    no_motion_label: str
    counterfactual: Callable | None = None
    first_motion_target: Callable | None = None
    tasks_per_split: int = 1  # MetaWorld: episodes are grouped by task, `held_out` per task

    def split(self, total_episodes: int | None = None) -> tuple[list[int], list[int]]:
        """(train, held-out) episode indices: the last `held_out` of each task's block of `episodes`."""
        per = self.episodes if total_episodes is None else total_episodes // self.tasks_per_split
        train, held = [], []
        for t in range(self.tasks_per_split):
            eps = list(range(t * per, (t + 1) * per))
            train += eps[: per - self.held_out]
            held += eps[per - self.held_out:]
        return train, held


def specs(episodes: dict[str, int] | None = None, held_out: dict[str, int] | None = None) -> dict[str, DatasetSpec]:
    """The benchmark's datasets; `episodes` / `held_out` override the sizes per dataset name."""
    e, h = episodes or {}, held_out or {}
    return {
        "metaworld": DatasetSpec("metaworld", MW_REPO_ID, build_metaworld, e.get("metaworld", 18),
                                 h.get("metaworld", 2), 20, 128, mw_no_motion, "zero action (xyz deltas, grip 0)",
                                 tasks_per_split=len(MW_TASKS)),
        "two_targets": DatasetSpec("two_targets", "local/heldout_two_targets", build_two_targets,
                                   e.get("two_targets", 48), h.get("two_targets", 8), 10, 64, tt_no_motion,
                                   "zero displacement", counterfactual=tt_counterfactual,
                                   first_motion_target=tt_first_motion_target),
        "two_cameras": DatasetSpec("two_cameras", "local/heldout_two_cameras", build_two_cameras,
                                   e.get("two_cameras", 48), h.get("two_cameras", 8), 10, 64, tc_no_motion,
                                   "hold the gripper (FK of the joint state)"),
    }
