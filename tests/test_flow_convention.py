"""Training and sampling share one flow-matching time convention (flow_matching.py: t = 1 is noise).

The paper writes the mirrored form (tau = 1 - t). A sampler that integrated in the paper's direction over an
expert trained in LeRobot's would still return finite chunks of the right shape, and every shape or
determinism test would pass. What cannot pass: a policy that has memorized one deterministic chunk per
sample must land on it from any noise, with one Euler step (x_0 = x_1 - v(x_1, 1) = E[a | obs]) as with four.
The in-test mutation feeds the expert 1 - t at sampling time only (the mixed convention) and must miss by far.
"""

from __future__ import annotations

import torch
from helpers import raw_batch, tiny_config

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.verifier import draft_spread

FIT_STEPS = 600  # ~0.02 L_FM on this fixed batch; at 200 steps one Euler step is not yet on target


def test_a_memorized_chunk_is_reached_in_one_euler_step_and_a_mirrored_sampler_misses_it():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=0))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(FIT_STEPS):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    model, target = policy.model, batch["action"]  # (B, H, A) normalized
    B, H, A = target.shape
    noise = torch.randn(B, 8, H, A, generator=torch.Generator().manual_seed(1))
    no_motion = target.pow(2).mean().item()  # the error of predicting zeros: the scale of the signal

    def drafts(steps: int, mirrored: bool = False) -> torch.Tensor:
        expert = model.expert.forward
        if mirrored:  # the mutation: the sampler hands the expert the paper's tau = 1 - t
            model.expert.forward = lambda x, t, ctx: expert(x, 1 - t, ctx)
        try:
            with torch.no_grad():
                prefix = model.prefill(*policy.prepare_inputs(batch))
                return model.draft(prefix, 8, noise=noise, num_steps=steps)  # (B, 8, H, A)
        finally:
            model.expert.forward = expert

    err = {k: (d - target[:, None]).pow(2).mean().item() for k, d in
           (("1", drafts(1)), ("4", drafts(4)), ("mirrored", drafts(1, mirrored=True)))}
    # measured here: 1 step 0.02 .. 0.05, 4 steps 0.006 .. 0.01, mirrored 0.4 .. 0.6, no motion 0.32
    assert err["1"] < 0.2 * no_motion and err["4"] < 0.2 * no_motion, (err, no_motion)
    assert draft_spread(drafts(1)).max().item() < 0.2 * no_motion  # every noise lands on the same chunk
    assert err["mirrored"] > 5 * err["1"] and err["mirrored"] > 0.5 * no_motion, (err, no_motion)
