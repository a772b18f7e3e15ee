"""A simulated arm and a scripted leader, registered with LeRobot for CLI tests (no hardware, no display).

    --robot.type=advla_sim_arm     SimArm:    N joints (`joint_<i>.pos`), deterministic synthetic cameras
    --teleop.type=advla_sim_leader SimLeader: a scripted sine trajectory in the same joint space

Neither is registered by ``import lerobot_policy_advla``: a LeRobot CLI sees them only when asked to load this
package, e.g. ``lerobot-rollout --robot.discover_packages_path=lerobot_policy_advla.testing --robot.type=advla_sim_arm``
(LeRobot's `parser.wrap` imports the package and its submodules before parsing; see `configs/parser.py::load_plugin`).

Dynamics (position control with a first-order lag; what the tests check recorded datasets against):
    target  = clip(action, -joint_limit, joint_limit)                  the commanded joint positions
    state  <- state + gain * (target - state)                          once per `send_action`
Cameras are pure functions of the state: a per-camera fixed gradient background plus a bright square whose
centre moves with two of the joints (camera k follows joints 2k and 2k+1, modulo N). So an observation is
reproducible from the state alone, and a policy has something in the image that moves with the arm.

`SimArmConfig.action_log` (optional) appends every executed action as one JSON line
``{"step": k, "t": monotonic seconds, "action": [...], "state": [...]}`` (state after the update), so a test can compare what a CLI
recorded with what the robot was actually sent.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.teleoperators.config import TeleoperatorConfig
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

logger = logging.getLogger(__name__)

SIM_ARM = "advla_sim_arm"
SIM_LEADER = "advla_sim_leader"


def joint_names(num_joints: int) -> list[str]:
    """The motor feature keys: ``joint_0.pos`` ... (LeRobot's rollout keeps only ``.pos``/``.vel`` scalars)."""
    return [f"joint_{i}.pos" for i in range(num_joints)]


def render_frame(state: np.ndarray, height: int, width: int, camera_index: int) -> np.ndarray:
    """A deterministic (height, width, 3) uint8 frame for `state` (N,) in [-1, 1].

    Background: a fixed gradient that differs per camera. Foreground: a white square of side ~min(H, W)/4
    centred at ((s_a + 1) / 2 * W, (s_b + 1) / 2 * H), with a = 2k, b = 2k + 1 (mod N) for camera k.
    """
    ys = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None]
    xs = np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :]
    phase = 0.7 * camera_index
    frame = np.stack(
        [
            np.broadcast_to(80 + 60 * np.sin(3.0 * xs + phase), (height, width)),
            np.broadcast_to(80 + 60 * np.cos(2.0 * ys + phase), (height, width)),
            60 + 40 * (xs + ys),
        ],
        axis=-1,
    )  # (H, W, 3) float
    n = state.shape[0]
    cx = (float(np.clip(state[(2 * camera_index) % n], -1, 1)) + 1.0) / 2.0 * (width - 1)
    cy = (float(np.clip(state[(2 * camera_index + 1) % n], -1, 1)) + 1.0) / 2.0 * (height - 1)
    half = max(1, min(height, width) // 8)
    y0, y1 = max(0, round(cy) - half), min(height, round(cy) + half + 1)
    x0, x1 = max(0, round(cx) - half), min(width, round(cx) + half + 1)
    frame[y0:y1, x0:x1] = 255.0
    return np.ascontiguousarray(frame.astype(np.uint8))


# ---- robot ---------------------------------------------------------------------------------------------------


@RobotConfig.register_subclass(SIM_ARM)
@dataclass(kw_only=True)
class SimArmConfig(RobotConfig):
    """Args:
    num_joints: Number of joints N: state and action are `joint_<i>.pos`, i < N.
    image_shapes: Camera name -> (height, width). Named `image_shapes`, not `cameras`: LeRobot's
        `RobotConfig.__post_init__` expects `cameras` to hold camera configs with width/height/fps.
    gain: Fraction of the distance to the commanded position covered per `send_action`, in (0, 1].
    joint_limit: Commands are clipped to [-joint_limit, joint_limit].
    initial_state: Joint positions at `connect()`; None gives a fixed pseudo-random state from `seed`.
    seed: Seed of the default initial state.
    action_log: If set, every executed action is appended to this JSON-lines file.
    """

    num_joints: int = 4
    image_shapes: dict[str, tuple[int, int]] = field(
        default_factory=lambda: {"front": (48, 64), "wrist": (32, 32)}
    )
    gain: float = 0.5
    joint_limit: float = 1.0
    initial_state: list[float] | None = None
    seed: int = 0
    action_log: Path | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.num_joints < 1:
            raise ValueError(f"`num_joints` must be >= 1. Got {self.num_joints}.")
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"`gain` must be in (0, 1]. Got {self.gain}.")
        if self.initial_state is not None and len(self.initial_state) != self.num_joints:
            raise ValueError(
                f"`initial_state` must have num_joints={self.num_joints} values. Got {len(self.initial_state)}."
            )
        for name, shape in self.image_shapes.items():
            if len(shape) != 2 or min(shape) < 4:
                raise ValueError(f"`image_shapes[{name!r}]` must be (height, width) with both >= 4. Got {shape}.")


