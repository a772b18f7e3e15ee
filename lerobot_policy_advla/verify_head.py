"""A learned verification head (`verify_head="value"`): scores a draft against the observation, trained from
demonstrations without new labels (ADVLA paper, "learned verification heads").

    f_c (B, P, D_vlm) --ctx_proj--> (B, P, D)  -> per-block cross-attention K/V (once per prefill)
    [draft, draft - mean of its sample's M drafts] (B, M, H, 2A) --in_proj + step embedding--> (B*M, H, D)
        for each block: self-attention over the H steps, cross-attention to f_c, MLP (the expert's blocks)
    --mean over H, final MLP--> + c * log(mean squared distance to its siblings) = predicted log error (B, M)
    the head's score = -prediction

It is the flow expert's architecture (`expert.ExpertBlock`) at a fixed "time" (a learned embedding instead of
t), so it reads the same prefix states the drafts were conditioned on, but it has its own weights. Each draft is
seen with its offset from its siblings' mean: where the drafts disagree, how far a draft sits from the others is
the strongest sign of its error that needs no demonstration (verifier.consensus_scores). So the prediction is
that consensus prior, c * log distance (c learned, 1 at init: an untrained head ranks like `consensus_scores`),
plus what the network reads from the observation and the draft. It is trained
on the expert's own drafts (detached) to predict how far each one is from the demonstrated chunk
(`verifier.relative_error_loss`). Training never changes the VLM or the expert through it (its inputs are
detached), so the other losses are the same with or without a head.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .expert import ExpertBlock, ExpertContext
from .verifier import consensus_scores


class DraftValueHead(nn.Module):
    """s_psi(draft, f_c): the predicted log mean-squared error of a draft against the demonstration."""

    def __init__(self, *, action_dim: int, horizon: int, context_dim: int, hidden_size: int, num_layers: int,
                 num_heads: int):
        super().__init__()
        self.in_proj = nn.Linear(2 * action_dim, hidden_size)
        self.step_embed = nn.Parameter(torch.randn(horizon, hidden_size) * 0.02)
        self.cond = nn.Parameter(torch.zeros(hidden_size))  # the blocks' adaLN input (no flow time here)
        self.ctx_proj = nn.Sequential(nn.Linear(context_dim, hidden_size), nn.LayerNorm(hidden_size))
        self.blocks = nn.ModuleList(ExpertBlock(hidden_size, num_heads, 4.0) for _ in range(num_layers))
        self.out = nn.Sequential(nn.LayerNorm(hidden_size), nn.Linear(hidden_size, hidden_size), nn.GELU(),
                                 nn.Linear(hidden_size, 1))
        self.consensus_weight = nn.Parameter(torch.ones(()))  # c: the weight of the consensus prior
        nn.init.zeros_(self.out[-1].weight)  # at init the prediction is the consensus prior alone
        nn.init.zeros_(self.out[-1].bias)

    def encode_context(self, f_c: Tensor, pad_mask: Tensor) -> ExpertContext:
        """f_c (B, P, Dc) (detached here), pad_mask (B, P) True = valid -> every block's cross-attention K/V."""
        ctx = self.ctx_proj(f_c.detach().to(self.in_proj.weight.dtype))  # (B, P, D)
        kvs = [block.context_kv(ctx) for block in self.blocks]
        return ExpertContext(keys=[k for k, _ in kvs], values=[v for _, v in kvs],
                             attn_mask=pad_mask[:, None, None, :].bool())

    def forward(self, drafts: Tensor, ctx: ExpertContext) -> Tensor:
        """drafts (B, M, H, A) normalized actions -> predicted log error (B, M); lower = closer to the demo.

        A draft's score depends on its siblings (through their mean), so score every draft of a sample in one call.
        """
        B, M, H, _ = drafts.shape
        drafts = drafts.detach().to(self.in_proj.weight.dtype)
        feats = torch.cat([drafts, drafts - drafts.mean(1, keepdim=True)], dim=-1)  # (B, M, H, 2A)
        x = self.in_proj(feats.reshape(B * M, H, -1)) + self.step_embed
        cond = self.cond.expand(B * M, -1)  # (B*M, D)
        for block, k, v in zip(self.blocks, ctx.keys, ctx.values, strict=True):
            x = block(x, cond, k, v, ctx.attn_mask, M)  # (B*M, H, D)
        apart = -consensus_scores(drafts.float())  # (B, M) mean squared distance to the other drafts
        prior = self.consensus_weight * torch.log(apart + 1e-6)
        return (self.out(x.mean(1)).reshape(B, M) + prior).float()
