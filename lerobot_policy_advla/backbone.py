"""VLM backbone adapters: the small protocol ADVLA needs from a vision-language model, and its implementations.

ADVLA touches a backbone through five operations only (so any VLM family can be plugged in):

    embed_images(images (B, 3, S, S) in [0, 1])      -> (B, N_img, D)   vision tower + connector
    embed_tokens(ids (B, L))                         -> (B, L, D)       the LM's input embedding table
    run_lm(embeds (B, L, D), attention_mask (B, P+L), position_ids (B, L), past_key_values, use_cache)
                                                     -> (hidden (B, L, D) after the final norm, cache)
    lm_logits(hidden (B, L, D), token_ids=None)      -> (B, L, V)       the LM head (or only the K columns of
                                                                        `token_ids` (K,): (B, L, K))
    native_image_size                                   the square side the vision tower expects

Implemented here for the SmolVLM / Idefics3 family (LeRobot's default SmolVLM2) and for the built-in ``tiny``
preset, a random-init SmolVLM-architecture model built from code with the byte-level tiny tokenizer.
Qwen2.5-VL, InternVL3.5 and PaliGemma adapters implement the same protocol (see `_FAMILIES`).

All `transformers` imports are local: importing this module is cheap.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from .configuration_advla import TINY_BACKBONE, ADVLAConfig

if TYPE_CHECKING:
    from transformers import PreTrainedTokenizerBase

logger = logging.getLogger(__name__)

SMOLVLM_FAMILY = ("smolvlm", "idefics3")


@runtime_checkable
class VLMBackbone(Protocol):
    hidden_size: int
    vocab_size: int
    native_image_size: int

    def embed_images(self, images: Tensor) -> Tensor: ...

    def embed_tokens(self, ids: Tensor) -> Tensor: ...

    def run_lm(
        self,
        inputs_embeds: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        past_key_values=None,
        use_cache: bool = False,
    ) -> tuple[Tensor, object]: ...

    def lm_logits(self, hidden: Tensor, token_ids: Tensor | None = None) -> Tensor:
        """(..., D) -> (..., V) logits; with `token_ids` (K,), only those K columns, in that order."""
        ...

    def vision_parameters(self) -> list[nn.Parameter]: ...


class SmolVLMBackbone(nn.Module):
    """Adapter over `SmolVLMForConditionalGeneration` / `Idefics3ForConditionalGeneration`.

    Layout in transformers 5.x: ``vlm.model.vision_model`` (SigLIP), ``vlm.model.connector`` (pixel shuffle +
    projection), ``vlm.model.text_model`` (a `LlamaModel`, final norm included) and ``vlm.lm_head``.
    Images are fed as one square per camera, normalized to [-1, 1] as SmolVLM's processor does
    (mean = std = 0.5); the image tokens' embeddings are placed directly in the sequence (no image
    placeholder tokens), as SmolVLA does.
    """

    def __init__(self, vlm: nn.Module):
        super().__init__()
        self.vlm = vlm
        text_config = vlm.config.text_config
        self.hidden_size = int(text_config.hidden_size)
        self.vocab_size = int(text_config.vocab_size)
        image_size = vlm.config.vision_config.image_size
        self.native_image_size = int(image_size if isinstance(image_size, int) else image_size[0])

    @property
    def text_model(self) -> nn.Module:
        return self.vlm.model.text_model

    def embed_images(self, images: Tensor) -> Tensor:
        vision = self.vlm.model.vision_model
        pixels = (images * 2.0 - 1.0).to(dtype=next(vision.parameters()).dtype)  # (B, 3, S, S) in [-1, 1]
        patches = vision(pixel_values=pixels).last_hidden_state  # (B, (S/p)^2, Dv)
        return self.vlm.model.connector(patches)  # (B, N_img, D)

    def embed_tokens(self, ids: Tensor) -> Tensor:
        return self.text_model.get_input_embeddings()(ids)  # (B, L, D)

    def run_lm(self, inputs_embeds, attention_mask, position_ids, past_key_values=None, use_cache=False):
        out = self.text_model(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            past_key_values=past_key_values,
            use_cache=use_cache,
        )
        return out.last_hidden_state, out.past_key_values  # (B, L, D), cache or None

    def lm_logits(self, hidden: Tensor, token_ids: Tensor | None = None) -> Tensor:
        head = self.vlm.lm_head
        if token_ids is None:
            return head(hidden)  # (B, L, V)
        # only K rows of the head: constrained decoding compares K grammar tokens of a vocabulary of up to ~50k
        return nn.functional.linear(hidden, head.weight[token_ids], None if head.bias is None else head.bias[token_ids])

    def vision_parameters(self) -> list[nn.Parameter]:
        return list(self.vlm.model.vision_model.parameters())


def build_tokenizer(vlm_model_name: str) -> PreTrainedTokenizerBase:
    """The tokenizer of a backbone (``tiny`` is built in code; a Hub id or folder goes through AutoTokenizer)."""
    if vlm_model_name == TINY_BACKBONE:
        from .tiny_tokenizer import build_tiny_tokenizer

        return build_tiny_tokenizer()
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(vlm_model_name)
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.eos_token
    return tokenizer


def tiny_vlm_config(config: ADVLAConfig, vocab_size: int, special_ids: dict[str, int]):
    """A SmolVLM-architecture config of a few million parameters (sizes from `config.tiny_*`)."""
    from transformers import LlamaConfig, SmolVLMConfig

    d = config.tiny_hidden_size
    text = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=d,
        intermediate_size=2 * d,
        num_hidden_layers=config.tiny_num_layers,
        num_attention_heads=config.tiny_num_heads,
        num_key_value_heads=max(1, config.tiny_num_heads // 2),
        max_position_embeddings=2048,
        tie_word_embeddings=False,
        **special_ids,
    )
    vision = dict(
        hidden_size=config.tiny_vision_hidden_size,
        intermediate_size=2 * config.tiny_vision_hidden_size,
        num_hidden_layers=config.tiny_vision_layers,
        num_attention_heads=max(1, config.tiny_vision_hidden_size // 32),
        image_size=config.tiny_image_size,
        patch_size=16,
    )
    vlm_config = SmolVLMConfig(
        vision_config=vision,
        text_config=text.to_dict(),
        scale_factor=2,
        image_token_id=special_ids["pad_token_id"],
        tie_word_embeddings=False,
    )
    vlm_config._attn_implementation = "sdpa"
    return vlm_config


def _build_tiny(config: ADVLAConfig, tokenizer) -> SmolVLMBackbone:
    from transformers import SmolVLMForConditionalGeneration

    special_ids = {
        "pad_token_id": tokenizer.pad_token_id,
        "bos_token_id": tokenizer.bos_token_id,
        "eos_token_id": tokenizer.eos_token_id,
    }
    vlm_config = tiny_vlm_config(config, len(tokenizer), special_ids)
    with torch.random.fork_rng(devices=[]):  # seeded init that leaves the caller's RNG untouched
        torch.manual_seed(config.tiny_seed)
        vlm = SmolVLMForConditionalGeneration(vlm_config)
    return SmolVLMBackbone(vlm)


def _build_smolvlm(config: ADVLAConfig, hf_config) -> SmolVLMBackbone:
    from transformers import AutoModelForImageTextToText

    dtype = torch.bfloat16 if config.dtype == "bfloat16" else torch.float32
    if config.load_vlm_weights:
        vlm = AutoModelForImageTextToText.from_pretrained(config.vlm_model_name, dtype=dtype)
    else:
        vlm = AutoModelForImageTextToText.from_config(hf_config, dtype=dtype)
    return SmolVLMBackbone(vlm)


_FAMILIES = {family: _build_smolvlm for family in SMOLVLM_FAMILY}


def build_backbone(config: ADVLAConfig, tokenizer) -> VLMBackbone:
    """Build the backbone named by `config.vlm_model_name` (``tiny``, a Hub id or a local folder)."""
    if config.is_tiny_backbone:
        return _build_tiny(config, tokenizer)
    from transformers import AutoConfig

    hf_config = AutoConfig.from_pretrained(config.vlm_model_name)
    family = getattr(hf_config, "model_type", None)
    if family not in _FAMILIES:
        raise NotImplementedError(
            f"`vlm_model_name={config.vlm_model_name!r}` is a {family!r} model; ADVLA supports the "
            f"{sorted(_FAMILIES)} families (e.g. HuggingFaceTB/SmolVLM2-500M-Video-Instruct) and 'tiny'. "
            "Qwen2.5-VL, InternVL3.5 and PaliGemma adapters are planned; implement `VLMBackbone` to add one."
        )
    return _FAMILIES[family](config, hf_config)
