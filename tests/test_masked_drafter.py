"""The masked-diffusion drafter: bins, schedule, re-masking, the 4-D training mask, cached decoding, I/O, CLI.

The expert's zero-initialised layers get random weights (helpers.randomize_expert): the flow drafts and L_FM the
tests compare would otherwise not depend on the VLM states at all. Mask and cache tests run on a sharpened
backbone (`_sharpened`): near-uniform random-init attention hides a leak.
"""

from __future__ import annotations

import copy
import json
import math
import re

import pytest
import torch
from helpers import ACTION_DIM, randomize_expert, raw_batch, run_cli, tiny_config, write_dataset
from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_advla import ADVLAConfig, make_advla_pre_post_processors
from lerobot_policy_advla import masked_diffusion as md

HIDDEN_ATOL = 1e-5  # one 4-D-mask forward vs separately computed forwards (fp32, tiny backbone)
SHARPEN = 8.0  # q_proj scale: random-init attention is near uniform, a leak would hide in it
LEAK_MIN = 1e-3  # the smallest difference a leaking mask must make on the sharpened backbone
REMASK = 0.5  # the re-masking threshold of the behavioural tests


def _policy(**overrides):
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    torch.manual_seed(0)
    cfg = tiny_config(**{"drafter": "masked", "mdm_steps": 4, **overrides})
    policy = ADVLAPolicy(cfg).eval()
    randomize_expert(policy.model.expert)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    return policy, pre


@pytest.fixture(scope="module")
def masked_policy():
    policy, pre = _policy()
    batch = pre(raw_batch(2, policy.config.chunk_size, seed=1))
    return policy, batch


# ---- pure math ----------------------------------------------------------------------------------------------


def test_commit_schedule_values_and_full_commitment():
    T = 10
    rho = md.commit_schedule(T)
    assert rho == pytest.approx([math.cos(math.pi / 2 * (T + 1 - t) / (T + 1)) for t in range(1, T + 1)])
    assert rho[0] == pytest.approx(0.14231483827328523) and rho[-1] == pytest.approx(0.9898214418809327)
    assert all(a < b for a, b in zip(rho, rho[1:], strict=False))
    N = 32
    counts = md.committed_counts(N, T)
    assert counts == [5, 10, 14, 18, 21, 25, 27, 30, 31, 32]  # ceil(rho_t * 32), and all 32 after round T
    assert md.committed_counts(7, 1) == [7] and md.committed_counts(3, 12)[-1] == 3


@pytest.mark.parametrize("remask", [None, 0.5])
def test_denoise_rounds_follow_the_counts_and_commit_everything(remask):
    g = torch.Generator().manual_seed(0)
    rows, N, K, T = 3, 12, 6, 5
    tokens = torch.full((rows, N), K)
    committed = torch.zeros(rows, N, dtype=torch.bool)
    for n_commit in md.committed_counts(N, T):
        logits = 3 * torch.randn(rows, N, K, generator=g)
        before_tokens, before = tokens, committed
        tokens, committed = md.denoise_round(logits, tokens, committed, n_commit, mask_id=K, remask_threshold=remask,
                                             generator=g)
        assert (committed.sum(1) == n_commit).all()
        assert torch.equal(tokens == K, ~committed)  # uncommitted positions are exactly the [MASK]ed ones
        if remask is None:  # committed tokens are final
            assert (committed[before]).all() and torch.equal(tokens[before], before_tokens[before])
    assert committed.all() and (tokens < K).all()


def test_greedy_round_commits_the_most_confident_positions():
    logits = torch.tensor([[[5.0, 0.0], [0.0, 1.0], [0.0, 9.0], [0.1, 0.0]]])  # (1, 4, 2); confidences .99 .73 1 .52
    tokens, committed = md.denoise_round(logits, torch.full((1, 4), 2), torch.zeros(1, 4, dtype=torch.bool), 2,
                                         mask_id=2, temperature=0.0)
    assert torch.equal(committed, torch.tensor([[True, False, True, False]]))
    assert torch.equal(tokens, torch.tensor([[0, 2, 1, 2]]))


def _probs_as_logits(rows):
    return torch.tensor(rows).log()[None]  # (1, L, K): softmax gives back the rows


