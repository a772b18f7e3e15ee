"""Action codecs: a normalized action chunk (H, A) <-> one line of text the VLM tokenizes.

Textual FAST (method.md section 4): orthonormal DCT-II over time per action dim, times
`scale`, rounded, flattened frequency-major (index k*A + d), trailing zeros dropped, written as signed decimals.
The ablation codec `bins_*` is VLA-0 style: each value clipped to [-1, 1] -> one of `num_bins` uniform bins,
written time-major (index h*A + d), always exactly H*A numbers.

Everything here is stateless: horizon, action dim and scale are arguments (the codec classes hold only those
settings). Malformed text is reported through `valid`, and its actions are NaN, never a silent zero chunk.
Text carries no device: decoded actions are float32 on the CPU; move them where needed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import torch

# Convention: a chunk is its integers, each followed by SEPARATOR, then END_MARKER: "12 -3 0 5 1 |".
#   A Textual FAST chunk whose coefficients are all zero is END_MARKER alone: "|".
# Convention: an integer is canonical decimal: "0", or an optional "-" then [1-9][0-9]*. No "+", "-0",
#   leading zeros, or magnitude above `max_abs` (the module functions: MAX_ABS_INT, int64-safe; the
#   TextualFastCodec: `max_coefficient`, what a chunk within `max_action` can produce). The bins codec has no "-".
# Convention: characters of WHITESPACE are allowed (and ignored) before the first integer and after
#   END_MARKER; anywhere else (a double space, a tab between numbers) the text is malformed.
END_MARKER = "|"
SEPARATOR = " "
WHITESPACE = " \t\n\r"
MAX_ABS_INT = 2**63 - 1
MAX_ACTION = 10.0  # TextualFastCodec's default bound on a decoded normalized action |a| (normalized data: |a| ~ 1)
CodecName = Literal["textual_fast", "bins"]


@dataclass(frozen=True)
class DecodedActions:
    """What a codec's decode returns; `valid` is the only truth about which rows parsed."""

    actions: torch.Tensor  # (B, H, A) float32, CPU; rows with valid=False are all NaN
    valid: torch.Tensor  # (B,) bool


# ----------------------------------------------------------------------------------------- argument checks


def _check_dims(horizon: int, action_dim: int) -> int:
    for name, v in (("horizon", horizon), ("action_dim", action_dim)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"`{name}` must be an int >= 1 (the chunk is (H, A)). Got {v!r}.")
    return horizon * action_dim


def _check_actions(actions: torch.Tensor) -> None:
    if not isinstance(actions, torch.Tensor) or actions.ndim != 3 or not actions.is_floating_point():
        got = f"{actions.dtype} {tuple(actions.shape)}" if isinstance(actions, torch.Tensor) else type(actions)
        raise ValueError(f"actions must be a float tensor (B, H, A). Got {got}; add a batch dim with actions[None].")
    if actions.shape[1] < 1 or actions.shape[2] < 1:
        raise ValueError(f"actions (B, H, A) need H >= 1 and A >= 1. Got shape {tuple(actions.shape)}.")
    if not torch.isfinite(actions).all():
        raise ValueError("actions contain NaN or inf; the codec needs finite normalized actions. Check the normalizer.")


def _check_positive(name: str, v: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"`{name}` must be a finite number > 0. Got {v!r}.")


def _check_num_bins(num_bins: int) -> None:
    if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 2:
        raise ValueError(f"`num_bins` must be an int >= 2. Got {num_bins!r}.")


def _check_texts(texts: Sequence[str]) -> None:
    if isinstance(texts, str) or not isinstance(texts, Sequence):
        raise TypeError(f"texts must be a list of str, one per chunk. Got {type(texts).__name__}; wrap one: [text].")
    bad = [type(t).__name__ for t in texts if not isinstance(t, str)]
    if bad:
        raise TypeError(f"texts must be a list of str. Got element types {sorted(set(bad))}; decode token ids first.")


# ----------------------------------------------------------------------------------------- the grammar


