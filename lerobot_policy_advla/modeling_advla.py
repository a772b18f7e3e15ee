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
With `state_context`, the expert's context also gets one token of the continuous normalized state (`state=`,
`ADVLAPolicy.prepare_state`), in training and in every draft alike; the verify pass and AR decoding read the
prompt's state bins only.

The pipeline's stages live in one module each, mixed into `ADVLAModel`: drafting.py (flow / masked drafts,
RTC, adaptive M), scoring.py (action text, the verify pass), selection.py (the registry of selection rules),
ar_decoding.py (inference_mode=ar), losses.py (training); structures.py holds the data passed between them.
docs/architecture.md maps them.

Shape legend: B batch, M drafts, P prefix tokens, T action-text tokens, H chunk horizon, A action dim,
D VLM width, V vocabulary.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import replace

import torch
from lerobot.policies.chunk import ChunkPolicySpec, ExecutionMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn

from .ar_decoding import ARDecoding
from .backbone import TinySpec, VLMBackbone, build_backbone, build_tokenizer, expand_cache, next_positions
from .configuration_advla import ADVLAConfig
from .drafting import Drafting, draft_sources, draft_split
from .expert import ActionExpert, context_layers
from .image_ops import resize_with_pad
from .losses import Losses, hold_padded_steps
from .masked_head import MaskedActionHead
from .scoring import Scoring, pad_sequences
from .selection import Candidates, rule_for
from .structures import ADVLAOutput, ModelInputs, Prefix
from .textual_fast import make_codec
from .verifier import mask_leftover_padding
from .verify_head import DraftValueHead

logger = logging.getLogger(__name__)


