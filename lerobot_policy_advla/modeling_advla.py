"""ADVLA: Action Draft and Verify (Zhao et al., arXiv 2603.18091) as a LeRobot policy.

    cameras --vision+connector--> image tokens ┐
    prompt "Task: ..., State: ...;\\nAction: " ┴-> VLM prefix pass (once) --> KV cache, f_c (B, P, D)
                                                                              │            │
               M noises (B*M, H, A) --4 Euler steps of the expert(x_t, t, f_c)┘            │
                        drafts (B, M, H, A) --Textual FAST--> "12 -3 0 5 |" token ids      │
                        VLM verify pass over the cached prefix expanded to B*M <-----------┘
                        score = mean log p(action text) --> select lowest perplexity --> continuous chunk

Training runs one VLM forward over [images][prompt][action text]: the LM head gives L_AR on the action text
(teacher forcing) and the prefix hidden states f_c condition the flow-matching loss L_FM (with
`expert_context=layers`, each expert block gets its own VLM layer's prefix states instead, from the same pass).

Shape legend: B batch, M drafts, P prefix tokens, T action-text tokens, H chunk horizon, A action dim,
D VLM width, V vocabulary.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch
from lerobot.policies.chunk import ChunkPolicySpec, ExecutionMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn

from . import flow_matching as fm
from . import masked_diffusion as md
from .backbone import TinySpec, VLMBackbone, build_backbone, build_tokenizer, expand_cache, next_positions
from .configuration_advla import ADVLAConfig
from .expert import ActionExpert, ExpertContext, context_layers
from .image_ops import resize_with_pad
from .masked_head import MaskedActionHead
from .textual_fast import make_codec
from .verifier import (coherence_distances, draft_errors, draft_spread, fused_scores, relative_error_loss,
                       select_drafts, sequence_scores, token_logprobs)
from .verify_head import DraftValueHead

logger = logging.getLogger(__name__)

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


def draft_split(num_drafts: int) -> tuple[int, int]:
    """``drafter=both``: M drafts = ceil(M/2) flow drafts (first) + floor(M/2) masked drafts (after them)."""
    return num_drafts - num_drafts // 2, num_drafts // 2


def draft_sources(drafter: str, num_drafts: int) -> list[str]:
    """Which drafter made each of the M drafts, in draft order ("flow" / "masked")."""
    if drafter != "both":
        return [drafter] * num_drafts
    n_flow, n_masked = draft_split(num_drafts)
    return ["flow"] * n_flow + ["masked"] * n_masked


@dataclass
class Prefix:
    """The cached VLM pass over [images][prompt], shared by drafting, verification and AR decoding."""

    cache: object  # transformers DynamicCache over the P prefix positions
    pad_mask: Tensor  # (B, P) bool, True = real token
    next_position: Tensor  # (B,) position id of the first action token (`backbone.continue_positions` from it)
    last_logits: Tensor  # (B, V) logits at the last prefix position (predict the first action token)
    context: ExpertContext  # the expert's cross-attention K/V of f_c
    head_context: ExpertContext | None = None  # the learned verification head's K/V of f_c (verify_head != none)


class ModelInputs(NamedTuple):
    """What `ADVLAModel` consumes, from a preprocessed batch (`ADVLAPolicy.prepare_inputs`)."""

    images: list[Tensor]  # one (B, 3, S, S) float in [0, 1] per camera, in `config.image_features` order
    prompt_ids: Tensor  # (B, L) long, the task + state prompt, left padded
    prompt_mask: Tensor  # (B, L), True / 1 = real token


@dataclass
class ADVLAOutput:
    actions: Tensor  # (B, H, A) the chunk to execute (normalized units)
    drafts: Tensor | None = None  # (B, M, H, A)
    scores: Tensor | None = None  # (B, M) mean log-probability of each draft's text
    chosen: Tensor | None = None  # (B,)
    margin: Tensor | None = None  # (B,) score(best) - score(second best)
    valid: Tensor | None = None  # (B,) ar mode: decoded text was valid
    texts: list[str] = field(default_factory=list)  # ar mode: decoded action text
    num_drafted: Tensor | None = None  # (B,) drafts made per sample (adv; < num_drafts where adaptive M stopped)
    agreed: Tensor | None = None  # (B,) adaptive M: the first drafts agreed, the first one was executed unverified
    fallback: Tensor | None = None  # (B,) ar mode: True = invalid text, `actions` is a flow draft instead
    head_scores: Tensor | None = None  # (B, M) the learned head's score of each draft (minus its predicted log error)
    verify_passes: int = 0  # verification passes run (1 + verify_rounds in adv mode, 0 without a verify pass)
    confidence: Tensor | None = None  # (B, M) each draft's own drafter confidence (masked: nats/token; flow: NaN)
    coherence: Tensor | None = None  # (B,) selection='coherent' after the first chunk: the executed draft's distance


class ADVLAModel(nn.Module):
    """Backbone + flow-matching expert + codec: all of ADVLA's math (LeRobot glue lives in ADVLAPolicy)."""

    def __init__(self, config: ADVLAConfig, backbone: VLMBackbone, tokenizer, action_dim: int, *,
                 masked_head: bool | None = None):
        super().__init__()
        self.config = config
        self.backbone = backbone
        self.tokenizer = tokenizer  # not a module: rebuilt from config, never in the state dict
        self.action_dim = action_dim
        self.horizon = config.chunk_size
        self.codec = make_codec(
            config.action_codec,
            config.chunk_size,
            action_dim,
            scale=config.fast_scale,
            num_bins=config.codec_num_bins,
        )
        self.expert = ActionExpert(
            action_dim=action_dim,
            horizon=config.chunk_size,
            context_dim=backbone.hidden_size,
            hidden_size=config.expert_hidden_size,
            num_layers=config.expert_num_layers,
            num_heads=config.expert_num_heads,
            mlp_ratio=config.expert_mlp_ratio,
            min_period=config.min_period,
            max_period=config.max_period,
            per_block_context=config.expert_context == "layers",
        )
        # the masked drafter's head (bins in, bin logits out): built for drafter masked/both, or where the checkpoint
        # being loaded has one (`masked_head`, set by ADVLAPolicy.from_pretrained); None for a flow-only model
        if masked_head is None:
            masked_head = config.drafter != "flow"
        n_block = config.chunk_size * action_dim
        self.mdm = MaskedActionHead(config.mdm_num_bins, n_block, backbone.hidden_size) if masked_head else None
        self.verify_head = None if config.verify_head == "none" else DraftValueHead(
            action_dim=action_dim, horizon=config.chunk_size, context_dim=backbone.hidden_size,
            hidden_size=config.verify_head_hidden_size, num_layers=config.verify_head_num_layers,
            num_heads=config.verify_head_num_heads,
        )
        self.rtc_processor = None
        self._grammar_vocab: list[tuple[int, str]] | None = None
        self._grammar_ids: dict[torch.device, Tensor] = {}  # grammar_vocab's ids as a tensor, per device
        self._grammar_lookup: dict[torch.device, Tensor] = {}  # token id -> index in grammar_vocab (-1: not one)

    # ---- prefix -------------------------------------------------------------------------------------------

    def embed_prefix(self, images: list[Tensor], prompt_ids: Tensor, prompt_mask: Tensor) -> tuple[Tensor, Tensor]:
        """[image tokens of each camera][left-padded prompt] -> embeds (B, P, D), pad mask (B, P)."""
        img = [self.backbone.embed_images(x) for x in images]  # each (B, N_img, D)
        txt = self.backbone.embed_tokens(prompt_ids)  # (B, L, D)
        embeds = torch.cat([*img, txt.to(img[0].dtype)], dim=1)  # (B, P, D)
        img_mask = torch.ones(embeds.shape[0], embeds.shape[1] - txt.shape[1], dtype=torch.bool, device=embeds.device)
        return embeds, torch.cat([img_mask, prompt_mask.bool()], dim=1)

    def positions(self, mask: Tensor, image_sizes=()) -> Tensor:
        """Position ids of [image blocks (one per camera, side S in `image_sizes`)][tokens], skipping padding:
        (B, L) bool -> (B, L) long, or (3, B, L) for M-RoPE families. The backbone owns the scheme."""
        return self.backbone.positions(mask, image_sizes)

    def prefill(self, images: list[Tensor], prompt_ids: Tensor, prompt_mask: Tensor) -> Prefix:
        embeds, pad_mask = self.embed_prefix(images, prompt_ids, prompt_mask)
        pos = self.positions(pad_mask, [x.shape[-1] for x in images])
        attn = self.backbone.attention_mask(pad_mask, prefix_length=pad_mask.shape[1])  # prefix-LMs: bidirectional
        hidden, cache, layers = self.run_lm_for_expert(embeds, attn, pos, use_cache=True)  # (B, P, D)
        return Prefix(
            cache=cache,
            pad_mask=pad_mask,
            next_position=next_positions(pos, pad_mask),  # (B,)
            last_logits=self.backbone.lm_logits(hidden[:, -1]),  # (B, V): prompt is left padded
            context=self.expert.encode_context(self.expert_inputs(hidden, layers, pad_mask.shape[1]), pad_mask),
            head_context=None if self.verify_head is None else self.verify_head.encode_context(hidden, pad_mask),
        )

    def run_lm_for_expert(self, embeds: Tensor, attn, pos: Tensor, *, use_cache: bool = False):
        """`backbone.run_lm` -> (hidden (B, L, D), cache, layers): layers is None for ``expert_context=final``,
        else every decoder layer's output (`backbone.run_lm_layers`), from the same single forward."""
        if self.config.expert_context == "final":
            return (*self.backbone.run_lm(embeds, attn, pos, past_key_values=None, use_cache=use_cache), None)
        return self.backbone.run_lm_layers(embeds, attn, pos, past_key_values=None, use_cache=use_cache)

    def expert_inputs(self, hidden: Tensor, layers: tuple[Tensor, ...] | None, P: int) -> Tensor | list[Tensor]:
        """What the expert cross-attends to over the first P (prefix) positions.

        ``final``: f_c = hidden[:, :P] (B, P, D). ``layers``: one (B, P, D) per expert block, block i's VLM layer
        (`expert.context_layers`); the last layer is taken from `hidden` (after the final norm), so a block mapped
        to it sees exactly f_c.
        """
        if layers is None:
            return hidden[:, :P]
        states = [*layers[:-1], hidden]  # VLM layers 1 .. L, each (B, L_seq, D)
        return [states[i - 1][:, :P] for i in context_layers(len(states), len(self.expert.blocks))]

    # ---- action text --------------------------------------------------------------------------------------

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
        Padded positions (mask False) hold meaningless values; reduce with `verifier.sequence_scores`.
        """
        repeats = ids.shape[0] // prefix.pad_mask.shape[0]
        cache = expand_cache(prefix.cache, repeats)
        attn = torch.cat([prefix.pad_mask.repeat_interleave(repeats, 0), mask], dim=1).long()  # (B*M, P+T)
        pos = self.backbone.continue_positions(prefix.next_position.repeat_interleave(repeats, 0), ids.shape[1])
        hidden, _ = self.backbone.run_lm(self.backbone.embed_tokens(ids), attn, pos, past_key_values=cache, use_cache=True)
        rows = torch.arange(ids.shape[0], device=ids.device) // repeats  # draft n belongs to sample n // M
        if not grammar_only:
            logits = self.backbone.lm_logits(hidden[:, :-1])  # (B*M, T-1, V): row j predicts ids[:, j+1]
            return token_logprobs(prefix.last_logits, logits, ids, first_rows=rows)
        grammar = self.grammar_token_ids(ids.device)  # (K,)
        logits = self.backbone.lm_logits(hidden[:, :-1], token_ids=grammar)  # (B*M, T-1, K)
        return token_logprobs(prefix.last_logits[:, grammar], logits, self.grammar_positions(ids, mask), first_rows=rows)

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

    # ---- training -----------------------------------------------------------------------------------------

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
    ) -> dict[str, Tensor]:
        """L_AR and L_FM (and L_MDM, drafter masked/both) from one VLM forward. actions (B, H, A) normalized;
        action_is_pad (B, H); mdm_mask (B, H*A) bool, True = [MASK] (None: `md.sample_train_mask`)."""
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
        # L_AR: positions P-1 .. P+T-2 predict the T action tokens (teacher forcing)
        logits = self.backbone.lm_logits(hidden[:, P - 1 : -1])  # (B, T, V)
        ce = nn.functional.cross_entropy(logits.float().transpose(1, 2), act_ids, reduction="none")  # (B, T)
        loss_ar = (ce * act_mask).sum() / act_mask.sum().clamp_min(1)
        # L_FM: the expert conditioned on the prefix states (f_c, or per-layer; causal: blind to the text)
        ctx = self.expert.encode_context(self.expert_inputs(hidden, layers, P), prefix_mask)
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
        with torch.no_grad():
            acc = ((logits.argmax(-1) == act_ids) & act_mask).sum() / act_mask.sum().clamp_min(1)
        out = {"loss_ar": loss_ar, "loss_fm": loss_fm, "ar_token_acc": acc, "action_text_len": act_mask.sum(1).float().mean()}
        if self.verify_head is not None:
            out.update(self.verify_head_loss(hidden[:, :P], prefix_mask, ctx, actions, action_is_pad))
        return out if self.config.drafter == "flow" else {**out, **mdm_out}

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

    # ---- masked-diffusion drafter (drafter = masked | both; math in masked_diffusion.py) ---------------------

    def _require_mdm(self) -> MaskedActionHead:
        if self.mdm is None:
            raise ValueError(
                f"`drafter={self.config.drafter!r}` needs the masked-diffusion head, and this model has none: it was "
                "built (or trained) with drafter='flow'. Run it with --policy.drafter=flow, or train with "
                "--policy.drafter=masked or --policy.drafter=both."
            )
        return self.mdm

    def _attention_mask(self, allowed: Tensor, dtype: torch.dtype) -> Tensor:
        cfg = getattr(getattr(self.backbone, "text_model", None), "config", None)
        return md.to_attention_mask(allowed, getattr(cfg, "_attn_implementation", None) or "sdpa", dtype)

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
            torch.cat([embeds, block], dim=1), self._attention_mask(allowed, embeds.dtype),
            torch.cat([pos, block_pos], dim=-1),
        )  # (B, P+T+N, D)
        logits = head.logits(hidden[:, -N:])  # (B, N, K)
        valid = None if action_is_pad is None else (~action_is_pad.bool()).repeat_interleave(self.action_dim, dim=1)
        loss = md.masked_cross_entropy(logits, targets, mdm_mask, valid)
        with torch.no_grad():
            hit = (logits.argmax(-1) == targets) & mdm_mask
            acc = hit.sum() / mdm_mask.sum().clamp_min(1)
        return hidden[:, :-N], layers, {"loss_mdm": loss, "mdm_token_acc": acc}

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
        hidden, _ = self.backbone.run_lm(block, self._attention_mask(allowed, block.dtype), pos,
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

    # ---- inference ----------------------------------------------------------------------------------------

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

    def sample_actions(
        self,
        images: list[Tensor],
        prompt_ids: Tensor,
        prompt_mask: Tensor,
        *,
        mode: str | None = None,
        num_drafts: int | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        coherence_tail: Tensor | None = None,
        **rtc_kwargs,
    ) -> ADVLAOutput:
        """Draft, render, verify, select (`adv`); or one draft (`diffusion`); or constrained AR decoding (`ar`).

        coherence_tail (B, T, A), normalized: the previous chunk's unexecuted steps; with selection='coherent' the
        draft nearest it runs and no verify pass is made (None: an episode's first chunk, verified as argmin).
        """
        c = self.config
        mode = mode or c.inference_mode
        # 1. prefill the VLM once: KV cache, f_c and the expert's cross-attention K/V
        prefix = self.prefill(images, prompt_ids, prompt_mask)
        if mode == "ar":
            return self.decode_ar(prefix, noise=noise, generator=generator)
        M = 1 if mode == "diffusion" else (num_drafts or c.num_drafts)
        if mode == "adv" and c.verify_rounds and self.rtc_enabled() and rtc_kwargs.get("prev_chunk_left_over") is not None:
            raise ValueError(
                "`verify_rounds` > 0 re-integrates drafts without RTC guidance, so it cannot run with RTC (the refined "
                "drafts would ignore the previous chunk). Use --policy.verify_rounds=0 with --inference.type=rtc."
            )
        if mode == "adv" and c.adaptive_drafts and c.adaptive_drafts < M:
            if c.selection != "coherent":
                return self._sample_adaptive(prefix, M, noise=noise, generator=generator, **rtc_kwargs)
            if coherence_tail is not None:  # an episode's first chunk is drafted M times and verified below
                return self._sample_coherent_adaptive(prefix, M, coherence_tail, noise=noise, generator=generator,
                                                      **rtc_kwargs)
        # 2. draft M chunks in one batch
        drafts, confidence = self.draft_with_confidence(c.drafter, prefix, M, noise=noise, generator=generator,
                                                        **rtc_kwargs)  # (B, M, H, A), (B, M)
        if mode == "diffusion":
            return ADVLAOutput(actions=drafts[:, 0], drafts=drafts, confidence=confidence)
        # 3-5. render, verify all drafts in one pass over the cached prefix, select the continuous chunk
        out = self._verify_and_select(prefix, drafts, generator, confidence=confidence, coherence_tail=coherence_tail)
        out.confidence = confidence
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

    def _verify_and_select(self, prefix: Prefix, drafts: Tensor, generator=None,
                           confidence: Tensor | None = None, coherence_tail: Tensor | None = None) -> ADVLAOutput:
        B, M = drafts.shape[:2]
        if self.config.selection == "draft_mean":  # no verification: the mean of the M drafts (a baseline)
            return ADVLAOutput(actions=drafts.mean(1), drafts=drafts, num_drafted=torch.full((B,), M, device=drafts.device))
        if self.config.selection == "coherent" and coherence_tail is not None:  # continue the last chunk, no verify
            dist = coherence_distances(drafts, coherence_tail.to(drafts.device))  # (B, M)
            return self._coherent_output(drafts, dist, dist.argmin(1), torch.full((B,), M, device=drafts.device))
        scores, head = self.score_drafts(prefix, drafts)  # (B, M)
        passes = int(self.config.verify_lm)
        if self.config.verify_rounds:  # the pool of every draft verified: (B, M * (1 + R), H, A)
            drafts, scores, head = self.refine_rounds(prefix, drafts, scores, head, generator=generator)
            passes *= 1 + self.config.verify_rounds
            M = drafts.shape[1]
        num_drafted = torch.full((B,), M, device=drafts.device)
        rule = "argmin" if self.config.selection in ("verified_mean", "fused", "coherent") else self.config.selection
        if self.config.selection == "fused":  # verifier + fusion_weight * the drafter's own confidence
            if confidence is None:
                raise ValueError("selection='fused' needs the drafts' confidence (draft_with_confidence).")
            ranked = fused_scores(scores, confidence, self.config.fusion_weight)
        else:
            ranked = scores
        sel = select_drafts(ranked, rule, k=self.config.selection_k, generator=generator, drafts=drafts)
        if self.config.selection == "verified_mean":  # the mean of the better half by perplexity
            keep = sel.rank_order[:, : (M + 1) // 2]  # (B, ceil(M/2))
            actions = drafts.gather(1, keep[..., None, None].expand(-1, -1, *drafts.shape[2:])).mean(1)
        else:
            actions = drafts[torch.arange(B, device=drafts.device), sel.index]  # (B, H, A)
        return ADVLAOutput(actions=actions, drafts=drafts, scores=scores, chosen=sel.index, margin=sel.margin,
                           num_drafted=num_drafted, head_scores=head, verify_passes=passes)

    def _sample_adaptive(self, prefix: Prefix, M: int, *, noise=None, generator=None, **rtc_kwargs) -> ADVLAOutput:
        """Adaptive M: draft `adaptive_drafts` first; samples whose drafts agree execute their first draft.

        The noises are those fixed M would use (`noise` or one (B, M, H, A) draw from `generator`), so where
        drafts disagree the M drafts, their scores and the choice equal fixed M's exactly. A batch drafts the
        rest only if one of its samples disagrees; samples that agreed keep their first draft either way.
        """
        c = self.config
        m0 = c.adaptive_drafts
        noise = self.fixed_m_noise(prefix, M, noise, generator)  # (B, M, H, A)
        first = self.draft(prefix, m0, noise=noise[:, :m0], **rtc_kwargs)  # (B, m0, H, A)
        agree = draft_spread(first) <= c.draft_agreement  # (B,)
        if bool(agree.all()):
            return ADVLAOutput(actions=first[:, 0], drafts=first, num_drafted=torch.full_like(agree, m0, dtype=torch.long),
                               agreed=agree)
        rest = self.draft(prefix, M - m0, noise=noise[:, m0:], **rtc_kwargs)  # (B, M - m0, H, A)
        out = self._verify_and_select(prefix, torch.cat([first, rest], dim=1), generator)
        out.actions = torch.where(agree[:, None, None], first[:, 0], out.actions)
        if out.chosen is not None:  # selection='draft_mean' picks none: the disagreeing samples run the mean
            out.chosen = torch.where(agree, torch.zeros_like(out.chosen), out.chosen)
        out.num_drafted = torch.where(agree, torch.full_like(out.num_drafted, m0), out.num_drafted)
        out.agreed = agree
        return out

    def fixed_m_noise(self, prefix: Prefix, M: int, noise: Tensor | None, generator=None) -> Tensor:
        """The (B, M, H, A) noises fixed M drafts from: `noise` reshaped, or one draw from `generator`."""
        B = prefix.pad_mask.shape[0]
        if noise is None:
            shape = (B * M, self.horizon, self.action_dim)
            noise = fm.sample_noise(shape, device=prefix.pad_mask.device, generator=generator)
        return noise.reshape(B, M, self.horizon, self.action_dim)

    def _sample_coherent_adaptive(self, prefix: Prefix, M: int, tail: Tensor, *, noise=None, generator=None,
                                  **rtc_kwargs) -> ADVLAOutput:
        """Adaptive M for selection='coherent' after an episode's first chunk: draft `adaptive_drafts` (m0) first;
        a sample whose nearest draft is within `coherence_threshold` of the plan (tail (B, T, A), normalized)
        runs it; the others draft the other M - m0 from the noises fixed M would use and run the nearest of all
        M, so their chunk equals fixed-M coherent's exactly. No verify pass either way."""
        c = self.config
        m0 = c.adaptive_drafts
        noise = self.fixed_m_noise(prefix, M, noise, generator)  # (B, M, H, A)
        drafts = self.draft(prefix, m0, noise=noise[:, :m0], **rtc_kwargs)  # (B, m0, H, A)
        tail = tail.to(drafts.device)
        dist = coherence_distances(drafts, tail)  # (B, m0)
        agree = dist.min(1).values <= c.coherence_threshold  # (B,)
        if not bool(agree.all()):
            rest = self.draft(prefix, M - m0, noise=noise[:, m0:], **rtc_kwargs)  # (B, M - m0, H, A)
            drafts = torch.cat([drafts, rest], dim=1)  # (B, M, H, A)
            dist = torch.cat([dist, coherence_distances(rest, tail)], dim=1)  # (B, M)
        index = torch.where(agree, dist[:, :m0].argmin(1), dist.argmin(1))  # (B,)
        num = torch.where(agree, torch.full_like(index, m0), torch.full_like(index, drafts.shape[1]))  # (B,)
        out = self._coherent_output(drafts, dist, index, num)
        out.agreed = agree
        return out

    @staticmethod
    def _coherent_output(drafts: Tensor, dist: Tensor, index: Tensor, num_drafted: Tensor) -> ADVLAOutput:
        """A coherent pick (no verify pass): drafts (B, M, H, A), their distances to the plan (B, M), the
        executed index (B,) and the drafts made per sample (B,)."""
        rows = torch.arange(drafts.shape[0], device=drafts.device)
        return ADVLAOutput(actions=drafts[rows, index], drafts=drafts, chosen=index, num_drafted=num_drafted,
                           verify_passes=0, coherence=dist[rows, index])

    # ---- AR decoding (the "Model-FAST" baseline) -----------------------------------------------------------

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

    def grammar_logits(self, hidden: Tensor) -> Tensor:
        """Final hidden states (B, D) -> (B, K) logits of the K grammar tokens, in `grammar_vocab()` order.

        Constrained greedy decoding only ever compares these K logits, so the LM head is applied to its K rows
        alone (K ~ 10-100 against a vocabulary of up to ~50k; `VLMBackbone.lm_logits(..., token_ids=)`).
        """
        return self.backbone.lm_logits(hidden, token_ids=self.grammar_token_ids(hidden.device))

    def _constrained_argmax(self, logits: Tensor, text: str) -> tuple[int, str] | None:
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


class ADVLAPolicy(PreTrainedPolicy):
    """LeRobot contract around ADVLAModel: input checks, action queue, diagnostics, and the chunk-serving
    contract of LeRobot's asynchronous engines and policy server (`chunk_inference_spec`)."""

    config_class = ADVLAConfig
    name = "advla"

    def __init__(self, config: ADVLAConfig, dataset_stats=None, *, from_checkpoint: bool = False,
                 checkpoint_drafter: str | None = None, **kwargs):
        """`from_checkpoint` / `checkpoint_drafter` are set by `from_pretrained` only: the checkpoint carries every
        weight, so the backbone is built from its config (no second download of the base VLM's weights), and a
        masked/both checkpoint keeps its masked head (its weights are in the file) even when run with
        --policy.drafter=flow."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        backbone = build_backbone(  # first: an unsupported family is refused before anything else is loaded
            config.vlm_model_name, load_weights=config.load_vlm_weights and not from_checkpoint, dtype=config.dtype,
            tiny=TinySpec.from_config(config), gradient_checkpointing=config.gradient_checkpointing,
        )
        self.tokenizer = build_tokenizer(config.vlm_model_name)
        masked_head = None if checkpoint_drafter is None else checkpoint_drafter != "flow"
        self.model = ADVLAModel(config, backbone, self.tokenizer, config.action_feature.shape[0], masked_head=masked_head)
        self.init_rtc_processor()
        self._set_requires_grad()
        self.last_diagnostics: dict[str, float | list] = {}
        # `ar` chunks whose text was invalid and replaced by a flow draft (ar_invalid_fallback="diffusion"):
        # cumulative counts, and per batch row since the last reset() (one episode per row in lerobot-eval)
        self.ar_chunk_count = 0
        self.ar_fallback_count = 0
        self.episode_ar_fallbacks: Tensor | None = None  # (B,) long
        self._ar_fallback_announced = False
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, strict: bool = True, **kwargs):
        from lerobot.configs.policies import PreTrainedConfig
        from safetensors import SafetensorError

        from .checkpoint_checks import check_is_advla_checkpoint, unreadable_weights_error

        hub = {k: kwargs[k] for k in ("revision", "cache_dir", "force_download", "token", "local_files_only",
                                      "proxies", "resume_download") if k in kwargs}
        if config is not None:  # built by a script (CLI overrides, env/dataset features): check it fits first
            from .envs import check_checkpoint_fits

            saved = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
            check_checkpoint_fits(saved, config, str(pretrained_name_or_path))
            check_drafter_override(saved, config, str(pretrained_name_or_path))
            drafter = getattr(saved, "drafter", "flow")
        else:
            check_is_advla_checkpoint(pretrained_name_or_path, **hub)
            # the checkpoint's own config (LeRobot would load it too): its drafter builds the same modules
            config, drafter = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub), None
        try:  # LeRobot passes the extra keywords on to __init__ (`cls(config, **kwargs)`)
            return super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, from_checkpoint=True,
                                           checkpoint_drafter=drafter, **kwargs)
        except SafetensorError as e:
            raise unreadable_weights_error(pretrained_name_or_path, e) from e

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's loader, with one exception to `strict`: the learned verification head.

        A checkpoint saved without a head loads into a policy with `verify_head=value` (the head starts fresh, said
        in one log line: train it with `--policy.verify_head_only=true`), and a head in the checkpoint is dropped
        when the policy runs with `verify_head=none`. Every other missing or unexpected key still raises.
        """
        from lerobot.policies.utils import log_model_loading_keys
        from lerobot.utils.device_utils import resolve_safetensors_device
        from safetensors.torch import load_model as load_model_as_safetensor

        missing, unexpected = load_model_as_safetensor(model, model_file, strict=False,
                                                       device=resolve_safetensors_device(map_location))
        head = "model.verify_head."
        other_missing = [k for k in missing if not k.startswith(head)]
        other_unexpected = [k for k in unexpected if not k.startswith(head)]
        if strict and (other_missing or other_unexpected):
            raise RuntimeError(
                f"Error(s) in loading state_dict for {type(model).__name__}: missing keys {other_missing[:8]}, "
                f"unexpected keys {other_unexpected[:8]} (the checkpoint {model_file} does not match this policy's "
                "architecture: check the sizes in its config.json against the --policy.* flags)."
            )
        if len(other_missing) < len(missing):
            logger.warning("ADVLA: the checkpoint has no verification head; verify_head=%r starts from random weights "
                           "(train it with --policy.verify_head_only=true).", model.config.verify_head)
        log_model_loading_keys(other_missing, other_unexpected)
        return model

    def init_rtc_processor(self) -> None:
        """(Re)build the RTC processor from `config.rtc_config` (None removes it).

        The name is LeRobot's: `lerobot-rollout --inference.type=rtc` sets `policy.config.rtc_config` to the
        CLI's `--inference.rtc.*` config after loading the checkpoint, then calls `init_rtc_processor()` if
        the policy has it (rollout/context.py), as SmolVLA and pi0 do; `lerobot-policy-server` sets it before
        the policy is built (remote_inference/deployment.py), so `__init__` runs this.

        Raises ValueError when an enabled `rtc_config` asks for an RTC mode this configuration cannot run
        (`serving_refusals`): the message names the field and the fix.
        """
        self.model.rtc_processor = None
        self._rtc_announced = False
        rtc = self.config.rtc_config
        if rtc is not None:
            refused = self.serving_refusals().get(f"rtc_{rtc.mode}") if rtc.enabled else None
            if refused:
                raise ValueError(f"ADVLA cannot run RTC mode {rtc.mode!r} with this configuration: {refused}")
            from lerobot.policies.rtc.modeling_rtc import RTCProcessor

            self.model.rtc_processor = RTCProcessor(rtc)

    def _set_requires_grad(self) -> None:
        if self.config.verify_head_only:  # add a head to a trained policy: everything else stays as it was
            for name, p in self.named_parameters():
                p.requires_grad_(name.startswith("model.verify_head."))
            return
        if not self.config.train_vlm:
            for p in self.model.backbone.parameters():
                p.requires_grad_(False)
        if self.config.freeze_vision_encoder:
            for p in self.model.backbone.vision_parameters():
                p.requires_grad_(False)

    def get_optim_params(self) -> list[nn.Parameter] | list[dict]:
        """The trainable parameters; with `expert_lr_scale` != 1 two AdamW param groups, the flow expert's at
        `optimizer_lr * expert_lr_scale` (LeRobot's scheduler then scales both groups by the same factor)."""
        trainable = [p for p in self.parameters() if p.requires_grad]
        if self.config.expert_lr_scale == 1.0:
            return trainable
        in_expert = {id(p) for p in self.model.expert.parameters()}
        expert = [p for p in trainable if id(p) in in_expert]
        rest = [p for p in trainable if id(p) not in in_expert]
        groups = [{"params": rest}] if rest else []
        if expert:
            groups.append({"params": expert, "lr": self.config.optimizer_lr * self.config.expert_lr_scale})
        return groups

    def reset(self) -> None:
        from .relative_actions import reset_chunk_anchors

        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._coherence_tail: Tensor | None = None  # selection='coherent': the last chunk's unexecuted steps
        self.episode_ar_fallbacks = None
        self._rtc_announced = False  # the RTC log line comes once per episode / served session
        reset_chunk_anchors()  # lerobot-eval resets the policy, not the postprocessor: drop stale chunk anchors

    def drop_queued_actions(self) -> None:
        """LeRobot's: empty the action queue (a new instruction, a text query); with selection='coherent' the
        dropped chunk's plan goes too, so the next chunk is chosen as an episode's first (verified)."""
        super().drop_queued_actions()
        self._coherence_tail = None

    # ---- serving contract (lerobot-rollout --inference.type=rtc|remote, lerobot-policy-server) --------------

    def serving_refusals(self) -> dict[str, str]:
        """The LeRobot execution modes (`ExecutionMode` values) this configuration cannot serve: {mode: why,
        with the fix}. `chunk_inference_spec` declares every other mode ADVLA implements.

        - ``chunk``: refused for selection='coherent' (adv): the draft nearest the previous chunk's unexecuted
          steps needs those steps, and a plain-chunk caller never says which of its actions were still queued
          when the next chunk starts (an aligned merge replaces the queue from the observation's cursor).
          In ``rtc_guided`` the engine hands them over as `prev_chunk_left_over`, which coherent reads.
        - ``rtc_guided``: refused for inference_mode='ar' (greedy text decoding, nothing to guide), for
          verify_rounds > 0 (the re-integrated drafts are not guided) and for action_frame='chunk_relative'
          (LeRobot re-anchors the leftover by subtraction, `reanchor_relative_rtc_prefix`; ADVLA's deltas
          compose rotations, relative_actions.py).
        - ``rtc_trained``: always (ADVLA is not trained with RTC prefix conditioning).
        """
        c = self.config
        out = {ExecutionMode.RTC_TRAINED.value: (
            "ADVLA is not trained with RTC prefix conditioning (no rtc_training_max_delay). Use "
            "--inference.rtc.mode=guided (lerobot-rollout) or --execution.rtc.mode=guided (lerobot-policy-server).")}
        if c.inference_mode == "adv" and c.selection == "coherent":
            out[ExecutionMode.CHUNK.value] = (
                "selection='coherent' runs the draft nearest the previous chunk's unexecuted steps, and plain chunks "
                "never tell the policy which steps those are (the engine may replace the queue from the new "
                "observation's cursor). Serve it with RTC, where they arrive as prev_chunk_left_over: "
                "`lerobot-rollout --inference.type=rtc`, or `lerobot-policy-server --execution.supported_modes="
                "'[rtc_guided]'` with `lerobot-rollout --inference.type=remote --inference.mode=rtc_guided`; or run "
                "`--inference.type=sync`, or pick another --policy.selection.")
        plain = ("serve plain chunks instead (`--inference.rtc.enabled=false` locally, `--inference.mode=chunk` "
                 "remotely) or use `--inference.type=sync`")
        if c.inference_mode == "ar":
            out[ExecutionMode.RTC_GUIDED.value] = (
                "inference_mode='ar' decodes the action text greedily and has no draft to guide towards the previous "
                f"chunk's leftover. Use --policy.inference_mode=adv (or diffusion), or {plain}.")
        elif c.inference_mode == "adv" and c.verify_rounds:
            out[ExecutionMode.RTC_GUIDED.value] = (
                f"verify_rounds={c.verify_rounds} re-integrates the kept drafts without RTC guidance, so the executed "
                f"chunk would ignore the previous one. Use --policy.verify_rounds=0, or {plain}.")
        elif c.action_frame == "chunk_relative":
            out[ExecutionMode.RTC_GUIDED.value] = (
                "action_frame='chunk_relative' composes rotations (relative_actions.py), and LeRobot's RTC re-anchors "
                "the previous chunk's leftover to the new state by plain subtraction (reanchor_relative_rtc_prefix), "
                f"which ADVLA's relative step refuses. Use --policy.action_frame=absolute, or {plain}.")
        return out

    def supports_rtc(self) -> bool:
        """LeRobot's RTC gate: True unless `serving_refusals` refuses ``rtc_guided`` (ar, verify_rounds,
        chunk_relative). Guided drafts: every flow draft follows the leftover; masked drafts fix its first
        inference_delay steps (`ADVLAModel.rtc_fixed_steps`)."""
        return ExecutionMode.RTC_GUIDED.value not in self.serving_refusals()

    def chunk_inference_spec(self) -> ChunkPolicySpec:
        """ADVLA's chunk-serving contract (LeRobot's default checks first: one observation step, no history).

        `predict_action_chunk` takes one preprocessed current observation and returns (B, chunk_size, A)
        normalized actions that the postprocessor turns into a whole chunk (absolute or chunk-relative).
        Declared: prediction_steps=chunk_size, execution_steps=n_action_steps, the modes `serving_refusals`
        does not refuse (the refused ones and why are logged once), no trained RTC, and
        retains_session_state=False: no chunk call depends on an earlier one (coherent reads the plan from
        `prev_chunk_left_over`; only `select_action`, the sync engine's path, keeps a queue and a plan).
        Raises ValueError (naming the fields) if no mode is left.
        """
        spec = super().chunk_inference_spec()
        refused = self.serving_refusals()
        modes = tuple(m for m in (ExecutionMode.CHUNK, ExecutionMode.RTC_GUIDED) if m.value not in refused)
        if not modes:
            raise ValueError("ADVLA cannot serve this configuration in any mode: " + " ".join(
                f"{m}: {why}" for m, why in refused.items()))
        if not getattr(self, "_refusals_logged", False):
            self._refusals_logged = True
            for mode in (ExecutionMode.CHUNK, ExecutionMode.RTC_GUIDED):
                if mode.value in refused:
                    logger.info("ADVLA declares no %r execution mode: %s", mode.value, refused[mode.value])
        return replace(spec, modes=modes, training_max_delay=0, retains_session_state=False)

    # ---- inputs -------------------------------------------------------------------------------------------

    def prepare_inputs(self, batch: dict[str, Tensor]) -> ModelInputs:
        """A preprocessed batch (ADVLA's preprocessor output) -> the model's inputs: the current frame of every
        camera resized with padding to the backbone's image size, and the tokenized prompt.

        `ADVLAModel.sample_actions(*policy.prepare_inputs(batch))` and `model.prefill(*...)` take them as they are.
        Raises KeyError naming the missing camera or prompt key, and ValueError for processors of another
        checkpoint.
        """
        ids, mask = self._prompt(batch)
        return ModelInputs(self._images(batch), ids, mask)

    def _images(self, batch: dict[str, Tensor]) -> list[Tensor]:
        size = self.config.image_size or self.model.backbone.native_image_size
        missing = [k for k in self.config.image_features if k not in batch]
        if missing:
            raise KeyError(
                f"Missing camera(s) {missing}: the policy was built for {sorted(self.config.image_features)}, "
                f"the batch has {sorted(k for k in batch if k.startswith('observation.image'))}. "
                "Map dataset/env keys with --rename_map."
            )
        out = []
        for key in self.config.image_features:
            img = batch[key]
            if img.ndim == 5:  # (B, T, C, H, W): the current frame
                img = img[:, -1]
            out.append(resize_with_pad(img.float(), size))  # (B, 3, S, S) in [0, 1]
        return out

    def _prompt(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        from .checkpoint_checks import check_processor_signature

        check_processor_signature(batch, self.config)  # processors of another checkpoint: say so
        if OBS_LANGUAGE_TOKENS not in batch:
            raise KeyError(
                f"The batch has no `{OBS_LANGUAGE_TOKENS}`: run it through the ADVLA preprocessor "
                "(make_pre_post_processors) which writes the task and state prompt as tokens."
            )
        return batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]

    def _check_actions(self, actions: Tensor) -> None:
        A = self.model.action_dim
        if actions.ndim != 3 or actions.shape[-1] != A or actions.shape[1] != self.config.chunk_size:
            raise ValueError(
                f"Expected `action` of shape (B, chunk_size={self.config.chunk_size}, action_dim={A}). Got "
                f"{tuple(actions.shape)}. The dataset's action width must match the policy's action feature."
            )
        peak = actions.detach().abs().amax(dim=(0, 1))  # (A,)
        if bool((peak > 1e3).any()):
            dims = (peak > 1e3).nonzero().flatten().tolist()
            raise ValueError(
                f"Normalized `action` reaches {peak.max().item():.3g} on dimension(s) {dims} (quantile-normalized "
                "actions lie around [-1, 1]): the normalizer's q01..q99 range collapsed to a point there. LeRobot "
                "averages per-episode quantiles, so a dimension constant within each episode (a gripper held open "
                "in one task, closed in another) gets q01 == q99. ADVLA's own processors widen such ranges to "
                "min/max, but `lerobot-train --policy.path=...` replaces the checkpoint's stats by the dataset's raw "
                "ones. Run `advla-widen-stats --dataset-root <dataset> --policy-path <checkpoint>` once (it writes the "
                "widened ranges into the dataset's meta/stats.json, keeping the original), then fine-tune again."
            )

    # ---- training -----------------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Tensor], noise: Tensor | None = None, time: Tensor | None = None,
                reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        actions = batch[ACTION]
        self._check_actions(actions)
        out = self.model.compute_loss(*self.prepare_inputs(batch), actions, batch.get("action_is_pad"), noise=noise,
                                      time=time)
        loss = out["loss_ar"] + self.config.fm_loss_weight * out["loss_fm"]
        if "loss_mdm" in out:  # drafter masked / both: L = L_AR + lambda L_FM + mu L_MDM
            loss = loss + self.config.mdm_loss_weight * out["loss_mdm"]
        if "loss_head" in out:  # a learned verification head: + nu L_head (alone with verify_head_only)
            head = self.config.verify_head_loss_weight * out["loss_head"]
            loss = head if self.config.verify_head_only else loss + head
        if not torch.isfinite(loss):
            raise FloatingPointError(f"Non-finite ADVLA loss: L_AR={out['loss_ar'].item()}, L_FM={out['loss_fm'].item()}.")
        logs = {"loss": loss.item(), **{k: v.item() for k, v in out.items()}}
        return loss, logs

    # ---- inference ----------------------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                             generator: torch.Generator | None = None, coherence_tail: Tensor | None = None, *,
                             inference_delay: int | None = None, prev_chunk_left_over: Tensor | None = None,
                             **kwargs) -> Tensor:
        """(B, chunk_size, A) normalized actions; diagnostics of the call in `self.last_diagnostics`.

        RTC (LeRobot's call: `inference_delay`, `prev_chunk_left_over` (T, A) or (B, T, A), normalized, the
        previous chunk's unexecuted steps from the engine's cursor on): the drafts are guided (`ADVLAModel.draft`,
        `rtc_fixed_steps`). `execution_horizon` may come in `kwargs`.
        coherence_tail (B, T, A): the previous chunk's unexecuted steps, for selection='coherent'. None: the
        leftover when one is given (rows beyond the chunk dropped; rows past the real leftover are the engine's
        padding, its last action repeated), else an episode's first chunk (verified). `select_action` passes
        its own. The call keeps no state."""
        self.eval()
        inputs = self.prepare_inputs(batch)
        ids = inputs.prompt_ids
        rtc = {"inference_delay": inference_delay, "prev_chunk_left_over": prev_chunk_left_over}
        if "execution_horizon" in kwargs:
            rtc["execution_horizon"] = kwargs["execution_horizon"]
        from_leftover = (coherence_tail is None and prev_chunk_left_over is not None
                         and self.config.selection == "coherent" and self.config.inference_mode == "adv")
        if from_leftover:  # the plan the RTC engine hands over: the previous chunk's unexecuted steps
            coherence_tail = self.model.rtc_prefix(prev_chunk_left_over, ids.shape[0], 1, prev_chunk_left_over)
        out = self.model.sample_actions(*inputs, noise=noise, generator=generator,
                                        coherence_tail=coherence_tail, **rtc)
        self.last_diagnostics = self._diagnostics(out)
        if from_leftover:
            self.last_diagnostics["coherence_tail"] = "prev_chunk_left_over"
        if out.fallback is not None:
            self._count_ar_fallbacks(out.fallback)
        # ar mode decodes text and ignores the leftover (out.drafts is None there); flow drafts are guided over the
        # execution horizon, masked drafts only where steps are fixed (inference_delay > 0: `rtc_fixed_steps`)
        sources = draft_sources(self.config.drafter, out.drafts.shape[1]) if out.drafts is not None else []
        has_leftover = self.model.rtc_enabled() and rtc.get("prev_chunk_left_over") is not None
        n_flow = sources.count("flow") if has_leftover else 0
        n_fixed = 0
        if has_leftover and "masked" in sources:
            fixed = self.model.rtc_fixed_steps(ids.shape[0], **rtc)
            n_fixed = 0 if fixed is None else fixed.shape[1]
        guided = bool(n_flow or n_fixed)
        self.last_diagnostics["rtc_guided"] = guided
        if "masked" in sources and has_leftover:
            self.last_diagnostics["rtc_fixed_steps"] = n_fixed
        if guided and not self._rtc_announced:  # once per episode: a log line that says RTC really is on
            self._rtc_announced = True
            masked = (f"; {sources.count('masked')} masked draft(s) with their first {n_fixed} step(s) fixed to it"
                      if "masked" in sources else "")
            then = ("the draft nearest the leftover runs (selection='coherent', no verify pass)" if from_leftover
                    else "verified")
            logger.info(
                "ADVLA RTC guidance active: %d draft(s) guided towards the previous chunk's leftover%s "
                "(inference_delay=%s, execution_horizon=%s), then %s.",
                n_flow, masked, rtc.get("inference_delay"), self.config.rtc_config.execution_horizon, then,
            )
        return out.actions

    def _count_ar_fallbacks(self, fallback: Tensor) -> None:
        """Tally `ar` chunks replaced by a flow draft (fallback (B,) bool); say so once, in one log line."""
        fallback = fallback.detach().cpu()
        n = int(fallback.sum())
        self.ar_chunk_count += fallback.numel()
        self.ar_fallback_count += n
        if self.episode_ar_fallbacks is None or self.episode_ar_fallbacks.shape != fallback.shape:
            self.episode_ar_fallbacks = torch.zeros(fallback.shape, dtype=torch.long)
        self.episode_ar_fallbacks += fallback.long()
        if n and not self._ar_fallback_announced:
            self._ar_fallback_announced = True
            logger.warning(
                "ADVLA ar mode: %d of %d chunk(s) had invalid action text and were replaced by a flow-matching draft "
                "(ar_invalid_fallback='diffusion'); counted in policy.ar_fallback_count / ar_chunk_count.",
                n, fallback.numel(),
            )

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        if not self._action_queue:
            n = self.config.n_action_steps
            if self.config.selection == "coherent":
                kwargs["coherence_tail"] = self._coherence_tail
            full = self.predict_action_chunk(batch, noise=noise, **kwargs)  # (B, H, A)
            if self.config.selection == "coherent":  # what this chunk would do after its executed steps
                self._coherence_tail = full[:, n:]
            self._action_queue.extend(full[:, :n].transpose(0, 1))  # n_action_steps x (B, A)
        return self._action_queue.popleft()

    def _diagnostics(self, out: ADVLAOutput) -> dict[str, float | list]:
        d: dict[str, float | list] = {"mode": self.config.inference_mode}
        if out.scores is not None:
            ppl = torch.exp(-out.scores)
            d.update(
                perplexity=ppl.tolist(),
                chosen=out.chosen.tolist(),
                margin=out.margin.tolist(),
                chosen_perplexity=ppl.gather(1, out.chosen[:, None]).squeeze(1).tolist(),
            )
        elif out.chosen is not None:  # chosen without a verify pass (selection='coherent' after the first chunk)
            d.update(chosen=out.chosen.tolist(), selected_by="coherence")
        if out.coherence is not None:  # the executed draft's distance to the plan (calibrates coherence_threshold)
            d["coherence_distance"] = out.coherence.tolist()
        if out.valid is not None:
            d.update(ar_valid=out.valid.tolist(), ar_texts=out.texts)
        if out.num_drafted is not None:
            d["drafts_used"] = out.num_drafted.tolist()
        if out.agreed is not None:
            d["drafts_agreed"] = out.agreed.tolist()
        if out.drafts is not None and self.config.drafter != "flow":
            sources = draft_sources(self.config.drafter, out.drafts.shape[1])
            d["drafter"] = self.config.drafter
            if out.chosen is not None:  # which drafter made the executed draft, per sample
                d["chosen_drafter"] = [sources[i] for i in out.chosen.tolist()]
            if out.confidence is not None:  # the drafter's own confidence per draft (NaN: a flow draft)
                d["drafter_confidence"] = out.confidence.tolist()
        if out.fallback is not None:
            d.update(ar_fallback=out.fallback.tolist())
        if out.head_scores is not None:
            d["head_scores"] = out.head_scores.tolist()
        if out.verify_passes:
            d["verify_passes"] = out.verify_passes
        return d

    # ---- PEFT hook (LeRobot's wrap_with_peft calls it; the Hub model card is hub.py's, from the config alone) --

    def _get_default_peft_targets(self) -> dict:
        """`--peft.method_type=LORA` defaults: LoRA on the VLM text model's q/k/v/o attention projections (the
        regex is the backbone adapter's `lora_target_modules`, each family's module path); the
        expert (ADVLA's new, task-specific module) is trained fully and saved with the adapter (modules_to_save).
        Override with --peft.target_modules / --peft.full_training_modules."""
        return {
            "target_modules": r"model\.backbone\." + self.model.backbone.lora_target_modules,  # the family's own
            "modules_to_save": ["model.expert"] + (["model.verify_head"] if self.model.verify_head is not None else []),
        }

    def _validate_peft_config(self, peft_config) -> None:
        if not self.config.pretrained_path:
            raise ValueError(
                "PEFT (--peft.*) fine-tunes an existing ADVLA checkpoint: LeRobot reloads the adapter on top of the "
                "base policy it was trained from. Got no --policy.path. Pass --policy.path=<checkpoint>/"
                "pretrained_model (or a Hub repo), or drop the --peft.* flags to train all weights from scratch."
            )


def check_drafter_override(saved, runtime, checkpoint: str) -> None:
    """A ``flow`` checkpoint has no masked head: refuse --policy.drafter=masked|both for it, saying why."""
    trained = getattr(saved, "drafter", "flow")  # config.json written before the field existed: flow
    if trained == "flow" and runtime.drafter != "flow":
        raise ValueError(
            f"--policy.drafter={runtime.drafter!r} needs the masked-diffusion head, but the checkpoint {checkpoint} "
            "was trained with drafter='flow' and has none. Evaluate it with --policy.drafter=flow (the default), or "
            "train a checkpoint with --policy.drafter=both (it can then run flow, masked or both)."
        )


__all__ = ["ADVLAModel", "ADVLAOutput", "ADVLAPolicy", "ModelInputs", "Prefix", "expand_cache"]
