"""`verify_score` variants of the verify pass: each equals its naive, uncached definition, and the variants differ.

The test model's LM head is scaled up (x 8) so that token distributions are far from uniform: a wrong softmax
domain or a wrong reduction changes scores by nats, against a tolerance of 1e-4.
"""

from __future__ import annotations

import pytest
import torch
from helpers import ACTION_DIM, peak_cpu_alloc_mib, raw_batch, tiny_config
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from tolerance import assert_close_to_signal

from lerobot_policy_advla import backbone as backbone_module
from lerobot_policy_advla import make_advla_pre_post_processors, scoring
from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.verifier import chunked_target_logprobs, logit_block_shape, sequence_scores, token_logprobs

ATOL = 1e-4


@pytest.fixture(scope="module")
def sharp():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    with torch.no_grad():
        policy.model.backbone.vlm.lm_head.weight.mul_(8.0)  # peaked next-token distributions
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    model = policy.model
    images, ids, mask = policy.prepare_inputs(batch)
    prefix = model.prefill(images, ids, mask)
    noise = torch.randn(2, 3, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    drafts = model.draft(prefix, 3, noise=noise) * 0.5  # (2, 3, H, A): short, distinct texts
    return policy, batch, images, prefix, drafts


def _naive_logprobs(model, images, ids, mask, act_ids, n, M, columns=None):
    """Token log-probs of text n from one uncached forward of [prefix][text n]; softmax over `columns` if given."""
    b = n // M
    pre_emb, pre_mask = model.embed_prefix([x[b : b + 1] for x in images], ids[b : b + 1], mask[b : b + 1])
    emb = torch.cat([pre_emb, model.backbone.embed_tokens(act_ids[n : n + 1])], dim=1)
    full = torch.cat([pre_mask, torch.ones_like(act_ids[n : n + 1], dtype=torch.bool)], dim=1)
    hidden, _ = model.backbone.run_lm(emb, full.long(), model.positions(full))
    logits = model.backbone.vlm.lm_head(hidden[:, pre_emb.shape[1] - 1 : -1]).float()  # (1, T, V)
    targets = act_ids[n : n + 1]
    if columns is not None:
        logits = logits[..., columns]
        targets = torch.tensor([[columns.tolist().index(int(t)) for t in targets[0]]])
    return torch.log_softmax(logits, -1).gather(-1, targets[..., None]).squeeze(-1)[0]  # (T,)


@torch.no_grad()
@pytest.mark.parametrize("score", ["mean", "sum", "grammar_mean"])
def test_verify_score_equals_its_uncached_definition(sharp, score):
    policy, batch, images, prefix, drafts = sharp
    model = policy.model
    model.config.verify_score = score
    try:
        cached = model.verify(prefix, drafts).flatten()  # (B*M,)
    finally:
        model.config.verify_score = "mean"
    B, M = drafts.shape[:2]
    texts = model.codec.encode(drafts.reshape(B * M, *drafts.shape[2:]))
    ids, mask = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
    columns = model.grammar_token_ids("cpu") if score == "grammar_mean" else None
    naive, full_vocab = [], []
    for n, text in enumerate(texts):
        act = torch.tensor([model.tokenizer(text, add_special_tokens=False)["input_ids"]])
        lp = _naive_logprobs(model, images, ids, mask, act.expand(B * M, -1), n, M, columns)
        naive.append(lp.sum() if score == "sum" else lp.mean())
        full_vocab.append(_naive_logprobs(model, images, ids, mask, act.expand(B * M, -1), n, M).mean())
    naive, full_vocab = torch.stack(naive), torch.stack(full_vocab)
    torch.testing.assert_close(cached, naive, atol=ATOL, rtol=0)
    if score != "mean":
        # the variant is not the paper's score under another name: it differs by far more than the tolerance
        gap = (cached - full_vocab).abs().min()
        assert gap > 100 * ATOL, f"{score} equals the full-vocabulary mean to {gap:.2e}"


def test_sequence_scores_sum_and_mean_and_empty_rows():
    lp = torch.tensor([[-1.0, -2.0, -3.0], [-0.5, -9.0, -9.0], [-1.0, -1.0, -1.0]])
    mask = torch.tensor([[True, True, True], [True, False, False], [False, False, False]])
    torch.testing.assert_close(sequence_scores(lp, mask), torch.tensor([-2.0, -0.5, float("-inf")]))
    torch.testing.assert_close(sequence_scores(lp, mask, reduction="sum"), torch.tensor([-6.0, -0.5, float("-inf")]))
    with pytest.raises(ValueError, match="reduction must be"):
        sequence_scores(lp, mask, reduction="max")


def test_bad_verify_score_is_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="verify_score"):
        tiny_config(verify_score="median")


