"""VLM backbone adapters: the small protocol ADVLA needs from a vision-language model, and its implementations.

ADVLA touches a backbone through these operations only (so any VLM family can be plugged in):

    embed_images(images (B, 3, S, S) in [0, 1])      -> (B, N_img, D)   vision tower + connector, framed by the
                                                                        family's image start/end tokens if any
    embed_tokens(ids (B, L))                         -> (B, L, D)       the LM's input embedding table
    positions(pad_mask (B, L), image_sizes)          -> (B, L) or (3, B, L) position ids of a sequence that starts
                                                                        with one image block per camera (side S
                                                                        each, in `image_sizes`) and skips padding
    continue_positions(next_position (B,), T)        -> (B, T)          positions of T tokens after a cached prefix
    attention_mask(pad_mask (B, L), prefix_length)   -> what `run_lm` takes: the 2-D padding mask (causal LMs), or
                                                                        a 4-D mask, bidirectional over the first
                                                                        `prefix_length` tokens (prefix-LMs)
    run_lm(embeds (B, L, D), attention_mask, position_ids, past_key_values, use_cache)
                                                     -> (hidden (B, L, D) after the final norm, cache)
    run_lm_layers(same arguments)                    -> (hidden, cache, layers): also every decoder layer's output,
                                                        layers[j] (B, L, D) = layer j+1's (num_layers of them;
                                                        the last is `hidden` itself, after the final norm)
    num_layers                                          the LM's decoder layer count
    lm_logits(hidden (B, L, D), token_ids=None)      -> (B, L, V)       the LM head (or only the K columns of
                                                                        `token_ids` (K,): (B, L, K), or of the
                                                                        vocabulary slice `token_ids=slice(a, b)`:
                                                                        (B, L, b - a), no copy of the head)
    native_image_size                                   the square side fed to the vision tower by default
    framing                                             how the prompt text is framed (`PromptFraming`: BOS)
    lora_target_modules                                 regex (relative to the backbone) of LoRA's default targets
    set_gradient_checkpointing(enabled)                 recompute the VLM's layers in the backward pass (training)

and `expand_cache` below repeats any transformers `DynamicCache` (full and sliding-window layers) for the M
drafts. Families (`SUPPORTED_FAMILIES`): the built-in ``tiny`` preset (a random-init SmolVLM-architecture model
built from code with the byte-level tiny tokenizer), SmolVLM / Idefics3 (here), Qwen2.5-VL (`backbone_qwen.py`),
PaliGemma / PaliGemma 2 (`backbone_paligemma.py`) and InternVL3.5 in transformers' format (`backbone_internvl.py`).

All `transformers` imports are local: importing this module is cheap.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from .configuration_advla import TINY_BACKBONE

if TYPE_CHECKING:
    from transformers import PreTrainedTokenizerBase

logger = logging.getLogger(__name__)

SMOLVLM_FAMILY = ("smolvlm", "idefics3")
# transformers `model_type` -> (module, adapter class); the tiny preset is not a model_type (built from code)
_FAMILIES = {
    "smolvlm": (".backbone", "SmolVLMBackbone"),
    "idefics3": (".backbone", "SmolVLMBackbone"),
    "qwen2_5_vl": (".backbone_qwen", "Qwen2_5_VLBackbone"),
    "paligemma": (".backbone_paligemma", "PaliGemmaBackbone"),
    "internvl": (".backbone_internvl", "InternVLBackbone"),
}
SUPPORTED_FAMILIES = (TINY_BACKBONE, *_FAMILIES)
_EXAMPLES = (
    "HuggingFaceTB/SmolVLM2-500M-Video-Instruct, Qwen/Qwen2.5-VL-3B-Instruct, OpenGVLab/InternVL3_5-2B-HF, "
    "google/paligemma2-3b-pt-224"
)


class UnsupportedBackboneError(NotImplementedError):
    """`vlm_model_name` names a model of a family ADVLA has no adapter for."""


@dataclass(frozen=True)
class PromptFraming:
    """How a family frames the prompt text (the images' own start/end tokens are added by `embed_images`).

    bos: prepend the tokenizer's BOS token to the prompt (Gemma: ``<image>...<bos>prompt``; PaliGemma's processor).
    """

    bos: bool = False


@dataclass(frozen=True)
class TinySpec:
    """Sizes of the built-in ``tiny`` backbone (`ADVLAConfig.tiny_*`)."""

    hidden_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    vision_hidden_size: int = 64
    vision_layers: int = 2
    image_size: int = 128
    seed: int = 0

    @classmethod
    def from_config(cls, config) -> TinySpec:
        """The `tiny_*` fields of an `ADVLAConfig` (or any object that has them)."""
        return cls(**{f.name: getattr(config, f"tiny_{f.name}") for f in fields(cls)})


@runtime_checkable
class VLMBackbone(Protocol):
    hidden_size: int
    vocab_size: int
    num_layers: int
    native_image_size: int
    prefix_lm: bool  # image + prompt attend bidirectionally (the masked drafter's joint mask follows it)
    framing: PromptFraming
    lora_target_modules: str

    def embed_images(self, images: Tensor) -> Tensor: ...

    def embed_tokens(self, ids: Tensor) -> Tensor: ...

    def positions(self, pad_mask: Tensor, image_sizes: Sequence[int] = ()) -> Tensor: ...

    def continue_positions(self, next_position: Tensor, length: int) -> Tensor: ...

    def attention_mask(self, pad_mask: Tensor, prefix_length: int | None = None) -> Tensor: ...

    def run_lm(
        self,
        inputs_embeds: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        past_key_values=None,
        use_cache: bool = False,
    ) -> tuple[Tensor, object]: ...

    def run_lm_layers(
        self,
        inputs_embeds: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        past_key_values=None,
        use_cache: bool = False,
    ) -> tuple[Tensor, object, tuple[Tensor, ...]]: ...

    def lm_logits(self, hidden: Tensor, token_ids: Tensor | slice | None = None) -> Tensor:
        """(..., D) -> (..., V) logits; with `token_ids` (K,), only those K columns, in that order; with a slice
        `slice(a, b)` of the vocabulary, columns a..b-1 (the full head's, exactly: the verify pass's chunked
        full-vocabulary score, `verifier.chunked_target_logprobs`, is built on it)."""
        ...

    def vision_parameters(self) -> list[nn.Parameter]: ...

    def set_gradient_checkpointing(self, enabled: bool) -> None: ...


# ---- shared helpers (every family) ------------------------------------------------------------------------


def expand_cache(cache, repeats: int):
    """A new DynamicCache whose batch is repeated `repeats` times (row b -> rows b*r .. b*r+r-1).

    The input cache is left untouched (verification appends the action tokens to the cache it is given).
    The rows go to DynamicCache as broadcast views (no copy at all for a batch of 1, a robot's query), and
    DynamicCache copies them once into its own tensors: one copy of the prefix instead of two. Each layer's
    sliding window (Gemma 2's alternating layers; None for full attention) travels with it, so the copy has
    the layer types of the original (exact while the prefix is shorter than the window: 4096 for Gemma 2).
    """
    from transformers import DynamicCache

    def rows(x: Tensor) -> Tensor:  # (B, h, P, d) -> (B*r, h, P, d), row b -> rows b*r .. b*r+r-1
        return x.unsqueeze(1).expand(x.shape[0], repeats, *x.shape[1:]).flatten(0, 1)

    # iterating a DynamicCache yields each layer's window as a 0-d tensor; its constructor indexes it ([0])
    return DynamicCache(tuple((rows(k), rows(v), None if sw is None else sw.reshape(1)) for k, v, sw in cache))


def sequential_positions(mask: Tensor) -> Tensor:
    """Position ids that skip padding: (B, L) bool -> (B, L) long (0 at the first real token)."""
    return (mask.long().cumsum(-1) - 1).clamp_min(0)


def next_positions(positions: Tensor, mask: Tensor) -> Tensor:
    """The position id of the first token after a prefix: max over its real tokens + 1. (B, L) or (3, B, L) -> (B,).

    1-D positions 0..n-1 give n (the count of real tokens); M-RoPE's image tokens take fewer ids than tokens
    (an h x w grid spans max(h, w) ids), so the next id is below the token count there.
    """
    pos = positions if positions.ndim == 3 else positions[None]  # (K, B, L)
    real = mask.bool()[None].expand_as(pos)
    return torch.where(real, pos, torch.full_like(pos, -1)).amax(dim=(0, 2)) + 1


def prefix_lm_allowed(pad_mask: Tensor, prefix_length: int) -> Tensor:
    """(B, L) bool -> (B, 1, L, L) bool "may attend": every real key of the first `prefix_length` tokens, and
    causally the real keys after them (a query always sees itself, so no row is empty)."""
    L = pad_mask.shape[1]
    idx = torch.arange(L, device=pad_mask.device)
    causal = idx[None, :] <= idx[:, None]  # (L, L) key j <= query i
    in_prefix = (idx < prefix_length)[None, :].expand(L, L)
    allowed = (causal | in_prefix)[None] & pad_mask.bool()[:, None, :]  # (B, L, L)
    return (allowed | torch.eye(L, dtype=torch.bool, device=pad_mask.device))[:, None]


class HFBackbone(nn.Module):
    """What every transformers-based adapter shares: the LM call, the head, positions, masks and framing.

    Subclasses set `text_model` / `lm_head` / `vision_modules` for their layout and implement `_image_features`
    (images (B, 3, S, S) in [0, 1] -> (B, N, D)); `image_start_id` / `image_end_id` frame each camera's tokens.
    """

    family: str = ""
    prefix_lm: bool = False  # image + prompt attend bidirectionally (PaliGemma), the action text causally
    framing: PromptFraming = PromptFraming()
    lora_target_modules: str = r"vlm\.model\.language_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"

    def __init__(self, vlm: nn.Module, *, native_image_size: int):
        super().__init__()
        self.vlm = vlm
        text_config = vlm.config.get_text_config()
        self.hidden_size = int(text_config.hidden_size)
        self.vocab_size = int(text_config.vocab_size)
        self.num_layers = int(text_config.num_hidden_layers)
        self.native_image_size = int(native_image_size)
        self.image_start_id: int | None = None
        self.image_end_id: int | None = None
        self.gradient_checkpointing = False

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        """Turn transformers' own gradient checkpointing of the whole VLM on or off (every layer that supports it:
        the text decoder's and the vision tower's), non-reentrant (`use_reentrant=False`: no input has to require
        grad, so a frozen vision tower or LoRA needs nothing more). transformers only checkpoints in training
        mode; `run_lm` refuses a cached pass then, because transformers would silently drop the cache."""
        if enabled:
            self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        else:
            self.vlm.gradient_checkpointing_disable()
        self.gradient_checkpointing = bool(enabled)

    @property
    def text_model(self) -> nn.Module:
        return self.vlm.model.language_model

    @property
    def lm_head(self) -> nn.Linear:
        return self.vlm.lm_head

    def vision_modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def _image_features(self, images: Tensor) -> Tensor:
        raise NotImplementedError

    def embed_images(self, images: Tensor) -> Tensor:
        feats = self._image_features(images)  # (B, N, D)
        ends = [i for i in (self.image_start_id, self.image_end_id) if i is not None]
        if not ends:
            return feats
        B = feats.shape[0]
        ids = torch.tensor(ends, device=feats.device).expand(B, -1)
        marks = self.embed_tokens(ids).to(feats.dtype)  # (B, 2, D)
        return torch.cat([marks[:, :1], feats, marks[:, 1:]], dim=1)  # (B, 1+N+1, D)

    def embed_tokens(self, ids: Tensor) -> Tensor:
        return self.text_model.get_input_embeddings()(ids)  # (B, L, D)

    def positions(self, pad_mask: Tensor, image_sizes: Sequence[int] = ()) -> Tensor:
        """1-D positions over the real tokens (images are one token per position here)."""
        return sequential_positions(pad_mask)

    def continue_positions(self, next_position: Tensor, length: int) -> Tensor:
        """(B,) -> (B, T): text after a cached prefix takes consecutive ids (M-RoPE expands them to its 3 axes)."""
        return next_position[:, None] + torch.arange(length, device=next_position.device)

    def attention_mask(self, pad_mask: Tensor, prefix_length: int | None = None) -> Tensor:
        if not self.prefix_lm or prefix_length is None:
            return pad_mask.long()
        from .masked_diffusion import to_attention_mask

        impl = getattr(self.text_model.config, "_attn_implementation", None) or "sdpa"
        return to_attention_mask(prefix_lm_allowed(pad_mask, prefix_length), impl, self.text_model.dtype)

    def _text_forward(self, inputs_embeds, attention_mask, position_ids, past_key_values, use_cache, **kwargs):
        """The text model's forward, refused where checkpointing would silently drop the KV cache."""
        if self.gradient_checkpointing and self.training and (use_cache or past_key_values is not None):
            raise RuntimeError(
                "A cached LM pass (prefill / verify / AR decoding) ran in training mode with gradient_checkpointing=True: "
                "transformers' checkpointed layers drop the KV cache in training mode, so the result would be wrong. "
                "Expected eval mode for inference; call `policy.eval()` first (lerobot-eval and lerobot-rollout do)."
            )
        return self.text_model(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            past_key_values=past_key_values,
            use_cache=use_cache,
            **kwargs,
        )

    def run_lm(self, inputs_embeds, attention_mask, position_ids, past_key_values=None, use_cache=False):
        out = self._text_forward(inputs_embeds, attention_mask, position_ids, past_key_values, use_cache)
        return out.last_hidden_state, out.past_key_values  # (B, L, D), cache or None

    def run_lm_layers(self, inputs_embeds, attention_mask, position_ids, past_key_values=None, use_cache=False):
        """`run_lm` plus each decoder layer's output (transformers' `output_hidden_states`, embeddings dropped):
        layers[j] (B, L, D) is layer j+1's output, layers[-1] the final-normed `hidden` (transformers ties it)."""
        out = self._text_forward(inputs_embeds, attention_mask, position_ids, past_key_values, use_cache,
                                 output_hidden_states=True)
        layers = tuple(out.hidden_states[1:])  # (num_layers,) of (B, L, D)
        if len(layers) != self.num_layers:
            raise RuntimeError(f"{type(self.text_model).__name__} returned {len(layers)} layer states, expected "
                               f"num_hidden_layers={self.num_layers} (+ the embeddings).")
        return out.last_hidden_state, out.past_key_values, layers

    def lm_logits(self, hidden: Tensor, token_ids: Tensor | slice | None = None) -> Tensor:
        head = self.lm_head
        if token_ids is None:
            return head(hidden)  # (B, L, V)
        # only K rows of the head: constrained decoding compares K grammar tokens of a vocabulary of up to ~250k;
        # a slice takes a view of the head's rows (the chunked full-vocabulary verify score), an id tensor a copy
        return nn.functional.linear(hidden, head.weight[token_ids], None if head.bias is None else head.bias[token_ids])

    def vision_parameters(self) -> list[nn.Parameter]:
        return [p for m in self.vision_modules() for p in m.parameters()]


class SmolVLMBackbone(HFBackbone):
    """Adapter over `SmolVLMForConditionalGeneration` / `Idefics3ForConditionalGeneration`.

    Layout in transformers 5.x: ``vlm.model.vision_model`` (SigLIP), ``vlm.model.connector`` (pixel shuffle +
    projection), ``vlm.model.text_model`` (a `LlamaModel`, final norm included) and ``vlm.lm_head``.
    Images are fed as one square per camera, normalized to [-1, 1] as SmolVLM's processor does
    (mean = std = 0.5); the image tokens' embeddings are placed directly in the sequence (no image
    placeholder or framing tokens), as SmolVLA does. 64 tokens per 512 px camera (SmolVLM2).
    """

    family = "smolvlm"
    lora_target_modules = r"vlm\.model\.text_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"

    def __init__(self, vlm: nn.Module):
        image_size = vlm.config.vision_config.image_size
        super().__init__(vlm, native_image_size=image_size if isinstance(image_size, int) else image_size[0])

    @property
    def text_model(self) -> nn.Module:
        return self.vlm.model.text_model

    def vision_modules(self) -> list[nn.Module]:
        return [self.vlm.model.vision_model]

    def _image_features(self, images: Tensor) -> Tensor:
        vision = self.vlm.model.vision_model
        pixels = (images * 2.0 - 1.0).to(dtype=next(vision.parameters()).dtype)  # (B, 3, S, S) in [-1, 1]
        patches = vision(pixel_values=pixels).last_hidden_state  # (B, (S/p)^2, Dv)
        return self.vlm.model.connector(patches)  # (B, N_img, D)


# ---- building ---------------------------------------------------------------------------------------------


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


def backbone_family(vlm_model_name: str) -> str:
    """``tiny``, or the supported transformers `model_type` of a Hub id / folder (read from its config.json).

    Raises `UnsupportedBackboneError` for any other family, naming the supported ones.
    """
    if vlm_model_name == TINY_BACKBONE:
        return TINY_BACKBONE
    from transformers import AutoConfig

    family = getattr(AutoConfig.from_pretrained(vlm_model_name), "model_type", None)
    if family not in _FAMILIES:
        raise UnsupportedBackboneError(
            f"`vlm_model_name={vlm_model_name!r}` is a {family!r} model (config.json `model_type`). Expected one of "
            f"the supported families {list(SUPPORTED_FAMILIES)}. Pick a model of one of them (e.g. {_EXAMPLES}, "
            "or 'tiny' offline), or add an adapter: implement `VLMBackbone` (lerobot_policy_advla/backbone.py) and "
            "register its model_type in `_FAMILIES`."
        )
    return family


def _adapter_class(family: str) -> type:
    import importlib

    module, cls_name = _FAMILIES[family]
    return getattr(importlib.import_module(module, __package__), cls_name)


def prompt_framing(vlm_model_name: str) -> PromptFraming:
    """The prompt framing of a backbone's family (its adapter's `framing`), without building the model: the
    tokenizer step uses it."""
    family = backbone_family(vlm_model_name)
    return PromptFraming() if family == TINY_BACKBONE else _adapter_class(family).framing


def tiny_vlm_config(spec, vocab_size: int, special_ids: dict[str, int]):
    """A SmolVLM-architecture config of a few million parameters (`spec`: a TinySpec, or an ADVLAConfig)."""
    from transformers import LlamaConfig, SmolVLMConfig

    if not isinstance(spec, TinySpec):
        spec = TinySpec.from_config(spec)
    d = spec.hidden_size
    text = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=d,
        intermediate_size=2 * d,
        num_hidden_layers=spec.num_layers,
        num_attention_heads=spec.num_heads,
        num_key_value_heads=max(1, spec.num_heads // 2),
        max_position_embeddings=2048,
        tie_word_embeddings=False,
        **special_ids,
    )
    vision = dict(
        hidden_size=spec.vision_hidden_size,
        intermediate_size=2 * spec.vision_hidden_size,
        num_hidden_layers=spec.vision_layers,
        num_attention_heads=max(1, spec.vision_hidden_size // 32),
        image_size=spec.image_size,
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


def _build_tiny(spec: TinySpec) -> SmolVLMBackbone:
    from transformers import SmolVLMForConditionalGeneration

    from .tiny_tokenizer import build_tiny_tokenizer

    tokenizer = build_tiny_tokenizer()
    special_ids = {
        "pad_token_id": tokenizer.pad_token_id,
        "bos_token_id": tokenizer.bos_token_id,
        "eos_token_id": tokenizer.eos_token_id,
    }
    vlm_config = tiny_vlm_config(spec, len(tokenizer), special_ids)
    with torch.random.fork_rng(devices=[]):  # seeded init that leaves the caller's RNG untouched
        torch.manual_seed(spec.seed)
        vlm = SmolVLMForConditionalGeneration(vlm_config)
    return SmolVLMBackbone(vlm)


def _torch_dtype(dtype) -> torch.dtype:
    if dtype is None:  # LeRobot's base `dtype` default: PyTorch's default
        return torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    return {"bfloat16": torch.bfloat16, "float32": torch.float32, "float16": torch.float16}[dtype]


def build_backbone(name: str, *, load_weights: bool = False, dtype="float32", tiny: TinySpec | None = None,
                   gradient_checkpointing: bool = False) -> VLMBackbone:
    """Build the backbone `name` (``tiny``, a Hub id or a local folder) for its family's adapter.

    load_weights: the pretrained weights (a Hub id or folder); False builds the architecture from its config with
        random weights (what loading an ADVLA checkpoint does: its file carries every weight).
    dtype: ``float32`` / ``bfloat16`` (or a torch dtype) of the VLM's parameters.
    tiny: the sizes of the ``tiny`` preset (ignored for any other name; default `TinySpec()`).
    gradient_checkpointing: turn on the backbone's `set_gradient_checkpointing` (training memory).
    """
    backbone = _build(name, load_weights=load_weights, dtype=dtype, tiny=tiny)
    if gradient_checkpointing:
        backbone.set_gradient_checkpointing(True)
    return backbone


def _build(name: str, *, load_weights: bool, dtype, tiny: TinySpec | None) -> VLMBackbone:
    family = backbone_family(name)
    if family == TINY_BACKBONE:
        return _build_tiny(tiny or TinySpec())
    from transformers import AutoConfig, AutoModelForImageTextToText

    adapter = _adapter_class(family)
    hf_config = AutoConfig.from_pretrained(name)
    kwargs = {"dtype": _torch_dtype(dtype), **(adapter.load_kwargs(hf_config) if hasattr(adapter, "load_kwargs") else {})}
    if load_weights:
        vlm = AutoModelForImageTextToText.from_pretrained(name, **kwargs)
    else:
        vlm = AutoModelForImageTextToText.from_config(hf_config, **kwargs)
    return adapter.from_vlm(vlm, name) if hasattr(adapter, "from_vlm") else adapter(vlm)
