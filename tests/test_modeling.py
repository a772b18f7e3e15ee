"""ADVLAModel / ADVLAPolicy behaviour on the tiny backbone: KV-cache exactness, selection, training, I/O."""

from __future__ import annotations

import pytest
import torch
from helpers import ACTION_DIM, CAMERAS, raw_batch, tiny_config
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy, hold_padded_steps
from lerobot_policy_advla.verifier import select_drafts, sequence_scores, token_logprobs

KV_ATOL = 1e-4  # cached verify vs naive full forward (fp32)


@pytest.fixture(scope="module")
def policy_and_batch():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    return policy, batch


def _inputs(policy, batch):
    return policy._images(batch), batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]


def _noise(cfg, B, M, seed):
    return torch.randn(B, M, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(seed))


def _naive_scores(model, images, ids, mask, drafts):
    """Mean log-prob of each draft's text from a full forward of prefix + text, no cache at all."""
    B, M = drafts.shape[:2]
    texts = model.codec.encode(drafts.reshape(B * M, *drafts.shape[2:]))
    act_ids, act_mask = model.tokenize_action_text(texts, ids.device)
    scores = []
    for n in range(B * M):
        b = n // M
        pre_emb, pre_mask = model.embed_prefix([x[b : b + 1] for x in images], ids[b : b + 1], mask[b : b + 1])
        emb = torch.cat([pre_emb, model.backbone.embed_tokens(act_ids[n : n + 1])], dim=1)
        full_mask = torch.cat([pre_mask, act_mask[n : n + 1]], dim=1)
        hidden, _ = model.backbone.run_lm(emb, full_mask.long(), model.positions(full_mask))
        P = pre_emb.shape[1]
        logits = model.backbone.lm_logits(hidden[:, P - 1 : -1])  # (1, T, V)
        lp = torch.log_softmax(logits.float(), -1).gather(-1, act_ids[n : n + 1, :, None]).squeeze(-1)
        scores.append(sequence_scores(lp, act_mask[n : n + 1]))
    return torch.cat(scores).reshape(B, M)


def _cache_tensors(cache):
    return [(k.clone(), v.clone()) for k, v, _ in cache]


@torch.no_grad()
def test_cached_verify_equals_naive_forward_and_keeps_prefix_cache(policy_and_batch):
    policy, batch = policy_and_batch
    model = policy.model
    images, ids, mask = _inputs(policy, batch)
    prefix = model.prefill(images, ids, mask)
    before = _cache_tensors(prefix.cache)
    drafts = model.draft(prefix, 4, noise=_noise(policy.config, 2, 4, seed=3))
    cached = model.verify(prefix, drafts)
    naive = _naive_scores(model, images, ids, mask, drafts)
    torch.testing.assert_close(cached, naive, atol=KV_ATOL, rtol=0)
    after = _cache_tensors(prefix.cache)
    assert len(before) == len(after)
    for (k0, v0), (k1, v1) in zip(before, after, strict=True):
        assert torch.equal(k0, k1) and torch.equal(v0, v1), "drafting/verifying modified the prefix cache"
    assert prefix.cache.get_seq_length() == prefix.pad_mask.shape[1]  # still exactly the P prefix positions


def test_token_logprobs_alignment():
    # first_logits predicts target 0, logits[:, j] predicts target j+1
    V = 5
    first = torch.log(torch.tensor([[0.1, 0.6, 0.1, 0.1, 0.1]]))
    logits = torch.log(torch.tensor([[[0.7, 0.1, 0.1, 0.05, 0.05], [0.2, 0.2, 0.2, 0.2, 0.2]]]))
    lp = token_logprobs(first, logits, torch.tensor([[1, 0]]))
    torch.testing.assert_close(lp, torch.log(torch.tensor([[0.6, 0.7]])))
    assert lp.shape == (1, 2) and V == first.shape[-1]


def test_token_logprobs_shared_first_rows_equal_log_softmax():
    g = torch.Generator().manual_seed(0)
    B, M, T, V = 2, 3, 4, 11
    first = torch.randn(B, V, generator=g)
    logits = torch.randn(B * M, T - 1, V, generator=g)
    targets = torch.randint(0, V, (B * M, T), generator=g)
    rows = torch.arange(B * M) // M
    stacked = torch.cat([first[rows][:, None], logits], dim=1)  # (B*M, T, V), the plain definition
    expected = torch.log_softmax(stacked, -1).gather(-1, targets[..., None]).squeeze(-1)
    torch.testing.assert_close(token_logprobs(first, logits, targets, first_rows=rows), expected)


