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

from .selection import RULES, rule_for

VLM_DTYPES = (torch.float32, torch.bfloat16)  # `dtype` (LeRobot's base field) values ADVLA's VLM accepts

TINY_BACKBONE = "tiny"  # reserved `vlm_model_name`: the built-in, offline, random-init SmolVLM-architecture model

InferenceMode = Literal["adv", "diffusion", "ar"]
Selection = Literal[tuple(RULES)]  # the rules registered in selection.py when the config is imported
VerifyScore = Literal["mean", "sum", "grammar_mean"]
ActionCodecName = Literal["textual_fast", "bins"]
ArFallback = Literal["diffusion", "error"]
ActionFrame = Literal["absolute", "chunk_relative"]
Drafter = Literal["flow", "masked", "both"]
VerifyHead = Literal["none", "value"]
ExpertContextName = Literal["final", "layers"]
ArLossVocab = Literal["full", "grammar"]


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
    Each field's comment says what it does; docs/configuration.md explains the groups at length.
    """

    # Input / output structure
    n_obs_steps: int = 1  # observation steps given to the policy; only 1 (the current frame)
    chunk_size: int = 10  # H: the horizon of every drafted, verified and executed chunk
    n_action_steps: int = 10  # steps of a chunk executed before the next query (<= chunk_size)
    normalization_mapping: dict[str, NormalizationMode] = field(  # quantiles: q01..q99 -> [-1, 1]
        default_factory=lambda: {
            FeatureType.VISUAL.value: NormalizationMode.IDENTITY,
            FeatureType.STATE.value: NormalizationMode.QUANTILES,
            FeatureType.ACTION.value: NormalizationMode.QUANTILES,
        }
    )
    image_size: int | None = None  # side the cameras are padded-resized to; None: the backbone's native size

    # Backbone
    vlm_model_name: str = TINY_BACKBONE  # Hub id / folder of a supported VLM family, or "tiny" (offline, random)
    load_vlm_weights: bool = False  # load the VLM's pretrained weights (ignored for tiny and ADVLA checkpoints)
    tiny_hidden_size: int = 128  # tiny_*: sizes of the built-in tiny backbone
    tiny_num_layers: int = 4
    tiny_num_heads: int = 4
    tiny_vision_hidden_size: int = 64
    tiny_vision_layers: int = 2
    tiny_image_size: int = 128
    tiny_seed: int = 0
    freeze_vision_encoder: bool = False  # freeze the vision tower (connector and LM still train)
    train_vlm: bool = True  # False: train the expert (and heads) only; L_AR is then only logged
    gradient_checkpointing: bool = False  # recompute the VLM's layers in backward (training forward only)

    # Prompt
    tokenizer_max_length: int = 160  # max prompt tokens (task + state text); longer raises
    state_bins: int = 256  # the state is written as integers 0..state_bins-1 of the normalized state
    default_task: str | None = None  # instruction used when a task string is empty; None: an empty task raises

    # Action codec
    action_codec: ActionCodecName = "textual_fast"  # textual_fast (DCT coefficients as text) | bins (per step)
    fast_scale: float = 10.0  # Textual FAST quantization scale
    codec_num_bins: int = 256  # bins of the `bins` codec
    max_action_tokens: int = 256  # cap on action-text tokens (training targets, verification, AR decoding)

    # Flow-matching expert
    expert_hidden_size: int = 256  # the expert: a DiT over the H noisy action tokens, cross-attending to the VLM
    expert_num_layers: int = 4
    expert_num_heads: int = 4
    expert_mlp_ratio: float = 4.0
    expert_context: ExpertContextName = "final"  # final: every block on the final prefix states | layers: per layer
    state_context: bool = False  # true: + one context token, a Linear of the normalized state (needs a state feature)
    min_period: float = 4e-3  # range of the sinusoidal time embedding
    max_period: float = 4.0

    # Draft and verify
    inference_mode: InferenceMode = "adv"  # adv (draft M, verify, select) | diffusion (one draft) | ar (decode text)
    num_drafts: int = 8  # M, the drafts per chunk in adv mode
    num_steps: int = 4  # Euler steps of the flow-matching sampler
    selection: Selection = "argmin"  # which draft runs: a rule of selection.py (docs/configuration.md lists them)
    selection_k: int = 1  # K of selection=kth (1 = argmin)
    verify_score: VerifyScore = "mean"  # token log-probs -> score: mean (the paper) | sum | grammar_mean
    adaptive_drafts: int = 0  # adaptive M: draft this many first, the rest only where the rule's test says so
    draft_agreement: float = 1e-3  # adaptive M: drafts agree at mean pairwise squared distance <= this
    coherence_threshold: float = 0.0  # adaptive M with selection=coherent: distance to the plan that suffices
    ar_invalid_fallback: ArFallback = "diffusion"  # ar mode, invalid text: run one flow draft | raise

    # Training
    fm_loss_weight: float = 1.0  # lambda in L = L_AR + lambda L_FM
    # L_AR's softmax: full (the vocabulary, the paper) | grammar (the codec's K tokens only: the LM head's K rows,
    # training at the cost of the grammar; such a checkpoint is scored with verify_score=grammar_mean)
    ar_loss_vocab: ArLossVocab = "full"
    time_sampling_beta_alpha: float = 1.5  # t ~ Beta(alpha, beta) * scale + offset (LeRobot / openpi)
    time_sampling_beta_beta: float = 1.0
    time_sampling_scale: float = 0.999
    time_sampling_offset: float = 0.001
    action_frame: ActionFrame = "absolute"  # absolute targets | chunk_relative (deltas to the chunk's start state)

    # Training presets (AdamW + cosine decay with warmup, as SmolVLA)
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-10
    optimizer_grad_clip_norm: float = 10.0
    # torch's fused AdamW (one kernel over all parameters; the same update): on a CPU the default per-tensor loop
    # is a third of a tiny model's step. None = torch's choice (LeRobot's default)
    optimizer_fused: bool | None = True
    expert_lr_scale: float = 1.0  # the expert's learning rate = optimizer_lr * this (its own param group)
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 2.5e-6

    # Real-time chunking
    rtc_config: RTCConfig | None = None  # RTC guidance of the drafts (lerobot-rollout --inference.type=rtc)

    # Masked-diffusion drafter (method.md section 6)
    drafter: Drafter = "flow"  # who drafts: flow (the expert) | masked (bin tokens in the VLM) | both (half each)
    mdm_num_bins: int = 256  # K: uniform bins per dimension over [-1, 1]
    mdm_steps: int = 10  # T: parallel decoding rounds (cosine commit schedule)
    mdm_loss_weight: float = 1.0  # mu in L = L_AR + lambda L_FM + mu L_MDM
    mdm_remask: float | None = None  # None: committed tokens are final; p in (0, 1): below p they compete again
    mdm_temperature: float = 1.0  # Gumbel-max temperature of the masked drafts; 0 = greedy (all M identical)
    fusion_weight: float = 1.0  # w of selection=fused: verify score + w * the drafter's own confidence (>= 0)

    # Verification extensions: multi-round verification, a learned verification head
    verify_rounds: int = 0  # R: re-noise the best drafts and verify again R times (0 = plain draft and verify)
    verify_keep: int = 2  # k: drafts kept per round (1 <= k <= num_drafts)
    renoise_time: float = 0.5  # t_r in (0, 1]: how far a kept draft is pushed back towards noise
    verify_head: VerifyHead = "none"  # none | value: a learned head predicting each draft's error
    verify_head_weight: float = 1.0  # w in score = mean log p(text) + w * head score; 0 = the paper's score
    verify_lm: bool = True  # False: rank by the head alone, no LM verify pass (needs a head)
    verify_head_loss_weight: float = 1.0  # nu in L = ... + nu L_head
    verify_head_only: bool = False  # train the head alone (everything else frozen, L = nu L_head)
    verify_head_train_drafts: int = 4  # drafts per training sample the head learns to rank (>= 2)
    verify_head_hidden_size: int = 128  # the head's size
    verify_head_num_layers: int = 2
    verify_head_num_heads: int = 4

    # Hub: off by default so `lerobot-train` does not demand a repo_id (LeRobot's default is True).
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("inference_mode", self.inference_mode, InferenceMode)
        rule = rule_for(self.selection)  # the registry, not `Selection`: a rule registered later is accepted
        _check_choice("verify_score", self.verify_score, VerifyScore)
        _check_choice("action_codec", self.action_codec, ActionCodecName)
        _check_choice("ar_invalid_fallback", self.ar_invalid_fallback, ArFallback)
        _check_choice("action_frame", self.action_frame, ActionFrame)
        _check_choice("ar_loss_vocab", self.ar_loss_vocab, ArLossVocab)
        if self.ar_loss_vocab == "grammar" and self.verify_score != "grammar_mean":
            raise ValueError(
                "`ar_loss_vocab='grammar'` trains the LM head's grammar rows only, so the full-vocabulary "
                f"distribution its verify_score={self.verify_score!r} reads was never trained. Expected "
                "verify_score='grammar_mean' with it; pass --policy.verify_score=grammar_mean (or "
                "--policy.ar_loss_vocab=full)."
            )
        if self.dtype is not None and self.dtype not in VLM_DTYPES:
            raise ValueError(
                f"`dtype` must be one of {[str(d).removeprefix('torch.') for d in VLM_DTYPES]} (the VLM's parameter "
                f"dtype) or unset. Got {self.dtype!r}. For bf16 mixed-precision training pass "
                "--accelerator.mixed_precision=bf16."
            )
        for name in ("gradient_checkpointing", "freeze_vision_encoder", "train_vlm", "state_context"):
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
        if self.image_size is not None:
            _check_positive("image_size", self.image_size)
        if not self.vlm_model_name:
            raise ValueError("`vlm_model_name` must be a Hub id, a local folder or 'tiny'. Got an empty string.")
        self._validate_masked_drafter()
        self._validate_verify_extensions()
        rule.validate(self)  # the rule's own fields (selection.py), once every general field is known valid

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
        state = self.robot_state_feature
        if self.state_context and (state is None or len(state.shape) != 1):
            got = "none" if state is None else f"shape {state.shape}"
            raise ValueError(
                f"`state_context=true` projects the normalized `observation.state` vector into the expert's context, "
                f"and the policy's state feature is {got}. Train on a dataset with a 1-D `observation.state`, or set "
                "--policy.state_context=false."
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=self.optimizer_fused,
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
