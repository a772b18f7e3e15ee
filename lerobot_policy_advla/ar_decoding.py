"""AR decoding: the action text decoded greedily over the cached prefix, constrained to the codec grammar
(inference_mode=ar, the "Model-FAST" baseline). Invalid text falls back to one flow draft or raises.

`ARDecoding` is a mixin of `ADVLAModel`: it reads `config`, `backbone`, `tokenizer` and `codec`, and the grammar
vocabulary of `Scoring` (scoring.py).

Shape legend: B batch, K grammar tokens, H horizon, A action dim.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .backbone import expand_cache
from .structures import ADVLAOutput, Prefix


class ARDecoding:
    """Grammar-constrained greedy decoding with the KV cache."""

    def constrained_argmax(self, logits: Tensor, text: str) -> tuple[int, str] | None:
        """Highest-logit token that keeps `text` a valid prefix of the codec grammar, or None.

        logits (K,): the grammar tokens' logits, in `grammar_vocab()` order (`grammar_logits`).
        """
        vocab = self.grammar_vocab()
        for j in torch.argsort(logits, descending=True).tolist():
            tid, piece = vocab[j]
            if not text and piece[0] == " ":  # the grammar allows leading blanks; decoding never emits them
                continue
            if self.codec.is_valid_prefix(text + piece):
                return tid, piece
        return None

    @torch.no_grad()
    def decode_ar(self, prefix: Prefix, *, noise: Tensor | None = None, generator=None) -> ADVLAOutput:
        """Greedy decoding of the action text with the KV cache, constrained to the codec grammar."""
        B = prefix.pad_mask.shape[0]
        device = prefix.pad_mask.device
        cache = expand_cache(prefix.cache, 1)  # decoding appends to it: keep the prefix cache intact
        texts, done = [""] * B, [False] * B
        attn = prefix.pad_mask.long()
        pos = prefix.next_position.clone()
        logits = prefix.last_logits[:, self.grammar_token_ids(device)]  # (B, K) grammar tokens only
        for _ in range(self.config.max_action_tokens):
            next_ids = torch.full((B, 1), self.tokenizer.pad_token_id, dtype=torch.long, device=device)
            for b in range(B):
                if done[b]:
                    continue
                pick = self.constrained_argmax(logits[b], texts[b])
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
                self.backbone.embed_tokens(next_ids), attn, self.backbone.continue_positions(pos, 1),
                past_key_values=cache, use_cache=True,
            )
            pos = pos + 1
            logits = self.grammar_logits(hidden[:, -1])  # (B, K)
        decoded = self.codec.decode(texts)
        actions = decoded.actions.to(device)
        valid = decoded.valid.to(device)
        if not bool(valid.all()):
            if self.config.ar_invalid_fallback == "error":
                bad = [t for t, ok in zip(texts, valid.tolist(), strict=True) if not ok]
                raise RuntimeError(f"AR decoding produced invalid action text {bad!r} (ar_invalid_fallback='error').")
            fallback = self.draft(prefix, 1, noise=noise, generator=generator)[:, 0]  # (B, H, A)
            actions = torch.where(valid[:, None, None], actions, fallback)
        return ADVLAOutput(actions=actions, valid=valid, texts=texts, fallback=~valid)
