"""`selection='coherent'` (BID-style backward coherence, ours): an episode's first chunk by the verifier, every later
one the draft nearest the previous chunk's unexecuted steps, with no verify pass (benchmarks/multimodal_faucet.py
measures it against the paper's rule on two-mode demonstrations)."""

from __future__ import annotations

import pytest
import torch
from helpers import ACTION_DIM, randomize_expert, raw_batch, tiny_config

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.verifier import coherence_distances


def test_coherence_distances_compare_tail_step_j_with_draft_step_j():
    """Draft 0 starts with the tail (what the robot was about to do), draft 1 *ends* with it: the tail's step j is
    the draft's step j, so draft 0 is nearest (distance 0). Comparing the tail with the drafts' last T steps
    (a shifted alignment, the bug) picks draft 1 instead."""
    g = torch.Generator().manual_seed(0)
    H, T = 6, 3
    tail = torch.randn(1, T, 2, generator=g)
    drafts = torch.randn(1, 3, H, 2, generator=g)
    drafts[0, 0, :T] = tail[0]
    drafts[0, 1, H - T:] = tail[0]
    d = coherence_distances(drafts, tail)
    assert d.shape == (1, 3) and d[0, 0] == 0 and int(d.argmin()) == 0
    shifted = (drafts[:, :, H - T:] - tail[:, None]).pow(2).mean((2, 3))
    assert int(shifted.argmin()) == 1
    with pytest.raises(ValueError, match=r"tail must be \(B=1, T, A=2\) with 1 <= T <= H=6"):
        coherence_distances(drafts, torch.zeros(1, H + 1, 2))
    with pytest.raises(ValueError, match="tail must be"):
        coherence_distances(drafts, torch.zeros(2, T, 2))


@pytest.fixture(scope="module")
def coherent_policy():
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    torch.manual_seed(0)
    cfg = tiny_config(selection="coherent", num_drafts=6)
    policy = ADVLAPolicy(cfg).eval()
    randomize_expert(policy.model.expert, std=0.3, seed=1)  # zero-init out_proj would return the noise itself
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    return policy, pre(raw_batch(1, cfg.chunk_size, seed=3))


def _drafts(policy, batch, noise):
    m = policy.model
    prefix = m.prefill(*policy.prepare_inputs(batch))
    return prefix, m.draft(prefix, noise.shape[1], noise=noise)  # (1, M, H, A)


@torch.no_grad()
def test_coherent_policy_verifies_the_first_chunk_then_continues_the_tail_until_reset(coherent_policy):
    """Over three chunk boundaries of `select_action`: chunk 1 is the verifier's argmin (a verify pass ran);
    chunk 2 is the draft nearest chunk 1's unexecuted steps, chosen without a verify pass, and is *not* the draft
    the verifier would pick (so ignoring the tail fails), nor the one a tail shifted by one step picks; after `reset()` the memory is gone and the first chunk
    is verified again (a policy that kept the tail across episodes fails the last asserts)."""
    policy, batch = coherent_policy
    cfg, m = policy.config, policy.model
    n, H, M = cfg.n_action_steps, cfg.chunk_size, cfg.num_drafts
    g = torch.Generator().manual_seed(1)
    noises = [torch.randn(1, M, H, ACTION_DIM, generator=g) for _ in range(3)]

    def run_chunk(noise):
        first = policy.select_action(batch, noise=noise)
        diag = dict(policy.last_diagnostics)
        rest = [policy.select_action(batch) for _ in range(n - 1)]
        return torch.stack([first, *rest], 1), diag  # (1, n, A)

    policy.reset()
    prefix, d1 = _drafts(policy, batch, noises[0])
    scores1 = m.verify(prefix, d1)
    exec1, diag1 = run_chunk(noises[0])
    assert "perplexity" in diag1 and diag1["chosen"] == [int(scores1.argmax())]
    chunk1 = d1[0, diag1["chosen"][0]]  # (H, A)
    torch.testing.assert_close(exec1[0], chunk1[:n])

    _, d2 = _drafts(policy, batch, noises[1])
    want = int(coherence_distances(d2, chunk1[None, n:]).argmin())
    exec2, diag2 = run_chunk(noises[1])
    assert diag2["selected_by"] == "coherence" and "perplexity" not in diag2 and diag2["chosen"] == [want]
    assert want != int(m.verify(prefix, d2).argmax())  # the verifier alone would run another draft
    assert want != int(coherence_distances(d2, chunk1[None, n - 1 : -1]).argmin())  # so would a tail shifted by 1
    torch.testing.assert_close(exec2[0], d2[0, want, :n])

    policy.reset()
    _, d3 = _drafts(policy, batch, noises[2])
    scores3 = m.verify(prefix, d3)
    _, diag3 = run_chunk(noises[2])
    assert "perplexity" in diag3 and diag3["chosen"] == [int(scores3.argmax())]
    tail2 = d2[0, want, n:]
    assert int(coherence_distances(d3, tail2[None]).argmin()) != int(scores3.argmax())  # a stale tail picks another