# ---- adaptive M ------------------------------------------------------------------------------------------------


def _adaptive_out(policy, batch, noise, m0, threshold):
    model = policy.model
    model.config.adaptive_drafts, model.config.draft_agreement = m0, threshold
    try:
        images, ids, mask = policy.prepare_inputs(batch)
        return model.sample_actions(images, ids, mask, mode="adv", num_drafts=noise.shape[1], noise=noise)
    finally:
        model.config.adaptive_drafts, model.config.draft_agreement = 0, 1e-3


@torch.no_grad()
def test_adaptive_drafting_equals_fixed_m_where_drafts_disagree_and_stops_where_they_agree(sharp):
    policy, batch = sharp[0], sharp[1]
    cfg = policy.config
    noise = torch.randn(2, 6, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    noise[1] = noise[1, :1] + 1e-3 * noise[1]  # sample 1: six nearly equal noises -> drafts that agree
    fixed = _adaptive_out(policy, batch, noise, 0, 0.0)
    spread = [float(x) for x in __import__("lerobot_policy_advla.verifier", fromlist=["x"]).draft_spread(
        fixed.drafts[:, :2])]
    assert spread[1] < 1e-3 * spread[0], spread  # the set-up really gives one agreeing, one disagreeing sample
    threshold = (spread[0] * spread[1]) ** 0.5
    adaptive = _adaptive_out(policy, batch, noise, 2, threshold)
    assert adaptive.num_drafted.tolist() == [6, 2] and adaptive.agreed.tolist() == [False, True]
    # sample 0: the same six drafts, scores and choice as fixed M (the rest drafted from noise[:, 2:]); drafted in
    # batches of 2 + 4 instead of 6, so equal up to the GEMM's rounding on other shapes (relative to the signal)
    assert_close_to_signal(adaptive.drafts[:1], fixed.drafts[:1], "adaptive.drafts[0]")
    assert_close_to_signal(adaptive.scores[:1], fixed.scores[:1], "adaptive.scores[0]")
    assert adaptive.chosen[0] == fixed.chosen[0]
    assert_close_to_signal(adaptive.actions[:1], fixed.actions[:1], "adaptive.actions[0]")
    # sample 1: its first draft, unverified
    assert_close_to_signal(adaptive.actions[1:], fixed.drafts[1:, 0], "adaptive.actions[1]")
    # mutation: drafting the rest from the first noises again (a slicing bug) changes sample 0's drafts
    shifted = noise.clone()
    shifted[:, 2:4] = noise[:, :2]
    wrong = _adaptive_out(policy, batch, shifted, 2, threshold)
    assert (wrong.drafts[0] - fixed.drafts[0]).abs().max() > 0.1


@torch.no_grad()
def test_adaptive_drafting_all_agree_skips_verification(sharp):
    policy, batch = sharp[0], sharp[1]
    noise = torch.randn(2, 4, policy.config.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(6))
    out = _adaptive_out(policy, batch, noise, 2, float("inf"))
    fixed = _adaptive_out(policy, batch, noise, 0, 0.0)
    assert out.scores is None and out.num_drafted.tolist() == [2, 2]
    assert_close_to_signal(out.actions, fixed.drafts[:, 0], "adaptive.actions")  # drafted in a batch of 2, not 4


@pytest.mark.parametrize("m0", [1, 8, 9])
def test_adaptive_drafts_outside_two_to_num_drafts_is_rejected(m0):
    with pytest.raises(ValueError, match="adaptive_drafts"):
        tiny_config(adaptive_drafts=m0, num_drafts=8)


# ---- verified_consensus selection -------------------------------------------------------------------------------


def test_verified_consensus_picks_the_most_central_of_the_better_half():
    from lerobot_policy_advla.verifier import consensus_scores, select_drafts

    # 6 drafts on a line: values 0, 1, 2, 3, 10, 11 (one sample, H = A = 1); the better half by score is the
    # drafts at 0, 11 and 10 (indices 0, 5, 4)
    drafts = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0, 11.0]).reshape(1, 6, 1, 1)
    scores = torch.tensor([[5.0, 1.0, 0.0, 0.5, 3.0, 4.0]])
    sel = select_drafts(scores, "verified_consensus", drafts=drafts)
    assert sel.index.tolist() == [4]  # among 0, 11, 10 the value 10 is the most central
    # mutation: consensus over all six drafts (ignoring the verifier) picks the value 3
    assert int(consensus_scores(drafts).argmax()) == 3
    # mutation: the verifier alone (argmin perplexity) picks 0
    assert select_drafts(scores, "argmin").index.tolist() == [0]
    with pytest.raises(ValueError, match="needs the drafts"):
        select_drafts(scores, "verified_consensus")