def test_remasking_reopens_exactly_the_committed_tokens_below_the_threshold():
    """Greedy round, K = 3 bins ([MASK] = 3), threshold 0.5, 4 positions committed after the round:

        pos  before      p(its token)  candidate (p)   with re-masking
        0    0 commit    0.9           0 (0.9)         kept: 0
        1    0 commit    0.05          2 (0.9)         re-masked, competes, re-committed as 2
        2    1 commit    0.3           0 (0.4)         re-masked, competes, loses its slot: [MASK]
        3    [MASK]      -             1 (0.8)         committed: 1
        4    [MASK]      -             2 (0.6)         committed: 2

    Without re-masking (or with the comparison inverted) positions 0-3 are committed as [0, 0, 1, 1].
    Injected once in `md.denoise_round`: the re-masking line removed -> this test fails (tokens [0, 0, 1, 1, 3]);
    `current >= threshold` inverted to `<` -> fails the same way (the confident token 0 re-opens, 1 and 2 stay).
    """
    logits = _probs_as_logits([[0.9, 0.05, 0.05], [0.05, 0.05, 0.9], [0.4, 0.3, 0.3], [0.1, 0.8, 0.1],
                               [0.2, 0.2, 0.6]])  # (1, 5, 3)
    tokens = torch.tensor([[0, 0, 1, 3, 3]])
    committed = torch.tensor([[True, True, True, False, False]])
    args = dict(mask_id=3, temperature=0.0)
    new, new_committed = md.denoise_round(logits, tokens, committed, 4, remask_threshold=0.5, **args)
    assert new.tolist() == [[0, 2, 3, 1, 2]] and new_committed.tolist() == [[True, True, False, True, True]]
    final, final_committed = md.denoise_round(logits, tokens, committed, 4, remask_threshold=None, **args)
    assert final.tolist() == [[0, 0, 1, 1, 3]] and final_committed.tolist() == [[True, True, True, True, False]]


def test_bins_round_trip_within_half_a_bin():
    K, H, A = 256, 8, 4
    g = torch.Generator().manual_seed(0)
    x = torch.rand(16, H, A, generator=g) * 2 - 1
    x[0, 0] = torch.tensor([-1.0, 1.0, 0.0, 1 - 1e-7])  # both edges, the centre, just below the top
    ids = md.to_bins(x, K)
    assert ids.shape == (16, H * A) and ids.min() >= 0 and ids.max() <= K - 1
    back = md.from_bins(ids, K, H, A)
    err = (back - x).abs().max().item()
    assert err <= md.bin_width(K) / 2 + 1e-6, err  # bound: half a bin width, 1/256
    assert torch.equal(md.to_bins(torch.tensor([[[-3.0], [3.0]]]), K), torch.tensor([[0, K - 1]]))  # clipped
    assert torch.equal(md.to_bins(x[:, :1], 4)[0], torch.tensor([0, 3, 2, 3]))  # the docstring's EXAMPLE
    with pytest.raises(ValueError, match="no \\[MASK\\] left"):
        md.from_bins(torch.tensor([[K]]), K, 1, 1)


def test_joint_mask_docstring_case():
    prefix = torch.tensor([[False, True, True]])  # one left pad
    text = torch.tensor([[True, False]])  # one right pad
    allowed = md.joint_allowed(prefix, text, 2)[0, 0].int()
    expected = torch.tensor([  # columns: pad p1 p2 | t0 tpad | b0 b1
        [1, 0, 0, 0, 0, 0, 0],  # pad: only itself
        [0, 1, 0, 0, 0, 0, 0],  # p1 causal
        [0, 1, 1, 0, 0, 0, 0],  # p2 causal
        [0, 1, 1, 1, 0, 0, 0],  # t0 causal over prefix + text
        [0, 1, 1, 1, 1, 0, 0],  # tpad: itself (never attended by anyone)
        [0, 1, 1, 0, 0, 1, 1],  # b0: real prefix + whole block, no text
        [0, 1, 1, 0, 0, 1, 1],
    ])
    assert torch.equal(allowed, expected)
    cached = md.cached_block_allowed(prefix, 2)[0, 0].int()
    assert torch.equal(cached, torch.tensor([[0, 1, 1, 1, 1], [0, 1, 1, 1, 1]]))
    additive = md.to_attention_mask(md.joint_allowed(prefix, text, 2), "eager", torch.float32)
    assert torch.equal(additive == 0, md.joint_allowed(prefix, text, 2))
    with pytest.raises(NotImplementedError, match="flash_attention_2"):
        md.to_attention_mask(allowed.bool(), "flash_attention_2", torch.float32)


