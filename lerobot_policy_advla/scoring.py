"""Scoring: drafts as action text, the verify pass over the cached prefix, the head mix, refinement rounds.

    drafts (B, M, H, A) --codec--> "12 -3 0 5 |" --tokenizer--> ids (B*M, T)
        --one LM pass over the prefix cache expanded to B*M--> log p(token) (B*M, T) --> score (B, M)

`Scoring` is a mixin of `ADVLAModel`: it reads the model's `config`, `backbone`, `tokenizer`, `codec`,
`expert`, `verify_head`, `horizon` and `action_dim`; its only state is the grammar vocabulary's caches (plain
dicts, not in the state dict), shared with AR decoding (ar_decoding.py).

Shape legend: B batch, M drafts, P prefix tokens, T action-text tokens, H horizon, A action dim, V vocabulary,
K grammar tokens.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import flow_matching as fm
from .backbone import expand_cache
from .structures import Prefix
from .verifier import chunked_target_logprobs, first_token_logprobs, logit_block_shape, sequence_scores, token_logprobs

# The most bytes of float32 logits the full-vocabulary verify score holds at once (one block; `logsumexp` adds a
# temporary of the same size): small on CPU, where a block that stays in cache is also the fastest, larger on an
# accelerator, where each block is a few kernel launches.
VERIFY_BLOCK_BYTES = {"cpu": 2 * 2**20}
VERIFY_BLOCK_BYTES_ACCELERATOR = 64 * 2**20


def pad_sequences(seqs: list[list[int]], pad_id: int, *, side: str, device) -> tuple[Tensor, Tensor]:
    """Pad token-id lists to (N, T_max) ids and a bool mask (True = real token)."""
    T = max((len(s) for s in seqs), default=0)
    ids = torch.full((len(seqs), T), pad_id, dtype=torch.long)
    mask = torch.zeros((len(seqs), T), dtype=torch.bool)
    for i, s in enumerate(seqs):
        sl = slice(T - len(s), T) if side == "left" else slice(0, len(s))
        ids[i, sl] = torch.tensor(s, dtype=torch.long)
        mask[i, sl] = True
    return ids.to(device), mask.to(device)


class Scoring:
    """Action text <-> ids, the cached verify pass, the grammar vocabulary, the head mix, refinement rounds."""

    # ---- action text ----------------------------------------------------------------------------------------

    def tokenize_action_text(self, texts: list[str], device, *, drop_overlong: bool = False) -> tuple[Tensor, Tensor]:
        """Action texts -> right-padded ids (N, T) and mask (N, T); never truncated.

        A text over `max_action_tokens` raises, or with `drop_overlong` gets an all-False mask row (scored -inf
        by `sequence_scores`, so verification never picks it).
        """
        seqs = self.tokenizer(texts, add_special_tokens=False)["input_ids"]
        cap = self.config.max_action_tokens
        too_long = [len(s) > cap for s in seqs]
        if any(too_long) and not drop_overlong:
            raise ValueError(
                f"An action text has {max(len(s) for s in seqs)} tokens, more than `max_action_tokens`={cap}. "
                "Raise --policy.max_action_tokens or lower --policy.fast_scale (coarser coefficients)."
            )
        seqs = [[] if long else s for s, long in zip(seqs, too_long, strict=True)]
        if not any(seqs):
            seqs[0] = [self.tokenizer.pad_token_id]  # keep T >= 1; the row stays masked out below
            ids, mask = pad_sequences(seqs, self.tokenizer.pad_token_id, side="right", device=device)
            return ids, torch.zeros_like(mask)
        return pad_sequences(seqs, self.tokenizer.pad_token_id, side="right", device=device)

    # ---- the verify pass --------------------------------------------------------------------------------------

    def verify(self, prefix: Prefix, drafts: Tensor) -> Tensor:
        """Render every draft (B, M, H, A) as action text and score it over the cached prefix: (B, M).

        A draft whose text exceeds `max_action_tokens` (a wild draft of an untrained or off-distribution model)
        scores -inf and is never chosen; if every draft of a sample does, that is an error that says what to
        change, not a silent pick.
        """
        B, M = drafts.shape[:2]
        texts = self.codec.encode(drafts.reshape(B * M, self.horizon, self.action_dim).float().cpu())
        ids, mask = self.tokenize_action_text(texts, drafts.device, drop_overlong=True)
        scores = self.score_action_ids(prefix, ids, mask).reshape(B, M)
        hopeless = torch.isneginf(scores).all(dim=1)
        if bool(hopeless.any()):
            longest = max(len(t) for t in texts)
            raise ValueError(
                f"Every one of the {M} drafts of sample(s) {hopeless.nonzero().flatten().tolist()} renders to more "
                f"than `max_action_tokens`={self.config.max_action_tokens} tokens (longest text: {longest} "
                "characters), so none can be verified. Raise --policy.max_action_tokens, lower --policy.fast_scale, "
                "or check that the checkpoint was trained on this robot's action space."
            )
        return scores

    def score_action_ids(self, prefix: Prefix, ids: Tensor, mask: Tensor) -> Tensor:
        """Verify: the score of each action text over the cached prefix. ids, mask (B*M, T) -> (B*M,).

        `config.verify_score` says how token log-probabilities become a score (verifier.sequence_scores): the
        paper's ``mean`` over the full vocabulary, ``sum``, or ``grammar_mean`` (log-softmax over the codec
        grammar's tokens only).
        """
        grammar = self.config.verify_score == "grammar_mean"
        logprobs = self.action_token_logprobs(prefix, ids, mask, grammar_only=grammar)  # (B*M, T)
        return sequence_scores(logprobs, mask, reduction="sum" if self.config.verify_score == "sum" else "mean")

    def action_token_logprobs(self, prefix: Prefix, ids: Tensor, mask: Tensor, *, grammar_only: bool = False) -> Tensor:
        """log p(token j | prefix, tokens < j) of each action text over the cached prefix: (B*M, T) float32.

        One forward of all B*M texts over the prefix cache expanded to B*M; the prefix is never recomputed.
        The M drafts of a sample share its last prompt position's logits (`first_rows`, no copy). With
        `grammar_only`, the softmax runs over the codec grammar's K tokens only (`grammar_vocab`): probability
        the LM puts on tokens the grammar forbids is ignored, and the head is applied to K rows instead of V.
        Without it (the full vocabulary), the LM head runs on the real (mask True) positions only, in blocks of
        logits of at most `VERIFY_BLOCK_BYTES` (`full_vocab_logprobs`): no (B*M, T-1, V) tensor is made.
        Padded positions (mask False) are 0 on the full-vocabulary path and arbitrary on the grammar path; reduce
        with `verifier.sequence_scores`, which ignores them.
        """
        repeats = ids.shape[0] // prefix.pad_mask.shape[0]
        cache = expand_cache(prefix.cache, repeats)
        attn = torch.cat([prefix.pad_mask.repeat_interleave(repeats, 0), mask], dim=1).long()  # (B*M, P+T)
        pos = self.backbone.continue_positions(prefix.next_position.repeat_interleave(repeats, 0), ids.shape[1])
        hidden, _ = self.backbone.run_lm(self.backbone.embed_tokens(ids), attn, pos, past_key_values=cache, use_cache=True)
        rows = torch.arange(ids.shape[0], device=ids.device) // repeats  # draft n belongs to sample n // M
        if not grammar_only:
            first = first_token_logprobs(prefix.last_logits, ids[:, 0], rows)  # (B*M,)
            # hidden row j predicts ids[:, j+1]; it is scored where that token is real
            V = prefix.last_logits.shape[-1]  # the full head's width
            rest = self.full_vocab_logprobs(hidden[:, :-1], ids[:, 1:], mask[:, 1:].bool(), V)  # (B*M, T-1)
            return torch.cat([first[:, None], rest], dim=1)  # (B*M, T)
        grammar = self.grammar_token_ids(ids.device)  # (K,)
        logits = self.backbone.lm_logits(hidden[:, :-1], token_ids=grammar)  # (B*M, T-1, K)
        return token_logprobs(prefix.last_logits[:, grammar], logits, self.grammar_positions(ids, mask), first_rows=rows)

    def full_vocab_logprobs(self, hidden: Tensor, targets: Tensor, real: Tensor, vocab_size: int) -> Tensor:
        """log p(target) over the full vocabulary where `real`: hidden (N, L, D), targets and real (N, L) -> (N, L)
        float32, 0 where `real` is False (no logits are computed there).

        vocab_size: the width of the full head's logits (the prefix's `last_logits`). The head runs through
        `backbone.lm_logits(..., token_ids=slice)` in blocks of at most `VERIFY_BLOCK_BYTES` of logits
        (`verifier.chunked_target_logprobs`).
        """
        out = torch.zeros(targets.shape, dtype=torch.float32, device=targets.device)  # (N, L)
        picked = hidden[real]  # (n, D): the real positions only
        if picked.shape[0] == 0:
            return out
        budget = VERIFY_BLOCK_BYTES.get(hidden.device.type, VERIFY_BLOCK_BYTES_ACCELERATOR)
        rows, cols = logit_block_shape(picked.shape[0], vocab_size, budget)
        head = lambda h, columns: self.backbone.lm_logits(h, token_ids=columns)  # noqa: E731  (n, D) -> (n, |columns|)
        out[real] = chunked_target_logprobs(picked, targets[real], head, vocab_size, rows=rows, cols=cols)
        return out

    def score_drafts(self, prefix: Prefix, drafts: Tensor) -> tuple[Tensor, Tensor | None]:
        """The selection score of every draft (B, M, H, A) -> (B, M) (higher = executed), and the head's part.

        score = mean log p(text) (the verify pass, `verify`) + verify_head_weight * head score, where the head
        score is minus the head's predicted log error; without a head it is the verify pass alone, with
        `verify_lm=False` the head alone (no verify pass is run).
        """
        c = self.config
        head = None if self.verify_head is None else -self.verify_head(drafts, prefix.head_context)  # (B, M)
        if not c.verify_lm:
            return head, head
        lm = self.verify(prefix, drafts)  # (B, M)
        if head is None or c.verify_head_weight == 0:
            return lm, head
        return lm + c.verify_head_weight * head.to(lm.dtype), head

    def refine_rounds(self, prefix: Prefix, drafts: Tensor, scores: Tensor, head: Tensor | None, *,
                      generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """Multi-round verification: `verify_rounds` times, re-noise the best `verify_keep` drafts so far to flow
        time `renoise_time`, re-integrate them into M new drafts and score those (one verify pass per round).

        drafts (B, M, H, A), scores/head (B, M) of the first verification -> the pool of every draft verified,
        (B, M * (1 + R), H, A) in round order, with its scores (and head scores). The prefix cache and the
        expert's context K/V are reused: no second prefill.
        """
        c = self.config
        B, M, H, A = drafts.shape
        steps = max(1, round(c.renoise_time * c.num_steps))
        t_r = torch.full((B * M,), c.renoise_time, device=drafts.device)
        pool, pool_scores, pool_head = drafts, scores, head
        for _ in range(c.verify_rounds):
            best = pool_scores.argsort(dim=1, descending=True, stable=True)[:, : c.verify_keep]  # (B, k)
            kept = pool.gather(1, best[..., None, None].expand(-1, -1, H, A))  # (B, k, H, A)
            parents = kept.repeat_interleave(-(-M // c.verify_keep), dim=1)[:, :M]  # (B, M, H, A)
            noise = fm.sample_noise((B * M, H, A), device=drafts.device, dtype=drafts.dtype, generator=generator)
            x_t = fm.interpolate(parents.reshape(B * M, H, A), noise, t_r)
            new = fm.integrate_from(lambda x, t: self.expert(x, t, prefix.context), x_t, c.renoise_time, steps)
            new_scores, new_head = self.score_drafts(prefix, new.reshape(B, M, H, A))
            pool = torch.cat([pool, new.reshape(B, M, H, A)], dim=1)
            pool_scores = torch.cat([pool_scores, new_scores], dim=1)
            pool_head = None if new_head is None else torch.cat([pool_head, new_head], dim=1)
        return pool, pool_scores, pool_head

    # ---- the codec grammar's tokens (verify_score=grammar_mean, AR decoding) -----------------------------------

    def grammar_vocab(self) -> list[tuple[int, str]]:
        """(token id, text) of every token made only of characters the codec can emit (computed once)."""
        if self._grammar_vocab is None:
            alphabet = set("0123456789 -|")
            vocab = []
            for tid in range(len(self.tokenizer)):
                text = self.tokenizer.decode([tid])
                if text and set(text) <= alphabet and tid not in self.tokenizer.all_special_ids:
                    vocab.append((tid, text))
            if not vocab:
                raise RuntimeError("The tokenizer has no token made of digits, ' ', '-' or '|': AR decoding is impossible.")
            self._grammar_vocab = vocab
        return self._grammar_vocab

    def grammar_token_ids(self, device) -> Tensor:
        """The ids of `grammar_vocab()` as a (K,) tensor on `device`, built once per device (not per token)."""
        device = torch.device(device)
        ids = self._grammar_ids.get(device)
        if ids is None:
            ids = self._grammar_ids[device] = torch.tensor([t for t, _ in self.grammar_vocab()], device=device)
        return ids

    def grammar_positions(self, ids: Tensor, mask: Tensor) -> Tensor:
        """Token ids (N, T) -> their index in `grammar_vocab()` (N, T); padded positions map to 0.

        Raises if a real (mask True) token is not a grammar token: action text is made of grammar tokens only.
        """
        lookup = self._grammar_lookup.get(ids.device)
        if lookup is None:
            grammar = self.grammar_token_ids(ids.device)
            lookup = torch.full((max(len(self.tokenizer), int(grammar.max()) + 1),), -1, dtype=torch.long, device=ids.device)
            lookup[grammar] = torch.arange(grammar.numel(), device=ids.device)
            self._grammar_lookup[ids.device] = lookup
        pos = lookup[ids]
        if bool(((pos < 0) & mask.bool()).any()):
            raise ValueError("An action text holds a token outside the codec grammar; it cannot be scored over it.")
        return pos.clamp_min(0)

    def grammar_logits(self, hidden: Tensor) -> Tensor:
        """Final hidden states (B, D) -> (B, K) logits of the K grammar tokens, in `grammar_vocab()` order.

        Constrained greedy decoding only ever compares these K logits, so the LM head is applied to its K rows
        alone (K ~ 10-100 against a vocabulary of up to ~50k; `VLMBackbone.lm_logits(..., token_ids=)`).
        """
        return self.backbone.lm_logits(hidden, token_ids=self.grammar_token_ids(hidden.device))