@torch.no_grad()
def test_draft_mean_and_verified_mean_average_the_right_drafts(sharp):
    policy, batch = sharp[0], sharp[1]
    model = policy.model
    noise = torch.randn(2, 4, policy.config.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(7))
    images, ids, mask = policy.prepare_inputs(batch)
    outs = {}
    for rule in ("argmin", "draft_mean", "verified_mean"):
        model.config.selection = rule
        try:
            outs[rule] = model.sample_actions(images, ids, mask, mode="adv", num_drafts=4, noise=noise)
        finally:
            model.config.selection = "argmin"
    drafts, scores = outs["argmin"].drafts, outs["argmin"].scores
    assert outs["draft_mean"].scores is None  # no verification pass at all
    torch.testing.assert_close(outs["draft_mean"].actions, drafts.mean(1), atol=0, rtol=0)
    best2 = scores.argsort(1, descending=True)[:, :2]  # the better half of 4 drafts
    expected = torch.stack([drafts[b, best2[b]].mean(0) for b in range(2)])
    torch.testing.assert_close(outs["verified_mean"].actions, expected, atol=1e-6, rtol=0)
    # mutation: the worse half's mean is a different chunk (the ranking matters)
    worst2 = scores.argsort(1)[:, :2]
    other = torch.stack([drafts[b, worst2[b]].mean(0) for b in range(2)])
    assert (other - expected).abs().max() > 0.1


# ---- the full-vocabulary score without the (N, V) logits -----------------------------------------------------

EXACT_RTOL = 1e-5  # chunked vs materialized log-softmax, relative to the largest |log p| compared (rounding only)