# ---- the 4-D mask forward on the backbone ----------------------------------------------------------------------


def _sharpened(model):
    sharp = copy.deepcopy(model)
    for layer in sharp.backbone.text_model.layers:
        layer.self_attn.q_proj.weight.data.mul_(SHARPEN)
    return sharp


@torch.no_grad()
def test_4d_mask_forward_equals_separate_forwards(masked_policy):
    """[prefix][text][block] in one forward == today's prefix+text forward, and == the block over a causal prefix
    cache with transformers' own bidirectional mask; a mask letting the block (or the text) see the other fails.

    Injected once in `md.joint_allowed`, each fails this test (max hidden difference, atol 1e-5):
    the block sees the text: 0.73; the text sees the block: 0.51; the prefix sees the block: 2.1;
    the block causal in itself: 0.40.
    """
    from transformers.masking_utils import create_bidirectional_mask

    policy, batch = masked_policy
    model = _sharpened(policy.model)
    bb = model.backbone
    images, ids, mask = policy.prepare_inputs(batch)
    prefix_emb, prefix_mask = model.embed_prefix(images, ids, mask)  # (B, P, D)
    assert not prefix_mask.all(), "the test needs a left-padded prompt (pad keys must be masked)"
    B, P = prefix_mask.shape
    texts = model.codec.encode(batch["action"])
    act_ids, act_mask = model.tokenize_action_text(texts, ids.device)
    T, N = act_ids.shape[1], model.horizon * model.action_dim
    g = torch.Generator().manual_seed(0)
    block_ids = torch.randint(0, model.mdm.num_bins + 1, (B, N), generator=g)
    block = model.mdm.embed(block_ids)
    embeds = torch.cat([prefix_emb, bb.embed_tokens(act_ids), block], dim=1)
    text_pos = model.positions(torch.cat([prefix_mask, act_mask], 1))
    block_pos = prefix_mask.sum(-1, keepdim=True) + torch.arange(N)
    pos = torch.cat([text_pos, block_pos], dim=1)

    def joint(allowed):
        return bb.run_lm(embeds, model.block_attention_mask(allowed, embeds.dtype), pos)[0]

    allowed = md.joint_allowed(prefix_mask, act_mask, N)
    hidden = joint(allowed)  # (B, P+T+N, D)
    # (a) prefix + text: today's forward, transformers' own causal + padding mask, no block at all
    real = torch.cat([prefix_mask, act_mask], 1)
    ref_text = bb.run_lm(embeds[:, : P + T], real.long(), text_pos)[0]
    torch.testing.assert_close(hidden[:, : P + T][real], ref_text[real], atol=HIDDEN_ATOL, rtol=0)
    # (b) block: causal prefix cache, then the block with transformers' bidirectional mask over cache + block
    _, cache = bb.run_lm(prefix_emb, prefix_mask.long(), model.positions(prefix_mask), use_cache=True)
    keys = torch.cat([prefix_mask, torch.ones(B, N, dtype=torch.bool)], 1).long()
    bidir = create_bidirectional_mask(bb.text_model.config, block, keys, past_key_values=cache)
    assert bidir is not None and bidir.shape[-2:] == (N, P + N)
    ref_block = bb.run_lm(block, bidir, block_pos, past_key_values=cache, use_cache=True)[0]
    torch.testing.assert_close(hidden[:, P + T :], ref_block, atol=HIDDEN_ATOL, rtol=0)
    # (c) the test has teeth: a block that can see the text, or a text that can see the block, is caught
    leak = allowed.clone()
    leak[:, 0, P + T :, P : P + T] = act_mask[:, None, :]
    assert (joint(leak)[:, P + T :] - ref_block).abs().max() > LEAK_MIN
    leak = allowed.clone()
    leak[:, 0, P : P + T, P + T :] = True
    assert (joint(leak)[:, : P + T][real] - ref_text[real]).abs().max() > LEAK_MIN
    # (d) bidirectional: the first block position depends on the last one (a causal block would not)
    embeds[:, -1] += 1.0
    assert (joint(allowed)[:, P + T] - hidden[:, P + T]).abs().max() > LEAK_MIN


