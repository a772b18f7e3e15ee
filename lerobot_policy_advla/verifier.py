"""The verifier's math: length-normalized log-likelihood of action text, and the picks of the selection rules
(selection.py), as pure functions of tensors.

Given the LM's logits over the action-text tokens of N sequences (teacher forcing), the score of a sequence is
the mean log-probability of its valid tokens; perplexity = exp(-score). Lower perplexity is better.

Convention: the logits that predict action token j are those of position j - 1; the first action token is
predicted by the logits of the last prefix position (`first_logits`), so a verify pass over a cached prefix
needs that one extra row.

The full-vocabulary score never needs the (N, V) logits at once: log p(target) = logit[target] - logsumexp(logits)
is computed a block of rows and a slice of the vocabulary at a time (`chunked_target_logprobs`), the logsumexp of
a row being the logsumexp of its slices' logsumexps (the same quantity; only the rounding differs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


def token_logprobs(first_logits: Tensor, logits: Tensor, targets: Tensor, first_rows: Tensor | None = None) -> Tensor:
    """log p(target_j | prefix, target_<j) for every j.

    Args:
        first_logits: (N, V) logits at the last prefix position (predict targets[:, 0]); or (B, V) shared by
            several rows, with `first_rows` (N,) saying which row of `first_logits` each target row uses
            (M drafts of one prompt share its last-position logits: no (N, V) copy is made).
        logits: (N, T', V) logits at action positions 0..T'-1, T' >= T - 1 (row j predicts targets[:, j+1]).
        targets: (N, T) token ids.
    Returns:
        (N, T) float32 log-probabilities.

    The first position and the rest are handled apart, so no (N, T, V) concatenation of the two is made (with a
    large vocabulary that copy costs as much as the LM pass); log_softmax + gather is the cheapest of the exact
    formulations on CPU.
    """
    T = targets.shape[1]
    rest = logits[:, : T - 1].float()  # (N, T-1, V)
    tail = torch.log_softmax(rest, dim=-1).gather(-1, targets[:, 1:, None]).squeeze(-1)  # (N, T-1)
    head = first_token_logprobs(first_logits, targets[:, 0], first_rows)  # (N,)
    return torch.cat([head[:, None], tail], dim=1)  # (N, T)


def first_token_logprobs(first_logits: Tensor, targets: Tensor, first_rows: Tensor | None = None) -> Tensor:
    """log p(first action token | prefix): first_logits (N, V), or (B, V) with `first_rows` (N,) naming each
    target's row; targets (N,) -> (N,) float32 (no (N, V) copy of shared rows is made)."""
    first = first_logits.float()
    rows = torch.arange(targets.shape[0], device=targets.device) if first_rows is None else first_rows
    return first[rows, targets] - torch.logsumexp(first, dim=-1)[rows]  # (N,)


# head(hidden (n, D), columns: slice) -> (n, len(columns)) logits of those vocabulary columns
HeadSlice = Callable[[Tensor, slice], Tensor]


def logit_block_shape(n_rows: int, vocab_size: int, max_bytes: int, min_cols: int = 512) -> tuple[int, int]:
    """(rows, cols) of the float32 logits blocks `chunked_target_logprobs` works on: rows * cols * 4 <= max_bytes
    (one row and one column at the least), as many rows as leave `min_cols` columns (each row block reads the
    whole LM head once: fewer row blocks, fewer passes over it), then as many columns as fit. rows <= n_rows,
    cols <= vocab_size.
    """
    cells = max(1, max_bytes // 4)
    rows = max(1, min(n_rows, cells // min(min_cols, vocab_size)))
    cols = max(1, min(vocab_size, cells // rows))
    return rows, cols


def chunked_target_logprobs(hidden: Tensor, targets: Tensor, head: HeadSlice, vocab_size: int, *, rows: int,
                            cols: int) -> Tensor:
    """log_softmax(head(hidden))[target] of every row over the full vocabulary, without the (N, V) logits.

    Args:
        hidden: (N, D) final hidden states (only the positions to score: nothing is computed for any other).
        targets: (N,) token ids in [0, vocab_size).
        head: the LM head restricted to a slice of the vocabulary (`HeadSlice`; `VLMBackbone.lm_logits` with
            `token_ids=slice`), its columns being those of the full head's (n, vocab_size) logits.
        vocab_size: V, the width of the full head's logits (the softmax runs over all of it).
        rows, cols: the block shape (`logit_block_shape`): no logits tensor larger than (rows, cols) is made.
    Returns:
        (N,) float32: logit[target] - logsumexp(logits), the same value as log_softmax + gather up to rounding.
    """
    if targets.numel() and bool(((targets < 0) | (targets >= vocab_size)).any()):
        raise ValueError(f"target token ids must be in [0, {vocab_size}) (the LM head's width).")
    out = torch.empty(targets.shape[0], dtype=torch.float32, device=hidden.device)  # (N,)
    for r0 in range(0, targets.shape[0], rows):
        r1 = min(r0 + rows, targets.shape[0])
        out[r0:r1] = _row_block_logprobs(hidden[r0:r1], targets[r0:r1], head, vocab_size, cols)
    return out


def _row_block_logprobs(hidden: Tensor, targets: Tensor, head: HeadSlice, vocab_size: int, cols: int) -> Tensor:
    """One block of rows, the vocabulary `cols` columns at a time: hidden (n, D), targets (n,) -> (n,) float32."""
    slice_lse = []  # per vocabulary slice: (n,) logsumexp over its columns
    target_logit = torch.zeros(targets.shape[0], dtype=torch.float32, device=hidden.device)  # (n,)
    for v0 in range(0, vocab_size, cols):
        v1 = min(v0 + cols, vocab_size)
        logits = head(hidden, slice(v0, v1)).float()  # (n, v1 - v0)
        slice_lse.append(torch.logsumexp(logits, dim=-1))
        inside = (targets >= v0) & (targets < v1)  # (n,) the rows whose target is in this slice
        picked = logits.gather(1, (targets - v0).clamp(0, v1 - v0 - 1)[:, None]).squeeze(1)  # (n,)
        target_logit = torch.where(inside, picked, target_logit)
    return target_logit - torch.logsumexp(torch.stack(slice_lse, dim=-1), dim=-1)  # (n,)


def sequence_scores(logprobs: Tensor, mask: Tensor, reduction: str = "mean") -> Tensor:
    """Log-probability over valid tokens. logprobs, mask (N, T) -> (N,). Empty rows give -inf.

    reduction: ``mean`` (length-normalized: the paper's score, perplexity = exp(-score)) or ``sum`` (the log
    likelihood of the whole text: every draft encodes a chunk of the same size, so no length prior is needed).
    """
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum'. Got {reduction!r}.")
    mask = mask.to(logprobs.dtype)
    total = (logprobs * mask).sum(-1)
    count = mask.sum(-1)
    value = total / count.clamp_min(1.0) if reduction == "mean" else total
    return torch.where(count > 0, value, torch.full_like(total, float("-inf")))


def perplexity(scores: Tensor) -> Tensor:
    return torch.exp(-scores)


@dataclass
class Selection:
    index: Tensor  # (B,) chosen draft per sample
    rank_order: Tensor  # (B, M) draft indices from best (lowest perplexity) to worst
    margin: Tensor  # (B,) score(best) - score(second best) in nats/token (0 when M == 1)


def consensus_scores(drafts: Tensor) -> Tensor:
    """How central each draft is among its sample's drafts: minus its mean squared distance to the others.

    (B, M, H, A) -> (B, M), higher = closer to the rest (the medoid scores highest). Needs no model at all.
    """
    M = drafts.shape[1]
    return -pairwise_sq_distances(drafts).sum(-1) / max(M - 1, 1)


def fused_scores(scores: Tensor, confidence: Tensor, weight: float) -> Tensor:
    """Confidence-weighted fusion (HybridVLA-style): verifier score + weight * the drafter's own confidence.

    scores (B, M): the verify pass's score per draft (higher = better); confidence (B, M): the drafter's own
    confidence in the same unit (masked drafts: the mean log-probability of their committed bin tokens,
    nats/token, `masked_diffusion.commit_logprobs`), NaN where the drafter has none (flow drafts). A NaN is
    replaced by the mean of the sample's finite confidences, so in ``drafter=both`` fusion re-ranks the masked
    drafts by how far their confidence is from their own average and leaves the flow drafts where the verifier
    put them. weight 0 returns `scores` itself (the choice is exactly argmin's). A sample without any finite
    confidence (flow drafts only) raises: it has nothing to fuse.
    """
    if weight < 0 or weight != weight:
        raise ValueError(f"weight must be >= 0. Got {weight!r}.")
    known = torch.isfinite(confidence)
    if not bool(known.any(1).all()):
        rows = (~known.any(1)).nonzero().flatten().tolist()
        raise ValueError(f"fused selection needs the drafter's confidence; sample(s) {rows} have none (flow drafts "
                         "only). Use drafter='masked' or 'both', or another selection.")
    if weight == 0:
        return scores
    mean = torch.where(known, confidence, 0.0).sum(1, keepdim=True) / known.sum(1, keepdim=True)  # (B, 1)
    return scores + weight * torch.where(known, confidence, mean).to(scores.dtype)


def select_drafts(
    scores: Tensor, rule: str, *, k: int = 1, generator: torch.Generator | None = None,
    drafts: Tensor | None = None,
) -> Selection:
    """Pick one draft per sample from scores (B, M) (higher score = lower perplexity).

    rule: ``argmin`` (lowest perplexity), ``kth`` (k-th lowest, k = 1 is argmin), ``random`` (uniform,
    `generator` makes it reproducible), ``first`` (draft 0), ``verified_consensus`` (among the better half of
    the drafts by perplexity, ceil(M/2) of them, the most central one by `consensus_scores`: the verifier
    removes the bad drafts, the drafts' agreement picks among the rest; needs `drafts` (B, M, H, A)).
    """
    B, M = scores.shape
    order = torch.argsort(scores, dim=1, descending=True, stable=True)  # (B, M)
    ranked = scores.gather(1, order)
    margin = ranked[:, 0] - ranked[:, 1] if M > 1 else torch.zeros(B, device=scores.device)
    if rule == "argmin":
        index = order[:, 0]
    elif rule == "kth":
        if not 1 <= k <= M:
            raise ValueError(f"k must be in [1, {M}] (the number of drafts) for rule='kth'. Got {k}.")
        index = order[:, k - 1]
    elif rule == "random":
        gen_device = generator.device if generator is not None else scores.device
        index = torch.randint(0, M, (B,), generator=generator, device=gen_device).to(scores.device)
    elif rule == "first":
        index = torch.zeros(B, dtype=torch.long, device=scores.device)
    elif rule == "verified_consensus":
        if drafts is None or drafts.shape[:2] != scores.shape:
            got = None if drafts is None else tuple(drafts.shape)
            raise ValueError(f"rule='verified_consensus' needs the drafts (B, M, H, A) = ({B}, {M}, ...). Got {got}.")
        keep = order[:, : (M + 1) // 2]  # (B, ceil(M/2)) the better half by perplexity
        central = consensus_scores(drafts.gather(1, keep[..., None, None].expand(-1, -1, *drafts.shape[2:])))
        index = keep.gather(1, central.argmax(1, keepdim=True)).squeeze(1)
    else:
        raise ValueError(
            f"rule must be one of ['argmin', 'kth', 'random', 'first', 'verified_consensus']. Got {rule!r}."
        )
    return Selection(index=index, rank_order=order, margin=margin)


def pairwise_sq_distances(drafts: Tensor) -> Tensor:
    """Mean squared distance between every two drafts of a sample: (B, M, H, A) -> (B, M, M), zero diagonal."""
    flat = drafts.flatten(2)  # (B, M, H*A)
    return torch.cdist(flat, flat).pow(2) / flat.shape[-1]


def draft_spread(drafts: Tensor) -> Tensor:
    """How much the M drafts of a sample disagree: their mean pairwise squared distance (B, M, H, A) -> (B,).

    In normalized action units per element; 0 when all drafts are equal (M = 1 gives 0).
    """
    M = drafts.shape[1]
    if M < 2:
        return drafts.new_zeros(drafts.shape[0])
    return pairwise_sq_distances(drafts).sum((1, 2)) / (M * (M - 1))


def coherence_distances(drafts: Tensor, tail: Tensor) -> Tensor:
    """How far each draft departs from what the robot was about to do (backward coherence, BID-style).

    drafts (B, M, H, A) start at the step where the previous chunk's execution stopped; tail (B, T, A), T <= H,
    is that chunk's unexecuted rest, step j of the tail and step j of a draft being the same time step. Returns
    the mean squared distance over those T steps, (B, M): 0 for a draft that continues the tail exactly.
    A tail row holding a NaN is not part of the plan (`mask_leftover_padding`: LeRobot's padding of an RTC
    leftover) and is left out, the mean being over a sample's other rows; each sample needs one such row.
    """
    B, M, H, A = drafts.shape
    if tail.ndim != 3 or tail.shape[0] != B or tail.shape[-1] != A or not 1 <= tail.shape[1] <= H:
        raise ValueError(f"tail must be (B={B}, T, A={A}) with 1 <= T <= H={H} (the previous chunk's unexecuted "
                         f"steps); got {tuple(tail.shape)}.")
    T = tail.shape[1]
    real = ~torch.isnan(tail).any(-1)  # (B, T)
    if bool(real.all()):
        return (drafts[:, :, :T].float() - tail.float()[:, None]).pow(2).mean((2, 3))
    if not bool(real.any(1).all()):
        raise ValueError("tail has a sample whose every row is NaN (padding): each sample's plan needs one real step.")
    sq = (drafts[:, :, :T].float() - tail.float().nan_to_num()[:, None]).pow(2).mean(-1)  # (B, M, T)
    w = real.float()[:, None]  # (B, 1, T)
    return (sq * w).sum(-1) / w.sum(-1)


def mask_leftover_padding(leftover: Tensor) -> Tensor:
    """An RTC leftover (B, T, A) with LeRobot's padding rows set to NaN, for `coherence_distances`.

    LeRobot's RTC engines pad a leftover shorter than `execution_horizon` by repeating its last action
    (`lerobot.inference.prediction._prepare_continuation`) and pass no length. The padding is therefore read
    off the rows: in the run of rows identical to the last one that ends the leftover, all but the run's first
    row (the real last action) become NaN. A real leftover that ends in identical actions loses those repeats
    as well, which only drops steps that equal the one kept. Row 0 is never masked.
    """
    if leftover.ndim != 3 or leftover.shape[1] < 2:
        return leftover
    same = (leftover == leftover[:, -1:]).all(-1)  # (B, T): equal to the last row
    run = same.flip(1).long().cumprod(1).flip(1).bool()  # (B, T): in the run of such rows that ends the leftover
    pad = torch.zeros_like(run)
    pad[:, 1:] = run[:, 1:] & run[:, :-1]  # in the run, after its first row
    if not bool(pad.any()):
        return leftover
    return leftover.masked_fill(pad[..., None], float("nan"))


def draft_errors(drafts: Tensor, target: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """Mean squared error of every draft to the demonstrated chunk over its valid steps.

    drafts (B, M, H, A), target (B, H, A), is_pad (B, H) True = past the episode end -> (B, M) float32.
    """
    err = (drafts.float() - target.float()[:, None]).pow(2).mean(-1)  # (B, M, H)
    if is_pad is None:
        return err.mean(-1)
    valid = (~is_pad.bool()).float()[:, None]  # (B, 1, H)
    return (err * valid).sum(-1) / valid.sum(-1).clamp_min(1.0)


def relative_error_loss(pred: Tensor, errors: Tensor, eps: float = 1e-4) -> Tensor:
    """Train a value head on the drafts of one observation: its predictions (B, M) must reproduce how the
    drafts' log errors (B, M) differ from each other.

    Both are centred over the M drafts of a sample first: what selection needs is which draft is closer, and
    the per-observation level (some frames are harder for every draft) would otherwise dominate the regression.
    The result is a squared error in log units: a draft twice as far as its siblings' typical one should be
    predicted log(2) ~ 0.69 above them. `eps` keeps the log finite for a perfect draft.
    """
    if pred.shape != errors.shape or pred.ndim != 2 or pred.shape[1] < 2:
        raise ValueError(f"pred and errors must both be (B, M) with M >= 2. Got {tuple(pred.shape)}, {tuple(errors.shape)}.")
    target = torch.log(errors.float() + eps)
    centred = lambda x: x - x.mean(1, keepdim=True)  # noqa: E731
    return (centred(pred.float()) - centred(target)).pow(2).mean()