def _scan(text: str, *, signed: bool, min_count: int, max_count: int, max_abs: int) -> tuple[str, list[int]]:
    """Run the grammar automaton over `text` in one pass. Returns (status, integers read so far).

    status is "dead" (no extension of `text` is valid), "open" (some extension is) or "done" (complete).
    Every non-dead state can still reach END_MARKER, so "open or done" == "valid prefix".
    """
    values: list[int] = []
    state, sign, value = "lead", 1, 0  # lead | minus | zero | digits | sep | done
    for ch in text:
        if ch in WHITESPACE and state in ("lead", "done"):  # surrounding whitespace
            continue
        if state in ("lead", "sep"):  # expecting an integer or the end marker
            if ch == END_MARKER:
                if len(values) < min_count:
                    return "dead", values
                state = "done"
                continue
            if len(values) == max_count:  # too many numbers
                return "dead", values
            if ch == "-" and signed:
                state, sign = "minus", -1
                continue
            if ch not in "0123456789":
                return "dead", values
            state, sign, value = ("zero" if ch == "0" else "digits"), 1, int(ch)
        elif state == "minus" and ch in "123456789":
            state, value = "digits", int(ch)
        elif state == "digits" and ch in "0123456789":
            value = 10 * value + int(ch)
        elif state in ("zero", "digits") and ch == SEPARATOR:
            values.append(sign * value)
            state = "sep"
            continue
        else:
            return "dead", values
        if value > max_abs:
            return "dead", values
    return ("done" if state == "done" else "open"), values


def _parse_rows(texts, n: int, *, signed: bool, min_count: int, max_abs: int) -> tuple[torch.Tensor, torch.Tensor]:
    _check_texts(texts)
    rows, valid = [], []
    for text in texts:
        status, values = _scan(text, signed=signed, min_count=min_count, max_count=n, max_abs=max_abs)
        ok = status == "done"
        rows.append(values + [0] * (n - len(values)) if ok else [0] * n)
        valid.append(ok)
    return torch.tensor(rows, dtype=torch.int64).reshape(len(texts), n), torch.tensor(valid, dtype=torch.bool)


def _join(ints: list[int]) -> str:
    return "".join(f"{v}{SEPARATOR}" for v in ints) + END_MARKER


def _with_nan(actions: torch.Tensor, valid: torch.Tensor) -> DecodedActions:
    actions = actions.to(torch.float32)
    actions[~valid] = float("nan")  # loud on misuse: an invalid row must never look like a real chunk
    return DecodedActions(actions=actions, valid=valid)


# ----------------------------------------------------------------------------------------- Textual FAST