def test_training_forward_flow_is_unchanged_and_masked_adds_loss_mdm(masked_policy):
    """drafter=flow: one forward over P+T with a 2-D mask (today's); masked: same L_AR / L_FM plus L_MDM.

    Injected once in `md.joint_allowed`: the text sees the block -> this test fails (a loss differs); the prefix
    sees the block -> fails.
    """
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy, batch = masked_policy
    flow = ADVLAPolicy(tiny_config(drafter="flow"))
    missing = flow.load_state_dict(policy.state_dict(), strict=False)
    assert missing.missing_keys == [] and all(k.startswith("model.mdm.") for k in missing.unexpected_keys)
    seen = []
    run_lm = flow.model.backbone.run_lm

    def spy(embeds, attention_mask, *a, **k):
        seen.append((embeds.shape[1], attention_mask.ndim))
        return run_lm(embeds, attention_mask, *a, **k)

    flow.model.backbone.run_lm = spy
    noise = torch.randn(2, policy.config.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    time = torch.tensor([0.3, 0.7])
    with torch.no_grad():
        out_flow = flow.model.compute_loss(*flow.prepare_inputs(batch), batch["action"], noise=noise, time=time)
        out_masked = policy.model.compute_loss(*policy.prepare_inputs(batch), batch["action"], noise=noise, time=time)
    assert set(out_flow) == {"loss_ar", "loss_fm", "ar_token_acc", "action_text_len"}
    P_plus_T = seen[0][0]
    assert seen == [(P_plus_T, 2)]  # no block appended, transformers builds the mask as before
    for key in out_flow:  # the block is invisible to the prefix and the text
        torch.testing.assert_close(out_masked[key], out_flow[key], atol=1e-5, rtol=0)
    assert torch.isfinite(out_masked["loss_mdm"]) and "mdm_token_acc" in out_masked
    loss, logs = policy.forward(batch, noise=noise, time=time)
    c = policy.config
    assert logs["loss"] == pytest.approx(logs["loss_ar"] + c.fm_loss_weight * logs["loss_fm"]
                                         + c.mdm_loss_weight * logs["loss_mdm"], rel=1e-5)
    loss.backward()
    assert policy.model.mdm.token.weight.grad.abs().sum() > 0 and policy.model.mdm.out.weight.grad.abs().sum() > 0


# ---- decoding -------------------------------------------------------------------------------------------------


def _uncached_masked_drafts(model, images, ids, mask, M, generator):
    """The T rounds with no cache at all: a full forward of [prefix][block] per round (empty text)."""
    head, c = model.mdm, model.config
    prefix_emb, prefix_mask = model.embed_prefix(images, ids, mask)
    prefix_emb, prefix_mask = prefix_emb.repeat_interleave(M, 0), prefix_mask.repeat_interleave(M, 0)
    BM, P = prefix_mask.shape
    N = model.horizon * model.action_dim
    allowed = md.joint_allowed(prefix_mask, torch.zeros(BM, 0, dtype=torch.bool), N)
    pos = torch.cat([model.positions(prefix_mask), prefix_mask.sum(-1, keepdim=True) + torch.arange(N)], 1)
    tokens = torch.full((BM, N), head.mask_id)
    committed = torch.zeros_like(tokens, dtype=torch.bool)
    for n_commit in md.committed_counts(N, c.mdm_steps):
        embeds = torch.cat([prefix_emb, head.embed(tokens)], 1)
        hidden = model.backbone.run_lm(embeds, model.block_attention_mask(allowed, embeds.dtype), pos)[0]
        tokens, committed = md.denoise_round(head.logits(hidden[:, P:]), tokens, committed, n_commit,
                                             mask_id=head.mask_id, temperature=c.mdm_temperature,
                                             remask_threshold=c.mdm_remask, generator=generator)
    return md.from_bins(tokens, head.num_bins, model.horizon, model.action_dim).reshape(-1, M, model.horizon,
                                                                                        model.action_dim)


def _masked(model, prefix, M, seed):
    return model.masked_drafts(prefix, M, generator=torch.Generator().manual_seed(seed))[0]  # (B, M, H, A)


@pytest.fixture(scope="module")
def padded_batch(masked_policy):
    """Prompts of very different lengths (39 and 125 tokens): the short one is left padded by 86."""
    policy, _ = masked_policy
    pre, _ = make_advla_pre_post_processors(policy.config, dataset_stats=None)
    raw = raw_batch(2, policy.config.chunk_size, seed=1)
    raw["task"] = ["go", "pick up the red cube, then press the blue button, then put the cube back on the shelf"]
    return pre(raw)


@torch.no_grad()
@pytest.mark.parametrize("remask", [None, 0.3])
def test_cached_multi_round_decoding_equals_uncached(masked_policy, padded_batch, remask):
    """The T rounds over the prefix cache == full uncached forwards of [prefix][block] per round, bit for bit, on
    the sharpened backbone with one prompt padded by 86 tokens (the block must never attend the padding).

    Injected once in `md.cached_block_allowed` (the block attends every prefix key, padding included): this test
    fails for both parameters: 39 (no re-masking) and 15 (re-masking 0.3) of the padded sample's 96 values
    differ, the unpadded sample's none. (Unsharpened, with 4 pad tokens, the same leak changed no draft.)
    """
    policy, _ = masked_policy
    model = _sharpened(policy.model)
    model.config.mdm_remask = remask  # the copy's own config
    inputs = policy.prepare_inputs(padded_batch)
    real = inputs.prompt_mask.sum(1)
    assert real.max() - real.min() >= 50, f"the test needs very different prompt lengths, got {real.tolist()}"
    prefix = model.prefill(*inputs)
    before = [(k.clone(), v.clone()) for k, v, _ in prefix.cache]
    cached = _masked(model, prefix, 3, seed=4)
    uncached = _uncached_masked_drafts(model, *inputs, 3, torch.Generator().manual_seed(4))
    assert cached.shape == (2, 3, model.horizon, ACTION_DIM)
    differ = (cached != uncached).flatten(1).sum(1).tolist()  # per sample
    assert differ == [0, 0], f"cached and uncached drafts differ in {differ} of {cached[0].numel()} values per sample"
    assert prefix.cache.get_seq_length() == prefix.pad_mask.shape[1]  # the block was never left in the cache
    for (k0, v0), (k1, v1, _) in zip(before, prefix.cache, strict=True):
        assert torch.equal(k0, k1) and torch.equal(v0, v1)


@torch.no_grad()
def test_masked_drafts_are_deterministic_given_generator_and_differ_across_m(masked_policy):
    policy, batch = masked_policy
    model = policy.model
    prefix = model.prefill(*policy.prepare_inputs(batch))
    a, b, c = _masked(model, prefix, 4, seed=1), _masked(model, prefix, 4, seed=1), _masked(model, prefix, 4, seed=2)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[:, 0], a[:, 1])  # temperature 1: the M drafts differ
    step = md.bin_width(model.config.mdm_num_bins)
    assert torch.allclose((a + 1) / step - 0.5, ((a + 1) / step - 0.5).round(), atol=1e-4)  # bin centres
    old = model.config.mdm_temperature
    model.config.mdm_temperature = 0.0
    try:
        greedy = _masked(model, prefix, 2, seed=3)
    finally:
        model.config.mdm_temperature = old
    assert torch.equal(greedy[:, 0], greedy[:, 1])