@pytest.mark.parametrize("fields, match", [
    (dict(n_action_steps=8), "nothing is left unexecuted"),
    (dict(action_frame="chunk_relative"), "one action frame"),
    (dict(adaptive_drafts=2), "adaptive_drafts"),
    (dict(verify_rounds=1), "verify_rounds"),
])
def test_coherent_selection_refuses_settings_it_cannot_honour(fields, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(selection="coherent", **fields)


def test_coherence_threshold_is_refused_where_it_would_do_nothing():
    tiny_config(selection="coherent", adaptive_drafts=1, coherence_threshold=0.1)  # m0 = 1 is valid here
    with pytest.raises(ValueError, match="coherence_threshold"):
        tiny_config(selection="argmin", coherence_threshold=0.1)
    with pytest.raises(ValueError, match=r"in \[2, num_drafts\)"):
        tiny_config(selection="argmin", adaptive_drafts=1)


@torch.no_grad()
def test_adaptive_coherent_runs_a_first_draft_near_the_plan_and_drafts_fixed_m_elsewhere():
    """Adaptive M after the first chunk (m0 = 1): sample 0's first draft is within the threshold of its tail, so
    it runs (1 draft) although draft 5 is nearer (a rule that always drafts M picks 5); sample 1's first draft is
    not, so the other drafts are drafted from fixed M's own noises and the nearest of all M runs: exactly fixed-M
    coherent's chunk (fresh noise for the rest, or a reversed threshold test, fails)."""
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    torch.manual_seed(0)
    cfg = tiny_config(selection="coherent", num_drafts=6, n_action_steps=4)
    policy = ADVLAPolicy(cfg).eval()
    randomize_expert(policy.model.expert, std=0.3, seed=1)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=3))
    m, n, H, M = policy.model, cfg.n_action_steps, cfg.chunk_size, cfg.num_drafts
    noise = torch.randn(2, M, H, ACTION_DIM, generator=torch.Generator().manual_seed(2))
    images, ids, mask = policy.prepare_inputs(batch)
    _, drafts = _drafts(policy, batch, noise)  # (2, M, H, A): what fixed M drafts
    T = H - n
    tail = torch.stack([drafts[0, 5, :T] + 0.3 * (drafts[0, 0, :T] - drafts[0, 5, :T]), drafts[1, 4, :T]])
    d = coherence_distances(drafts, tail)  # (2, M)
    threshold = float(d[0, 0]) * 1.01
    assert int(d[0].argmin()) == 5 and float(d[1, 0]) > threshold  # the premise: sample 0 agrees, sample 1 does not

    fixed = m.sample_actions(images, ids, mask, noise=noise, coherence_tail=tail)
    m.config.adaptive_drafts, m.config.coherence_threshold = 1, threshold
    try:
        out = m.sample_actions(images, ids, mask, noise=noise, coherence_tail=tail)
    finally:
        m.config.adaptive_drafts, m.config.coherence_threshold = 0, 0.0
    assert out.agreed.tolist() == [True, False] and out.num_drafted.tolist() == [1, M]
    assert out.chosen.tolist() == [0, int(fixed.chosen[1])] and int(fixed.chosen[0]) == 5
    assert out.verify_passes == 0 and out.scores is None
    torch.testing.assert_close(out.actions[0], drafts[0, 0])
    torch.testing.assert_close(out.actions[1], fixed.actions[1])
    torch.testing.assert_close(out.coherence, d[[0, 1], out.chosen])


