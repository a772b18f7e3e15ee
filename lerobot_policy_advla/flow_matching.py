"""Flow-matching math for the action expert (pure functions, no parameters).

Convention (LeRobot / openpi, used everywhere in this package; never mix with the paper's mirrored form):
    x_t = t * noise + (1 - t) * actions          t = 1 is pure noise, t = 0 is data
    u   = noise - actions                        the velocity target, dx_t/dt
    sampling integrates dx = v dt from t = 1 down to t = 0 (`euler_integrate`, dt = -1 / num_steps).
The paper writes A^tau = tau * A + (1 - tau) * eps with target A - eps, i.e. tau = 1 - t.

The sampler and the time distribution are LeRobot's own primitives, re-exported here.
"""

from __future__ import annotations

import torch
from lerobot.policies.common.flow_matching import euler_integrate, sample_time_beta
from torch import Tensor

__all__ = ["euler_integrate", "integrate_from", "sample_time_beta", "interpolate", "velocity_target", "masked_mse",
           "sample_noise"]


def interpolate(actions: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """x_t for actions, noise (N, H, A) and t (N,)."""
    t = t[:, None, None].to(actions.dtype)
    return t * noise + (1.0 - t) * actions  # (N, H, A)


def velocity_target(actions: Tensor, noise: Tensor) -> Tensor:
    """u = noise - actions, (N, H, A)."""
    return noise - actions


def masked_mse(pred: Tensor, target: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """Mean squared error over the valid steps. pred, target (N, H, A); is_pad (N, H) bool, True = ignore."""
    err = (pred - target).pow(2)  # (N, H, A)
    if is_pad is None:
        return err.mean()
    valid = (~is_pad).to(err.dtype)[..., None]  # (N, H, 1)
    denom = (valid.sum() * err.shape[-1]).clamp_min(1.0)
    return (err * valid).sum() / denom


def sample_noise(shape: tuple[int, ...], *, device, dtype=torch.float32, generator: torch.Generator | None = None) -> Tensor:
    """Standard normal noise, reproducible with `generator` (drawn on the generator's device, then moved)."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device, dtype=dtype).to(device)


def integrate_from(denoise_fn, x_t: Tensor, t_start: float, num_steps: int) -> Tensor:
    """Euler integration from t = `t_start` (in (0, 1]) down to 0 in `num_steps` steps of size t_start/num_steps.

    LeRobot's `euler_integrate` always starts at t = 1; here it runs on the rescaled time s = t / t_start, whose
    velocity is t_start * v(x, t_start * s). With t_start = 1 this is `euler_integrate` itself; with
    t_start = k / n and k steps it visits exactly the last k times of an n-step integration.
    """
    if not 0 < t_start <= 1:
        raise ValueError(f"t_start must be in (0, 1]. Got {t_start!r}.")
    return euler_integrate(lambda x, s: t_start * denoise_fn(x, s * t_start), x_t, num_steps)