@torch.no_grad()
def test_remasking_changes_the_drafts(masked_policy):
    """mdm_remask=REMASK on the tests' model, the same Gumbel noise: committed tokens the head no longer trusts
    are re-opened and re-drawn, so the drafts differ from those without re-masking.

    Injected once: `md.denoise_round` without its re-masking line -> this test fails (0 tokens differ);
    `masked_drafts` not passing `mdm_remask` -> fails (0 differ); the comparison inverted -> fails (0 differ:
    the untrained head gives every token p < REMASK, so the inverted rule re-opens none).
    """
    policy, batch = masked_policy
    model = policy.model
    prefix = model.prefill(*policy.prepare_inputs(batch))
    old = model.config.mdm_remask
    try:
        model.config.mdm_remask = None
        plain = _masked(model, prefix, 3, seed=4)
        model.config.mdm_remask = REMASK
        remasked = _masked(model, prefix, 3, seed=4)
    finally:
        model.config.mdm_remask = old
    changed = (plain != remasked).sum().item()
    assert changed > 0.1 * plain.numel(), f"re-masking changed {changed} of {plain.numel()} tokens"


@torch.no_grad()
def test_both_pools_flow_and_masked_drafts_into_one_verification(masked_policy):
    policy, batch = masked_policy
    model, cfg = policy.model, policy.config
    noise = torch.randn(2, 4, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    cfg.drafter = "both"
    try:
        out = model.sample_actions(*policy.prepare_inputs(batch), num_drafts=4, noise=noise,
                                   generator=torch.Generator().manual_seed(6))
        diag = policy.diagnostics(out)
    finally:
        cfg.drafter = "masked"
    prefix = model.prefill(*policy.prepare_inputs(batch))
    torch.testing.assert_close(out.drafts[:, :2], model.draft(prefix, 2, noise=noise[:, :2]), atol=1e-5, rtol=0)
    assert out.scores.shape == (2, 4)
    torch.testing.assert_close(out.scores, model.verify(prefix, out.drafts), atol=1e-5, rtol=0)
    assert diag["drafter"] == "both"
    assert diag["chosen_drafter"] == [("flow", "flow", "masked", "masked")[i] for i in out.chosen.tolist()]


# ---- checkpoints, config and CLI ------------------------------------------------------------------------------


def test_save_load_is_bit_exact_with_the_masked_head(tmp_path, masked_policy):
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy, batch = masked_policy
    policy.save_pretrained(tmp_path)
    loaded = ADVLAPolicy.from_pretrained(tmp_path)
    sd0, sd1 = policy.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys() and any(k.startswith("model.mdm.") for k in sd0)
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    a = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_drafter_override_at_load(tmp_path, masked_policy):
    """A `both`/`masked` checkpoint runs with any drafter; a `flow` checkpoint refuses masked, naming why."""
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy, batch = masked_policy
    policy.save_pretrained(tmp_path / "masked")
    for drafter in ("flow", "both", "masked"):
        cfg = PreTrainedConfig.from_pretrained(tmp_path / "masked")
        cfg.drafter = drafter
        loaded = ADVLAPolicy.from_pretrained(tmp_path / "masked", config=cfg)  # strict: the head is kept
        chunk = loaded.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(chunk).all()
    flow, _ = _policy(drafter="flow")
    assert flow.model.mdm is None and not any(k.startswith("model.mdm.") for k in flow.state_dict())
    flow.save_pretrained(tmp_path / "flow")
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "flow")
    cfg.drafter = "masked"
    with pytest.raises(ValueError, match="trained with drafter='flow' and has none"):
        ADVLAPolicy.from_pretrained(tmp_path / "flow", config=cfg)


