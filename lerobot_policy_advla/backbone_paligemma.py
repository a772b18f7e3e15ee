"""PaliGemma / PaliGemma 2 (`PaliGemmaForConditionalGeneration`) as an ADVLA backbone: a prefix-LM.

Layout in transformers 5.22: ``vlm.model.vision_tower`` (`SiglipVisionModel`, whose parameters sit directly under
it: ``vision_tower.embeddings.*``; transformers 5.5 nested them as ``vision_tower.vision_model.embeddings.*``),
``vlm.model.multi_modal_projector``, ``vlm.model.language_model`` (`GemmaModel` / `Gemma2Model`; Gemma scales its
token embeddings by sqrt(D) inside the embedding module, and the projected image features go in unscaled, as
PaliGemma's own forward does) and ``vlm.lm_head`` (tied to the embeddings; transformers' PaliGemma applies no
final-logit soft-capping, so neither does this backbone).

Convention (PaliGemma's processor): ``<image> x n  <bos> prompt``: each camera's (S/14)^2 SigLIP tokens (256 at
the checkpoints' 224 px; `native_image_size` is the vision config's), images normalized to [-1, 1], then BOS (the
tokenizer step adds it: `PromptFraming(bos=True)`) and the prompt. Attention is a prefix-LM: image + prompt
attend each other bidirectionally (`attention_mask(..., prefix_length=P)` gives the 4-D mask), the action text is
causal; a cached prefix needs nothing more (every action token may see the whole prefix). Position ids start at
1 (PaliGemma's convention).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from .backbone import HFBackbone, PromptFraming, sequential_positions


class PaliGemmaBackbone(HFBackbone):
    family = "paligemma"
    prefix_lm = True
    framing = PromptFraming(bos=True)
    lora_target_modules = r"vlm\.model\.language_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"

    def __init__(self, vlm: nn.Module):
        super().__init__(vlm, native_image_size=int(vlm.config.vision_config.image_size))

    @staticmethod
    def load_kwargs(hf_config) -> dict:
        """Gemma 2 soft-caps its attention logits, which only transformers' eager attention applies (SDPA
        silently skips it): PaliGemma 2 is loaded with eager attention, PaliGemma (Gemma 1) with the default."""
        text = hf_config.get_text_config()
        return {"attn_implementation": "eager"} if getattr(text, "attn_logit_softcapping", None) else {}

    def vision_modules(self) -> list[nn.Module]:
        return [self.vlm.model.vision_tower]

    def _image_features(self, images: Tensor) -> Tensor:
        tower = self.vlm.model.vision_tower
        pixels = (images * 2.0 - 1.0).to(dtype=next(tower.parameters()).dtype)  # (B, 3, S, S) in [-1, 1]
        return self.vlm.model.get_image_features(pixels).pooler_output  # (B, (S/14)^2, D)

    def positions(self, pad_mask: Tensor, image_sizes: Sequence[int] = ()) -> Tensor:
        return sequential_positions(pad_mask) + 1  # PaliGemma's position ids are 1-indexed