@pytest.mark.parametrize("rows", [1, 7, 13, 20])  # N = 13: one row at a time, uneven blocks, all rows, more than N
@pytest.mark.parametrize("cols", [1, 7, 101, 150])  # V = 101: the same for the vocabulary slices
def test_chunked_target_logprobs_equal_the_materialized_log_softmax(rows, cols):
    g = torch.Generator().manual_seed(0)
    N, D, V = 13, 16, 101
    hidden = torch.randn(N, D, generator=g)
    weight, bias = 2.0 * torch.randn(V, D, generator=g), torch.randn(V, generator=g)  # logits' std ~ 8 nats
    logits = hidden @ weight.T + bias  # (N, V)
    targets = torch.randint(0, V, (N,), generator=g)
    targets[:4] = logits[:4].argmax(-1)  # likely tokens (log p near 0) next to unlikely ones
    targets[4], targets[5] = V - 1, 0  # the vocabulary's two ends
    want = torch.log_softmax(logits, -1).gather(-1, targets[:, None]).squeeze(-1)  # (N,)
    assert want[:4].min() > -2 and want.min() < -10  # far from uniform (-log V = -4.6)
    seen = []

    def head(h, columns):  # (n, D) -> (n, |columns|), recording each block's shape
        seen.append((h.shape[0], columns.stop - columns.start))
        return torch.nn.functional.linear(h, weight[columns], bias[columns])

    got = chunked_target_logprobs(hidden, targets, head, V, rows=rows, cols=cols)
    assert_close_to_signal(got, want, f"rows={rows}, cols={cols}", rtol=EXACT_RTOL, scale=want.abs().max())
    assert max(r for r, _ in seen) == min(rows, N) and max(c for _, c in seen) == min(cols, V)
    assert sum(r * c for r, c in seen) == N * V  # every logit once, none twice


def test_chunked_target_logprobs_refuse_ids_outside_the_head():
    head = lambda h, columns: h[:, : columns.stop - columns.start]  # noqa: E731
    with pytest.raises(ValueError, match=r"in \[0, 4\)"):
        chunked_target_logprobs(torch.zeros(2, 4), torch.tensor([1, 4]), head, 4, rows=2, cols=4)


@pytest.mark.parametrize("n, vocab, budget", [(480, 49156, 2**21), (7680, 49156, 2**21), (3, 49156, 2**21),
                                              (480, 260, 2**21), (480, 49156, 2**26), (5, 49156, 100)])
def test_logit_block_shape_stays_within_its_budget(n, vocab, budget):
    rows, cols = logit_block_shape(n, vocab, budget)
    assert 1 <= rows <= n and 1 <= cols <= vocab
    assert rows * cols * 4 <= max(budget, 4)  # one logit at the least
    assert rows == n or rows == 1 or cols >= 512  # rows come first: each row block is one more pass over the head


def _spy(monkeypatch, backbone):
    """Record run_lm's hidden states and the (rows, columns) of every lm_logits output."""
    hidden, blocks = [], []
    run_lm, lm_logits = backbone.run_lm, backbone.lm_logits

    def spy_run_lm(*args, **kwargs):
        out = run_lm(*args, **kwargs)
        hidden.append(out[0])
        return out

    def spy_lm_logits(h, token_ids=None):
        out = lm_logits(h, token_ids=token_ids)
        blocks.append(tuple(out.shape))
        return out

    monkeypatch.setattr(backbone, "run_lm", spy_run_lm)
    monkeypatch.setattr(backbone, "lm_logits", spy_lm_logits)
    return hidden, blocks, lm_logits