def test_config_json_without_the_new_fields_loads_as_flow(tmp_path):
    tiny_config().save_pretrained(tmp_path)
    path = tmp_path / "config.json"
    data = json.loads(path.read_text())
    for key in ("drafter", "mdm_num_bins", "mdm_steps", "mdm_loss_weight", "mdm_remask", "mdm_temperature"):
        data.pop(key)
    path.write_text(json.dumps(data))
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert loaded.drafter == "flow" and loaded.mdm_steps == 10 and loaded.mdm_num_bins == 256
    cfg = tiny_config(drafter="both", mdm_remask=0.2, mdm_temperature=0.5)
    cfg.save_pretrained(tmp_path / "b")
    back = PreTrainedConfig.from_pretrained(tmp_path / "b")
    assert (back.drafter, back.mdm_remask, back.mdm_temperature) == ("both", 0.2, 0.5)


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("drafter", "hybrid", "`drafter` must be one of ['flow', 'masked', 'both']"),
        ("mdm_num_bins", 1, "`mdm_num_bins` must be >= 2"),
        ("mdm_steps", 0, "`mdm_steps` must be > 0"),
        ("mdm_loss_weight", -1.0, "`mdm_loss_weight` must be >= 0"),
        ("mdm_remask", 1.5, "`mdm_remask` must be None (off) or a probability threshold in (0, 1)"),
        ("mdm_remask", 0.0, "`mdm_remask` must be None"),
        ("mdm_temperature", -0.1, "`mdm_temperature` must be >= 0"),
    ],
)
def test_bad_masked_drafter_values_name_the_field(field, value, expected):
    with pytest.raises(ValueError) as err:
        ADVLAConfig(**{field: value})
    msg = str(err.value)
    assert expected in msg and repr(value) in msg, msg


