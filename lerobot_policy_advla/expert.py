"""The flow-matching action expert: a small DiT over the H noisy action tokens (GR00T-style).

    x_t (N, H, A) --in_proj--> tokens (N, H, D) + learned step embedding
        for each block:   adaLN(t) -> self-attention over the H steps (bidirectional, per draft)
                          cross-attention to the projected VLM prefix states (B, P, D) (f_c, or block i's own VLM
                          layer: see Context below), key-padding masked
                          adaLN(t) -> MLP
    --final adaLN + out_proj--> v (N, H, A)

Context (`ADVLAConfig.expert_context`): ``final`` (the paper's design) gives every block the VLM's final hidden
states over the prefix, f_c (B, P, Dc), through one shared projection `ctx_proj`; ``layers`` gives block i its
own VLM layer's hidden states over the prefix (`context_layers` says which), each through its own projection
`ctx_projs[i]` (Linear + LayerNorm: intermediate residual streams are not normalized), as SmolVLA / pi0
condition their expert on per-layer prefix states. Either way the backbone is only asked for hidden states
(`VLMBackbone.run_lm_layers`), so any backbone works.
State token (`ADVLAConfig.state_context`, off by default): the normalized robot state (B, S) also enters the
context as one more token, `state_proj(state)` (one Linear, SmolVLA's `state_proj`), appended after the P prefix
tokens of every block's projected context and always attended: (B, P+1, D). Off, the state reaches the expert
only through the VLM, as the prompt's state bins (processor_advla.py).
N = B * M: the M drafts of sample b are rows b*M .. b*M+M-1. For cross-attention the M drafts of a sample are
laid side by side as one query sequence of length M*H, so the context K/V are computed once per sample (in
`encode_context`) and shared by every draft and every Euler step: nothing is expanded to B*M.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding
from torch import Tensor, nn


@dataclass
class ExpertContext:
    """Per-block cross-attention keys/values of f_c, computed once per `sample_actions` call."""

    keys: list[Tensor]  # each (B, heads, P, dh); P + 1 with the state token (the last key)
    values: list[Tensor]  # each (B, heads, P, dh); likewise
    attn_mask: Tensor  # (B, 1, 1, P) bool, True = attend; (B, 1, 1, P + 1) with the state token, last entry True


def context_layers(num_vlm_layers: int, num_blocks: int) -> list[int]:
    """For ``expert_context=layers``: the VLM layer whose output block i cross-attends to, 1-based (layer L =
    the final hidden states after the LM's final norm, i.e. f_c). Evenly spaced, ending at the last layer:
    block i -> ceil((i + 1) * L / n). L = 4, n = 4: [1, 2, 3, 4]; L = 24, n = 4: [6, 12, 18, 24]; L = 2,
    n = 4: [1, 1, 2, 2]."""
    if num_vlm_layers < 1 or num_blocks < 1:
        raise ValueError(f"Expected >= 1 VLM layers and expert blocks. Got {num_vlm_layers} and {num_blocks}.")
    return [-(-(i + 1) * num_vlm_layers // num_blocks) for i in range(num_blocks)]


STATE_FIX = ("Pass the normalized `observation.state` the ADVLA preprocessor writes (`ADVLAPolicy.prepare_state("
             "batch)`; `model.prefill`, `sample_actions` and `compute_loss` take it as `state=`), or use a checkpoint "
             "trained with state_context=false.")


def check_state(state: Tensor | None, batch_size: int, state_dim: int) -> None:
    """The state token's input (`state_context`): a finite floating-point (B, S) tensor of the normalized state.

    Raises ValueError saying what was expected, what came and how to fix it: a missing state (None), another
    shape (a (B, T, S) history, another robot's width, another batch size), or NaN / inf entries (which would
    become a plausible-looking token and plausible-looking actions).
    """
    want = f"the normalized `observation.state` of shape ({batch_size}, {state_dim})"
    if state is None:
        raise ValueError(f"state_context=true: the expert's context has a state token, and no state was given. "
                         f"Expected {want}. {STATE_FIX}")
    if not isinstance(state, Tensor) or not state.is_floating_point() or tuple(state.shape) != (batch_size, state_dim):
        got = (f"a {state.dtype} tensor of shape {tuple(state.shape)}" if isinstance(state, Tensor)
               else type(state).__name__)
        raise ValueError(f"state_context=true: expected {want} (floating point), got {got}. {STATE_FIX}")
    bad = ~torch.isfinite(state)
    if bool(bad.any()):
        rows = bad.any(1).nonzero().flatten().tolist()
        raise ValueError(
            f"state_context=true: the state holds {int(bad.sum())} non-finite value(s) in batch row(s) {rows[:8]} "
            f"(e.g. {state[bad][:4].tolist()}). Expected {want} with finite entries: fix the source (a sensor or "
            "driver read that failed, a normalizer whose range collapsed) or skip this frame."
        )


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


def _context_projection(context_dim: int, hidden_size: int) -> nn.Module:
    return nn.Sequential(nn.Linear(context_dim, hidden_size), nn.LayerNorm(hidden_size))  # (B, P, Dc) -> (B, P, D)


class ExpertBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.attn_out = nn.Linear(dim, dim)
        self.norm_x = nn.LayerNorm(dim, eps=1e-6)
        self.cross_q = nn.Linear(dim, dim)
        self.cross_kv = nn.Linear(dim, 2 * dim)
        self.cross_out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.ada = nn.Linear(dim, 6 * dim)  # shift/scale/gate for attention and MLP (adaLN-Zero)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def _split_heads(self, x: Tensor) -> Tensor:
        n, s, d = x.shape
        return x.view(n, s, self.heads, d // self.heads).transpose(1, 2)  # (N, heads, S, dh)

    def context_kv(self, ctx: Tensor) -> tuple[Tensor, Tensor]:
        k, v = self.cross_kv(ctx).chunk(2, dim=-1)  # (B, P, D) each
        return self._split_heads(k), self._split_heads(v)

    def forward(self, x: Tensor, temb: Tensor, k: Tensor, v: Tensor, mask: Tensor, num_drafts: int) -> Tensor:
        N, H, D = x.shape
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(F.silu(temb)).chunk(6, dim=-1)  # (N, D) each
        # 1. self-attention over the H steps of each draft
        q, kk, vv = self.qkv(_modulate(self.norm1(x), shift1, scale1)).chunk(3, dim=-1)
        a = F.scaled_dot_product_attention(self._split_heads(q), self._split_heads(kk), self._split_heads(vv))
        x = x + gate1[:, None] * self.attn_out(a.transpose(1, 2).reshape(N, H, D))
        # 2. cross-attention: the M drafts of a sample form one query sequence of M*H tokens
        B = N // num_drafts
        q = self._split_heads(self.cross_q(self.norm_x(x)).reshape(B, num_drafts * H, D))  # (B, h, M*H, dh)
        c = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, h, M*H, dh)
        x = x + self.cross_out(c.transpose(1, 2).reshape(N, H, D))
        # 3. MLP
        return x + gate2[:, None] * self.mlp(_modulate(self.norm2(x), shift2, scale2))


class ActionExpert(nn.Module):
    """v_phi(x_t, t, f_c): the velocity field of the flow-matching drafter."""

    def __init__(
        self,
        *,
        action_dim: int,
        horizon: int,
        context_dim: int,
        hidden_size: int,
        num_layers: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        min_period: float = 4e-3,
        max_period: float = 4.0,
        per_block_context: bool = False,
        state_dim: int | None = None,
    ):
        """per_block_context: False = one projection of f_c shared by every block (``expert_context=final``);
        True = block i gets its own context tensor and projection (``expert_context=layers``).
        state_dim: None = no state token (``state_context=false``: no `state_proj`, the state dict of a model
        without the field); S = the state token's input width, `state_proj` (S -> D) built last."""
        super().__init__()
        self.hidden_size = hidden_size
        self.min_period, self.max_period = min_period, max_period
        self.in_proj = nn.Linear(action_dim, hidden_size)
        self.step_embed = nn.Parameter(torch.randn(horizon, hidden_size) * 0.02)
        self.time_mlp = nn.Sequential(
            nn.Linear(hidden_size, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size)
        )
        self.per_block_context = per_block_context
        if per_block_context:  # its own attribute name: a `final` checkpoint never loads silently into `layers`
            self.ctx_projs = nn.ModuleList(_context_projection(context_dim, hidden_size) for _ in range(num_layers))
        else:
            self.ctx_proj = _context_projection(context_dim, hidden_size)
        self.blocks = nn.ModuleList(ExpertBlock(hidden_size, num_heads, mlp_ratio) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Linear(hidden_size, 2 * hidden_size)
        self.out_proj = nn.Linear(hidden_size, action_dim)
        for layer in (self.final_ada, self.out_proj):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.state_dim = state_dim
        if state_dim is not None:  # last: every other layer draws the same initial weights with or without it
            self.state_proj = nn.Linear(state_dim, hidden_size)  # (B, S) -> (B, D), default (non-zero) init

    def encode_context(self, f_c: Tensor | Sequence[Tensor], pad_mask: Tensor, state: Tensor | None = None
                       ) -> ExpertContext:
        """Project the context and precompute every block's cross-attention K/V. pad_mask (B, P) True = valid.

        f_c: (B, P, Dc), the final hidden states (shared by every block); with `per_block_context`, a sequence of
        one (B, P, Dc) tensor per block (block i's VLM layer, `context_layers`).
        state: (B, S) the normalized state, required with a state token (`state_dim` set) and refused without
        one: its token is appended after the P prefix tokens of every block's context, always attended
        (`check_state` says what is refused).
        """
        dtype = self.in_proj.weight.dtype
        if not self.per_block_context:
            ctxs = [self.ctx_proj(f_c.to(dtype))] * len(self.blocks)  # one (B, P, D), shared
        else:
            if isinstance(f_c, Tensor) or len(f_c) != len(self.blocks):
                got = "one tensor" if isinstance(f_c, Tensor) else f"{len(f_c)} tensors"
                raise ValueError(f"A per-block-context expert needs one context tensor per block: expected "
                                 f"{len(self.blocks)}, got {got}. Pass the VLM layers `context_layers` picks.")
            ctxs = [proj(x.to(dtype)) for proj, x in zip(self.ctx_projs, f_c, strict=True)]  # each (B, P, D)
        pad_mask = pad_mask.bool()
        token = self.state_token(state, pad_mask.shape[0])  # (B, 1, D) or None
        if token is not None:
            ctxs = [torch.cat([ctx, token], dim=1) for ctx in ctxs]  # each (B, P+1, D)
            pad_mask = torch.cat([pad_mask, pad_mask.new_ones(pad_mask.shape[0], 1)], dim=1)  # (B, P+1)
        kvs = [block.context_kv(ctx) for block, ctx in zip(self.blocks, ctxs, strict=True)]  # each (B, h, P', dh)
        return ExpertContext(keys=[k for k, _ in kvs], values=[v for _, v in kvs], attn_mask=pad_mask[:, None, None, :])

    def state_token(self, state: Tensor | None, batch_size: int) -> Tensor | None:
        """(B, S) normalized state -> its context token (B, 1, D); None for an expert without one (given no state)."""
        if self.state_dim is None:
            if state is not None:
                raise ValueError(
                    "This expert has no state token (state_context=false), and a state was given: it would be "
                    "ignored. Pass state=None (`ADVLAPolicy.prepare_state` returns None for such a policy), or train "
                    "with --policy.state_context=true."
                )
            return None
        check_state(state, batch_size, self.state_dim)
        return self.state_proj(state.to(self.state_proj.weight.dtype))[:, None]  # (B, 1, D)

    def forward(self, x_t: Tensor, t: Tensor, ctx: ExpertContext) -> Tensor:
        """x_t (N, H, A) with N = B * M, t (N,) -> velocity (N, H, A)."""
        N = x_t.shape[0]
        B = ctx.attn_mask.shape[0]
        if N % B:
            raise ValueError(f"x_t batch {N} must be a multiple of the context batch {B} (N = B * num_drafts).")
        temb = create_sinusoidal_pos_embedding(
            t, self.hidden_size, self.min_period, self.max_period, device=t.device
        ).to(x_t.dtype)
        temb = self.time_mlp(temb)  # (N, D)
        x = self.in_proj(x_t) + self.step_embed  # (N, H, D)
        for block, k, v in zip(self.blocks, ctx.keys, ctx.values, strict=True):
            x = block(x, temb, k, v, ctx.attn_mask, N // B)
        shift, scale = self.final_ada(F.silu(temb)).chunk(2, dim=-1)
        return self.out_proj(_modulate(self.final_norm(x), shift, scale))  # (N, H, A)
