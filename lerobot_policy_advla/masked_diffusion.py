"""Masked discrete diffusion over action tokens: the math of ADVLA's second drafter (pure functions, torch only).

The masked drafter (``--policy.drafter=masked|both``, method.md section 6; Discrete Diffusion VLA, LLaDA-VLA)
denoises a fixed block of N = H * A discrete action tokens inside the same VLM that verifies the drafts:

    [images][prompt] (causal, cached) [block: N tokens, each a bin id or [MASK]] (bidirectional in itself)

Convention (used by every function here):
    token layout   time-major: block position n = h * A + a holds bin of action step h, dimension a.
    bins           per-dimension uniform bins over the normalized range [-1, 1]: K = num_bins bins of width
                   w = 2 / K, bin k covers [-1 + k w, -1 + (k + 1) w), its centre is -1 + (k + 0.5) w.
                   Values outside [-1, 1] are clipped to the first / last bin.
    [MASK]         id K (one past the last bin): the embedding table has K + 1 rows, the output head K logits
                   (the model never predicts [MASK]).
    rounds         t = 1 .. T. After round t, n_t = ceil(rho_t * N) positions are committed, with
                   rho_t = cos(pi/2 * (T + 1 - t) / (T + 1)), and n_T = N (every position is committed after T
                   rounds; rho_T alone is < 1).

Embedding choice: the bins are *added* embeddings, `nn.Embedding(K + 1, D)` plus a learned slot embedding
(which (h, a) a position is) and a small `nn.Linear(D, K)` output head (`masked_head.MaskedActionHead`), not
ids of the VLM's vocabulary and not its LM head. Why: (1) the verifier scores Textual FAST *digit* text with the
LM head; re-purposing vocabulary rows for bins (OpenVLA overwrites the last 256 ids) would move those logits and
the verifier's likelihood with them; (2) it works for every tokenizer, including the built-in tiny one whose
vocabulary is smaller than 256; (3) a ``flow`` checkpoint has no such parameters at all, so its state dict and
outputs are unchanged, and the block's parameters are ~ (2K + N) * D.

Attention (one 4-D mask, `joint_allowed`): prefix causal as the backbone attends, action text causal over the
prefix, block bidirectional in itself and causal to the prefix; the block never sees the action text and the
text never sees the block. Masks are built as bool "may attend" tensors (B, 1, L_q, L_kv); `to_attention_mask`
turns them into what the attention implementation takes. Every query may attend to itself, so no row is empty
(a left-padded prompt's pad rows would otherwise be all-masked, NaN under SDPA).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "to_bins", "from_bins", "bin_width", "commit_schedule", "committed_counts", "sample_train_mask",
    "masked_cross_entropy", "denoise_round", "commit_logprobs", "joint_allowed", "cached_block_allowed",
    "to_attention_mask",
]


# ---- bins codec -------------------------------------------------------------------------------------------


def bin_width(num_bins: int) -> float:
    return 2.0 / num_bins


def to_bins(actions: Tensor, num_bins: int) -> Tensor:
    """Normalized actions (..., H, A) in [-1, 1] -> bin ids (..., H * A) long, time-major.

    EXAMPLE: num_bins = 4 (w = 0.5): -1.0 -> 0, -0.3 -> 1, 0.0 -> 2 (the edge belongs to the bin above),
    0.99 -> 3, 1.0 -> 3 (the top edge is clipped into the last bin, not id 4 = [MASK]).
    """
    ids = torch.floor((actions.float() + 1.0) / bin_width(num_bins)).long().clamp_(0, num_bins - 1)
    return ids.flatten(-2)  # (..., H*A)


def from_bins(ids: Tensor, num_bins: int, horizon: int, action_dim: int) -> Tensor:
    """Bin ids (..., H * A) -> bin centres (..., H, A). |from_bins(to_bins(x)) - x| <= w / 2 for x in [-1, 1]."""
    if bool((ids >= num_bins).any()) or bool((ids < 0).any()):
        raise ValueError(f"Bin ids must be in [0, {num_bins - 1}] (no [MASK] left). Got range "
                         f"[{int(ids.min())}, {int(ids.max())}].")
    centres = -1.0 + (ids.float() + 0.5) * bin_width(num_bins)
    return centres.unflatten(-1, (horizon, action_dim))


# ---- schedule ---------------------------------------------------------------------------------------------


def commit_schedule(num_rounds: int) -> list[float]:
    """rho_t = cos(pi/2 * (T + 1 - t) / (T + 1)) for t = 1 .. T: the committed fraction after round t."""
    T = num_rounds
    return [math.cos(math.pi / 2 * (T + 1 - t) / (T + 1)) for t in range(1, T + 1)]


def committed_counts(num_positions: int, num_rounds: int) -> list[int]:
    """Positions committed after each round: ceil(rho_t * N), non-decreasing, and exactly N after round T."""
    counts = [min(num_positions, math.ceil(r * num_positions - 1e-9)) for r in commit_schedule(num_rounds)]
    counts[-1] = num_positions
    return counts


# ---- training ---------------------------------------------------------------------------------------------


def sample_train_mask(batch: int, num_positions: int, *, device=None, generator: torch.Generator | None = None) -> Tensor:
    """Which block positions are masked during training: (B, N) bool, True = [MASK] (the loss is taken there).

    Per sample a mask ratio r ~ U(0, 1), then round(r * N) positions (at least 1) chosen uniformly: every
    decoding round's masked fraction is seen in training (LLaDA / Discrete Diffusion VLA).
    """
    gen_device = generator.device if generator is not None else device
    ratio = torch.rand(batch, 1, generator=generator, device=gen_device)
    count = (ratio * num_positions).round().clamp(1, num_positions)  # (B, 1)
    rank = torch.rand(batch, num_positions, generator=generator, device=gen_device).argsort(-1).argsort(-1)
    return (rank < count).to(device)  # (B, N): the `count` positions of lowest random rank


def masked_cross_entropy(logits: Tensor, targets: Tensor, masked: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean CE over masked (and valid) positions. logits (B, N, K), targets (B, N), masked / valid (B, N) bool."""
    ce = torch.nn.functional.cross_entropy(logits.float().transpose(1, 2), targets, reduction="none")  # (B, N)
    weight = masked if valid is None else masked & valid
    return (ce * weight).sum() / weight.sum().clamp_min(1)