def test_hub_card_lists_the_drafter(monkeypatch):
    from huggingface_hub import ModelCard

    from lerobot_policy_advla.hub import draft_verify_settings, generate_model_card

    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)  # the network: a Hub POST
    text = str(generate_model_card(tiny_config(drafter="both", mdm_steps=12)))
    assert "**Drafter:** `both`" in text and "+ 1.0 * L_MDM" in text
    assert "| `drafter` | `both` |" in text and "| `mdm_steps` | `12` |" in text
    flow = draft_verify_settings(tiny_config())
    assert flow["drafter"] == "flow" and "mdm_steps" not in flow


TRAIN_STEPS = 30


def test_lerobot_train_with_both_drafters_logs_a_falling_loss_mdm(tmp_path):
    from test_train_cli import train_args

    dataset = write_dataset(tmp_path / "ds", n_episodes=4, episode_len=24)
    extra = ["--policy.drafter=both", "--policy.mdm_num_bins=32", "--policy.mdm_steps=4"]
    proc = run_cli(train_args(dataset, tmp_path / "out", TRAIN_STEPS, extra=extra), cwd=tmp_path)
    log = proc.stdout + proc.stderr
    mdm = [float(m) for m in re.findall(r"loss_mdm:([0-9.]+)", log)]
    print(f"logged loss_mdm: {mdm}")
    assert len(mdm) == TRAIN_STEPS // 5, log[-3000:]
    assert sum(mdm[-2:]) / 2 < 0.9 * sum(mdm[:2]) / 2, f"loss_mdm did not go down: {mdm}"
    ckpt = tmp_path / "out" / "checkpoints" / f"{TRAIN_STEPS:06d}" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["drafter"] == "both"


@pytest.mark.slow  # heavy tier (38 s): lerobot-eval is in the fast suite through test_eval_cli.py
def test_lerobot_eval_switches_the_drafter_and_refuses_masked_for_a_flow_checkpoint(tmp_path):
    """`lerobot-eval --policy.drafter=masked` on a `both` checkpoint runs (PushT, 4 steps); on a `flow` checkpoint
    it stops before any episode with the error that says why."""
    from lerobot.envs.configs import PushtEnvConfig
    from test_eval_cli import (PUSHT_STATS, PUSHT_TASK, env_features, logged_policy_config, pusht_env, run_eval,
                               run_eval_expecting_failure, write_checkpoint)

    features = env_features(PushtEnvConfig())
    both = write_checkpoint(tmp_path / "both", features, PUSHT_STATS, default_task=PUSHT_TASK, drafter="both",
                            mdm_steps=2, mdm_num_bins=32)
    info, log = run_eval(both, tmp_path / "eval_masked", pusht_env(4), "--policy.drafter=masked")
    assert info["overall"]["n_episodes"] == 1 and "'drafter': 'masked'" in logged_policy_config(log)
    flow = write_checkpoint(tmp_path / "flow", features, PUSHT_STATS, default_task=PUSHT_TASK)
    log = run_eval_expecting_failure(flow, tmp_path / "eval_flow", pusht_env(4), "--policy.drafter=masked")
    assert "trained with drafter='flow' and has none" in log and "--policy.drafter=flow" in log


def test_masked_drafting_benchmark_smoke(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import masked_drafting

    masked_drafting.main(["--reps", "1", "--warmup", "0", "--drafts", "1,2", "--chunk-size", "4", "--action-dim", "3",
                          "--mdm-steps", "2", "--threads", "1", "--out", str(tmp_path / "md")])
    result = json.loads((tmp_path / "md.json").read_text())
    assert {"masked M=1", "flow M=2", "prefill"} <= set(result["rows"]) and result["setup"]["block_tokens"] == 12
    assert result["rows"]["masked M=2"]["action_tokens"] == 24 and result["machine"]["git_commit"]
    assert "masked_M1_3x_faster_than_ar_per_chunk" in result["targets"]
    assert (tmp_path / "md.md").read_text().startswith("# Masked vs flow drafting")