def lerobot_padded(leftover: torch.Tensor, horizon: int) -> torch.Tensor:
    """A leftover (T, A) as LeRobot's RTC engines hand it over: its last action repeated up to `horizon` rows
    (`lerobot.inference.prediction._prepare_continuation`)."""
    from lerobot.inference.prediction import _prepare_continuation

    return _prepare_continuation(leftover, None, model_action_dim=leftover.shape[-1], horizon=horizon,
                                 device="cpu", relative_step=None, normalizer_step=None)


@torch.no_grad()
def test_coherent_leaves_the_leftover_padding_out_of_the_comparison():
    """Under RTC the plan is `prev_chunk_left_over`, which LeRobot pads to the execution horizon by repeating the
    leftover's last action; those rows are no plan (RTC's own guidance weights them lowest). Draft 0 continues the
    2 real rows exactly, draft 1 is 0.1 off on them but equals the padding. Two versions of draft 0 that differ
    only on the padding rows (equal to it, or 1 away) must both run: comparing the padded leftover whole (the bug)
    runs draft 1 for the second."""
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy
    from lerobot_policy_advla.verifier import mask_leftover_padding

    torch.manual_seed(0)
    cfg = tiny_config(selection="coherent")  # M = 4, H = 8; no RTC processor: drafts are selected, not guided
    policy = ADVLAPolicy(cfg).eval()  # untrained expert (zero-init out_proj): every draft is its noise
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(1, cfg.chunk_size, seed=3))
    M, H, horizon = cfg.num_drafts, cfg.chunk_size, 4
    g = torch.Generator().manual_seed(1)
    real = torch.randn(2, ACTION_DIM, generator=g) * 0.5  # the previous chunk's 2 unexecuted steps
    leftover = lerobot_padded(real, horizon)  # (4, A): rows 2, 3 repeat row 1
    assert torch.equal(leftover[2:], real[-1:].expand(2, -1))
    torch.testing.assert_close(mask_leftover_padding(leftover[None])[0, :2], real)
    assert torch.isnan(mask_leftover_padding(leftover[None])[0, 2:]).all()

    noise = torch.randn(1, M, H, ACTION_DIM, generator=g) + 3.0  # drafts 2, 3: far from everything
    noise[0, 1, :2], noise[0, 1, 2:horizon] = real + 0.1, leftover[2:]
    picks = []
    for off_padding in (0.0, 1.0):
        noise[0, 0, :2], noise[0, 0, 2:horizon] = real, leftover[2:] + off_padding
        out = policy.predict_action_chunk(batch, noise=noise.clone(), inference_delay=1, prev_chunk_left_over=leftover)
        torch.testing.assert_close(out[0], noise[0, policy.last_diagnostics["chosen"][0]])  # a draft is its noise
        picks.append(policy.last_diagnostics["chosen"])
        assert policy.last_diagnostics["coherence_tail"] == "prev_chunk_left_over"
    assert picks == [[0], [0]], f"draft 0 continues the real leftover; picks per padding offset: {picks}"
    assert policy.last_diagnostics["coherence_distance"] == [0.0]


def test_leftover_padding_mask_keeps_real_rows_and_per_sample_lengths():
    """`mask_leftover_padding`: per sample, the run of rows equal to the last one loses all but its first row;
    a leftover without a repeat is returned as it is (the same tensor); `coherence_distances` averages over the
    real rows only and refuses a sample with none."""
    from lerobot_policy_advla.verifier import mask_leftover_padding

    g = torch.Generator().manual_seed(0)
    rows = torch.randn(2, 4, 3, generator=g)
    rows[0, 2:] = rows[0, 1]  # sample 0: 2 real rows, padded; sample 1: 4 real rows
    masked = mask_leftover_padding(rows)
    assert torch.isnan(masked[0, 2:]).all() and torch.isfinite(masked[0, :2]).all() and torch.isfinite(masked[1]).all()
    unpadded = rows[1:]
    assert mask_leftover_padding(unpadded) is unpadded
    drafts = torch.randn(2, 3, 5, 3, generator=g)
    d = coherence_distances(drafts, masked)
    torch.testing.assert_close(d[0], (drafts[0, :, :2] - rows[0, :2]).pow(2).mean((1, 2)))
    torch.testing.assert_close(d[1], (drafts[1, :, :4] - rows[1]).pow(2).mean((1, 2)))
    with pytest.raises(ValueError, match="every row is NaN"):
        coherence_distances(drafts, torch.full((2, 4, 3), float("nan")))