class ADVLAModel(Drafting, Scoring, ARDecoding, Losses, nn.Module):
    """Backbone + flow-matching expert + codec (+ masked head, + learned verification head): ADVLA's math.

    `sample_actions` runs the pipeline; each stage is a mixin (drafting.py, scoring.py, ar_decoding.py,
    losses.py) over the modules built here, and the choice among drafts is the configured rule's (selection.py).
    LeRobot glue lives in ADVLAPolicy.
    """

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
            state_dim=config.robot_state_feature.shape[0] if config.state_context else None,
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

    def prefill(self, images: list[Tensor], prompt_ids: Tensor, prompt_mask: Tensor, *,
                state: Tensor | None = None) -> Prefix:
        """One VLM pass over the prefix: its cache, and the expert's context K/V (state (B, S): the normalized
        state of its token, with `state_context`; None without)."""
        embeds, pad_mask = self.embed_prefix(images, prompt_ids, prompt_mask)
        pos = self.positions(pad_mask, [x.shape[-1] for x in images])
        attn = self.backbone.attention_mask(pad_mask, prefix_length=pad_mask.shape[1])  # prefix-LMs: bidirectional
        hidden, cache, layers = self.run_lm_for_expert(embeds, attn, pos, use_cache=True)  # (B, P, D)
        return Prefix(
            cache=cache,
            pad_mask=pad_mask,
            next_position=next_positions(pos, pad_mask),  # (B,)
            last_logits=self.backbone.lm_logits(hidden[:, -1]),  # (B, V): prompt is left padded
            context=self.expert.encode_context(self.expert_inputs(hidden, layers, pad_mask.shape[1]), pad_mask,
                                               state),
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

    # ---- inference: prefill -> draft -> verify -> select ------------------------------------------------------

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
        state: Tensor | None = None,
        **rtc_kwargs,
    ) -> ADVLAOutput:
        """``adv``: draft M chunks, verify them, let the selection rule pick; ``diffusion``: one draft, no verify;
        ``ar``: constrained greedy decoding of the action text.

        noise (B, M, H, A) makes the flow drafts exact; coherence_tail (B, T, A), normalized: the previous
        chunk's unexecuted steps, for rules that read it (`SelectionRule.uses_tail`; None: an episode's first
        chunk); state (B, S): the normalized state of the expert's state token (`state_context`, `prefill`), so
        every draft of every mode sees it; rtc_kwargs: LeRobot's `inference_delay`, `prev_chunk_left_over`,
        `execution_horizon`.
        """
        c = self.config
        mode = mode or c.inference_mode
        prefix = self.prefill(images, prompt_ids, prompt_mask, state=state)  # 1. one VLM pass: cache, expert's K/V
        if mode == "ar":
            return self.decode_ar(prefix, noise=noise, generator=generator)
        if mode == "diffusion":
            drafts, confidence = self.draft_with_confidence(c.drafter, prefix, 1, noise=noise, generator=generator,
                                                            **rtc_kwargs)  # (B, 1, H, A), (B, 1)
            return ADVLAOutput(actions=drafts[:, 0], drafts=drafts, confidence=confidence)
        M = num_drafts or c.num_drafts
        self.check_rounds_without_rtc(rtc_kwargs.get("prev_chunk_left_over"))
        accept = rule_for(c.selection).adaptive_test(c, coherence_tail) if 0 < c.adaptive_drafts < M else None
        if accept is not None:  # 2-4 in two steps: more drafts only where the first ones do not pass
            return self.sample_adaptive(prefix, M, accept, noise=noise, generator=generator,
                                        coherence_tail=coherence_tail, **rtc_kwargs)
        drafts, confidence = self.draft_with_confidence(c.drafter, prefix, M, noise=noise, generator=generator,
                                                        **rtc_kwargs)  # 2. (B, M, H, A), (B, M)
        out = self.verify_and_select(prefix, drafts, generator, confidence=confidence,
                                     coherence_tail=coherence_tail)  # 3. verify (if the rule asks), 4. select
        out.confidence = confidence
        return out

    def verify_and_select(self, prefix: Prefix, drafts: Tensor, generator: torch.Generator | None = None, *,
                          confidence: Tensor | None = None, coherence_tail: Tensor | None = None) -> ADVLAOutput:
        """Score the drafts (B, M, H, A) as the configured rule asks and let it pick (selection.py).

        A rule that verifies gets the verify pass's scores (and, with `verify_rounds`, the pool of every draft
        verified, (B, M * (1 + R), H, A)); one that does not (draft_mean, coherent with a tail) gets no pass.
        confidence (B, M): the drafters' own, for rules that read it; coherence_tail (B, T, A): for rules that
        read the previous chunk's rest.
        """
        c = self.config
        rule = rule_for(c.selection)
        if rule.needs_confidence and confidence is None:
            raise ValueError(f"selection={rule.name!r} needs the drafts' confidence (draft_with_confidence).")
        scores = head = None
        passes = 0
        if rule.verifies(coherence_tail):
            scores, head = self.score_drafts(prefix, drafts)  # (B, M)
            passes = int(c.verify_lm)
            if c.verify_rounds:  # the pool of every draft verified: (B, M * (1 + R), H, A)
                drafts, scores, head = self.refine_rounds(prefix, drafts, scores, head, generator=generator)
                passes *= 1 + c.verify_rounds
        choice = rule.pick(Candidates(drafts, scores, confidence, coherence_tail, generator), c)
        return ADVLAOutput(actions=choice.actions, drafts=drafts, scores=scores, chosen=choice.index,
                           margin=choice.margin, head_scores=head, verify_passes=passes, coherence=choice.coherence,
                           num_drafted=torch.full((drafts.shape[0],), drafts.shape[1], device=drafts.device))

    def check_rounds_without_rtc(self, prev_chunk_left_over: Tensor | None) -> None:
        """`verify_rounds` re-integrates drafts without RTC guidance: refuse it where the drafts are guided."""
        if self.config.verify_rounds and self.rtc_enabled() and prev_chunk_left_over is not None:
            raise ValueError(
                "`verify_rounds` > 0 re-integrates drafts without RTC guidance, so it cannot run with RTC (the refined "
                "drafts would ignore the previous chunk). Use --policy.verify_rounds=0 with --inference.type=rtc."
            )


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
        self._coherence_tail: Tensor | None = None  # rules with `uses_tail`: the last chunk's unexecuted steps
        self.episode_ar_fallbacks = None
        self._rtc_announced = False  # the RTC log line comes once per episode / served session
        reset_chunk_anchors()  # lerobot-eval resets the policy, not the postprocessor: drop stale chunk anchors

    def drop_queued_actions(self) -> None:
        """LeRobot's: empty the action queue (a new instruction, a text query); the dropped chunk's plan goes too
        (selection='coherent'), so the next chunk is chosen as an episode's first (verified)."""
        super().drop_queued_actions()
        self._coherence_tail = None

    # ---- serving contract (lerobot-rollout --inference.type=rtc|remote, lerobot-policy-server) --------------

    def serving_refusals(self) -> dict[str, str]:
        """The LeRobot execution modes (`ExecutionMode` values) this configuration cannot serve: {mode: why,
        with the fix}. `chunk_inference_spec` declares every other mode ADVLA implements.

        - ``chunk``: refused where the selection rule says so (`SelectionRule.chunk_refusal`, adv mode):
          selection='coherent' needs the previous chunk's unexecuted steps, and a plain-chunk caller never says
          which of its actions were still queued when the next chunk starts (an aligned merge replaces the queue
          from the observation's cursor). In ``rtc_guided`` the engine hands them over as `prev_chunk_left_over`.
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
        chunk_refusal = rule_for(c.selection).chunk_refusal(c) if c.inference_mode == "adv" else None
        if chunk_refusal:
            out[ExecutionMode.CHUNK.value] = chunk_refusal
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

    def prepare_state(self, batch: dict[str, Tensor]) -> Tensor | None:
        """The normalized state (B, S) the expert's state token reads (`state_context`): `observation.state` as the
        preprocessor's normalizer left it (the prompt's state bins come from the same tensor). None when
        state_context is off (then the state reaches the model only as prompt text). The model checks its shape
        and values (`expert.check_state`); a batch without the key raises KeyError saying how to fix it.
        """
        if not self.config.state_context:
            return None
        if OBS_STATE not in batch:
            raise KeyError(
                f"state_context=true: the expert reads the normalized `{OBS_STATE}`, and the batch has none (keys: "
                f"{sorted(batch)}). Run the batch through the ADVLA preprocessor (make_pre_post_processors), which "
                f"keeps the normalized state, or map the state's key with --rename_map."
            )
        return batch[OBS_STATE]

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
                                      time=time, state=self.prepare_state(batch))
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
        coherence_tail (B, T, A): the previous chunk's unexecuted steps, for selection='coherent' (NaN rows are
        not part of the plan). None: the leftover when one is given (rows beyond the chunk dropped; the rows past
        the real leftover, the engine's padding that repeats its last action, are left out of the comparison,
        `verifier.mask_leftover_padding`), else an episode's first chunk (verified). `select_action` passes
        its own. The call keeps no state."""
        self.eval()
        inputs = self.prepare_inputs(batch)
        ids = inputs.prompt_ids
        rtc = {"inference_delay": inference_delay, "prev_chunk_left_over": prev_chunk_left_over}
        if "execution_horizon" in kwargs:
            rtc["execution_horizon"] = kwargs["execution_horizon"]
        from_leftover = (coherence_tail is None and prev_chunk_left_over is not None
                         and rule_for(self.config.selection).uses_tail and self.config.inference_mode == "adv")
        if from_leftover:  # the plan the RTC engine hands over: the previous chunk's unexecuted steps
            coherence_tail = mask_leftover_padding(  # LeRobot's padding rows (its last action repeated) left out
                self.model.rtc_prefix(prev_chunk_left_over, ids.shape[0], 1, prev_chunk_left_over))
        out = self.model.sample_actions(*inputs, noise=noise, generator=generator,
                                        coherence_tail=coherence_tail, state=self.prepare_state(batch), **rtc)
        self.last_diagnostics = self.diagnostics(out)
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
            uses_tail = rule_for(self.config.selection).uses_tail
            if uses_tail:
                kwargs["coherence_tail"] = self._coherence_tail
            full = self.predict_action_chunk(batch, noise=noise, **kwargs)  # (B, H, A)
            if uses_tail:  # what this chunk would do after its executed steps
                self._coherence_tail = full[:, n:]
            self._action_queue.extend(full[:, :n].transpose(0, 1))  # n_action_steps x (B, A)
        return self._action_queue.popleft()

    def diagnostics(self, out: ADVLAOutput) -> dict[str, float | list]:
        """What `predict_action_chunk` logs of one call (`last_diagnostics`): JSON-ready lists per sample."""
        d: dict[str, float | list] = {"mode": self.config.inference_mode}
        if out.scores is not None:
            ppl = torch.exp(-out.scores)
            d.update(
                perplexity=ppl.tolist(),
                chosen=out.chosen.tolist(),
                chosen_perplexity=ppl.gather(1, out.chosen[:, None]).squeeze(1).tolist(),
            )
            if out.margin is not None:  # a rule that ranks the drafts reports how clear its pick was
                d["margin"] = out.margin.tolist()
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



__all__ = ["ADVLAModel", "ADVLAOutput", "ADVLAPolicy", "ModelInputs", "Prefix", "draft_sources", "draft_split",
           "expand_cache", "hold_padded_steps", "pad_sequences"]
