"""ADVLAModel / ADVLAPolicy behaviour on the tiny backbone: KV-cache exactness, selection, training, I/O."""

from __future__ import annotations

import dataclasses
import logging
import math

import pytest
import torch
from helpers import ACTION_DIM, CAMERAS, randomize_expert, raw_batch, tiny_config

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy, hold_padded_steps
from lerobot_policy_advla.textual_fast import DecodedActions
from lerobot_policy_advla.verifier import select_drafts, token_logprobs

KV_RTOL = 1e-4  # cached verify vs the unpadded forward, relative to the spread of the scores (the signal)
MUTATION_MARGIN = 100  # a mutated cached path must miss the unpadded forward by >= this many tolerances
# Sharp tiny model for the exactness tests: at random init (std 0.02) attention is near-uniform and every score is
# ~ -log V, so a wrong position id or mask hardly moves it (a shift of +1 changed scores by 2e-5..7e-5).
SHARP_QK, SHARP_VO, SHARP_HEAD = 10.0, 8.0, 20.0  # multipliers of q/k, v/o and lm_head weights


@pytest.fixture(scope="module")
def policy_and_batch():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    return policy, batch


def _inputs(policy, batch):
    return policy.prepare_inputs(batch)


def _noise(cfg, B, M, seed):
    return torch.randn(B, M, cfg.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(seed))


def _unpadded_scores(model, images, ids, mask, drafts):
    """Mean log-prob of each draft's text, one sample and one draft at a time, with no padding anywhere.

    [image tokens][the prompt's real tokens][action text] go through the HF text model in one forward at positions
    0..L-1, no cache and no attention mask (plain causal). Shares none of the cached path's code (`embed_prefix`,
    `positions`, `prefill`, `tokenize_action_text`, `expand_cache`, `score_action_ids`, `token_logprobs`,
    `sequence_scores`): only the vision tower (`embed_images`), the codec and the tokenizer.
    """
    text_model, head = model.backbone.vlm.model.text_model, model.backbone.vlm.lm_head
    B, M = drafts.shape[:2]
    out = torch.empty(B, M)
    for b in range(B):
        img = torch.cat([model.backbone.embed_images(x[b : b + 1]) for x in images], dim=1)  # (1, N_img, D)
        prompt = ids[b][mask[b].bool()]  # the real tokens only
        for m in range(M):
            text = model.codec.encode(drafts[b, m][None].float().cpu())[0]
            act = torch.tensor(model.tokenizer(text, add_special_tokens=False)["input_ids"])  # (T,)
            emb = torch.cat([img, text_model.embed_tokens(torch.cat([prompt, act]))[None]], dim=1)  # (1, L, D)
            L, T = emb.shape[1], act.shape[0]
            hidden = text_model(inputs_embeds=emb, position_ids=torch.arange(L)[None]).last_hidden_state
            logp = torch.log_softmax(head(hidden[0, L - T - 1 : -1]).float(), dim=-1)  # (T, V): row j predicts act[j]
            out[b, m] = logp[torch.arange(T), act].mean()
    return out


def _cache_tensors(cache):
    return [(k.clone(), v.clone()) for k, v, _ in cache]


@pytest.fixture(scope="module")
def sharp_policy_and_batch():
    """A tiny policy with sharp attention and LM head, and prompts of very different lengths (one padded by ~50).

    q/k are scaled by SHARP_QK (attention logits x100), v/o by SHARP_VO and lm_head by SHARP_HEAD, so scores sit
    several nats from -log V and depend on which positions each token attends and at what position ids.
    """
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    text_model = policy.model.backbone.vlm.model.text_model
    with torch.no_grad():
        for layer in text_model.layers:
            att = layer.self_attn
            for proj, gain in ((att.q_proj, SHARP_QK), (att.k_proj, SHARP_QK), (att.v_proj, SHARP_VO),
                               (att.o_proj, SHARP_VO)):
                proj.weight.mul_(gain)
        policy.model.backbone.vlm.lm_head.weight.mul_(SHARP_HEAD)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    raw = raw_batch(2, cfg.chunk_size, seed=1)
    raw["task"] = ["pick", "press the blue button on the left side of the table"]
    return policy, pre(raw)


