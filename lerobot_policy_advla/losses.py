"""Training losses from one VLM forward over [images][prompt][action text] (+ the masked block):

    L = L_AR (teacher-forced action text) + lambda L_FM (the expert on the prefix states)
        [+ mu L_MDM (drafter masked | both)] [+ nu L_head (verify_head = value)]

`Losses` is a mixin of `ADVLAModel`: it reads `config`, `backbone`, `expert`, `mdm`, `verify_head`, `codec`,
`horizon` and `action_dim`, and the model's `embed_prefix`, `positions`, `run_lm_for_expert`, `expert_inputs`,
`tokenize_action_text`, `grammar_logits`, `grammar_positions` (scoring.py) and the masked drafter's 4-D mask (drafting.py).

Shape legend: B batch, P prefix tokens, T action-text tokens, N = H*A block tokens, H horizon, A action dim,
D VLM width, V vocabulary, K bins.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from . import flow_matching as fm
from . import masked_diffusion as md
from .backbone import next_positions
from .expert import ExpertContext
from .verifier import draft_errors, relative_error_loss


def hold_padded_steps(actions: Tensor, is_pad: Tensor | None) -> Tensor:
    """Replace padded steps (past the episode end) by the last valid action: a full chunk for the DCT.

    actions (B, H, A); is_pad (B, H) True = padded. Rows whose every step is padded are returned unchanged.
    """
    if is_pad is None or not bool(is_pad.any()):
        return actions
    H = actions.shape[1]
    steps = torch.arange(H, device=actions.device).expand_as(is_pad)
    last_valid = torch.where(~is_pad, steps, torch.zeros_like(steps)).cummax(dim=1).values  # (B, H)
    return actions.gather(1, last_valid[..., None].expand_as(actions))


class Losses:
    """`compute_loss` and its parts: the learned head's loss, the masked block's forward and L_MDM."""

    def compute_loss(
        self,
        images: list[Tensor],
        prompt_ids: Tensor,
        prompt_mask: Tensor,
        actions: Tensor,
        action_is_pad: Tensor | None = None,
        *,
        noise: Tensor | None = None,
        time: Tensor | None = None,
        mdm_mask: Tensor | None = None,
        state: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """L_AR and L_FM (and L_MDM, drafter masked/both) from one VLM forward. actions (B, H, A) normalized;
        action_is_pad (B, H); mdm_mask (B, H*A) bool, True = [MASK] (None: `md.sample_train_mask`); state (B, S)
        the normalized state of the expert's state token (`state_context`; None without), as in `prefill`."""
        B = actions.shape[0]
        texts = self.codec.encode(hold_padded_steps(actions, action_is_pad).detach().float().cpu())
        act_ids, act_mask = self.tokenize_action_text(texts, actions.device)  # (B, T)
        prefix_embeds, prefix_mask = self.embed_prefix(images, prompt_ids, prompt_mask)  # (B, P, D)
        P = prefix_embeds.shape[1]
        embeds = torch.cat([prefix_embeds, self.backbone.embed_tokens(act_ids).to(prefix_embeds.dtype)], dim=1)
        mask = torch.cat([prefix_mask, act_mask], dim=1)  # (B, P+T)
        sizes = [x.shape[-1] for x in images]
        if self.config.drafter == "flow":
            attn = self.backbone.attention_mask(mask, prefix_length=P)  # prefix-LMs: bidirectional over the prefix
            hidden, _, layers = self.run_lm_for_expert(embeds, attn, self.positions(mask, sizes))  # (B, P+T, D)
        else:  # the same forward with the masked block appended behind the text (one 4-D mask)
            hidden, layers, mdm_out = self.masked_block_loss(embeds, prefix_mask, act_mask, actions, action_is_pad, mdm_mask,
                                                     image_sizes=sizes)
        loss_ar, acc = self.ar_loss(hidden[:, P - 1 : -1], act_ids, act_mask)
        # L_FM: the expert conditioned on the prefix states (f_c, or per-layer; causal: blind to the text) [+ state]
        ctx = self.expert.encode_context(self.expert_inputs(hidden, layers, P), prefix_mask, state)
        if noise is None:
            noise = torch.randn_like(actions)
        if time is None:
            c = self.config
            time = fm.sample_time_beta(
                B, actions.device, alpha=c.time_sampling_beta_alpha, beta=c.time_sampling_beta_beta,
                scale=c.time_sampling_scale, offset=c.time_sampling_offset,
            )
        v = self.expert(fm.interpolate(actions, noise, time), time, ctx)  # (B, H, A)
        loss_fm = fm.masked_mse(v, fm.velocity_target(actions, noise), action_is_pad)
        out = {"loss_ar": loss_ar, "loss_fm": loss_fm, "ar_token_acc": acc, "action_text_len": act_mask.sum(1).float().mean()}
        if self.verify_head is not None:
            out.update(self.verify_head_loss(hidden[:, :P], prefix_mask, ctx, actions, action_is_pad))
        return out if self.config.drafter == "flow" else {**out, **mdm_out}

    def ar_loss(self, hidden: Tensor, act_ids: Tensor, act_mask: Tensor) -> tuple[Tensor, Tensor]:
        """L_AR (mean cross-entropy over the real action-text tokens) and the token accuracy (no grad).

        hidden (B, T, D): the states at positions P-1 .. P+T-2, each predicting the next action token; act_ids,
        act_mask (B, T). Only the real tokens go through the LM head, as contiguous (N, V) rows: padded positions
        cost no head rows, and the log-softmax runs over the last axis (a (B, V, T) transposed input made the
        full-vocabulary softmax and its backward several times slower). The value equals the padded
        per-position mean up to float summation order. With `ar_loss_vocab="grammar"` the softmax runs over the
        codec grammar's K tokens (`grammar_logits`; the accuracy is then the argmax among them): the distribution
        `verify_score="grammar_mean"` and AR decoding read.
        """
        real = act_mask.bool()  # (B, T)
        if self.config.ar_loss_vocab == "grammar":  # the codec's K tokens: K rows of the head
            targets = self.grammar_positions(act_ids, act_mask)[real]  # (N,) indices into grammar_vocab()
            logits = self.grammar_logits(hidden[real])  # (N, K)
        else:
            targets = act_ids[real]  # (N,)
            logits = self.backbone.lm_logits(hidden[real])  # (N, V)
        n = real.sum().clamp_min(1)
        loss = nn.functional.cross_entropy(logits.float(), targets, reduction="sum") / n
        with torch.no_grad():
            acc = (logits.argmax(-1) == targets).sum() / n
        return loss, acc

    def verify_head_loss(self, f_c: Tensor, prefix_mask: Tensor, ctx: ExpertContext, actions: Tensor,
                         action_is_pad: Tensor | None) -> dict[str, Tensor]:
        """L_head: the head predicts how the errors of the expert's own drafts of each sample differ.

        f_c (B, P, D) prefix states, ctx the expert's context of them; actions (B, H, A) the demonstration. The
        `verify_head_train_drafts` drafts are no-grad Euler integrations of the current expert (what the head
        will rank at inference); only the head gets gradients. Also logs `head_pair_acc`: the share of draft
        pairs the head orders like their true errors (0.5 = chance).
        """
        B, m = actions.shape[0], self.config.verify_head_train_drafts
        with torch.no_grad():
            x1 = torch.randn(B * m, self.horizon, self.action_dim, device=actions.device, dtype=actions.dtype)
            drafts = fm.euler_integrate(lambda x_t, t: self.expert(x_t, t, ctx), x1, self.config.num_steps)
            drafts = drafts.reshape(B, m, self.horizon, self.action_dim)
            errors = draft_errors(drafts, actions, action_is_pad)  # (B, m)
        pred = self.verify_head(drafts, self.verify_head.encode_context(f_c, prefix_mask))  # (B, m)
        with torch.no_grad():
            later = torch.triu(torch.ones(m, m, dtype=torch.bool, device=pred.device), diagonal=1)
            agree = (pred[:, :, None] < pred[:, None, :]) == (errors[:, :, None] < errors[:, None, :])  # (B, m, m)
            pair_acc = agree[:, later].float().mean()
        return {"loss_head": relative_error_loss(pred, errors), "head_pair_acc": pair_acc}

    def masked_block_loss(self, embeds: Tensor, prefix_mask: Tensor, act_mask: Tensor, actions: Tensor,
                          action_is_pad: Tensor | None, mdm_mask: Tensor | None,
                          image_sizes=()) -> tuple[Tensor, tuple[Tensor, ...] | None, dict[str, Tensor]]:
        """One VLM forward over [prefix][action text][masked block]: hidden (B, P+T, D), the layer states
        (`run_lm_for_expert`; each (B, P+T+N, D), only their prefix positions are read) and L_MDM.

        embeds (B, P+T, D) and the masks are `compute_loss`'s; the block takes positions right after the prefix
        (where decoding puts it), and `md.joint_allowed` keeps it and the text blind to each other.
        """
        head = self._require_mdm()
        B, P = prefix_mask.shape
        N = self.horizon * self.action_dim
        targets = md.to_bins(hold_padded_steps(actions, action_is_pad), head.num_bins)  # (B, N)
        if mdm_mask is None:
            mdm_mask = md.sample_train_mask(B, N, device=actions.device)
        block_ids = torch.where(mdm_mask, torch.full_like(targets, head.mask_id), targets)
        block = head.embed(block_ids).to(embeds.dtype)  # (B, N, D)
        allowed = md.joint_allowed(prefix_mask, act_mask, N)  # (B, 1, P+T+N, P+T+N)
        if self.backbone.prefix_lm:  # image + prompt attend each other both ways (PaliGemma)
            allowed[:, :, :P, :P] |= prefix_mask.bool()[:, None, None, :]
        mask = torch.cat([prefix_mask, act_mask], dim=1)
        pos = self.positions(mask, image_sizes)  # (B, P+T) or (3, B, P+T)
        block_pos = self.backbone.continue_positions(next_positions(pos[..., :P], prefix_mask), N)  # (B, N)
        block_pos = block_pos.expand(*pos.shape[:-1], N)  # the M-RoPE axes share text positions
        hidden, _, layers = self.run_lm_for_expert(
            torch.cat([embeds, block], dim=1), self.block_attention_mask(allowed, embeds.dtype),
            torch.cat([pos, block_pos], dim=-1),
        )  # (B, P+T+N, D)
        logits = head.logits(hidden[:, -N:])  # (B, N, K)
        valid = None if action_is_pad is None else (~action_is_pad.bool()).repeat_interleave(self.action_dim, dim=1)
        loss = md.masked_cross_entropy(logits, targets, mdm_mask, valid)
        with torch.no_grad():
            hit = (logits.argmax(-1) == targets) & mdm_mask
            acc = hit.sum() / mdm_mask.sum().clamp_min(1)
        return hidden[:, :-N], layers, {"loss_mdm": loss, "mdm_token_acc": acc}