class SimArm(Robot):
    """The simulated arm (see the module docstring for its dynamics and cameras).

    Position-controlled, so it declares LeRobot's position hold (`supports_position_hold`): while an engine
    withholds motion (RTC start-up, a remote round trip), `lerobot-rollout` re-sends the last applied targets
    (`send_action` returns every joint's clipped target, as the hold needs). Those re-sent targets reach
    `send_action`, so they are in `action_log` too. Remote rollouts (`--inference.type=remote`) require a hold.
    """

    config_class = SimArmConfig
    name = SIM_ARM
    supports_position_hold = True

    def __init__(self, config: SimArmConfig):
        super().__init__(config)
        self.config = config
        self.joints = joint_names(config.num_joints)
        # Only the count matters to LeRobot (`len(robot.cameras)` sizes the image-writer threads).
        self.cameras = {name: tuple(shape) for name, shape in config.image_shapes.items()}
        self._state = self._initial_state()
        self._connected = False
        self._steps = 0
        self._log = None

    def _initial_state(self) -> np.ndarray:
        if self.config.initial_state is not None:
            return np.asarray(self.config.initial_state, dtype=np.float32)
        rng = np.random.default_rng(self.config.seed)
        return rng.uniform(-0.5, 0.5, self.config.num_joints).astype(np.float32)

    @property
    def observation_features(self) -> dict[str, Any]:
        return {
            **{j: float for j in self.joints},
            **{cam: (h, w, 3) for cam, (h, w) in self.config.image_shapes.items()},
        }

    @property
    def action_features(self) -> dict[str, type]:
        return {j: float for j in self.joints}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        self._state = self._initial_state()
        self._steps = 0
        if self.config.action_log is not None:
            Path(self.config.action_log).parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.config.action_log, "a", encoding="utf-8")  # noqa: SIM115 (closed in disconnect)
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_observation(self) -> dict[str, Any]:
        self._check_connected()
        obs: dict[str, Any] = {j: float(v) for j, v in zip(self.joints, self._state, strict=True)}
        for k, (cam, (h, w)) in enumerate(self.config.image_shapes.items()):
            obs[cam] = render_frame(self._state, h, w, k)
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Move every joint a `gain` fraction towards its clipped command; return the clipped command."""
        self._check_connected()
        missing = [j for j in self.joints if j not in action]
        if missing:
            raise KeyError(f"{self.name} expects an action for every joint {self.joints}; missing {missing}. Got {sorted(action)}.")
        target = np.array([float(action[j]) for j in self.joints], dtype=np.float32)
        if not np.isfinite(target).all():
            raise ValueError(f"{self.name} received a non-finite action {target.tolist()}.")
        lim = self.config.joint_limit
        target = np.clip(target, -lim, lim)
        self._state = (self._state + self.config.gain * (target - self._state)).astype(np.float32)
        self._steps += 1
        if self._log is not None:
            entry = {"step": self._steps, "t": time.monotonic(), "action": target.tolist(), "state": self._state.tolist()}
            self._log.write(json.dumps(entry) + "\n")
            self._log.flush()
        return {j: float(v) for j, v in zip(self.joints, target, strict=True)}

    def disconnect(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        if self._log is not None:
            self._log.close()
            self._log = None
        self._connected = False

    def _check_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first.")


# ---- teleoperator --------------------------------------------------------------------------------------------


@TeleoperatorConfig.register_subclass(SIM_LEADER)
@dataclass(kw_only=True)
class SimLeaderConfig(TeleoperatorConfig):
    """Args:
    num_joints: Must match the arm's `num_joints`.
    amplitude: Joint command k at call n is amplitude * sin(2 pi n / period_steps + 0.9 k).
    period_steps: Period of the trajectory in `get_action` calls.
    """

    num_joints: int = 4
    amplitude: float = 0.8
    period_steps: int = 40

    def __post_init__(self):
        if self.num_joints < 1 or self.period_steps < 1:
            raise ValueError(
                f"`num_joints` and `period_steps` must be >= 1. Got {self.num_joints} and {self.period_steps}."
            )


class SimLeader(Teleoperator):
    """A scripted leader arm: a deterministic multi-joint sine trajectory, one step per `get_action`."""

    config_class = SimLeaderConfig
    name = SIM_LEADER

    def __init__(self, config: SimLeaderConfig):
        super().__init__(config)
        self.config = config
        self.joints = joint_names(config.num_joints)
        self._connected = False
        self._calls = 0

    @property
    def action_features(self) -> dict[str, type]:
        return {j: float for j in self.joints}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        self._calls = 0
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_action(self) -> dict[str, float]:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first.")
        c = self.config
        phase = 2.0 * math.pi * self._calls / c.period_steps
        self._calls += 1
        return {j: c.amplitude * math.sin(phase + 0.9 * k) for k, j in enumerate(self.joints)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """No motors to drive."""

    def disconnect(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self._connected = False


__all__ = ["SIM_ARM", "SIM_LEADER", "SimArm", "SimArmConfig", "SimLeader", "SimLeaderConfig", "joint_names", "render_frame"]
