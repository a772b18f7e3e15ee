"""Confidence-weighted fusion (`selection='fused'`) and RTC for masked drafts (issue 11's leftovers).

Fusion: the verifier's score + `fusion_weight` * the drafter's own confidence (masked drafts: the mean
log-probability of their committed bin tokens). RTC: masked drafts take the leftover's first `inference_delay`
steps as fixed tokens (inpainting), flow drafts keep LeRobot's guidance.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import ACTION_DIM, raw_batch, tiny_config
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla import masked_diffusion as md
from lerobot_policy_advla.modeling_advla import expand_cache
from lerobot_policy_advla.verifier import fused_scores, select_drafts

NAN = float("nan")


@pytest.fixture(scope="module")
def both_policy():
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    torch.manual_seed(0)
    cfg = tiny_config(drafter="both", mdm_steps=4, mdm_num_bins=32, num_drafts=6)
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    inputs = policy.prepare_inputs(batch)
    return policy, batch, inputs


def _set(cfg, **fields):
    old = {k: getattr(cfg, k) for k in fields}
    for k, v in fields.items():
        setattr(cfg, k, v)
    return old


# ---- pure math ----------------------------------------------------------------------------------------------


def test_fused_scores_weight_zero_is_argmin_and_nan_confidence_is_neutral():
    scores = torch.tensor([[-1.0, -0.5, -2.0, -0.7], [-0.3, -0.4, -0.2, -0.9]])
    conf = torch.tensor([[NAN, NAN, -0.1, -3.0], [NAN, NAN, -2.0, -0.1]])
    assert torch.equal(fused_scores(scores, conf, 0.0), scores)
    # flow drafts (NaN) get the mean of the masked drafts' confidence: only deviations from it move a draft
    fused = fused_scores(scores, conf, 1.0)
    torch.testing.assert_close(fused, torch.tensor([[-2.55, -2.05, -2.1, -3.7], [-1.35, -1.45, -2.2, -1.0]]))
    assert select_drafts(fused, "argmin").index.tolist() == [1, 3]  # argmin of scores alone: [1, 2]
    assert select_drafts(scores, "argmin").index.tolist() == [1, 2]
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have none"):
        fused_scores(scores, torch.tensor([[NAN, NAN, -1.0, -1.0], [NAN] * 4]), 1.0)
    with pytest.raises(ValueError, match="weight must be >= 0"):
        fused_scores(scores, conf, -0.5)


def test_commit_logprobs_keep_the_log_probability_of_the_committing_round():
    """Greedy rounds over random logits: each position's value is log_softmax of the round that committed it."""
    g = torch.Generator().manual_seed(0)
    N, L, K, T = 3, 12, 5, 4
    tokens = torch.full((N, L), K)
    committed = torch.zeros(N, L, dtype=torch.bool)
    logprobs = torch.zeros(N, L)
    expected = torch.zeros(N, L)
    for n_commit in md.committed_counts(L, T):
        logits = torch.randn(N, L, K, generator=g) * 3
        new_tokens, new_committed = md.denoise_round(logits, tokens, committed, n_commit, mask_id=K, temperature=0.0)
        logprobs = md.commit_logprobs(logits, tokens, committed, new_tokens, new_committed, logprobs)
        fresh = new_committed & ~committed
        step = torch.log_softmax(logits, -1).gather(-1, new_tokens.clamp_max(K - 1)[..., None]).squeeze(-1)
        expected = torch.where(fresh, step, expected)
        assert (logprobs[~new_committed] == 0).all()  # masked positions hold 0
        tokens, committed = new_tokens, new_committed
    assert committed.all()
    torch.testing.assert_close(logprobs, expected, atol=0, rtol=0)
    assert (logprobs < 0).all()


# ---- the policy ---------------------------------------------------------------------------------------------


@torch.no_grad()
def test_masked_confidence_is_the_drafts_own_log_probability(both_policy):
    """One round (T = 1) commits every position from the all-[MASK] block: confidence = mean log p(token)."""
    policy, _, inputs = both_policy
    model = policy.model
    old = _set(policy.config, mdm_steps=1)
    try:
        prefix = model.prefill(*inputs)
        drafts, conf = model.masked_drafts(prefix, 3, generator=torch.Generator().manual_seed(2))
        head = model.mdm
        N = model.horizon * model.action_dim
        blank = torch.full((2 * 3, N), head.mask_id)
        logits = model.masked_block_logits(prefix, blank, expand_cache(prefix.cache, 3), 3)  # (6, N, K)
    finally:
        _set(policy.config, **old)
    ids = md.to_bins(drafts.reshape(6, model.horizon, model.action_dim), head.num_bins)
    expected = torch.log_softmax(logits, -1).gather(-1, ids[..., None]).squeeze(-1).mean(1).reshape(2, 3)
    torch.testing.assert_close(conf, expected, atol=1e-5, rtol=0)
    assert conf.std() > 0  # temperature 1: drafts differ, and so do their confidences