@torch.no_grad()
def test_overlong_drafts_score_minus_inf_and_all_overlong_raises(policy_and_batch):
    policy, batch = policy_and_batch
    model = policy.model
    images, ids, mask = _inputs(policy, batch)
    prefix = model.prefill(images, ids, mask)
    drafts = model.draft(prefix, 3, noise=_noise(policy.config, 2, 3, seed=7))  # (2, 3, H, A)
    wild = 25.0 * torch.randn(drafts.shape[2:], generator=torch.Generator().manual_seed(8))  # (H, A)
    drafts[0, 1] = wild  # a wild draft: every DCT coefficient large, its text longer than any normal one
    lengths = [len(s) for s in model.tokenizer(model.codec.encode(drafts.reshape(6, *drafts.shape[2:])),
                                               add_special_tokens=False)["input_ids"]]
    cap = max(lengths[:1] + lengths[2:])  # every draft but the wild one fits
    assert lengths[1] > cap
    old = model.config.max_action_tokens
    model.config.max_action_tokens = cap
    try:
        scores = model.verify(prefix, drafts)
        assert torch.isneginf(scores[0, 1]) and torch.isfinite(scores[0, [0, 2]]).all()
        assert torch.isfinite(scores[1]).all()
        assert select_drafts(scores, "argmin").index[0] != 1
        drafts[1] = wild  # now every draft of sample 1 is too long
        with pytest.raises(ValueError, match="Every one of the 3 drafts of sample.*max_action_tokens"):
            model.verify(prefix, drafts)
    finally:
        model.config.max_action_tokens = old


@torch.no_grad()
def test_argmin_returns_the_lowest_perplexity_continuous_draft(policy_and_batch):
    policy, batch = policy_and_batch
    cfg = policy.config
    images, ids, mask = _inputs(policy, batch)
    noise = _noise(cfg, 2, 4, seed=5)
    out = policy.model.sample_actions(images, ids, mask, mode="adv", num_drafts=4, noise=noise)
    naive = _naive_scores(policy.model, images, ids, mask, out.drafts)
    best = naive.argmax(dim=1)
    assert torch.equal(out.chosen, best)
    assert torch.equal(out.actions, out.drafts[torch.arange(2), best])  # the continuous draft, not the text
    assert (out.margin >= 0).all()


@torch.no_grad()
def test_kth_selection_and_diffusion_mode(policy_and_batch):
    policy, batch = policy_and_batch
    model, cfg = policy.model, policy.config
    images, ids, mask = _inputs(policy, batch)
    noise = _noise(cfg, 2, 4, seed=7)
    cfg.selection, cfg.selection_k = "kth", 3
    try:
        out = model.sample_actions(images, ids, mask, mode="adv", num_drafts=4, noise=noise)
    finally:
        cfg.selection, cfg.selection_k = "argmin", 1
    order = torch.argsort(out.scores, dim=1, descending=True)
    assert torch.equal(out.chosen, order[:, 2])
    # diffusion: one unverified sample, identical to the expert's draft from the same noise
    diff = model.sample_actions(images, ids, mask, mode="diffusion", noise=noise[:, :1])
    assert diff.scores is None and diff.drafts.shape[1] == 1
    prefix = model.prefill(images, ids, mask)
    torch.testing.assert_close(diff.actions, model.draft(prefix, 1, noise=noise[:, :1])[:, 0])


@torch.no_grad()
def test_joint_drafting_equals_separate_drafting(policy_and_batch):
    """Drafts share f_c's K/V through the side-by-side cross-attention trick: no draft sees another."""
    policy, batch = policy_and_batch
    model = policy.model
    prefix = model.prefill(*_inputs(policy, batch))
    noise = _noise(policy.config, 2, 4, seed=9)
    joint = model.draft(prefix, 4, noise=noise)
    for m in range(4):
        torch.testing.assert_close(joint[:, m], model.draft(prefix, 1, noise=noise[:, m : m + 1])[:, 0], atol=1e-5, rtol=0)


@torch.no_grad()
def test_ar_mode_returns_decoded_text_actions_and_validity(policy_and_batch):
    policy, batch = policy_and_batch
    model = policy.model
    out = model.sample_actions(*_inputs(policy, batch), mode="ar")
    assert len(out.texts) == 2 and out.valid.shape == (2,)
    decoded = model.codec.decode(out.texts)
    assert torch.equal(decoded.valid, out.valid.cpu())
    for b in range(2):
        if out.valid[b]:
            assert torch.equal(out.actions[b], decoded.actions[b])
            assert model.codec.is_complete(out.texts[b])
        else:  # explicit fallback: a flow-matching draft, never NaN or zeros
            assert torch.isfinite(out.actions[b]).all()


def test_ar_invalid_fallback_error_raises(policy_and_batch):
    policy, batch = policy_and_batch
    cfg = policy.config
    old = (cfg.max_action_tokens, cfg.ar_invalid_fallback)
    cfg.max_action_tokens, cfg.ar_invalid_fallback = 1, "error"  # one token can never complete a chunk text
    try:
        with pytest.raises(RuntimeError, match="invalid action text"):
            policy.model.sample_actions(*_inputs(policy, batch), mode="ar")
    finally:
        cfg.max_action_tokens, cfg.ar_invalid_fallback = old


