"""Comparisons of stored outputs that hold on any CPU: continuous values within a tolerance relative to the
signal, discrete values exactly (a near-tie is a visible skip, never a silent pass).

torch picks its vectorized CPU kernels by instruction set (AVX-512, AVX2, NEON, `ATEN_CPU_CAPABILITY=default`), so
float32 results differ in their last bits from one CPU to another; on one machine the same code reproduces the same
bits. The stored outputs of `tests/test_golden.py` and `tests/test_checkpoint_061.py` were written on one CPU and
must pass on every contributor's and every CI runner's.

Measured spread (the golden generator and the 0.6.1 checkpoints run natively on an AVX2 box, under
`ATEN_CPU_CAPABILITY=default`, and against the files written on an AVX-512 box; largest difference over every case,
relative to the per-sample signal): chunks and drafts 5.7e-7, verify scores 7e-7, learned-head scores 6.9e-7,
coherence distances 4.3e-7, drafter confidence 2.2e-7, losses 3.6e-7; the score margins move by 5.7e-6 absolute
(3e-7 of the scores they separate). Every discrete output (chosen draft, adaptive agreement, AR texts and validity,
masked drafts' bins) was identical in all three settings.

- `RTOL` = 1e-5 (14x the largest spread): |got - want| <= RTOL * max|want[b]|, with b the leading (batch) index:
  each sample's tolerance is relative to that sample's own signal, so a sample with huge values (an AR chunk
  decoded from a runaway coefficient) does not loosen another's.
- A chosen index, an agreement flag or an AR token may differ only where the stored decision was a near-tie: its
  margin below `TIE_RTOL` of the signal it separates. Such a case is skipped with the margin in the reason
  (`pytest -rs` lists it); outside a near-tie a differing decision fails.
- `ADVLA_BITWISE=1` makes every comparison bit for bit (rtol = 0, ties not excused): the refactor guard, for
  the machine that wrote the files (`python tests/fixtures/make_golden.py` rewrites them on yours first).
"""

from __future__ import annotations

import json
import math
import os

import pytest
import torch
from torch import Tensor

BITWISE = os.environ.get("ADVLA_BITWISE", "") not in ("", "0")
RTOL = 0.0 if BITWISE else 1e-5
TIE_RTOL = 0.0 if BITWISE else 1e-4  # a decision whose margin is below this fraction of its signal is a near-tie
DIAG_RTOL = 0.0 if BITWISE else 1e-4  # floats in diagnostics JSON (perplexities = exp(score): errors grow)


class NearTie(Exception):
    """A stored discrete decision was a near-tie and came out otherwise here: skip, saying so."""


def sample_scale(want: Tensor) -> Tensor:
    """max |want| per leading index (NaN ignored), shaped to broadcast against `want`; a 0-d tensor: |want|."""
    mag = want.detach().double().abs().nan_to_num(0.0, posinf=0.0, neginf=0.0)
    if mag.ndim == 0:
        return mag
    return mag.reshape(mag.shape[0], -1).amax(1).reshape(-1, *([1] * (mag.ndim - 1)))


def assert_close_to_signal(got, want: Tensor, where: str, *, rtol: float = RTOL, scale: Tensor | None = None):
    """Continuous tensors: same shape, dtype and NaN/inf pattern, |got - want| <= rtol * scale.

    `scale` defaults to `sample_scale(want)`; pass another (broadcastable) one where a value is a difference of
    larger ones (a score margin: the scores it separates).
    """
    assert isinstance(got, Tensor), f"{where}: expected a tensor, got {type(got).__name__}"
    assert got.shape == want.shape and got.dtype == want.dtype, (
        f"{where}: expected shape {tuple(want.shape)} {want.dtype}, got {tuple(got.shape)} {got.dtype}")
    if not want.is_floating_point():
        assert torch.equal(got, want), f"{where}: expected {want.tolist()}, got {got.tolist()}"
        return
    g, w = got.detach().double(), want.detach().double()
    finite = torch.isfinite(w)
    assert torch.equal(torch.isfinite(g), finite) and torch.equal(g.isnan(), w.isnan()) and torch.equal(
        g[~finite & ~w.isnan()], w[~finite & ~w.isnan()]), f"{where}: NaN/inf pattern differs"
    if not want.numel():
        return
    s = sample_scale(want) if scale is None else scale.detach().double()
    err = (g - w).abs().where(finite, torch.zeros((), dtype=torch.float64))
    tol = rtol * s
    bad = err > tol
    if bool(bad.any()):
        idx = tuple(i[0].item() for i in bad.nonzero(as_tuple=True))
        ratio = (err / tol.clamp_min(1e-300)).max().item()
        raise AssertionError(
            f"{where}: {int(bad.sum())} of {want.numel()} values differ beyond rtol={rtol:g} of the signal "
            f"(worst {ratio:.3g}x the tolerance; at {idx}: got {g[idx].item():.9g}, expected {w[idx].item():.9g}, "
            f"signal {s.expand_as(w)[idx].item():.3g}). A kernel difference is below 1e-6 of the signal "
            f"(tests/tolerance.py); this is a change of behaviour.")


