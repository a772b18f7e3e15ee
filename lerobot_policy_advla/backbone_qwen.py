"""Qwen2.5-VL (`Qwen2_5_VLForConditionalGeneration`) as an ADVLA backbone: M-RoPE positions over the image grid.

Layout in transformers 5.22 (unchanged since 5.5): ``vlm.model.visual`` (the ViT with 2x2 patch merger), ``vlm.model.language_model``
(`Qwen2_5_VLTextModel`, final norm included) and ``vlm.lm_head``.

Convention (this backbone's, fixed so that a checkpoint always sees the same token layout):
- each camera is one square image of side S (`native_image_size` = 224, or --policy.image_size, a multiple of
  patch 14 x merge 2 = 28), as one temporal frame repeated to the 2-frame temporal patch (what Qwen's image
  processor does for a still image), normalized with the CLIP mean/std of Qwen's processor: (S/28)^2 tokens
  (64 at 224 px), framed as ``<|vision_start|> <|image_pad|> x n <|vision_end|>`` (start/end embedded here);
- no chat template: the prompt text follows the images directly (as pi0-FAST's raw prompt);
- positions: the (3, B, L) temporal/height/width ids of `Qwen2_5_VLModel.get_rope_index` over that layout, padding
  skipped; text after the prefix (verify, AR decoding, the masked block) continues at max(prefix ids) + 1 on all
  three axes, which `continue_positions` gives as (B, T) and the text model broadcasts to (3, B, T).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .backbone import HFBackbone

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # Qwen2VLImageProcessor's image_mean / image_std
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
DEFAULT_IMAGE_SIZE = 224


class Qwen2_5_VLBackbone(HFBackbone):
    family = "qwen2_5_vl"
    lora_target_modules = r"vlm\.model\.language_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"

    def __init__(self, vlm: nn.Module, native_image_size: int = DEFAULT_IMAGE_SIZE):
        super().__init__(vlm, native_image_size=native_image_size)
        vision = vlm.config.vision_config
        self.patch_size = int(vision.patch_size)
        self.merge_size = int(vision.spatial_merge_size)
        self.temporal_patch_size = int(vision.temporal_patch_size)
        self.image_start_id = int(vlm.config.vision_start_token_id)
        self.image_end_id = int(vlm.config.vision_end_token_id)

    def vision_modules(self) -> list[nn.Module]:
        visual = self.vlm.model.visual
        return [visual.patch_embed, visual.blocks]  # the merger (the connector to the LM) stays trainable

    def grid(self, side: int) -> int:
        """Patches per image side (S / 14); the LM sees (grid / 2)^2 tokens per camera."""
        unit = self.patch_size * self.merge_size
        if side % unit:
            raise ValueError(
                f"Qwen2.5-VL takes square images whose side is a multiple of patch {self.patch_size} x merge "
                f"{self.merge_size} = {unit} px. Got {side}. Set --policy.image_size to a multiple of {unit} "
                f"(default {DEFAULT_IMAGE_SIZE}: {(DEFAULT_IMAGE_SIZE // unit) ** 2} tokens per camera)."
            )
        return side // self.patch_size

    def pixel_values(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, S, S) in [0, 1] -> flattened patches (B*g*g, 3*2*14*14) and grid_thw (B, 3), in the order of
        Qwen2VLImageProcessor (patches grouped by 2x2 merge window)."""
        B, C, S, _ = images.shape
        g, m, p, tp = self.grid(S), self.merge_size, self.patch_size, self.temporal_patch_size
        mean = torch.tensor(CLIP_MEAN, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD, device=images.device).view(1, 3, 1, 1)
        x = ((images - mean) / std).unsqueeze(1).expand(B, tp, C, S, S)  # one frame repeated to the temporal patch
        x = x.reshape(B, tp, C, g // m, m, p, g // m, m, p)
        x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)  # (B, gh/m, gw/m, m, m, C, tp, p, p)
        patches = x.reshape(B * g * g, C * tp * p * p)
        grid = torch.tensor([[1, g, g]], device=images.device).expand(B, 3)
        return patches, grid

    def _image_features(self, images: Tensor) -> Tensor:
        patches, grid = self.pixel_values(images)
        feats = self.vlm.model.get_image_features(patches, image_grid_thw=grid).pooler_output  # B x (n, D)
        return torch.stack(list(feats))  # (B, n, D)

    def positions(self, pad_mask: Tensor, image_sizes: Sequence[int] = ()) -> Tensor:
        """(B, L) -> (3, B, L) M-RoPE ids: `get_rope_index` over [start, n image tokens, end] per camera, then
        the text; padding skipped (its ids are 0 and never attended)."""
        B, L = pad_mask.shape
        types, grids = [], []
        for side in image_sizes:
            g = self.grid(side)
            n = (g // self.merge_size) ** 2
            types += [0] + [1] * n + [0]
            grids.append([1, g, g])
        if len(types) > L:
            raise ValueError(f"The sequence ({L} tokens) is shorter than its image blocks ({len(types)} tokens).")
        mm = torch.zeros(B, L, dtype=torch.int, device=pad_mask.device)
        mm[:, : len(types)] = torch.tensor(types, dtype=torch.int, device=pad_mask.device)
        ids = torch.zeros(B, L, dtype=torch.long, device=pad_mask.device)  # only the token types are read
        grid_thw = torch.tensor(grids * B, dtype=torch.long, device=pad_mask.device) if grids else None
        if grid_thw is None:
            return super().positions(pad_mask)[None].expand(3, B, L)
        pos, _ = self.vlm.model.get_rope_index(ids, mm_token_type_ids=mm, image_grid_thw=grid_thw,
                                               attention_mask=pad_mask.long())
        return pos  # (3, B, L)