def test_verifier_prefers_a_chunk_the_model_was_trained_on():
    """Overfit one chunk, then the verifier must rank it above noisy versions of itself."""
    torch.manual_seed(0)
    cfg = tiny_config(num_drafts=4)
    policy = ADVLAPolicy(cfg)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(1, cfg.chunk_size, seed=2))
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(60):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    clean = batch["action"][:, None]  # (1, 1, H, A)
    g = torch.Generator().manual_seed(0)
    noisy = clean + 0.5 * torch.randn(1, 3, *clean.shape[2:], generator=g)
    drafts = torch.cat([noisy[:, :2], clean, noisy[:, 2:]], dim=1)  # clean at index 2
    with torch.no_grad():
        prefix = policy.model.prefill(*_inputs(policy, batch))
        scores = policy.model.verify(prefix, drafts)
    assert int(scores.argmax()) == 2, f"scores {scores.tolist()}"


def test_training_gradients_reach_expert_and_vlm():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    loss, logs = policy.forward(pre(raw_batch(2, cfg.chunk_size)))
    assert set(logs) >= {"loss", "loss_ar", "loss_fm"} and all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    assert logs["loss"] == pytest.approx(logs["loss_ar"] + cfg.fm_loss_weight * logs["loss_fm"], rel=1e-5)
    loss.backward()
    vlm = policy.model.backbone.vlm.model

    def has_grad(module):
        return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())

    assert has_grad(policy.model.expert)
    assert has_grad(vlm.text_model) and has_grad(vlm.vision_model) and has_grad(vlm.connector)
    assert has_grad(policy.model.backbone.vlm.lm_head)


def test_freezing_flags_stop_gradients():
    cfg = tiny_config(freeze_vision_encoder=True)
    policy = ADVLAPolicy(cfg)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    loss, _ = policy.forward(pre(raw_batch(2, cfg.chunk_size)))
    loss.backward()
    vlm = policy.model.backbone.vlm.model
    assert all(p.grad is None for p in vlm.vision_model.parameters())
    assert any(p.grad is not None for p in vlm.text_model.parameters())
    frozen = ADVLAPolicy(tiny_config(train_vlm=False))
    trainable = {id(p) for p in frozen.get_optim_params()}
    assert trainable == {id(p) for p in frozen.model.expert.parameters()}


def test_padded_steps_are_held_and_masked():
    a = torch.arange(12.0).reshape(1, 6, 2)
    pad = torch.tensor([[False, False, False, True, True, True]])
    held = hold_padded_steps(a, pad)
    assert torch.equal(held[0, 3:], a[0, 2].expand(3, 2)) and torch.equal(held[0, :3], a[0, :3])


def test_select_action_queue_runs_n_action_steps_per_chunk(policy_and_batch):
    policy, batch = policy_and_batch
    policy.reset()
    calls = []
    orig = policy.predict_action_chunk

    def counting(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    policy.predict_action_chunk = counting
    try:
        actions = [policy.select_action(batch) for _ in range(2 * policy.config.n_action_steps)]
    finally:
        del policy.predict_action_chunk
    assert len(calls) == 2 and actions[0].shape == (2, ACTION_DIM)
    assert "perplexity" in policy.last_diagnostics and len(policy.last_diagnostics["chosen"]) == 2


def test_save_and_reload_is_bit_exact(tmp_path, policy_and_batch):
    policy, batch = policy_and_batch
    policy.save_pretrained(tmp_path)
    loaded = ADVLAPolicy.from_pretrained(tmp_path)
    sd0, sd1 = policy.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys()
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    noise = _noise(policy.config, 2, policy.config.num_drafts, seed=11)
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise), atol=0, rtol=0)


def test_bad_inputs_raise_clear_errors():
    cfg = tiny_config()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    good = raw_batch(2, cfg.chunk_size)
    cam = next(iter(CAMERAS))
    with pytest.raises(KeyError, match="Missing camera"):
        pre({k: v for k, v in good.items() if k != cam})
    with pytest.raises(KeyError, match="observation.state"):
        pre({k: v for k, v in good.items() if k != "observation.state"})
    with pytest.raises(ValueError, match="action` has width 5"):
        pre({**good, "action": torch.zeros(2, cfg.chunk_size, 5)})
    with pytest.raises(ValueError, match="Empty task"):
        pre({**good, "task": ["pick", "  "]})
    policy = ADVLAPolicy(cfg)
    with pytest.raises(KeyError, match="observation.language.tokens"):
        policy.forward(good)