# ---- decoding ---------------------------------------------------------------------------------------------


def denoise_round(
    logits: Tensor,
    tokens: Tensor,
    committed: Tensor,
    num_commit: int,
    *,
    mask_id: int,
    temperature: float = 1.0,
    remask_threshold: float | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """One parallel round: predict every position, keep the `num_commit` most confident committed.

    Args:
        logits: (N', L, K) the head's logits for the current block `tokens` (N' = B * M rows).
        tokens: (N', L) current ids (bins, or `mask_id` where uncommitted).
        committed: (N', L) bool, positions committed in earlier rounds.
        num_commit: how many positions are committed after this round (`committed_counts`).
        temperature: 0 = greedy (candidate = argmax); > 0 samples the candidate from softmax(logits / temperature)
            by Gumbel-max with `generator`, so the M drafts of one prompt differ.
        remask_threshold: None = committed tokens are final. A float: a committed token whose probability under
            this round's logits fell below it competes again for commitment with its new candidate (secondary
            re-masking); the count rule still holds.
    Returns:
        (tokens, committed) after the round; exactly `num_commit` committed per row.

    Confidence s = p(candidate | x_t, c) under softmax(logits), which is max_k p(k | x_t, c) when greedy.
    Ties are broken by position (stable sort), so the round is deterministic given `generator`.
    """
    probs = torch.softmax(logits.float(), dim=-1)  # (N', L, K)
    if temperature > 0:
        gen_device = generator.device if generator is not None else logits.device
        u = torch.rand(logits.shape, generator=generator, device=gen_device).to(logits.device)
        gumbel = -torch.log((-torch.log(u.clamp_min(1e-20))).clamp_min(1e-20))  # (N', L, K) standard Gumbel
        candidate = (logits.float() / temperature + gumbel).argmax(-1)  # (N', L)
    else:
        candidate = logits.argmax(-1)
    confidence = probs.gather(-1, candidate[..., None]).squeeze(-1)  # (N', L)
    keep = committed.clone()
    if remask_threshold is not None:
        current = probs.gather(-1, tokens.clamp_max(probs.shape[-1] - 1)[..., None]).squeeze(-1)
        keep &= current >= remask_threshold
    score = torch.where(keep, torch.full_like(confidence, float("inf")), confidence)
    order = torch.argsort(score, dim=-1, descending=True, stable=True)  # (N', L)
    new_committed = torch.zeros_like(committed).scatter_(-1, order[:, :num_commit], True)
    new_tokens = torch.where(keep, tokens, candidate)
    new_tokens = torch.where(new_committed, new_tokens, torch.full_like(tokens, mask_id))
    return new_tokens, new_committed


def commit_logprobs(logits: Tensor, tokens: Tensor, committed: Tensor, new_tokens: Tensor, new_committed: Tensor,
                    logprobs: Tensor) -> Tensor:
    """The drafter's own confidence, kept per position: log p(token | x_t, c) under the round that committed it.

    Call after each `denoise_round` with that round's `logits` (N', L, K), the block before (`tokens`,
    `committed`) and after it (`new_tokens`, `new_committed`), and the running `logprobs` (N', L) (zeros at
    the start). A position committed this round (or re-committed to another token after re-masking) takes this
    round's log-probability of its token; a token kept from an earlier round keeps its earlier value; masked
    positions are 0. After the last round, the mean over the block is a draft's confidence in nats/token (the
    unit of the verifier's mean score; `selection='fused'`).
    """
    fresh = new_committed & ~(committed & (new_tokens == tokens))  # (N', L)
    ids = new_tokens.clamp_max(logits.shape[-1] - 1)[..., None]  # [MASK] rows are not fresh: any id will do
    step = torch.log_softmax(logits.float(), dim=-1).gather(-1, ids).squeeze(-1)  # (N', L)
    kept = torch.where(new_committed, logprobs, torch.zeros_like(logprobs))
    return torch.where(fresh, step, kept)


# ---- attention masks ----------------------------------------------------------------------------------------


def joint_allowed(prefix_mask: Tensor, text_mask: Tensor, block_len: int) -> Tensor:
    """The training forward's mask over [prefix P][action text T][block N]: (B, 1, L, L) bool, True = may attend.

    prefix_mask (B, P), text_mask (B, T): True = real token. Rows are queries, columns keys:

                 prefix     text       block
        prefix   causal     -          -
        text     causal     causal     -
        block    all real   -          all (bidirectional)

    Padded keys are never attended; every query attends to itself (no empty row).
    """
    B, P = prefix_mask.shape
    T, N = text_mask.shape[1], block_len
    L = P + T + N
    device = prefix_mask.device
    real = torch.cat([prefix_mask.bool(), text_mask.bool(), torch.ones(B, N, dtype=torch.bool, device=device)], 1)
    idx = torch.arange(L, device=device)
    is_block = idx >= P + T  # (L,)
    causal = idx[None, :] <= idx[:, None]  # (L, L)
    rows_block, cols_block = is_block[:, None], is_block[None, :]
    cols_prefix = (idx < P)[None, :]
    structure = torch.where(rows_block, cols_block | cols_prefix, causal & ~cols_block)  # (L, L)
    allowed = structure[None] & real[:, None, :]  # (B, L, L)
    allowed |= torch.eye(L, dtype=torch.bool, device=device)[None]
    return allowed[:, None]  # (B, 1, L, L)


def cached_block_allowed(prefix_mask: Tensor, block_len: int) -> Tensor:
    """The block run over a cached prefix: (B', 1, N, P + N) bool. All real prefix keys, all block keys."""
    B, _ = prefix_mask.shape
    block = torch.ones(B, block_len, dtype=torch.bool, device=prefix_mask.device)
    keys = torch.cat([prefix_mask.bool(), block], dim=1)  # (B', P+N)
    return keys[:, None, None, :].expand(B, 1, block_len, keys.shape[1])


def to_attention_mask(allowed: Tensor, attn_implementation: str, dtype: torch.dtype) -> Tensor:
    """A bool "may attend" mask -> what the backbone's attention takes as a ready 4-D mask.

    transformers 5.5.4 (`masking_utils._preprocess_mask_arguments`) returns any 4-D mask unchanged. SDPA takes a
    bool mask directly (True = attend; dtype-agnostic, so also right under bf16 autocast); eager attention adds
    the mask to the scores, so it gets 0 / finfo(dtype).min. Flash / flex kernels take no dense custom mask.
    """
    if attn_implementation == "sdpa":
        return allowed
    if attn_implementation == "eager":
        zero = torch.zeros((), dtype=dtype, device=allowed.device)
        return torch.where(allowed, zero, torch.full((), torch.finfo(dtype).min, dtype=dtype, device=allowed.device))
    raise NotImplementedError(
        f"The masked drafter needs a dense 4-D attention mask; attn_implementation={attn_implementation!r} takes "
        "none. Load the backbone with attn_implementation='sdpa' (the default) or 'eager'."
    )