def assert_decision(got: Tensor, want: Tensor, where: str, margin: Tensor | None,
                    signal: Tensor | float | None) -> None:
    """Discrete per-sample decisions (B,) equal, except a sample whose stored margin (B,) is below TIE_RTOL * signal
    (a (B,) tensor or one number for all): there a different decision raises `NearTie` (the caller skips, reporting
    it); anywhere else it fails, naming the samples and margins."""
    assert isinstance(got, Tensor) and got.shape == want.shape, f"{where}: expected shape {tuple(want.shape)}"
    differ = got != want
    if not bool(differ.any()):
        return
    if margin is not None and signal is not None and not BITWISE:
        margin = margin.detach().double()
        signal = torch.as_tensor(signal, dtype=torch.float64).expand_as(margin)
        tie = margin.abs() <= TIE_RTOL * signal
        if bool(tie[differ].all()):
            raise NearTie(f"{where}: samples {differ.nonzero().flatten().tolist()} decided {got[differ].tolist()} "
                          f"instead of {want[differ].tolist()} on a near-tie (stored margin "
                          f"{margin[differ].tolist()} <= {TIE_RTOL:g} x signal {signal[differ].tolist()})")
    raise AssertionError(f"{where}: expected {want.tolist()}, got {got.tolist()} (margins "
                         f"{None if margin is None else margin.tolist()}: not a near-tie)")


def assert_json_close(got: str | dict | list, want: str | dict | list, where: str, *, rtol: float = DIAG_RTOL):
    """Diagnostics as JSON text or parsed values: strings, ints and bools equal; floats within rtol of
    max(|value|, the largest |float| under the same top-level key)."""
    g = json.loads(got) if isinstance(got, str) else got
    w = json.loads(want) if isinstance(want, str) else want

    def floats(x):
        if isinstance(x, float):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from floats(v)
        elif isinstance(x, list):
            for v in x:
                yield from floats(v)

    def walk(a, b, path, scale):
        if isinstance(b, float):
            assert isinstance(a, (float, int)) and not isinstance(a, bool), f"{path}: expected {b!r}, got {a!r}"
            if math.isnan(b) or math.isinf(b):
                assert a == b or (math.isnan(b) and math.isnan(a)), f"{path}: expected {b!r}, got {a!r}"
                return
            tol = rtol * max(abs(b), scale)
            assert abs(a - b) <= tol, f"{path}: expected {b!r}, got {a!r} (tolerance {tol:.3g})"
        elif isinstance(b, dict):
            assert isinstance(a, dict) and a.keys() == b.keys(), f"{path}: keys {sorted(a)} != {sorted(b)}"
            for k in b:
                walk(a[k], b[k], f"{path}.{k}", scale)
        elif isinstance(b, list):
            assert isinstance(a, list) and len(a) == len(b), f"{path}: expected {b!r}, got {a!r}"
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                walk(x, y, f"{path}[{i}]", scale)
        else:
            assert a == b and type(a) is type(b), f"{path}: expected {b!r}, got {a!r}"

    if isinstance(w, dict):
        assert isinstance(g, dict) and g.keys() == w.keys(), f"{where}: keys {sorted(g)} != {sorted(w)}"
        for k in w:
            walk(g[k], w[k], f"{where}.{k}", max((abs(v) for v in floats(w[k]) if math.isfinite(v)), default=0.0))
    else:
        walk(g, w, where, max((abs(v) for v in floats(w) if math.isfinite(v)), default=0.0))


def skip_near_tie(fn):
    """Run `fn()`; a `NearTie` becomes a pytest skip whose reason names the decision and its margin."""
    try:
        return fn()
    except NearTie as e:
        pytest.skip(f"near-tie, not a failure: {e}")
