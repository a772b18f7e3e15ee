"""InternVL3.5 in transformers' own format (`InternVLForConditionalGeneration`, the ``-HF`` checkpoints).

Layout in transformers 5.22 (unchanged since 5.5): ``vlm.model.vision_tower`` (InternViT), ``vlm.model.multi_modal_projector`` (after
a 0.5 pixel shuffle), ``vlm.model.language_model`` (a Qwen3 / Qwen2 model) and ``vlm.lm_head``.

Convention (this backbone's, not InternVL's processor's: the dynamic tiling is replaced by one tile per camera,
so every camera costs the same tokens): each camera is one square of the vision config's side (448 for InternVL3.5: (448/14)^2 / 4 = 256
tokens), normalized with ImageNet mean/std (InternVL's processor), framed as ``<img> <IMG_CONTEXT> x n </img>``
(the start/end ids come from the checkpoint's tokenizer); 1-D positions; no chat template.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .backbone import HFBackbone

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IMAGE_START, IMAGE_END = "<img>", "</img>"


class InternVLBackbone(HFBackbone):
    family = "internvl"
    lora_target_modules = r"vlm\.model\.language_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"

    def __init__(self, vlm: nn.Module, image_start_id: int, image_end_id: int):
        size = vlm.config.vision_config.image_size
        super().__init__(vlm, native_image_size=int(size if isinstance(size, int) else size[0]))
        self.image_start_id, self.image_end_id = int(image_start_id), int(image_end_id)

    @classmethod
    def from_vlm(cls, vlm: nn.Module, name: str) -> InternVLBackbone:
        """The adapter, with `<img>` / `</img>` looked up in the checkpoint's tokenizer (`name`)."""
        from .backbone import build_tokenizer

        tok = build_tokenizer(name)
        ids = [tok.convert_tokens_to_ids(t) for t in (IMAGE_START, IMAGE_END)]
        if any(i is None or i == tok.unk_token_id for i in ids):
            raise ValueError(
                f"The tokenizer of {name!r} has no {IMAGE_START!r} / {IMAGE_END!r} tokens (got ids {ids}); an "
                "InternVL checkpoint in transformers' format (e.g. OpenGVLab/InternVL3_5-2B-HF) has both."
            )
        return cls(vlm, *ids)

    def vision_modules(self) -> list[nn.Module]:
        return [self.vlm.model.vision_tower]

    def _image_features(self, images: Tensor) -> Tensor:
        mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=images.device).view(1, 3, 1, 1)
        cfg = self.vlm.config
        return self.vlm.model.get_image_features(
            (images - mean) / std, vision_feature_layer=cfg.vision_feature_layer,
            vision_feature_select_strategy=cfg.vision_feature_select_strategy,
        ).pooler_output  # (B, n, D)