def dct_matrix(n: int, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """Orthonormal DCT-II matrix C (n, n): coeffs = C @ x along time, x = C.T @ coeffs (C @ C.T = I).

    C[k, t] = sqrt(2/n) * cos(pi * (2t + 1) * k / (2n)), row k=0 scaled by 1/sqrt(2); equals
    scipy.fft.dct(x, type=2, norm="ortho", axis=0). Built in float64 on the CPU, then cast and moved.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"`n` (the horizon) must be an int >= 1. Got {n!r}.")
    k = torch.arange(n, dtype=torch.float64)[:, None]
    t = torch.arange(n, dtype=torch.float64)[None, :]
    c = torch.cos(math.pi * (2 * t + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    c[0] /= math.sqrt(2.0)
    return c.to(device=device, dtype=dtype)


@functools.lru_cache(maxsize=32)
def _cached_dct(n: int, device: torch.device) -> torch.Tensor:
    return dct_matrix(n, device=device)  # float64; shared, so never modified in place


def quantize(actions: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, H, A) float normalized chunks -> (B, H*A) int64 coefficients, frequency-major (index k*A + d).

    round(scale * DCT(actions)) in float64 on the actions' device; ties round half to even (torch.round).
    """
    _check_actions(actions)
    _check_positive("scale", scale)
    B, H, A = actions.shape
    x = actions.detach().to(torch.float64)
    coeffs = (_cached_dct(H, x.device) @ x * scale).round()  # (H, H) @ (B, H, A) -> (B, H, A), row k = frequency
    if coeffs.numel() and coeffs.abs().max() >= 2.0**63:
        raise ValueError(f"a coefficient exceeds {MAX_ABS_INT}: actions must be normalized (|a| ~ 1). Got max |a| = "
                         f"{actions.abs().max().item():.3g}. Check the normalizer.")
    return coeffs.to(torch.int64).reshape(B, H * A)


def dequantize(coeffs: torch.Tensor, horizon: int, action_dim: int, scale: float) -> torch.Tensor:
    """(B, H*A) integer coefficients (frequency-major) -> (B, H, A) float32: C.T @ (coeffs / scale)."""
    n = _check_dims(horizon, action_dim)
    _check_positive("scale", scale)
    if not isinstance(coeffs, torch.Tensor) or coeffs.ndim != 2 or coeffs.shape[1] != n or coeffs.is_floating_point():
        got = f"{coeffs.dtype} {tuple(coeffs.shape)}" if isinstance(coeffs, torch.Tensor) else type(coeffs)
        raise ValueError(f"coeffs must be an integer tensor (B, H*A={n}). Got {got}; zero-pad short rows to H*A.")
    c = coeffs.to(torch.float64).reshape(-1, horizon, action_dim) / scale  # (B, H, A)
    return (_cached_dct(horizon, c.device).T @ c).to(torch.float32)  # (B, H, A)


def render(coeffs: torch.Tensor) -> list[str]:
    """(B, N) integer coefficients -> B texts: trailing zeros dropped, e.g. [12, -3, 0, 5, 1, 0] -> "12 -3 0 5 1 |"."""
    if not isinstance(coeffs, torch.Tensor) or coeffs.ndim != 2 or coeffs.is_floating_point():
        got = f"{coeffs.dtype} {tuple(coeffs.shape)}" if isinstance(coeffs, torch.Tensor) else type(coeffs)
        raise ValueError(f"coeffs must be an integer tensor (B, N). Got {got}; quantize() makes one.")
    texts = []
    for row in coeffs.tolist():
        n = len(row)
        while n and row[n - 1] == 0:
            n -= 1
        texts.append(_join(row[:n]))
    return texts


def max_coefficient(horizon: int, scale: float, max_action: float) -> int:
    """The largest |coefficient| a chunk with every |a| <= max_action quantizes to: the orthonormal DCT keeps each
    dim's L2 norm, so |c_k| <= ||a_d||_2 <= sqrt(H) * max_action, times `scale`, rounded."""
    _check_positive("max_action", max_action)
    return math.ceil(scale * math.sqrt(horizon) * max_action)


def parse(texts: Sequence[str], horizon: int, action_dim: int, *, max_abs: int = MAX_ABS_INT
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """B texts -> (coeffs (B, H*A) int64 zero-padded, valid (B,) bool). Rows with valid=False are all 0: mask them.
    A coefficient above `max_abs` makes its row invalid."""
    n = _check_dims(horizon, action_dim)
    return _parse_rows(texts, n, signed=True, min_count=0, max_abs=max_abs)


def encode(actions: torch.Tensor, scale: float) -> list[str]:
    """(B, H, A) normalized chunks -> B Textual FAST texts."""
    return render(quantize(actions, scale))


def decode(texts: Sequence[str], horizon: int, action_dim: int, scale: float, *, max_abs: int = MAX_ABS_INT
           ) -> DecodedActions:
    """B Textual FAST texts -> DecodedActions((B, H, A) float32, NaN where invalid; valid (B,))."""
    coeffs, valid = parse(texts, horizon, action_dim, max_abs=max_abs)
    return _with_nan(dequantize(coeffs, horizon, action_dim, scale), valid)


def is_valid_prefix(text: str, horizon: int, action_dim: int, *, max_abs: int = MAX_ABS_INT) -> bool:
    """True iff some extension of `text` (possibly text itself) parses. O(len(text)); for constrained decoding."""
    n = _check_dims(horizon, action_dim)
    return _scan(text, signed=True, min_count=0, max_count=n, max_abs=max_abs)[0] != "dead"


def is_complete(text: str, horizon: int, action_dim: int, *, max_abs: int = MAX_ABS_INT) -> bool:
    """True iff `text` parses as it is (same as parse([text], ...)[1][0])."""
    n = _check_dims(horizon, action_dim)
    return _scan(text, signed=True, min_count=0, max_count=n, max_abs=max_abs)[0] == "done"


# ----------------------------------------------------------------------------------------- VLA-0 style bins


def bins_encode(actions: torch.Tensor, num_bins: int) -> list[str]:
    """(B, H, A) normalized chunks -> B texts of H*A bin ids, time-major (index h*A + d).

    EXAMPLE =>> num_bins=4: bin edges -1, -0.5, 0, 0.5, 1; 0.0 -> bin 2, 1.0 (and 7.0, clipped) -> bin 3.
    """
    _check_actions(actions)
    _check_num_bins(num_bins)
    B = actions.shape[0]
    x = actions.detach().to(torch.float64).clamp(-1.0, 1.0)
    bins = torch.floor((x + 1.0) * (num_bins / 2.0)).clamp(max=num_bins - 1).to(torch.int64)  # (B, H, A)
    return [_join(row) for row in bins.reshape(B, -1).tolist()]


def bins_decode(texts: Sequence[str], horizon: int, action_dim: int, num_bins: int) -> DecodedActions:
    """B bin texts -> DecodedActions with bin centres (b + 0.5) * 2 / num_bins - 1; NaN where invalid."""
    n = _check_dims(horizon, action_dim)
    _check_num_bins(num_bins)
    bins, valid = _parse_rows(texts, n, signed=False, min_count=n, max_abs=num_bins - 1)
    centres = (bins.to(torch.float64) + 0.5) * (2.0 / num_bins) - 1.0  # (B, H*A)
    return _with_nan(centres.reshape(-1, horizon, action_dim), valid)


def bins_is_valid_prefix(text: str, horizon: int, action_dim: int, num_bins: int) -> bool:
    n = _check_dims(horizon, action_dim)
    _check_num_bins(num_bins)
    return _scan(text, signed=False, min_count=n, max_count=n, max_abs=num_bins - 1)[0] != "dead"


def bins_is_complete(text: str, horizon: int, action_dim: int, num_bins: int) -> bool:
    n = _check_dims(horizon, action_dim)
    _check_num_bins(num_bins)
    return _scan(text, signed=False, min_count=n, max_count=n, max_abs=num_bins - 1)[0] == "done"


# ----------------------------------------------------------------------------------------- pick one by name


class ActionCodec(Protocol):
    horizon: int
    action_dim: int

    def encode(self, actions: torch.Tensor) -> list[str]: ...
    def decode(self, texts: Sequence[str]) -> DecodedActions: ...
    def is_valid_prefix(self, text: str) -> bool: ...
    def is_complete(self, text: str) -> bool: ...


def _check_chunk_shape(actions: torch.Tensor, horizon: int, action_dim: int) -> torch.Tensor:
    _check_actions(actions)
    if tuple(actions.shape[1:]) != (horizon, action_dim):
        raise ValueError(f"actions must be (B, {horizon}, {action_dim}) for this codec. Got {tuple(actions.shape)}.")
    return actions


@dataclass(frozen=True)
class TextualFastCodec:
    """Textual FAST for (H, A) chunks, bounded on the way back: a decoded chunk is valid only if every normalized
    |a| <= `max_action`. Its grammar (constrained decoding) stops at the coefficients such a chunk can produce
    (`max_coefficient`), so a runaway number ("625555...") is never written, and `decode` marks a text whose
    coefficients are each in range but whose chunk is not invalid (NaN) too: AR decoding reports it and falls back,
    never executing a chunk of 1e17 or of 50 standard deviations. Encoding is unbounded."""

    horizon: int
    action_dim: int
    scale: float = 10.0  # FAST default
    max_action: float = MAX_ACTION

    def __post_init__(self):
        _check_dims(self.horizon, self.action_dim)
        _check_positive("scale", self.scale)
        _check_positive("max_action", self.max_action)

    @property
    def max_abs(self) -> int:
        return max_coefficient(self.horizon, self.scale, self.max_action)

    def encode(self, actions: torch.Tensor) -> list[str]:
        return encode(_check_chunk_shape(actions, self.horizon, self.action_dim), self.scale)

    def decode(self, texts: Sequence[str]) -> DecodedActions:
        out = decode(texts, self.horizon, self.action_dim, self.scale, max_abs=self.max_abs)
        in_range = (out.actions.abs() <= self.max_action).flatten(1).all(1)  # NaN rows (invalid already): False
        return _with_nan(out.actions, out.valid & in_range)

    def is_valid_prefix(self, text: str) -> bool:
        return is_valid_prefix(text, self.horizon, self.action_dim, max_abs=self.max_abs)

    def is_complete(self, text: str) -> bool:
        return is_complete(text, self.horizon, self.action_dim, max_abs=self.max_abs)


@dataclass(frozen=True)
class BinTextCodec:
    horizon: int
    action_dim: int
    num_bins: int = 256

    def __post_init__(self):
        _check_dims(self.horizon, self.action_dim)
        _check_num_bins(self.num_bins)

    def encode(self, actions: torch.Tensor) -> list[str]:
        return bins_encode(_check_chunk_shape(actions, self.horizon, self.action_dim), self.num_bins)

    def decode(self, texts: Sequence[str]) -> DecodedActions:
        return bins_decode(texts, self.horizon, self.action_dim, self.num_bins)

    def is_valid_prefix(self, text: str) -> bool:
        return bins_is_valid_prefix(text, self.horizon, self.action_dim, self.num_bins)

    def is_complete(self, text: str) -> bool:
        return bins_is_complete(text, self.horizon, self.action_dim, self.num_bins)


def make_codec(
    name: CodecName, horizon: int, action_dim: int, *, scale: float = 10.0, num_bins: int = 256
) -> ActionCodec:
    """"textual_fast" -> TextualFastCodec(horizon, action_dim, scale); "bins" -> BinTextCodec(..., num_bins)."""
    if name == "textual_fast":
        return TextualFastCodec(horizon, action_dim, scale)
    if name == "bins":
        return BinTextCodec(horizon, action_dim, num_bins)
    raise ValueError(f"codec name must be one of ['textual_fast', 'bins']. Got {name!r}.")
