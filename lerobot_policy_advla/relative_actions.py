"""Chunk-relative end-effector actions for ADVLA, as two registered LeRobot processor steps.

ADVLA trains either on absolute end-effector targets (the canonical xArm dataset stores those, see
`docs/xarm.md`) or on *chunk-relative* deltas: every action of a predicted chunk is expressed relative to
the end-effector pose of the observation the chunk was predicted from.

Convention (one place, used by both steps and by `lerobot_policy_advla.xarm.stats`):
    layout   action (B, H, A) and state (B, S) with A, S >= 7: [x, y, z, roll, pitch, yaw, gripper, ...].
             Position in metres; roll/pitch/yaw in radians in xArm's RPY convention,
             R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (extrinsic "xyz", scipy `Rotation.from_euler("xyz", ...)`).
    position dp_t = p_t - p_0 in the robot base frame (position_frame="base", the default), or
             dp_t = R_0^T (p_t - p_0) in the tool frame of the state (position_frame="tool").
    rotation dR_t = R_0^T @ R_t, the rotation from the state's tool frame to the target's, composed (never
             Euler differences) and stored as a rotation vector (axis * angle, |angle| <= pi), which has no
             gimbal lock and no +-pi wrap for the small rotations inside a chunk.
    other    dims 6.. (the gripper opening fraction, anything after it) stay absolute.
    inverse  p_t = p_0 + dp_t (or p_0 + R_0 dp_t), R_t = R_0 @ dR_t; the RPY of R_t is unwrapped
             along the chunk starting from the state's RPY, so an absolute chunk that continued smoothly
             through +-pi in the dataset comes back on the same branch (round trip exact to ~1e-12 in
             float64).

Pipeline placement: the relative step works on *raw* units, so it must run BEFORE the normalizer in the
preprocessor, and the absolute step AFTER the unnormalizer in the postprocessor (OpenPI / LeRobot pi05
order: raw -> relative -> normalize -> model -> unnormalize -> absolute). Normalization statistics must then
be statistics of the deltas, not of the absolute actions: `lerobot_policy_advla.xarm.stats` computes
them with exactly this math and writes them into the dataset's `meta/stats.json`.

State hand-over mirrors LeRobot's `RelativeActionsProcessorStep` / `AbsoluteActionsProcessorStep`
(`lerobot/processor/relative_action_processor.py`), which these steps subclass: the pre step caches the
raw state of every observation it sees, and the post step reads it through its `relative_step`
reference. Subclassing means LeRobot's `make_pre_post_processors(pretrained_path=...)` re-wires that
reference after a reload (`_reconnect_relative_absolute_steps` matches by isinstance). One departure:
LeRobot's post step uses the *latest* cached state unless a caller binds the policy's action queue to it
(LeRobot 0.7's `bind_relative_anchor`), which is wrong for per-step actions popped from a queue after the
observation changed. With `n_action_steps` set (the policy's runtime value when LeRobot's
`make_pre_post_processors` loads the processors for it), `ChunkAbsoluteActionsStep` latches the state at the
first action of every chunk and keeps it for the chunk's `n_action_steps` actions, whoever calls it.

LeRobot's own helpers for its additive relative actions (`to_relative_actions`, the RTC prefix
re-anchoring in `lerobot.policies.rtc.reanchor_relative_rtc_prefix`) would silently apply plain
subtraction to these steps; `_build_mask`, which they all go through, raises instead.

This module must stay light (torch + lerobot.processor): LeRobot imports every plugin in every CLI.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
)
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.utils.constants import OBS_STATE

__all__ = [
    "POSE_DIM",
    "ChunkAbsoluteActionsStep",
    "ChunkRelativeActionsStep",
    "make_relative_action_steps",
    "quat_to_rpy",
    "quat_to_rotvec",
    "reset_chunk_anchors",
    "rotvec_to_quat",
    "rpy_to_quat",
    "to_chunk_absolute",
    "to_chunk_relative",
    "unwrap_along_chunk",
]

POSE_DIM = 6  # x, y, z, roll, pitch, yaw; everything after it stays absolute
PositionFrame = Literal["base", "tool"]
_TWO_PI = 2.0 * math.pi


# --- Quaternion helpers (w, x, y, z), float64 inside -------------------------------------------------


def rpy_to_quat(rpy: Tensor) -> Tensor:
    """xArm RPY (..., 3) -> unit quaternion (..., 4) as (w, x, y, z); R = Rz(yaw) Ry(pitch) Rx(roll)."""
    half = rpy * 0.5
    cr, cp, cy = torch.cos(half).unbind(-1)
    sr, sp, sy = torch.sin(half).unbind(-1)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return torch.stack([w, x, y, z], dim=-1)


def quat_to_rpy(q: Tensor) -> Tensor:
    """Unit quaternion (..., 4) (w, x, y, z) -> xArm RPY (..., 3), roll/yaw in (-pi, pi], |pitch| <= pi/2.

    Pitch uses atan2(-R20, hypot(R00, R10)) rather than asin(-R20), which keeps full precision near
    pitch = +-pi/2.
    """
    w, x, y, z = q.unbind(-1)
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    roll = torch.atan2(r21, r22)
    pitch = torch.atan2(-r20, torch.hypot(r00, r10))
    yaw = torch.atan2(r10, r00)
    return torch.stack([roll, pitch, yaw], dim=-1)


def _quat_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def _quat_conj(q: Tensor) -> Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def _rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    qv = torch.cat([torch.zeros_like(v[..., :1]), v], dim=-1)
    return _quat_mul(_quat_mul(q, qv), _quat_conj(q))[..., 1:]


def quat_to_rotvec(q: Tensor) -> Tensor:
    """Unit quaternion (..., 4) -> rotation vector (..., 3) with angle in [0, pi].

    Uses angle = 2 atan2(|v|, w) after flipping to w >= 0, which is stable at every angle, and the
    series angle / sin(angle / 2) ~ 2 + angle^2 / 12 near zero.
    """
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    sin_half = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    small = sin_half < 1e-8
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12), angle / torch.where(small, 1.0, sin_half))
    return v * scale


def rotvec_to_quat(rotvec: Tensor) -> Tensor:
    """Rotation vector (..., 3) -> unit quaternion (..., 4) (w, x, y, z)."""
    angle = torch.linalg.vector_norm(rotvec, dim=-1, keepdim=True)
    small = angle < 1e-8
    # sin(angle/2)/angle ~ 1/2 - angle^2/48 near zero.
    safe = torch.where(small, 1.0, angle)
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(0.5 * safe) / safe)
    return torch.cat([torch.cos(0.5 * angle), rotvec * k], dim=-1)


def unwrap_along_chunk(angles: Tensor, reference: Tensor) -> Tensor:
    """Shift each angle by 2 pi k so the sequence is continuous, starting next to `reference`.

    Args:
        angles: (B, H, 3) angles, each already correct modulo 2 pi.
        reference: (B, 3) angles the first step must be closest to (the state's RPY).

    Returns:
        (B, H, 3): `np.unwrap` along H with `reference` prepended (and dropped again).
    """
    seq = torch.cat([reference.unsqueeze(1), angles], dim=1)  # (B, H+1, 3)
    steps = seq.diff(dim=1)  # (B, H, 3)
    steps = steps - _TWO_PI * torch.round(steps / _TWO_PI)
    return reference.unsqueeze(1) + steps.cumsum(dim=1)  # (B, H, 3)


# --- Chunk conversions --------------------------------------------------------------------------------


def _check_shapes(actions: Tensor, state: Tensor) -> None:
    if actions.ndim != 3 or state.ndim != 2 or actions.shape[0] != state.shape[0]:
        raise ValueError(
            f"Expected actions (B, H, A) and state (B, S) with the same B. Got actions {tuple(actions.shape)} "
            f"and state {tuple(state.shape)}."
        )
    if actions.shape[-1] < POSE_DIM or state.shape[-1] < POSE_DIM:
        raise ValueError(
            f"Chunk-relative actions need the end-effector layout [x, y, z, roll, pitch, yaw, ...] "
            f"(>= {POSE_DIM} dims) in both action and state. Got action dim {actions.shape[-1]}, "
            f"state dim {state.shape[-1]}."
        )


def to_chunk_relative(actions: Tensor, state: Tensor, position_frame: PositionFrame = "base") -> Tensor:
    """Absolute end-effector chunk -> deltas relative to the state (module docstring's convention).

    Args:
        actions: (B, H, A) absolute targets [x, y, z, roll, pitch, yaw, gripper, ...].
        state: (B, S) the observation's end-effector state, same layout for its first 6 dims.
        position_frame: "base" (dp = p_t - p_0) or "tool" (dp = R_0^T (p_t - p_0)).

    Returns:
        (B, H, A) [dx, dy, dz, rx, ry, rz, gripper, ...] in the dtype of `actions`.
    """
    _check_shapes(actions, state)
    a = actions.to(torch.float64)
    s = state.to(device=actions.device, dtype=torch.float64)
    q0 = rpy_to_quat(s[:, 3:POSE_DIM]).unsqueeze(1)  # (B, 1, 4)
    q0_inv = _quat_conj(q0)
    dp = a[..., :3] - s[:, None, :3]  # (B, H, 3)
    if position_frame == "tool":
        dp = _rotate(q0_inv.expand(*dp.shape[:-1], 4), dp)
    dq = _quat_mul(q0_inv, rpy_to_quat(a[..., 3:POSE_DIM]))  # (B, H, 4)
    out = torch.cat([dp, quat_to_rotvec(dq), a[..., POSE_DIM:]], dim=-1)
    return out.to(actions.dtype)


def to_chunk_absolute(
    deltas: Tensor,
    state: Tensor,
    position_frame: PositionFrame = "base",
    rpy_reference: Tensor | None = None,
) -> Tensor:
    """Inverse of `to_chunk_relative`.

    Args:
        deltas: (B, H, A) [dx, dy, dz, rx, ry, rz, gripper, ...].
        state: (B, S) the state the chunk was predicted from.
        position_frame: must match the one used by `to_chunk_relative`.
        rpy_reference: (B, 3) angles the first step is unwrapped towards; the state's RPY if None.
            (Per-step use passes the previous output's RPY.)

    Returns:
        (B, H, A) absolute targets, RPY continuous along H.
    """
    _check_shapes(deltas, state)
    d = deltas.to(torch.float64)
    s = state.to(device=deltas.device, dtype=torch.float64)
    q0 = rpy_to_quat(s[:, 3:POSE_DIM]).unsqueeze(1)  # (B, 1, 4)
    dp = d[..., :3]
    if position_frame == "tool":
        dp = _rotate(q0.expand(*dp.shape[:-1], 4), dp)
    p = s[:, None, :3] + dp  # (B, H, 3)
    rpy = quat_to_rpy(_quat_mul(q0.expand(*dp.shape[:-1], 4), rotvec_to_quat(d[..., 3:POSE_DIM])))
    ref = s[:, 3:POSE_DIM] if rpy_reference is None else rpy_reference.to(s)
    rpy = unwrap_along_chunk(rpy, ref)
    out = torch.cat([p, rpy, d[..., POSE_DIM:]], dim=-1)
    return out.to(deltas.dtype)


def _as_batch_state(state: Tensor) -> Tensor:
    """(S,) -> (1, S); (B, T, S) (observation history) -> its last step (B, S)."""
    if state.ndim == 1:
        return state.unsqueeze(0)
    if state.ndim == 3:
        return state[:, -1]
    return state


# --- Processor steps ----------------------------------------------------------------------------------


@ProcessorStepRegistry.register(name="advla_chunk_relative_actions")
@dataclass
class ChunkRelativeActionsStep(RelativeActionsProcessorStep):
    """Pre step: absolute end-effector action chunk -> chunk-relative deltas (see module docstring).

    Runs on raw units, BEFORE the normalizer. Caches the raw state of every observation (also when
    disabled or when the transition has no action, i.e. at inference) for `ChunkAbsoluteActionsStep`.

    Attributes:
        enabled: convert actions; when False the step only caches the state.
        state_key: observation key holding the end-effector state.
        position_frame: "base" or "tool" (see module docstring).
    """

    enabled: bool = False
    state_key: str = OBS_STATE
    position_frame: PositionFrame = "base"

    def __post_init__(self) -> None:
        if self.position_frame not in ("base", "tool"):
            raise ValueError(f"`position_frame` must be 'base' or 'tool'. Got {self.position_frame!r}.")

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        state = observation.get(self.state_key)
        if state is not None:
            self._last_state = state.detach().clone()  # raw units: later steps (the normalizer) must not alias it
        if not self.enabled:
            return transition
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        if state is None:
            raise KeyError(
                f"ChunkRelativeActionsStep needs observation[{self.state_key!r}] next to the action to express "
                f"the chunk relative to it. Observation keys: {sorted(observation)}."
            )
        chunk = action if action.ndim == 3 else action.unsqueeze(1)  # (B, H, A)
        relative = to_chunk_relative(chunk, _as_batch_state(state), self.position_frame)
        new_transition = transition.copy()
        new_transition[TransitionKey.ACTION] = relative if action.ndim == 3 else relative.squeeze(1)
        return new_transition

    def _build_mask(self, action_dim: int) -> list[bool]:
        raise NotImplementedError(
            "ADVLA chunk-relative actions compose rotations; LeRobot's additive relative-action helpers "
            "(to_relative_actions, RTC prefix re-anchoring) would silently subtract Euler angles. Use "
            "lerobot_policy_advla.relative_actions.to_chunk_relative / to_chunk_absolute instead."
        )

    def get_config(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "state_key": self.state_key, "position_frame": self.position_frame}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="advla_chunk_absolute_actions")
@dataclass
class ChunkAbsoluteActionsStep(AbsoluteActionsProcessorStep):
    """Post step: chunk-relative deltas -> absolute end-effector targets. Runs AFTER the unnormalizer.

    The reference state is the one cached by `relative_step`:
      - action (B, H, A), a whole chunk: the latest cached state, i.e. the observation that was just
        preprocessed to predict it;
      - action (B, A), one step popped from the policy's queue: with `n_action_steps` set, the state
        cached when the first action of the current chunk came through, kept for `n_action_steps`
        calls (the policy's queue length: a processor loaded for a policy through LeRobot's
        `make_pre_post_processors(config, pretrained_path=...)` takes the config's runtime
        `n_action_steps`, `processor_advla.RUNTIME_POST_OVERRIDES`; where lerobot-rollout binds the policy's
        queue, a chunk starts when the queue was refilled, and a queue of another length raises). The count
        must restart with every episode, as the policy's queue does: `reset()` (LeRobot's rollout engines call `postprocessor.reset()`), or
        `reset_chunk_anchors()` from the policy's own `reset()` for loops that only reset the policy
        (`lerobot-eval`). With `n_action_steps=None` the latest cached state is used, which is only
        right when a new chunk is predicted at every step.

    Attributes:
        enabled: convert actions; when False the step passes actions through.
        n_action_steps: the policy's `n_action_steps` (actions executed per predicted chunk), or None.
        relative_step: the paired pre step (re-wired by LeRobot after `from_pretrained`).
    """

    enabled: bool = False
    n_action_steps: int | None = None
    relative_step: ChunkRelativeActionsStep | None = field(default=None, repr=False)
    _anchor: Tensor | None = field(default=None, init=False, repr=False)
    _prev_rpy: Tensor | None = field(default=None, init=False, repr=False)
    _steps_in_chunk: int = field(default=0, init=False, repr=False)
    _queued_last: int | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"`n_action_steps` must be >= 1 or None. Got {self.n_action_steps}.")
        _LIVE_ABSOLUTE_STEPS[id(self)] = self

    def _cached_state(self) -> Tensor:
        if self.relative_step is None:
            raise RuntimeError(
                "ChunkAbsoluteActionsStep needs its paired ChunkRelativeActionsStep (relative_step is None). "
                "Build both with make_relative_action_steps(), or load them with LeRobot's "
                "make_pre_post_processors(), which re-wires the pair."
            )
        state = self.relative_step.get_cached_state()
        if state is None:
            raise RuntimeError(
                "ChunkAbsoluteActionsStep found no cached state: run the preprocessor on the observation "
                "before postprocessing the actions predicted from it."
            )
        return _as_batch_state(state)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if not self.enabled:
            return transition
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        new_transition = transition.copy()
        if action.ndim == 3:
            new_transition[TransitionKey.ACTION] = to_chunk_absolute(
                action, self._cached_state(), self.relative_step.position_frame
            )
            return new_transition
        new_transition[TransitionKey.ACTION] = self._one_step(action)
        return new_transition

    def _queued_actions(self) -> int | None:
        """The policy's queue length after it popped this action, when LeRobot bound the queue to the pre step
        (`bind_relative_anchor`, lerobot-rollout's sync engine); None otherwise."""
        count = getattr(self.relative_step, "_count_queued_actions", None)
        return None if count is None else int(count())

    def _one_step(self, action: Tensor) -> Tensor:
        """(B, A) delta -> (B, A) absolute, against the latched chunk anchor.

        A chunk starts at the first call, after `reset()`, and then every `n_action_steps` calls; where the
        policy's queue is bound (`_queued_actions`), whenever the queue did not shrink since the last call
        (it was refilled: a new chunk, also after `drop_queued_actions`). There a chunk that starts with
        other than `n_action_steps - 1` actions left in the queue means the policy runs another
        `n_action_steps` than this step counts, and raises.
        """
        queued = self._queued_actions()
        if queued is not None:
            new_chunk = self._anchor is None or self._queued_last is None or queued >= self._queued_last
            if new_chunk and self.n_action_steps is not None and queued + 1 != self.n_action_steps:
                raise ValueError(
                    f"ChunkAbsoluteActionsStep keeps a chunk's anchor for n_action_steps={self.n_action_steps} "
                    f"actions, but the policy's queue holds {queued + 1} per chunk (its n_action_steps): the "
                    f"actions after the first {min(queued + 1, self.n_action_steps)} of a chunk would be made "
                    "absolute against the wrong state. Expected the postprocessor's advla_chunk_absolute_actions "
                    "n_action_steps to equal the policy's. Fix: load the processors with LeRobot's "
                    "make_pre_post_processors(policy.config, pretrained_path=...) (it passes the policy's "
                    "n_action_steps), or pass postprocessor_overrides={'advla_chunk_absolute_actions': "
                    f"{{'n_action_steps': {queued + 1}}}}}."
                )
            self._queued_last = queued
        else:
            new_chunk = (
                self.n_action_steps is None or self._anchor is None or self._steps_in_chunk >= self.n_action_steps
            )
        if new_chunk:
            self._anchor = self._cached_state().detach().clone()
            self._prev_rpy = None
            self._steps_in_chunk = 0
        out = to_chunk_absolute(
            action.unsqueeze(1), self._anchor, self.relative_step.position_frame, self._prev_rpy
        ).squeeze(1)
        self._prev_rpy = out[:, 3:POSE_DIM].detach().to(torch.float64)
        self._steps_in_chunk += 1
        return out

    def reset(self) -> None:
        self._anchor = None
        self._prev_rpy = None
        self._steps_in_chunk = 0
        self._queued_last = None

    def get_config(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "n_action_steps": self.n_action_steps}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


_LIVE_ABSOLUTE_STEPS: weakref.WeakValueDictionary[int, ChunkAbsoluteActionsStep] = weakref.WeakValueDictionary()


def reset_chunk_anchors() -> None:
    """Restart the per-step chunk count of every live `ChunkAbsoluteActionsStep` in this process.

    For the policy's `reset()`: `lerobot-eval` resets the policy (emptying its action queue) at the start
    of every rollout but not the postprocessor, so the post step would otherwise keep the previous
    episode's anchor for the rest of an unfinished chunk. Two policies stepped alternately in one process
    would reset each other's count; nothing else is affected.
    """
    for step in list(_LIVE_ABSOLUTE_STEPS.values()):
        step.reset()


def make_relative_action_steps(
    enabled: bool,
    state_key: str = OBS_STATE,
    position_frame: PositionFrame = "base",
    n_action_steps: int | None = None,
) -> tuple[ChunkRelativeActionsStep, ChunkAbsoluteActionsStep]:
    """The paired (pre, post) steps. Put `pre` before the normalizer and `post` after the unnormalizer.

    Both steps are always returned (disabled ones pass actions through), so a checkpoint's processor
    JSON has the same shape whatever the action frame, and overrides can switch it.

    EXAMPLE (processor_advla.py):
        pre, post = make_relative_action_steps(
            enabled=config.action_frame == "chunk_relative", n_action_steps=config.n_action_steps
        )
        input_steps = [rename, to_batch, pre, normalize, ...]
        output_steps = [unnormalize, post, to_cpu]
    """
    pre = ChunkRelativeActionsStep(enabled=enabled, state_key=state_key, position_frame=position_frame)
    post = ChunkAbsoluteActionsStep(enabled=enabled, n_action_steps=n_action_steps, relative_step=pre)
    return pre, post
