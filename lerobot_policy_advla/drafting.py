"""Drafting: the M candidate chunks of one observation, from the flow expert, the masked drafter or both.

    noise (B*M, H, A) --Euler steps of expert(x_t, t, f_c) [+ RTC guidance towards the leftover]--> flow drafts
    [MASK] x (H*A) --mdm_steps rounds of the VLM over the cached prefix, most confident committed--> masked drafts

`Drafting` is a mixin of `ADVLAModel`: it reads the model's `config`, `expert`, `mdm`, `backbone`,
`rtc_processor`, `horizon` and `action_dim`, and holds no state of its own. Adaptive M (`sample_adaptive`) is
here too: it drafts in two steps and asks the selection rule's acceptance test whether the first are enough.

Shape legend: B batch, M drafts, P prefix tokens, H chunk horizon, A action dim, N = H*A block tokens, K bins.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import flow_matching as fm
from . import masked_diffusion as md
from .backbone import expand_cache
from .masked_head import MaskedActionHead
from .selection import AdaptiveTest, take
from .structures import ADVLAOutput, Prefix


def draft_split(num_drafts: int) -> tuple[int, int]:
    """``drafter=both``: M drafts = ceil(M/2) flow drafts (first) + floor(M/2) masked drafts (after them)."""
    return num_drafts - num_drafts // 2, num_drafts // 2


def draft_sources(drafter: str, num_drafts: int) -> list[str]:
    """Which drafter made each of the M drafts, in draft order ("flow" / "masked")."""
    if drafter != "both":
        return [drafter] * num_drafts
    n_flow, n_masked = draft_split(num_drafts)
    return ["flow"] * n_flow + ["masked"] * n_masked


class Drafting:
    """Flow drafts (with RTC guidance), masked drafts (with RTC's fixed steps), both pooled, adaptive M."""

    # ---- flow drafts ----------------------------------------------------------------------------------------

    def draft(
        self,
        prefix: Prefix,
        num_drafts: int,
        *,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
    ) -> Tensor:
        """M flow-matching drafts per sample in one batch: (B, M, H, A). noise (B, M, H, A) makes it exact.
        `num_steps` Euler steps from noise (None: `config.num_steps`); 1 step lands on the expert's estimate of
        E[a | obs] from any noise (docs/verification.md).

        With RTC enabled (`rtc_enabled()`) and a `prev_chunk_left_over`, every one of the M drafts is guided
        towards that leftover (LeRobot's `RTCProcessor` inside `euler_integrate`); verification then ranks the
        guided drafts. See `rtc_prefix` for the accepted shapes.
        """
        B = prefix.pad_mask.shape[0]
        shape = (B * num_drafts, self.horizon, self.action_dim)
        device = prefix.pad_mask.device
        x1 = noise.reshape(shape) if noise is not None else fm.sample_noise(shape, device=device, generator=generator)
        guided = self.rtc_enabled() and prev_chunk_left_over is not None
        if guided:
            prev_chunk_left_over = self.rtc_prefix(prev_chunk_left_over, B, num_drafts, x1)  # (B*M, T', A)
        steps = self.config.num_steps if num_steps is None else num_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1 (Euler steps from noise); got {steps!r}.")
        x0 = fm.euler_integrate(
            lambda x_t, t: self.expert(x_t, t, prefix.context),
            x1,
            steps,
            rtc_processor=self.rtc_processor,
            rtc_enabled=guided,
            inference_delay=inference_delay,
            prev_chunk_left_over=prev_chunk_left_over,
            execution_horizon=execution_horizon,
        )
        return x0.reshape(B, num_drafts, self.horizon, self.action_dim)

    def rtc_enabled(self) -> bool:
        """True when drafts are guided: an RTC processor is attached and `config.rtc_config.enabled`."""
        rtc = self.config.rtc_config
        return self.rtc_processor is not None and rtc is not None and rtc.enabled

    def rtc_prefix(self, prev: Tensor, batch_size: int, num_drafts: int, like: Tensor) -> Tensor:
        """The RTC leftover as one row per draft: (T, A) or (B, T, A) -> (B*M, min(T, H), A).

        Convention (what LeRobot's RTC engine hands over): the unexecuted tail of the previous chunk in the
        policy's *normalized* action units (the output of `predict_action_chunk` before the postprocessor),
        2-D (T, A) for one robot, zero-padded or truncated to `rtc_config.execution_horizon` steps.
        Rows are repeated per draft (row b -> rows b*M .. b*M+M-1, the layout of the drafts), and steps beyond
        the chunk horizon H are dropped (`RTCProcessor` requires the leftover to fit in the chunk).
        """
        if prev.ndim == 2:
            prev = prev.unsqueeze(0).expand(batch_size, -1, -1)  # (B, T, A)
        if prev.ndim != 3 or prev.shape[0] != batch_size or prev.shape[-1] != self.action_dim:
            raise ValueError(
                f"`prev_chunk_left_over` must be (T, {self.action_dim}) or ({batch_size}, T, {self.action_dim}) "
                f"(normalized actions of the previous chunk). Got {tuple(prev.shape)}."
            )
        prev = prev[:, : self.horizon].to(device=like.device, dtype=like.dtype)
        return prev.repeat_interleave(num_drafts, 0)  # (B*M, T', A)

    def fixed_m_noise(self, prefix: Prefix, M: int, noise: Tensor | None, generator=None) -> Tensor:
        """The (B, M, H, A) noises fixed M drafts from: `noise` reshaped, or one draw from `generator`."""
        B = prefix.pad_mask.shape[0]
        if noise is None:
            shape = (B * M, self.horizon, self.action_dim)
            noise = fm.sample_noise(shape, device=prefix.pad_mask.device, generator=generator)
        return noise.reshape(B, M, self.horizon, self.action_dim)

    # ---- masked drafts (drafter = masked | both; the math is masked_diffusion.py's) -------------------------

    def _require_mdm(self) -> MaskedActionHead:
        if self.mdm is None:
            raise ValueError(
                f"`drafter={self.config.drafter!r}` needs the masked-diffusion head, and this model has none: it was "
                "built (or trained) with drafter='flow'. Run it with --policy.drafter=flow, or train with "
                "--policy.drafter=masked or --policy.drafter=both."
            )
        return self.mdm

    def block_attention_mask(self, allowed: Tensor, dtype: torch.dtype) -> Tensor:
        """A bool mask (B, 1, Q, K), True = may attend, in the form the text model's attention implementation takes."""
        cfg = getattr(getattr(self.backbone, "text_model", None), "config", None)
        return md.to_attention_mask(allowed, getattr(cfg, "_attn_implementation", None) or "sdpa", dtype)

    def masked_block_logits(self, prefix: Prefix, tokens: Tensor, cache, repeats: int) -> Tensor:
        """The head's logits for block `tokens` (B*M, N) over the prefix cache expanded to B*M: (B*M, N, K).

        `cache` is that expanded copy; the block's K/V appended by the forward are cropped off again, so every
        round sees exactly the P prefix positions.
        """
        head = self._require_mdm()
        P = prefix.pad_mask.shape[1]
        N = tokens.shape[1]
        block = head.embed(tokens)
        allowed = md.cached_block_allowed(prefix.pad_mask.repeat_interleave(repeats, 0), N)  # (B*M, 1, N, P+N)
        pos = self.backbone.continue_positions(prefix.next_position.repeat_interleave(repeats, 0), N)
        hidden, _ = self.backbone.run_lm(block, self.block_attention_mask(allowed, block.dtype), pos,
                                         past_key_values=cache, use_cache=True)  # (B*M, N, D)
        cache.crop(P - cache.get_seq_length())  # back to the P prefix tokens (transformers 5.22 takes a negative count)
        return head.logits(hidden)

    @torch.no_grad()
    def draft_masked(self, prefix: Prefix, num_drafts: int, *, generator: torch.Generator | None = None) -> Tensor:
        """M masked-diffusion drafts per sample: (B, M, H, A) bin centres (`masked_drafts` without confidence)."""
        return self.masked_drafts(prefix, num_drafts, generator=generator)[0]

    @torch.no_grad()
    def masked_drafts(self, prefix: Prefix, num_drafts: int, *, generator: torch.Generator | None = None,
                      fixed: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """M masked-diffusion drafts per sample, one batch of B*M blocks per round, and their own confidence.

        Start fully masked; each of the T = `mdm_steps` rounds predicts every position in parallel and commits
        the most confident ones (`md.committed_counts`); all are committed after round T. Deterministic given
        `generator` (the Gumbel noise that makes the M drafts differ comes from it).
        `fixed` (B, d, A), normalized actions: the first d steps are committed to their bins before round 1 and
        never change (RTC's frozen prefix, `rtc_fixed_steps`); the schedule then runs over the other positions,
        which attend to the fixed ones (the block is bidirectional).
        Returns drafts (B, M, H, A) and confidence (B, M): the mean log-probability of the drafted (not fixed)
        tokens under the round that committed each (`md.commit_logprobs`), nats/token.
        """
        head, c = self._require_mdm(), self.config
        B, N = prefix.pad_mask.shape[0], self.horizon * self.action_dim
        cache = expand_cache(prefix.cache, num_drafts)  # the prefix cache itself is never touched
        tokens = torch.full((B * num_drafts, N), head.mask_id, dtype=torch.long, device=prefix.pad_mask.device)
        n_fixed = 0
        if fixed is not None:  # time-major layout: the first d steps are the first d * A positions
            fixed_ids = md.to_bins(fixed.to(tokens.device), head.num_bins).repeat_interleave(num_drafts, 0)
            n_fixed = fixed_ids.shape[1]
            tokens[:, :n_fixed] = fixed_ids
        committed = torch.zeros_like(tokens, dtype=torch.bool)
        logprobs = torch.zeros(tokens.shape, device=tokens.device)
        for n_commit in (md.committed_counts(N - n_fixed, c.mdm_steps) if n_fixed < N else []):
            logits = self.masked_block_logits(prefix, tokens, cache, num_drafts)[:, n_fixed:]  # (B*M, N', K)
            free, free_committed = md.denoise_round(
                logits, tokens[:, n_fixed:], committed[:, n_fixed:], n_commit, mask_id=head.mask_id,
                temperature=c.mdm_temperature, remask_threshold=c.mdm_remask, generator=generator,
            )
            logprobs[:, n_fixed:] = md.commit_logprobs(logits, tokens[:, n_fixed:], committed[:, n_fixed:], free,
                                                       free_committed, logprobs[:, n_fixed:])
            tokens[:, n_fixed:], committed[:, n_fixed:] = free, free_committed
        actions = md.from_bins(tokens, head.num_bins, self.horizon, self.action_dim)  # (B*M, H, A)
        confidence = logprobs[:, n_fixed:].mean(1) if n_fixed < N else torch.zeros(B * num_drafts, device=tokens.device)
        return (actions.reshape(B, num_drafts, self.horizon, self.action_dim), confidence.reshape(B, num_drafts))

    def rtc_fixed_steps(self, batch_size: int, inference_delay: int | None = None,
                        prev_chunk_left_over: Tensor | None = None, execution_horizon: int | None = None) -> Tensor | None:
        """RTC for masked drafts: the leftover's first d = min(inference_delay, execution horizon, H) steps, (B, d, A).

        Those steps run while the chunk is computed (RTC's weight-1 region), so masked drafts take them as they are
        (`masked_drafts(fixed=...)`: inpainting); the softly weighted steps after them are not guided. None when
        RTC is off, there is no leftover or the delay is 0.
        """
        if not (self.rtc_enabled() and prev_chunk_left_over is not None and inference_delay):
            return None
        horizon = execution_horizon or self.config.rtc_config.execution_horizon
        prev = self.rtc_prefix(prev_chunk_left_over, batch_size, 1, prev_chunk_left_over)  # (B, T', A)
        d = min(int(inference_delay), horizon, prev.shape[1])
        return prev[:, :d] if d > 0 else None

    # ---- either drafter ---------------------------------------------------------------------------------------

    def draft_with(self, drafter: str, prefix: Prefix, num_drafts: int, *, noise: Tensor | None = None,
                   generator: torch.Generator | None = None, num_steps: int | None = None, **rtc_kwargs) -> Tensor:
        """Drafts of `drafter` (flow | masked | both), (B, M, H, A) (`draft_with_confidence` without confidence)."""
        return self.draft_with_confidence(drafter, prefix, num_drafts, noise=noise, generator=generator,
                                          num_steps=num_steps, **rtc_kwargs)[0]

    def draft_with_confidence(self, drafter: str, prefix: Prefix, num_drafts: int, *, noise: Tensor | None = None,
                              generator: torch.Generator | None = None, num_steps: int | None = None,
                              **rtc_kwargs) -> tuple[Tensor, Tensor]:
        """Drafts of `drafter` (flow | masked | both), (B, M, H, A), and each draft's own confidence (B, M).
        `num_steps`: the flow drafts' Euler steps (None: `config.num_steps`; the masked drafter ignores it).

        ``both``: the first `draft_split(M)[0]` drafts are flow (from noise[:, :M_flow] when given), the rest
        masked. RTC guides the flow drafts (`draft`) and fixes the masked drafts' first steps (`rtc_fixed_steps`).
        Confidence: `masked_drafts`' for masked drafts, NaN for flow drafts (the expert gives none).
        """
        B = prefix.pad_mask.shape[0]
        n_flow, n_masked = (num_drafts, 0) if drafter == "flow" else (0, num_drafts) if drafter == "masked" \
            else draft_split(num_drafts)
        parts, conf = [], []
        if n_flow:
            parts.append(self.draft(prefix, n_flow, noise=None if noise is None else noise[:, :n_flow],
                                    generator=generator, num_steps=num_steps, **rtc_kwargs))
            conf.append(torch.full((B, n_flow), float("nan"), device=prefix.pad_mask.device))
        if n_masked:
            drafts, confidence = self.masked_drafts(prefix, n_masked, generator=generator,
                                                    fixed=self.rtc_fixed_steps(B, **rtc_kwargs))
            parts.append(drafts if not parts else drafts.to(parts[0].dtype))
            conf.append(confidence)
        return torch.cat(parts, dim=1), torch.cat(conf, dim=1)

    # ---- adaptive M ---------------------------------------------------------------------------------------------

    def sample_adaptive(self, prefix: Prefix, M: int, accept: AdaptiveTest, *, noise: Tensor | None = None,
                        generator: torch.Generator | None = None, coherence_tail: Tensor | None = None,
                        **rtc_kwargs) -> ADVLAOutput:
        """Adaptive M: draft `adaptive_drafts` (m0) flow drafts first; samples whose first drafts pass `accept`
        (the selection rule's test, `SelectionRule.adaptive_test`) run the one it names (the first when it names
        none), unverified; if any sample fails, the batch drafts the other M - m0 and `verify_and_select` picks
        among all M for the samples that failed.

        The noises are those fixed M would use (`noise` or one (B, M, H, A) draw from `generator`), so a failing
        sample's drafts, scores and choice equal fixed M's exactly.
        """
        m0 = self.config.adaptive_drafts
        noise = self.fixed_m_noise(prefix, M, noise, generator)  # (B, M, H, A)
        first = self.draft(prefix, m0, noise=noise[:, :m0], **rtc_kwargs)  # (B, m0, H, A)
        verdict = accept(first)
        index = torch.zeros_like(verdict.agree, dtype=torch.long) if verdict.index is None else verdict.index  # (B,)
        if bool(verdict.agree.all()):
            return ADVLAOutput(actions=take(first, index), drafts=first, chosen=verdict.index,
                               num_drafted=torch.full_like(index, m0), agreed=verdict.agree,
                               coherence=verdict.coherence)
        rest = self.draft(prefix, M - m0, noise=noise[:, m0:], **rtc_kwargs)  # (B, M - m0, H, A)
        out = self.verify_and_select(prefix, torch.cat([first, rest], dim=1), generator, coherence_tail=coherence_tail)
        agree = verdict.agree
        out.actions = torch.where(agree[:, None, None], take(first, index), out.actions)
        if out.chosen is not None:  # selection='draft_mean' picks none: the failing samples run the mean
            out.chosen = torch.where(agree, index, out.chosen)
        if out.coherence is not None:
            out.coherence = torch.where(agree, verdict.coherence, out.coherence)
        out.num_drafted = torch.where(agree, torch.full_like(out.num_drafted, m0), out.num_drafted)
        out.agreed = agree
        return out
