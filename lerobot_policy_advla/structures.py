"""The data passed between the pipeline's stages: the model's inputs, the cached prefix, the output.

Shape legend: B batch, M drafts, P prefix tokens, H chunk horizon, A action dim, V vocabulary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from torch import Tensor

from .expert import ExpertContext


@dataclass
class Prefix:
    """The cached VLM pass over [images][prompt], shared by drafting, verification and AR decoding."""

    cache: object  # transformers DynamicCache over the P prefix positions
    pad_mask: Tensor  # (B, P) bool, True = real token
    next_position: Tensor  # (B,) position id of the first action token (`backbone.continue_positions` from it)
    last_logits: Tensor  # (B, V) logits at the last prefix position (predict the first action token)
    context: ExpertContext  # the expert's cross-attention K/V of f_c (and of the state token, with state_context)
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


__all__ = ["ADVLAOutput", "ModelInputs", "Prefix"]
