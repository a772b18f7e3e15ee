"""The masked drafter's parameters: bin / [MASK] embeddings in, bin logits out (see `masked_diffusion`).

Only built when a checkpoint is trained with ``drafter=masked|both``: a ``flow`` checkpoint has none of these
parameters. The VLM's vocabulary and LM head are untouched (the verifier's likelihood is the LM head's).
"""

from __future__ import annotations

from torch import Tensor, nn


class MaskedActionHead(nn.Module):
    """embed: ids (B, N) in 0..K (K = [MASK]) -> (B, N, D); logits: VLM final hidden (B, N, D) -> (B, N, K)."""

    def __init__(self, num_bins: int, num_positions: int, hidden_size: int):
        super().__init__()
        self.num_bins = num_bins
        self.mask_id = num_bins
        self.token = nn.Embedding(num_bins + 1, hidden_size)  # K bins + [MASK]
        self.slot = nn.Embedding(num_positions, hidden_size)  # which (h, a) a block position is
        self.out = nn.Linear(hidden_size, num_bins)
        for emb in (self.token, self.slot):
            nn.init.normal_(emb.weight, std=0.02)

    def embed(self, ids: Tensor) -> Tensor:
        return self.token(ids) + self.slot.weight[: ids.shape[-1]]  # (B, N, D)

    def logits(self, hidden: Tensor) -> Tensor:
        return self.out(hidden)  # (B, N, K)