@torch.no_grad()
@pytest.mark.parametrize("block", [None, (7, 37)])  # the default budget; 7 rows x 37 columns (uneven everywhere)
def test_full_vocab_logprobs_equal_the_materialized_ones_and_skip_padding(sharp, monkeypatch, block):
    policy, _, _, prefix, drafts = sharp
    model = policy.model
    B, M = drafts.shape[:2]
    texts = model.codec.encode(drafts.reshape(B * M, *drafts.shape[2:]))
    texts[1], texts[4] = texts[1][: len(texts[1]) // 2], texts[4][:3]  # shorter rows: right padding
    ids, mask = model.tokenize_action_text(texts, "cpu")  # (B*M, T)
    mask[5] = False  # a dropped (overlong) text: not one real position
    if block is not None:
        monkeypatch.setattr(scoring, "logit_block_shape", lambda n, vocab, budget: block)
    hidden, blocks, lm_logits = _spy(monkeypatch, model.backbone)
    got = model.action_token_logprobs(prefix, ids, mask)  # (B*M, T)
    rows = torch.arange(B * M) // M
    want = token_logprobs(prefix.last_logits, lm_logits(hidden[0][:, :-1]), ids, first_rows=rows)  # materialized
    assert got.shape == want.shape and got.dtype == torch.float32
    assert_close_to_signal(got[mask], want[mask], "real positions", rtol=EXACT_RTOL, scale=want[mask].abs().max())
    assert float(want[mask].max() - want[mask].min()) > 3  # far from uniform: log p spans nats (sharp head)
    assert bool((got[:, 1:][~mask[:, 1:]] == 0).all())  # padded positions: 0, not computed
    assert_close_to_signal(sequence_scores(got, mask), sequence_scores(want, mask), "scores", rtol=EXACT_RTOL,
                           scale=sequence_scores(want, mask)[:5].abs().max())
    V = prefix.last_logits.shape[-1]
    assert sum(r * c for r, c in blocks) == int(mask[:, 1:].sum()) * V  # the head ran on the real positions only
    budget = scoring.VERIFY_BLOCK_BYTES["cpu"] // 4
    assert max(r * c for r, c in blocks) <= (block[0] * block[1] if block else budget)


@torch.no_grad()
def test_full_vocab_verify_at_m8_holds_a_few_mib_on_a_49k_vocabulary(monkeypatch):
    """The tiny backbone with SmolVLM's 49,156-token vocabulary (the latency benchmark's), M = 8 drafts: the verify
    pass holds at most 10 MiB of CPU tensors at its peak, where the materialized logits alone are N * V * 4 bytes
    (and the profiler sees them: the check can fail)."""
    V = 49156
    tiny_vlm_config = backbone_module.tiny_vlm_config
    monkeypatch.setattr(backbone_module, "tiny_vlm_config", lambda spec, _, special: tiny_vlm_config(spec, V, special))
    torch.manual_seed(0)
    cfg = tiny_config(tiny_hidden_size=128)  # ADVLAConfig's tiny width
    policy = ADVLAPolicy(cfg).eval()
    model = policy.model
    assert model.backbone.vocab_size == V
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    prefix = model.prefill(*policy.prepare_inputs(pre(raw_batch(1, cfg.chunk_size, seed=1))))
    drafts = model.draft(prefix, 8, noise=torch.randn(1, 8, cfg.chunk_size, ACTION_DIM,
                                                      generator=torch.Generator().manual_seed(2)))
    ids, mask = model.tokenize_action_text(model.codec.encode(drafts[0]), "cpu")  # (8, T)
    hidden, _, lm_logits = _spy(monkeypatch, model.backbone)
    model.score_action_ids(prefix, ids, mask)  # warm-up (and the hidden states for the reference)
    scores, chunked_mib = peak_cpu_alloc_mib(lambda: model.score_action_ids(prefix, ids, mask))
    rows = torch.zeros(8, dtype=torch.long)

    def materialized():
        return sequence_scores(token_logprobs(prefix.last_logits, lm_logits(hidden[0][:, :-1]), ids, first_rows=rows),
                               mask)

    want, materialized_mib = peak_cpu_alloc_mib(materialized)
    logits_mib = ids.shape[0] * (ids.shape[1] - 1) * V * 4 / 2**20
    assert ids.shape[1] > 20 and materialized_mib >= logits_mib > 50, (ids.shape, materialized_mib)
    assert chunked_mib <= 10, f"verify at M=8 held {chunked_mib:.1f} MiB (materialized: {materialized_mib:.0f} MiB)"
    assert_close_to_signal(scores, want, "scores", rtol=EXACT_RTOL)
    print(f"T={ids.shape[1]}: chunked verify peak {chunked_mib:.2f} MiB, materialized {materialized_mib:.1f} MiB")
