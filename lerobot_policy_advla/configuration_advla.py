"""Configuration of the ADVLA policy (``--policy.type=advla``).

Field names are a CLI and checkpoint contract: ``config.json`` is parsed strictly by draccus, so renaming or
removing a field breaks loading of existing checkpoints. Add fields, never rename them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

import torch

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

VLM_DTYPES = (torch.float32, torch.bfloat16)  # `dtype` (LeRobot's base field) values ADVLA's VLM accepts

TINY_BACKBONE = "tiny"  # reserved `vlm_model_name`: the built-in, offline, random-init SmolVLM-architecture model

InferenceMode = Literal["adv", "diffusion", "ar"]
Selection = Literal[
    "argmin", "kth", "random", "first", "verified_consensus", "verified_mean", "draft_mean", "fused", "coherent"
]
VerifyScore = Literal["mean", "sum", "grammar_mean"]
ActionCodecName = Literal["textual_fast", "bins"]
ArFallback = Literal["diffusion", "error"]
ActionFrame = Literal["absolute", "chunk_relative"]
Drafter = Literal["flow", "masked", "both"]
VerifyHead = Literal["none", "value"]
ExpertContextName = Literal["final", "layers"]


def _check_choice(name: str, value: object, literal: object) -> None:
    choices = get_args(literal)
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {list(choices)}. Got {value!r}.")


def _check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"`{name}` must be {bound}. Got {value!r}.")


@PreTrainedConfig.register_subclass("advla")
@dataclass
class ADVLAConfig(PreTrainedConfig):
    """ADVLA: a flow-matching expert drafts action chunks, the same VLM verifies them by perplexity.

    Defaults are sized for the built-in offline ``tiny`` backbone on a CPU. For a real backbone pass e.g.
    ``--policy.vlm_model_name=HuggingFaceTB/SmolVLM2-500M-Video-Instruct --policy.load_vlm_weights=true``.

    Args:
        n_obs_steps: Observation steps given to the policy. Only 1 is supported.
        chunk_size: Horizon H of every predicted (and verified) action chunk.
        n_action_steps: Steps of a chunk executed before the policy is queried again (<= chunk_size).
        normalization_mapping: Normalization per feature type. Quantiles map the 1st..99th percentile to
            [-1, 1], FAST's recommendation for DCT coefficients and what the 256-bin state text assumes.
        image_size: Side of the square the cameras are resized (with padding) to. None: the backbone's
            native size (512 for SmolVLM2, 224 for Qwen2.5-VL (a multiple of 28 there), the vision config's for
            PaliGemma (224) and InternVL3.5 (448), `tiny_image_size` for the tiny backbone); docs/backbones.md.

        vlm_model_name: Hub id or local folder of a SmolVLM2 / Idefics3, Qwen2.5-VL, PaliGemma / PaliGemma 2 or
            InternVL3.5 (transformers format, ``-HF``) model, or ``tiny`` for the built-in offline backbone
            (random init from code, seeded; tokenizer built in code, one token per digit). Other families are
            refused with the list of supported ones (`backbone.SUPPORTED_FAMILIES`).
        load_vlm_weights: Load the backbone's pretrained weights (Hub id or folder). False builds the
            architecture from its config with random weights. Ignored for ``tiny`` and when loading an
            ADVLA checkpoint (its own weights are used).
        tiny_*: Sizes of the built-in tiny backbone.
        freeze_vision_encoder: Freeze the vision tower (the connector and LM still train).
        train_vlm: Train the language model. False trains only the expert (the AR loss is then only logged).
        gradient_checkpointing: Recompute the VLM's decoder and vision layers in the backward pass instead of
            storing their activations (transformers' `gradient_checkpointing_enable`, non-reentrant), for every
            family: less activation memory for about one more forward per step, the same gradients. Only the
            training forward is checkpointed; the cached inference passes (prefill, verify, AR decoding) run in
            eval mode and are unaffected.

        tokenizer_max_length: Max prompt tokens (task + state text). Longer prompts raise a clear error.
        state_bins: The state is written as integers 0..state_bins-1 of the normalized state (pi0.5 style).
        default_task: Instruction used when an observation's task string is empty (e.g. PushT gives none).
            None: an empty task raises.

        action_codec: ``textual_fast`` (quantized DCT coefficients as text) or ``bins`` (VLA-0 style
            per-step integers, for the tokenization ablation).
        fast_scale: Textual FAST quantization scale (FAST's default is 10).
        codec_num_bins: Number of bins of the ``bins`` codec.
        max_action_tokens: Cap on action-text tokens (training targets and AR decoding).

        expert_hidden_size, expert_num_layers, expert_num_heads, expert_mlp_ratio: the flow-matching
            expert, a DiT over the H noisy action tokens (adaLN time conditioning) that cross-attends to
            the projected hidden states of the VLM prefix (which ones: `expert_context`).
        expert_context: What the expert cross-attends to. ``final`` (the paper's design, the default): every
            block attends to the VLM's final hidden states over the prefix, through one shared projection.
            ``layers`` (SmolVLA / pi0-style per-layer conditioning): block i of n attends to the output of VLM
            layer ceil((i + 1) * L / n) of L (evenly spaced, the last block on the final, normed states;
            `expert.context_layers`), each through its own projection (Linear + LayerNorm). The VLM runs
            once either way; the expert's context K/V are still computed once per prefill. A checkpoint
            keeps the value it was trained with (the weights differ).
        min_period, max_period: Range of the sinusoidal time embedding.

        inference_mode: ``adv`` (draft M, verify, select), ``diffusion`` (one draft, no verify), ``ar``
            (grammar-constrained greedy decoding of the action text). All run on the same weights.
        num_drafts: M, the number of drafts in ``adv`` mode.
        num_steps: Euler steps of the flow-matching sampler.
        selection: ``argmin`` (lowest perplexity), ``kth`` (K-th lowest, `selection_k`), ``random``,
            ``first`` (the first draft, i.e. diffusion-only with verification logged), ``verified_consensus``
            (the most central draft among the better half by perplexity; see verifier.select_drafts),
            ``verified_mean`` (the mean of the better half by perplexity: not one of the drafts), ``draft_mean``
            (the mean of all M drafts, no verification pass: a baseline that averages the drafter's noise),
            ``fused`` (drafter masked/both: the highest verifier score + `fusion_weight` * the drafter's own
            confidence; see `fusion_weight`), ``coherent`` (ours, BID-style backward coherence: an episode's
            first chunk by the verifier (argmin), every later one the draft nearest the previous chunk's
            unexecuted steps, `verifier.coherence_distances`, with no verify pass; needs n_action_steps <
            chunk_size; the policy remembers the tail between `select_action` calls until `reset()`; an RTC
            engine or server hands it to `predict_action_chunk` as `prev_chunk_left_over`, which coherent reads;
            plain served chunks are refused, `ADVLAPolicy.serving_refusals`).
        selection_k: K for ``kth`` (1 = argmin).
        verify_score: How the verify pass's token log-probabilities become a draft's score: ``mean`` (the
            paper: mean log-probability over the full vocabulary, perplexity = exp(-score)), ``sum`` (the
            text's total log-likelihood), ``grammar_mean`` (mean, with the softmax over the codec grammar's
            tokens only; cheaper with a large vocabulary). Measured in benchmarks/verification_sweep.py.
        adaptive_drafts: Adaptive M (0 = off: always `num_drafts`). Draft this many first; a sample whose
            drafts agree (mean pairwise squared distance, normalized units, <= `draft_agreement`) executes its
            first draft without drafting more or verifying; the others draft up to `num_drafts` (the same
            noises fixed M would use) and are verified as usual. With selection='coherent' it applies to the
            chunks after the first (which is drafted M times and verified), m0 may be 1, and agreement is with
            the plan: the nearest of the m0 drafts runs if its coherence distance to the previous chunk's tail
            is <= `coherence_threshold`, else the other M - m0 are drafted and the nearest of all M runs.
        draft_agreement: The agreement threshold of `adaptive_drafts` (see benchmarks/verification_sweep.py
            for how it was calibrated).
        coherence_threshold: The threshold of `adaptive_drafts` with selection='coherent' (a mean squared
            distance, normalized units; the policy's diagnostics log the executed draft's as
            `coherence_distance`: a high quantile of those is a label-free choice, see docs/verification.md).
        ar_invalid_fallback: What ``ar`` mode executes when the decoded text is invalid: ``diffusion``
            (one flow-matching draft, counted in the diagnostics) or ``error`` (raise).

        fm_loss_weight: lambda in L = L_AR + lambda * L_FM.
        time_sampling_*: t ~ Beta(alpha, beta) * scale + offset (LeRobot / openpi convention).
        optimizer_* / scheduler_*: AdamW and cosine-with-warmup presets used by `lerobot-train`.
        expert_lr_scale: The flow-matching expert's learning rate is `expert_lr_scale` times `optimizer_lr` (its
            own AdamW param group; the schedule scales both groups alike); 1 = one learning rate for everything.
            Applied through `get_optim_params`, i.e. with lerobot-train's `use_policy_training_preset` (its
            default); without the preset LeRobot optimizes `policy.parameters()` at one learning rate.
        dtype: LeRobot's base field (`torch.dtype | None`): the VLM's parameter storage dtype, ``bfloat16`` or
            ``float32`` (None: float32); the expert stays float32. bf16 *training* is LeRobot's accelerator:
            ``--accelerator.mixed_precision=bf16``. A 0.6.1-era ``config.json`` string decodes unchanged.
        action_frame: ``absolute`` targets, or ``chunk_relative`` deltas w.r.t. the state at chunk start.
        rtc_config: Real-time chunking guidance for the drafts (`lerobot-rollout --inference.type=rtc`).

        drafter: Who drafts the M chunks that are verified: ``flow`` (the flow-matching expert), ``masked``
            (masked discrete diffusion over H*A bin tokens in the same VLM, `masked_diffusion.py`) or ``both``
            (ceil(M/2) flow drafts then floor(M/2) masked drafts, pooled into one verification). ``masked`` and
            ``both`` add the masked head and L_MDM in training; at eval a ``both``/``masked`` checkpoint may
            switch among the three, a ``flow`` checkpoint (no masked head) only runs ``flow``.
        mdm_num_bins: K, per-dimension uniform bins over the normalized range [-1, 1] (256 as Discrete
            Diffusion VLA / LLaDA-VLA).
        mdm_steps: T, parallel decoding rounds (commit schedule rho_t = cos(pi/2 (T+1-t)/(T+1)); method.md sec. 6).
        mdm_loss_weight: mu in L = L_AR + lambda L_FM + mu L_MDM.
        mdm_remask: None: committed tokens are final. A probability in (0, 1): committed tokens whose
            probability falls below it compete again for commitment (secondary re-masking).
        mdm_temperature: Sampling temperature of the masked drafts (Gumbel-max); 0 = greedy (all M identical).

        fusion_weight: w of ``selection='fused'`` (confidence-weighted fusion, HybridVLA-style; ours): the draft
            with the highest mean log-probability of its action text + w * its drafter's confidence runs. A
            masked draft's confidence is the mean log-probability of its committed bin tokens (the round that
            committed each), in nats/token like the verifier's score; flow drafts have none: with
            ``drafter=both`` they get the mean confidence of the sample's masked drafts (neutral), and
            ``drafter=flow`` refuses ``fused``. 0 = plain argmin (>= 0).

        verify_rounds: R, multi-round verification (0 = off, plain draft-and-verify). After each verification the
            best `verify_keep` drafts are re-noised to flow time `renoise_time` (x = t_r * noise + (1 - t_r) *
            draft, SDEdit-style), re-integrated over the remaining round(t_r * num_steps) Euler steps into M new
            drafts, and verified again over the same prefix cache; the best of every draft verified is executed.
        verify_keep: k, the drafts kept per round (1 <= k <= num_drafts).
        renoise_time: t_r in (0, 1]: how far a kept draft is pushed back towards noise (1 = a fresh draft).
        verify_head: ``none`` or ``value``: a learned verification head (verify_head.py) on the VLM's prefix
            states and a draft, trained on the expert's own drafts to predict each one's error to the
            demonstration. Selection then ranks drafts by LM score + `verify_head_weight` * head score.
        verify_head_weight: w in score = mean log p(text) + w * head score (head score = minus the predicted log
            error); 0 = the paper's score (the head is trained and logged only).
        verify_lm: False ranks drafts by the head alone and skips the LM's verify pass (needs a head).
        verify_head_loss_weight: nu in L = L_AR + lambda L_FM (+ mu L_MDM) + nu L_head.
        verify_head_only: Train the head alone (backbone, expert and masked head frozen, the loss is nu L_head):
            adds a head to a trained checkpoint (`--policy.path=... --policy.verify_head=value`).
        verify_head_train_drafts: Drafts per training sample the head learns from (no-grad Euler integrations of
            the current expert; their spread is what the head learns to rank).
        verify_head_hidden_size, verify_head_num_layers, verify_head_num_heads: The head's size.
    """

    # Input / output structure
    n_obs_steps: int = 1
    chunk_size: int = 10
    n_action_steps: int = 10
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            FeatureType.VISUAL.value: NormalizationMode.IDENTITY,
            FeatureType.STATE.value: NormalizationMode.QUANTILES,
            FeatureType.ACTION.value: NormalizationMode.QUANTILES,
        }
    )
    image_size: int | None = None

    # Backbone
    vlm_model_name: str = TINY_BACKBONE
    load_vlm_weights: bool = False
    tiny_hidden_size: int = 128
    tiny_num_layers: int = 4
    tiny_num_heads: int = 4
    tiny_vision_hidden_size: int = 64
    tiny_vision_layers: int = 2
    tiny_image_size: int = 128
    tiny_seed: int = 0
    freeze_vision_encoder: bool = False
    train_vlm: bool = True
    gradient_checkpointing: bool = False

    # Prompt
    tokenizer_max_length: int = 160
    state_bins: int = 256
    default_task: str | None = None

    # Action codec
    action_codec: ActionCodecName = "textual_fast"
    fast_scale: float = 10.0
    codec_num_bins: int = 256
    max_action_tokens: int = 256

    # Flow-matching expert
    expert_hidden_size: int = 256
    expert_num_layers: int = 4
    expert_num_heads: int = 4
    expert_mlp_ratio: float = 4.0
    expert_context: ExpertContextName = "final"
    min_period: float = 4e-3
    max_period: float = 4.0

    # Draft and verify
    inference_mode: InferenceMode = "adv"
    num_drafts: int = 8
    num_steps: int = 4
    selection: Selection = "argmin"
    selection_k: int = 1
    verify_score: VerifyScore = "mean"
    adaptive_drafts: int = 0
    draft_agreement: float = 1e-3
    coherence_threshold: float = 0.0
    ar_invalid_fallback: ArFallback = "diffusion"

    # Training
    fm_loss_weight: float = 1.0
    time_sampling_beta_alpha: float = 1.5
    time_sampling_beta_beta: float = 1.0
    time_sampling_scale: float = 0.999
    time_sampling_offset: float = 0.001
    action_frame: ActionFrame = "absolute"

    # Training presets (AdamW + cosine decay with warmup, as SmolVLA)
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-10
    optimizer_grad_clip_norm: float = 10.0
    expert_lr_scale: float = 1.0
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 2.5e-6

    # Real-time chunking
    rtc_config: RTCConfig | None = None

    # Masked-diffusion drafter (issue 11; method.md section 6)
    drafter: Drafter = "flow"
    mdm_num_bins: int = 256
    mdm_steps: int = 10
    mdm_loss_weight: float = 1.0
    mdm_remask: float | None = None
    mdm_temperature: float = 1.0
    fusion_weight: float = 1.0

    # Verification extensions (issue 13): multi-round verification, a learned verification head
    verify_rounds: int = 0
    verify_keep: int = 2
    renoise_time: float = 0.5
    verify_head: VerifyHead = "none"
    verify_head_weight: float = 1.0
    verify_lm: bool = True
    verify_head_loss_weight: float = 1.0
    verify_head_only: bool = False
    verify_head_train_drafts: int = 4
    verify_head_hidden_size: int = 128
    verify_head_num_layers: int = 2
    verify_head_num_heads: int = 4

    # Hub: off by default so `lerobot-train` does not demand a repo_id (LeRobot's default is True).
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("inference_mode", self.inference_mode, InferenceMode)
        _check_choice("selection", self.selection, Selection)
        _check_choice("verify_score", self.verify_score, VerifyScore)
        _check_choice("action_codec", self.action_codec, ActionCodecName)
        _check_choice("ar_invalid_fallback", self.ar_invalid_fallback, ArFallback)
        _check_choice("action_frame", self.action_frame, ActionFrame)
        if self.dtype is not None and self.dtype not in VLM_DTYPES:
            raise ValueError(
                f"`dtype` must be one of {[str(d).removeprefix('torch.') for d in VLM_DTYPES]} (the VLM's parameter "
                f"dtype) or unset. Got {self.dtype!r}. For bf16 mixed-precision training pass "
                "--accelerator.mixed_precision=bf16."
            )
        for name in ("gradient_checkpointing", "freeze_vision_encoder", "train_vlm"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"`{name}` must be true or false. Got {getattr(self, name)!r}.")
        _check_choice("expert_context", self.expert_context, ExpertContextName)
        for name in ("chunk_size", "n_action_steps", "num_drafts", "num_steps", "state_bins",
                     "codec_num_bins", "max_action_tokens", "tokenizer_max_length", "expert_hidden_size",
                     "expert_num_layers", "expert_num_heads", "fast_scale", "selection_k"):
            _check_positive(name, getattr(self, name))
        _check_positive("fm_loss_weight", self.fm_loss_weight, allow_zero=True)
        _check_positive("expert_lr_scale", self.expert_lr_scale)
        _check_positive("adaptive_drafts", self.adaptive_drafts, allow_zero=True)
        _check_positive("draft_agreement", self.draft_agreement, allow_zero=True)
        _check_positive("coherence_threshold", self.coherence_threshold, allow_zero=True)
        low = 1 if self.selection == "coherent" else 2  # coherent: one draft can agree with the plan
        if self.adaptive_drafts and not low <= self.adaptive_drafts < self.num_drafts:
            why = ("with selection='coherent' one draft can agree with the plan;" if low == 1
                   else "agreement needs two drafts;")
            raise ValueError(
                f"`adaptive_drafts` must be 0 (off) or in [{low}, num_drafts) ({why} at num_drafts it would never "
                f"save one). Got adaptive_drafts={self.adaptive_drafts}, num_drafts={self.num_drafts}."
            )
        if self.adaptive_drafts and self.drafter != "flow":
            raise ValueError(
                f"`adaptive_drafts` works with drafter='flow' only (agreement is measured on flow drafts). Got "
                f"drafter={self.drafter!r}; set --policy.adaptive_drafts=0 or --policy.drafter=flow."
            )
        if self.n_obs_steps != 1:
            raise ValueError(f"`n_obs_steps` must be 1 (ADVLA conditions on the current frame). Got {self.n_obs_steps}.")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"`n_action_steps` must be <= `chunk_size` (the chunk is the upper bound of steps executed per "
                f"query). Got n_action_steps={self.n_action_steps}, chunk_size={self.chunk_size}."
            )
        if self.expert_hidden_size % self.expert_num_heads:
            raise ValueError(
                f"`expert_hidden_size` must be divisible by `expert_num_heads`. Got "
                f"{self.expert_hidden_size} and {self.expert_num_heads}."
            )
        if self.selection == "kth" and self.selection_k > self.num_drafts:
            raise ValueError(
                f"`selection_k` must be <= `num_drafts` for selection='kth'. Got selection_k={self.selection_k}, "
                f"num_drafts={self.num_drafts}; raise --policy.num_drafts or lower --policy.selection_k."
            )
        if self.selection == "coherent":
            self._validate_coherent()
        elif self.coherence_threshold:
            raise ValueError(
                f"`coherence_threshold`={self.coherence_threshold} applies to selection='coherent' with "
                f"adaptive_drafts only; got selection={self.selection!r}. Set --policy.coherence_threshold=0 or "
                "--policy.selection=coherent."
            )
        if self.image_size is not None:
            _check_positive("image_size", self.image_size)
        if not self.vlm_model_name:
            raise ValueError("`vlm_model_name` must be a Hub id, a local folder or 'tiny'. Got an empty string.")
        self._validate_masked_drafter()
        self._validate_verify_extensions()

    def _validate_coherent(self) -> None:
        if self.n_action_steps >= self.chunk_size:
            raise ValueError(
                "selection='coherent' picks the draft nearest the previous chunk's unexecuted steps, and with "
                f"n_action_steps={self.n_action_steps} >= chunk_size={self.chunk_size} nothing is left unexecuted. "
                "Lower --policy.n_action_steps (e.g. chunk_size // 2) or pick another --policy.selection."
            )
        if self.action_frame != "absolute":
            raise ValueError(
                f"selection='coherent' compares a draft with the previous chunk's tail, which needs one action frame "
                f"for both; action_frame={self.action_frame!r} makes each chunk relative to its own start state. "
                "Use --policy.action_frame=absolute or pick another --policy.selection."
            )
        if self.verify_rounds:
            raise ValueError(
                f"selection='coherent' does not combine with `verify_rounds`={self.verify_rounds} (coherent chunks "
                "are chosen without a verify pass). Set --policy.verify_rounds=0 or pick another --policy.selection."
            )
        if self.adaptive_drafts and not self.coherence_threshold:
            raise ValueError(
                f"selection='coherent' with adaptive_drafts={self.adaptive_drafts} needs `coherence_threshold` > 0 "
                "(the distance to the plan under which the first drafts are enough; at 0 they never are). Set "
                "--policy.coherence_threshold (e.g. a high quantile of the `coherence_distance` diagnostics of a "
                "fixed-M coherent run) or --policy.adaptive_drafts=0."
            )

    def _validate_masked_drafter(self) -> None:
        _check_choice("drafter", self.drafter, Drafter)
        if self.mdm_num_bins < 2:
            raise ValueError(f"`mdm_num_bins` must be >= 2. Got {self.mdm_num_bins!r}.")
        _check_positive("mdm_steps", self.mdm_steps)
        _check_positive("mdm_loss_weight", self.mdm_loss_weight, allow_zero=True)
        _check_positive("mdm_temperature", self.mdm_temperature, allow_zero=True)
        if self.mdm_remask is not None and not 0 < self.mdm_remask < 1:
            raise ValueError(
                f"`mdm_remask` must be None (off) or a probability threshold in (0, 1). Got {self.mdm_remask!r}."
            )
        if not (self.fusion_weight >= 0 and math.isfinite(self.fusion_weight)):
            raise ValueError(f"`fusion_weight` must be a finite number >= 0. Got {self.fusion_weight!r}.")
        if self.selection == "fused" and self.drafter == "flow":
            raise ValueError(
                "`selection='fused'` combines the verifier with the drafter's own confidence, and flow drafts have "
                "none (the expert gives no likelihood of its draft). Got drafter='flow'; use --policy.drafter=both "
                "or masked (a checkpoint trained with them), or another --policy.selection."
            )

    def _validate_verify_extensions(self) -> None:
        _check_choice("verify_head", self.verify_head, VerifyHead)
        for name in ("verify_rounds", "verify_head_weight", "verify_head_loss_weight"):
            _check_positive(name, getattr(self, name), allow_zero=True)
        for name in ("verify_head_hidden_size", "verify_head_num_layers", "verify_head_num_heads"):
            _check_positive(name, getattr(self, name))
        if not 1 <= self.verify_keep <= self.num_drafts:
            raise ValueError(
                f"`verify_keep` must be in [1, num_drafts={self.num_drafts}] (the drafts kept per verification "
                f"round). Got {self.verify_keep!r}."
            )
        if not 0 < self.renoise_time <= 1:
            raise ValueError(f"`renoise_time` must be in (0, 1] (1 re-drafts from pure noise). Got {self.renoise_time!r}.")
        if self.verify_rounds and self.selection == "fused":
            raise ValueError(
                "`verify_rounds` re-drafts with the flow expert, whose drafts have no confidence for "
                "selection='fused'. Set --policy.verify_rounds=0 or another --policy.selection."
            )
        if self.verify_rounds and self.selection == "draft_mean":
            raise ValueError(
                "`verify_rounds` needs verified drafts, but selection='draft_mean' never verifies. Set "
                "--policy.verify_rounds=0 or another --policy.selection."
            )
        if self.verify_head_hidden_size % self.verify_head_num_heads:
            raise ValueError(
                f"`verify_head_hidden_size` must be divisible by `verify_head_num_heads`. Got "
                f"{self.verify_head_hidden_size} and {self.verify_head_num_heads}."
            )
        if self.verify_head == "none" and (not self.verify_lm or self.verify_head_only):
            field = "verify_lm=false" if not self.verify_lm else "verify_head_only=true"
            raise ValueError(
                f"`{field}` needs a learned verification head, and verify_head='none'. Add "
                "--policy.verify_head=value (and train it), or drop the flag."
            )
        if self.verify_head != "none" and self.verify_head_train_drafts < 2:
            raise ValueError(
                "`verify_head_train_drafts` must be >= 2: the head learns how drafts of one observation differ. "
                f"Got {self.verify_head_train_drafts!r}."
            )

    @property
    def is_tiny_backbone(self) -> bool:
        return self.vlm_model_name == TINY_BACKBONE

    # ---- LeRobot contract -------------------------------------------------------------------------------

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError(
                "ADVLA needs at least one camera (an `observation.image*` feature of type VISUAL). Got input "
                f"features {sorted(self.input_features)}."
            )
        if self.action_feature is None:
            raise ValueError(f"ADVLA needs an `action` output feature. Got {sorted(self.output_features)}.")
        if len(self.action_feature.shape) != 1:
            raise ValueError(f"`action` must be a vector feature. Got shape {self.action_feature.shape}.")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None  # (B, C, H, W) frames, no time axis

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