@torch.no_grad()
def test_fused_selection_weight_zero_equals_argmin_and_follows_the_confidence(both_policy):
    policy, _, inputs = both_policy
    model, cfg = policy.model, policy.config
    noise = torch.randn(2, 6, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(5))

    def run(**fields):
        old = _set(cfg, **fields)
        try:
            return model.sample_actions(*inputs, noise=noise, generator=torch.Generator().manual_seed(6))
        finally:
            _set(cfg, **old)

    argmin = run(selection="argmin")
    zero = run(selection="fused", fusion_weight=0.0)
    assert torch.equal(zero.chosen, argmin.chosen) and torch.equal(zero.actions, argmin.actions)
    assert torch.isnan(argmin.confidence[:, :3]).all() and torch.isfinite(argmin.confidence[:, 3:]).all()
    # a huge weight: the masked draft with the highest own confidence wins (flow drafts sit at the mean)
    heavy = run(selection="fused", fusion_weight=1e6)
    conf = heavy.confidence
    assert heavy.chosen.tolist() == (3 + conf[:, 3:].argmax(1)).tolist()
    # mutation: swap the confidences of the winner and the least confident masked draft -> the choice follows
    prefix = model.prefill(*inputs)
    swapped = conf.clone()
    lo = 3 + conf[:, 3:].argmin(1)
    rows = torch.arange(2)
    swapped[rows, heavy.chosen], swapped[rows, lo] = conf[rows, lo], conf[rows, heavy.chosen]
    old = _set(cfg, selection="fused", fusion_weight=1e6)
    try:
        again = model.verify_and_select(prefix, heavy.drafts, confidence=conf)
        moved = model.verify_and_select(prefix, heavy.drafts, confidence=swapped)
    finally:
        _set(cfg, **old)
    assert torch.equal(again.chosen, heavy.chosen)
    assert torch.equal(moved.chosen, lo) and not torch.equal(moved.chosen, heavy.chosen)
    diag = policy.diagnostics(heavy)
    assert len(diag["drafter_confidence"][0]) == 6 and math.isnan(diag["drafter_confidence"][0][0])


@pytest.mark.parametrize(("fields", "expected"), [
    (dict(selection="fused", drafter="flow"), "`selection='fused'` combines the verifier"),
    (dict(fusion_weight=-1.0), "`fusion_weight` must be a finite number >= 0. Got -1.0"),
    (dict(fusion_weight=float("inf")), "`fusion_weight` must be a finite number >= 0. Got inf"),
])
def test_bad_fusion_values_name_the_field(fields, expected):
    with pytest.raises(ValueError, match=expected.replace("(", r"\(").replace(")", r"\)")):
        tiny_config(**{"drafter": "both", **fields})


# ---- RTC: the masked drafts' frozen steps -----------------------------------------------------------------------

DELAY, HORIZON = 3, 6


@torch.no_grad()
def test_rtc_fixes_the_first_steps_of_masked_drafts(both_policy):
    policy, batch, inputs = both_policy
    model, cfg = policy.model, policy.config
    steps = torch.arange(HORIZON, dtype=torch.float32)[:, None]
    prev = 0.6 * torch.sin(0.5 * steps + torch.arange(ACTION_DIM)[None])  # (6, A), what the RTC engine hands over
    cfg.rtc_config = RTCConfig(execution_horizon=HORIZON)
    policy.init_rtc_processor()
    old = _set(cfg, drafter="masked")
    try:
        prefix = model.prefill(*inputs)
        gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731
        free = model.draft_with("masked", prefix, 4, generator=gen())
        fixed = model.draft_with("masked", prefix, 4, generator=gen(), inference_delay=DELAY, prev_chunk_left_over=prev)
        centres = md.from_bins(md.to_bins(prev[:DELAY], cfg.mdm_num_bins), cfg.mdm_num_bins, DELAY, ACTION_DIM)
        assert torch.equal(fixed[:, :, :DELAY], centres.expand(2, 4, -1, -1))  # every draft, exactly
        assert not torch.equal(free[:, :, :DELAY], fixed[:, :, :DELAY])
        assert fixed[0, :, DELAY:].std(0).mean() > 0  # the rest is still drafted (and differs across drafts)
        # delay 0: nothing is fixed, the drafts are the free ones bit for bit
        assert torch.equal(model.draft_with("masked", prefix, 4, generator=gen(), inference_delay=0,
                                            prev_chunk_left_over=prev), free)
        # the policy entry point (what lerobot-rollout's RTC engine calls) says what it did
        policy.predict_action_chunk(batch, inference_delay=DELAY, prev_chunk_left_over=prev)
        d = policy.last_diagnostics
        assert d["rtc_guided"] is True and d["rtc_fixed_steps"] == DELAY
        policy.predict_action_chunk(batch, inference_delay=0, prev_chunk_left_over=prev)
        assert policy.last_diagnostics["rtc_guided"] is False and policy.last_diagnostics["rtc_fixed_steps"] == 0
        # RTC disabled: the leftover is ignored
        cfg.rtc_config = RTCConfig(execution_horizon=HORIZON, enabled=False)
        policy.init_rtc_processor()
        assert torch.equal(model.draft_with("masked", prefix, 4, generator=gen(), inference_delay=DELAY,
                                            prev_chunk_left_over=prev), free)
    finally:
        _set(cfg, **old)
        cfg.rtc_config = None
        policy.init_rtc_processor()