def _smooth_drafts(B, M, H, seed):
    """(B, M, H, A) random quadratic chunks of different amplitudes: action texts of different lengths."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, H)[None, None, :, None]
    c = torch.randn(B, M, 3, ACTION_DIM, generator=g) * torch.linspace(0.2, 0.8, M)[None, :, None, None]
    return (c[:, :, 0:1] + c[:, :, 1:2] * t + c[:, :, 2:3] * t**2).clamp(-1, 1)


@torch.no_grad()
def test_cached_verify_has_right_position_ids_and_masks_prompt_padding(sharp_policy_and_batch):
    """`verify` over the cached, left-padded prefix == an unpadded per-sample forward; and it would not be if the
    action tokens' position ids were off by one or the action text attended the prompt's padding."""
    policy, batch = sharp_policy_and_batch
    model = policy.model
    images, ids, mask = _inputs(policy, batch)
    assert (~mask.bool()).sum(1).max() >= 20, "the test needs one prompt padded by many tokens"
    prefix = model.prefill(images, ids, mask)
    before = _cache_tensors(prefix.cache)
    drafts = _smooth_drafts(2, 4, policy.config.chunk_size, seed=3)
    lengths = model.tokenize_action_text(model.codec.encode(drafts.flatten(0, 1)), "cpu")[1].sum(1)
    assert len(set(lengths.tolist())) > 1, "the texts must differ in length (right padding of the action text)"
    cached = model.verify(prefix, drafts)
    reference = _unpadded_scores(model, images, ids, mask, drafts)
    uniform = -math.log(len(model.tokenizer))
    signal = float(reference.max() - reference.min())
    tol = KV_RTOL * signal
    # the scores carry signal: far from uniform and spread over the drafts (~1 nat here, vs 0.04 at random init)
    assert float((reference - uniform).abs().min()) > 1.0 and signal > 0.5, (reference, uniform)
    err = float((cached - reference).abs().max())
    assert err <= tol, f"cached verify misses the unpadded forward by {err:.2e} > {tol:.2e}: {cached} vs {reference}"
    # mutations: the same cached path with its bug injected through the Prefix it reads
    mutants = {
        "position ids +1": dataclasses.replace(prefix, next_position=prefix.next_position + 1),
        "position ids -1": dataclasses.replace(prefix, next_position=prefix.next_position - 1),
        "text attends prompt padding": dataclasses.replace(prefix, pad_mask=torch.ones_like(prefix.pad_mask)),
    }
    misses = {name: float((model.verify(p, drafts) - reference).abs().max()) for name, p in mutants.items()}
    report = ", ".join(f"{n}: {d:.3g}" for n, d in misses.items()) + f" (tol {tol:.2e}, exact path {err:.2e})"
    assert all(d > MUTATION_MARGIN * tol for d in misses.values()), f"a mutation went unnoticed: {report}"
    # measured: +1 0.29, -1 0.38, padding 0.32 nats against tol 1.7e-4 (signal 1.69), exact path 1.9e-6; the same
    # model unsharpened: signal 0.04, +1 5.6e-5, padding 5.7e-3 (a shift would pass an absolute 1e-4)
    after = _cache_tensors(prefix.cache)
    assert len(before) == len(after)
    for (k0, v0), (k1, v1) in zip(before, after, strict=True):
        assert torch.equal(k0, k1) and torch.equal(v0, v1), "verifying modified the prefix cache"
    assert prefix.cache.get_seq_length() == prefix.pad_mask.shape[1]  # still exactly the P prefix positions


def _uncached_greedy_text(model, images, ids, mask, b):
    """Grammar-constrained greedy decoding of sample b, the whole unpadded sequence recomputed at every token."""
    text_model, head = model.backbone.vlm.model.text_model, model.backbone.vlm.lm_head
    vocab = model.grammar_vocab()
    img = torch.cat([model.backbone.embed_images(x[b : b + 1]) for x in images], dim=1)  # (1, N_img, D)
    seq, text = ids[b][mask[b].bool()].tolist(), ""
    for _ in range(model.config.max_action_tokens):
        emb = torch.cat([img, text_model.embed_tokens(torch.tensor(seq))[None]], dim=1)
        hidden = text_model(inputs_embeds=emb, position_ids=torch.arange(emb.shape[1])[None]).last_hidden_state
        logits = head(hidden[0, -1])[[t for t, _ in vocab]]  # (K,)
        legal = [j for j in torch.argsort(logits, descending=True).tolist()
                 if (text or vocab[j][1][0] != " ") and model.codec.is_valid_prefix(text + vocab[j][1])]
        if not legal:
            break
        seq.append(vocab[legal[0]][0])
        text += vocab[legal[0]][1]
        if model.codec.is_complete(text):
            break
    return text


@torch.no_grad()
def test_cached_ar_decoding_has_right_position_ids_and_masks_prompt_padding(sharp_policy_and_batch):
    """`decode_ar` (KV cache, left-padded prompts, batch of 2) == greedy decoding recomputed from scratch per
    token without padding; a position shift or attention to the prompt padding changes the decoded tokens."""
    policy, batch = sharp_policy_and_batch
    model = policy.model
    images, ids, mask = _inputs(policy, batch)
    old, codec = model.config.max_action_tokens, model.codec
    model.config.max_action_tokens = 40  # enough tokens to diverge, cheap to recompute from scratch
    model.codec = dataclasses.replace(codec, max_action=1e15)  # magnitude bound off: long texts (this is the cache)
    try:
        reference = [_uncached_greedy_text(model, images, ids, mask, b) for b in range(2)]
        prefix = model.prefill(images, ids, mask)
        assert model.decode_ar(prefix).texts == reference
        mutants = {
            "position ids +1": dataclasses.replace(prefix, next_position=prefix.next_position + 1),
            "position ids -1": dataclasses.replace(prefix, next_position=prefix.next_position - 1),
            "text attends prompt padding": dataclasses.replace(prefix, pad_mask=torch.ones_like(prefix.pad_mask)),
        }
        padded = int((~mask.bool()).sum(1).argmax())  # the padding mutation can only show on the padded prompt
        for name, p in mutants.items():
            texts = model.decode_ar(p).texts
            rows = [padded] if "padding" in name else [0, 1]
            assert all(texts[b] != reference[b] for b in rows), f"{name} went unnoticed: {texts} vs {reference}"
        # measured: the 40-token texts agree exactly; +1 diverges at characters 1 and 4, padding at character 8
    finally:
        model.config.max_action_tokens, model.codec = old, codec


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
    naive = _unpadded_scores(policy.model, images, ids, mask, out.drafts)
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


def _drafts_attend_each_other(block):
    """Mutation of an ExpertBlock: its self-attention runs over all M*H steps of a sample instead of each draft's H."""
    forward = block.forward

    def leaky(x, temb, k, v, mask, num_drafts):
        N, H, D = x.shape  # one row of M*H tokens per sample; temb is the same for a sample's drafts (same t)
        row = x.reshape(N // num_drafts, num_drafts * H, D)  # (B, M*H, D)
        return forward(row, temb[::num_drafts], k, v, mask, 1).reshape(N, H, D)

    return leaky


def _draft_rows_swapped(expert):
    """Mutation of the expert: the velocity of draft m is returned for draft m+1 (mod M) of the same sample."""
    forward = expert.forward

    def swapped(x_t, t, ctx):
        B = ctx.attn_mask.shape[0]
        v = forward(x_t, t, ctx)
        return v.reshape(B, -1, *v.shape[1:]).roll(1, dims=1).flatten(0, 1)

    return swapped


def _max_joint_vs_separate(model, prefix, noise):
    joint = model.draft(prefix, noise.shape[1], noise=noise)  # (B, M, H, A)
    separate = torch.stack([model.draft(prefix, 1, noise=noise[:, m : m + 1])[:, 0] for m in range(noise.shape[1])], 1)
    return float((joint - separate).abs().max())


@torch.no_grad()
def test_drafts_of_one_sample_do_not_leak_into_each_other(monkeypatch):
    """Drafting M chunks in one batch (side-by-side cross-attention queries) == drafting each alone, on an expert
    whose velocity is not zero; leakage between a sample's drafts (shared self-attention, swapped rows) is caught.

    The zero-init expert (out_proj and adaLN gates at 0) returns its noise unchanged, which hides any leak: that
    is checked too, as the reason the test needs a randomized expert.
    """
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    model = policy.model
    prefix = model.prefill(*_inputs(policy, pre(raw_batch(2, cfg.chunk_size, seed=1))))
    noise = _noise(cfg, 2, 4, seed=9)
    leaks = {
        "drafts attend each other": lambda: [monkeypatch.setattr(blk, "forward", _drafts_attend_each_other(blk))
                                             for blk in model.expert.blocks],
        "draft rows swapped": lambda: monkeypatch.setattr(model.expert, "forward", _draft_rows_swapped(model.expert)),
    }

    def leak_sizes():
        out = {}
        for name, inject in leaks.items():
            inject()
            out[name] = _max_joint_vs_separate(model, prefix, noise)
            monkeypatch.undo()
        return out

    assert torch.equal(model.draft(prefix, 4, noise=noise), noise)  # zero-init: the drafts are the noise...
    assert all(d == 0 for d in leak_sizes().values())  # ...so neither leak can show
    randomize_expert(model.expert)
    drafts = model.draft(prefix, 4, noise=noise)
    assert float((drafts - noise).abs().mean()) > 0.3, "the randomized expert must move the drafts"
    atol = 1e-5
    exact = _max_joint_vs_separate(model, prefix, noise)
    assert exact <= atol, f"joint drafting differs from separate drafting by {exact:.2e}"
    misses = leak_sizes()
    assert all(d > 1000 * atol for d in misses.values()), f"a leak went unnoticed: {misses} (atol {atol})"
    # measured: drafts attend each other 0.24, rows swapped 4.6 against atol 1e-5 (exact path 7e-7; drafts move 1.4)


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


class _Row1Invalid:
    """The codec, except that decoding says row 0's text is valid (every value 0.25) and row 1's is not."""

    def __init__(self, codec):
        self._codec = codec

    def __getattr__(self, name):
        return getattr(self._codec, name)

    def decode(self, texts):
        valid = torch.tensor([True, False])
        actions = torch.full_like(self._codec.decode(texts).actions, 0.25)
        return DecodedActions(actions=actions.masked_fill(~valid[:, None, None], float("nan")), valid=valid)


@torch.no_grad()
def test_ar_fallback_to_a_flow_draft_is_counted_per_chunk_and_logged_once(policy_and_batch, monkeypatch, caplog):
    """`ar` replaces an invalid text by a flow draft (ar_invalid_fallback="diffusion"). Each replaced chunk must be
    counted (output, diagnostics, policy counters, per episode row) and announced once, so no `ar` figure can be
    partly diffusion unnoticed. Row 0's text is made valid and row 1's invalid: a count of all or no chunks fails."""
    policy, batch = policy_and_batch
    model, cfg = policy.model, policy.config
    monkeypatch.setattr(model, "codec", _Row1Invalid(model.codec))
    monkeypatch.setattr(cfg, "inference_mode", "ar")
    monkeypatch.setattr(cfg, "max_action_tokens", 8)
    monkeypatch.setattr(policy, "_ar_fallback_announced", False)
    assert cfg.ar_invalid_fallback == "diffusion"  # the default
    policy.reset()
    chunks0, fallbacks0 = policy.ar_chunk_count, policy.ar_fallback_count
    noise = _noise(cfg, 2, 1, seed=4)
    with caplog.at_level(logging.INFO, logger="lerobot_policy_advla.modeling_advla"):
        chunks = [policy.predict_action_chunk(batch, noise=noise) for _ in range(3)]
    assert policy.last_diagnostics["ar_fallback"] == [False, True]
    assert policy.last_diagnostics["ar_valid"] == [True, False]
    assert (policy.ar_chunk_count - chunks0, policy.ar_fallback_count - fallbacks0) == (6, 3)
    assert policy.episode_ar_fallbacks.tolist() == [0, 3]
    flow = model.draft(model.prefill(*_inputs(policy, batch)), 1, noise=noise)[:, 0]  # (B, H, A)
    assert torch.all(chunks[0][0] == 0.25) and torch.equal(chunks[0][1], flow[1])  # text chunk / flow draft
    lines = [r for r in caplog.records if "ar_fallback_count" in r.getMessage()]
    assert len(lines) == 1 and lines[0].exc_info is None and "1 of 2 chunk" in lines[0].getMessage()
    policy.reset()  # a new episode: the per-row tally restarts, the cumulative counts stay
    assert policy.episode_ar_fallbacks is None and policy.ar_fallback_count - fallbacks0 == 3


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


@torch.no_grad()
def test_draft_num_steps_argument_overrides_config_steps_without_touching_config():
    """`draft(num_steps=k)` integrates k Euler steps (the drafts equal those of `config.num_steps = k`) and leaves
    the config as it was; an argument the drafter ignored would give the config's steps' drafts (checked apart).
    Bad step counts are refused instead of silently integrating zero steps (returning the noise)."""
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    model = policy.model
    randomize_expert(model.expert)  # the zero-init expert returns its noise whatever the steps
    prefix = model.prefill(*_inputs(policy, pre(raw_batch(2, cfg.chunk_size, seed=1))))
    noise = _noise(cfg, 2, 3, seed=4)
    default = cfg.num_steps
    assert default != 1
    by_config = model.draft(prefix, 3, noise=noise)  # (B, M, H, A) at config.num_steps
    one = model.draft(prefix, 3, noise=noise, num_steps=1)
    assert cfg.num_steps == default
    cfg.num_steps = 1
    try:
        one_by_config = model.draft(prefix, 3, noise=noise)
    finally:
        cfg.num_steps = default
    assert torch.equal(one, one_by_config)
    gap = float((one - by_config).abs().max())
    assert gap > 1e-2, f"1 and {default} Euler steps should differ on a randomized expert (max |diff| {gap:.1e})"
    both = model.draft_with_confidence("flow", prefix, 3, noise=noise, num_steps=1)[0]
    assert torch.equal(both, one)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="num_steps must be an integer >= 1"):
            model.draft(prefix, 1, noise=noise[:, :1], num_steps=bad)
