"""The inference code as it was before the benchmark-driven optimizations (commit 89bf059), for before/after rows.

`patched(model, fn)` returns a call that runs `fn` with these versions installed on `model` (and the module-level
`expand_cache` of `modeling_advla`), then restores the current ones. What changed:
- `expand_cache`: repeat_interleave copies -> broadcast views (one copy of the prefix fewer per expansion);
- `score_action_ids`: prompt logits repeated M times and concatenated to the (B*M, T-1, V) logits before the
  log-softmax -> first token from the shared prompt logits, log-softmax over the rest (same math);
- `_constrained_argmax` / `decode_ar`: the candidate ids tensor rebuilt per token and the full LM head every step
  -> ids built once and the head applied to the grammar's K tokens only (`grammar_logits`).
Results are the same (decoded text identical, verify scores to float rounding: tests/test_benchmarks.py checks it);
only the cost differs. Kept verbatim, `self` included.
"""

from __future__ import annotations

import types
from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_policy_advla import modeling_advla
from lerobot_policy_advla.modeling_advla import ADVLAOutput
from lerobot_policy_advla.verifier import sequence_scores


def expand_cache(cache, repeats: int):
    from transformers import DynamicCache

    return DynamicCache(
        tuple((k.repeat_interleave(repeats, 0), v.repeat_interleave(repeats, 0), sw) for k, v, sw in cache)
    )


def token_logprobs(first_logits: Tensor, logits: Tensor, targets: Tensor) -> Tensor:
    T = targets.shape[1]
    stacked = torch.cat([first_logits[:, None], logits[:, : T - 1]], dim=1).float()  # (N, T, V)
    logp = torch.log_softmax(stacked, dim=-1)
    return logp.gather(-1, targets[..., None]).squeeze(-1)  # (N, T)


def score_action_ids(self, prefix, ids: Tensor, mask: Tensor) -> Tensor:
    repeats = ids.shape[0] // prefix.pad_mask.shape[0]
    cache = modeling_advla.expand_cache(prefix.cache, repeats)
    attn = torch.cat([prefix.pad_mask.repeat_interleave(repeats, 0), mask], dim=1).long()  # (B*M, P+T)
    pos = prefix.next_position.repeat_interleave(repeats, 0)[:, None] + torch.arange(ids.shape[1], device=ids.device)
    hidden, _ = self.backbone.run_lm(self.backbone.embed_tokens(ids), attn, pos, past_key_values=cache, use_cache=True)
    logits = self.backbone.lm_logits(hidden[:, :-1])  # (B*M, T-1, V)
    first = prefix.last_logits.repeat_interleave(repeats, 0)  # (B*M, V)
    return sequence_scores(token_logprobs(first, logits, ids), mask)


def _constrained_argmax(self, logits: Tensor, text: str) -> tuple[int, str] | None:
    vocab = self.grammar_vocab()
    cand = logits[torch.tensor([t for t, _ in vocab], device=logits.device)]
    for j in torch.argsort(cand, descending=True).tolist():
        tid, piece = vocab[j]
        if not text and piece[0] == " ":
            continue
        if self.codec.is_valid_prefix(text + piece):
            return tid, piece
    return None


@torch.no_grad()
def decode_ar(self, prefix, *, noise: Tensor | None = None, generator=None):
    B = prefix.pad_mask.shape[0]
    device = prefix.pad_mask.device
    cache = modeling_advla.expand_cache(prefix.cache, 1)
    texts, done = [""] * B, [False] * B
    attn = prefix.pad_mask.long()
    pos = prefix.next_position.clone()
    logits = prefix.last_logits  # (B, V)
    for _ in range(self.config.max_action_tokens):
        next_ids = torch.full((B, 1), self.tokenizer.pad_token_id, dtype=torch.long, device=device)
        for b in range(B):
            if done[b]:
                continue
            pick = self._constrained_argmax(logits[b], texts[b])
            if pick is None:
                done[b] = True
                continue
            next_ids[b, 0] = pick[0]
            texts[b] += pick[1]
            done[b] = self.codec.is_complete(texts[b])
        if all(done):
            break
        attn = torch.cat([attn, torch.ones(B, 1, dtype=attn.dtype, device=device)], dim=1)
        hidden, cache = self.backbone.run_lm(
            self.backbone.embed_tokens(next_ids), attn, pos[:, None], past_key_values=cache, use_cache=True
        )
        pos = pos + 1
        logits = self.backbone.lm_logits(hidden[:, -1])
    decoded = self.codec.decode(texts)
    actions = decoded.actions.to(device)
    valid = decoded.valid.to(device)
    if not bool(valid.all()):
        if self.config.ar_invalid_fallback == "error":
            bad = [t for t, ok in zip(texts, valid.tolist(), strict=True) if not ok]
            raise RuntimeError(f"AR decoding produced invalid action text {bad!r} (ar_invalid_fallback='error').")
        fallback = self.draft(prefix, 1, noise=noise, generator=generator)[:, 0]  # (B, H, A)
        actions = torch.where(valid[:, None, None], actions, fallback)
    return ADVLAOutput(actions=actions, valid=valid, texts=texts)


LEGACY_METHODS = {
    "score_action_ids": score_action_ids,
    "_constrained_argmax": _constrained_argmax,
    "decode_ar": decode_ar,
}


def patched(model, fn: Callable[[], object]) -> Callable[[], object]:
    """`fn` run with the legacy methods bound on `model` (instance attributes) and the legacy `expand_cache`."""

    def call():
        current = modeling_advla.expand_cache
        for name, method in LEGACY_METHODS.items():
            setattr(model, name, types.MethodType(method, model))
        modeling_advla.expand_cache = expand_cache
        try:
            return fn()
        finally:
            modeling_advla.expand_cache = current
            for name in LEGACY_METHODS:
                delattr(model, name)

    return call
