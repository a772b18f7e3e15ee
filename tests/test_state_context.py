"""`state_context`: the continuous normalized state as one more token of the expert's cross-attention context.

Off (the default), the state reaches the expert only through the VLM, as the prompt's state bins. On, the expert
also cross-attends to `state_proj(state)`, one Linear of the normalized state (SmolVLA's `state_proj`), appended to
every block's context, in training (L_FM) and in every flow draft; the verify pass and AR decoding are unchanged.

Every test that reads an effect of the state, or a gradient into it, first gives random weights to the zero-init
layers on the path (the adaLN gates, final_ada and out_proj: `helpers.randomize_expert`; an untrained expert
returns its noise, blind to every context) and to `state_proj` itself (`_randomize_state_proj`). Where "only the
state changes", the state tensor is replaced after preprocessing: the prompt (its state bins, the VLM's path)
stays the original state's, so whatever moves, moved through the expert's state token.

Mutations (each injected once into the code, this module run, then reverted; 25 tests, all pass unmutated):
- `encode_context` skips appending the token (ctx and mask as without one): 12 fail, the token test (both
  contexts), drafts-move (both), prefill-context, every drafting path (5) and the FM-loss test (both).
- `prefill` feeds `torch.zeros_like(state)`: 11 fail, drafts-move (both), prefill-context, every path (5),
  FM-loss (both: its reference is the prefill's context) and the NaN case of the bad-state test.
- `compute_loss` feeds `torch.zeros_like(state)`: 3 fail, FM-loss (both) and the NaN case of the bad-state test.
- the token's mask entry False (`new_zeros`): 12 fail, the same 12 as a dropped token.
- `ADVLAModel` builds the expert with `state_dim=None` whatever `state_context` says: 22 fail (all but the
  config-json, parser and state-feature tests).
- `state_context` defaults to True: 3 fail, off-builds-nothing, config-json-without-the-field, parser.
- `check_state` without its finiteness check: 1 fails, the NaN case of the bad-state test.
- `state_context` dropped from the config's true/false check: 1 fails, the state-feature-and-boolean test.
- the verify score plus a term of the state token's first key (`score_drafts`): 1 fails, the verify-pass test.
- `policy.forward` calls `compute_loss` without `state=`: 2 fail, FM-loss (both), with the missing-state error.
- the field removed from `ADVLAConfig`: every test fails; the parser test with draccus' SystemExit 2.
"""

from __future__ import annotations

import json

import pytest
import torch
from helpers import ACTION_DIM, STATE_DIM, randomize_expert, raw_batch, tiny_config
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.constants import OBS_STATE

from lerobot_policy_advla import ADVLAConfig, make_advla_pre_post_processors
from lerobot_policy_advla import flow_matching as fm
from lerobot_policy_advla.modeling_advla import ADVLAPolicy

TOL = 1e-5  # float32 agreement of two computations of the same quantity
MUTATION_MARGIN = 100  # a changed state must move the output by >= this many tolerances
STATE_PROJ_STD = 0.5  # `_randomize_state_proj`'s weights: a token of order 1, like the LayerNormed prefix tokens
CONTEXTS = ("final", "layers")
LAYERS = dict(tiny_num_layers=4, expert_num_layers=4)  # `layers`: every block on its own VLM layer


def _randomize_state_proj(expert, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in expert.state_proj.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * STATE_PROJ_STD)


def _policy(state_context: bool = True, expert_context: str = "final", seed: int = 0, **overrides) -> ADVLAPolicy:
    torch.manual_seed(seed)
    sizes = LAYERS if expert_context == "layers" else {}
    policy = ADVLAPolicy(tiny_config(state_context=state_context, expert_context=expert_context, **sizes,
                                     **overrides)).eval()
    randomize_expert(policy.model.expert)
    if state_context:
        _randomize_state_proj(policy.model.expert)
    return policy


def _batch(policy: ADVLAPolicy, seed: int = 1) -> dict:
    pre, _ = make_advla_pre_post_processors(policy.config, dataset_stats=None)
    return pre(raw_batch(2, policy.config.chunk_size, seed=seed))


def _other_state(batch: dict) -> dict:
    """The same preprocessed batch (prompt ids included) with the two rows' states swapped: only the state the
    model reads as a tensor changes."""
    other = dict(batch)
    other[OBS_STATE] = batch[OBS_STATE].flip(0)
    assert not torch.equal(other[OBS_STATE], batch[OBS_STATE])
    return other


def _noise(policy: ADVLAPolicy, seed: int = 11) -> torch.Tensor:
    c = policy.config
    return torch.randn(2, c.num_drafts, c.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(seed))


def _prefix(policy: ADVLAPolicy, batch: dict):
    return policy.model.prefill(*policy.prepare_inputs(batch), state=policy.prepare_state(batch))


def _moved(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a - b).abs().max().item()


# ---- the token -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("expert_context", CONTEXTS)
@torch.no_grad()
def test_state_token_is_appended_to_every_blocks_context_and_always_attended(expert_context):
    """Same weights with and without the token: every block's first P keys/values are the state-less expert's
    (its mask entries exactly), and its last key/value is that block's K/V of `state_proj(state)`, attended."""
    on = _policy(expert_context=expert_context)
    off = _policy(state_context=False, expert_context=expert_context)
    weights = {k: v for k, v in on.state_dict().items() if ".state_proj." not in k}
    off.load_state_dict(weights, strict=True)  # off = on without its state_proj: nothing else differs
    expert, n = on.model.expert, len(on.model.expert.blocks)
    g = torch.Generator().manual_seed(2)
    B, P, Dc = 2, 5, on.model.backbone.hidden_size
    f_c = [torch.randn(B, P, Dc, generator=g) for _ in range(n)]
    f_c = f_c if expert_context == "layers" else f_c[0]
    pad_mask = torch.ones(B, P, dtype=torch.bool)
    pad_mask[0, :2] = False  # a left-padded prompt
    state = torch.rand(B, STATE_DIM, generator=g) * 2 - 1
    with_token = expert.encode_context(f_c, pad_mask, state)
    without = off.model.expert.encode_context(f_c, pad_mask)
    token = expert.state_proj(state)[:, None]  # (B, 1, D)
    assert with_token.attn_mask.shape == (B, 1, 1, P + 1) and bool(with_token.attn_mask[..., P].all())
    assert torch.equal(with_token.attn_mask[..., :P], without.attn_mask)
    for i, block in enumerate(expert.blocks):
        k_state, v_state = block.context_kv(token)  # (B, h, 1, dh) each
        assert with_token.keys[i].shape[2] == P + 1, f"block {i}"
        torch.testing.assert_close(with_token.keys[i][:, :, :P], without.keys[i], atol=TOL, rtol=0)
        torch.testing.assert_close(with_token.values[i][:, :, :P], without.values[i], atol=TOL, rtol=0)
        torch.testing.assert_close(with_token.keys[i][:, :, P:], k_state, atol=TOL, rtol=0)
        torch.testing.assert_close(with_token.values[i][:, :, P:], v_state, atol=TOL, rtol=0)


def test_off_builds_no_state_projection():
    """The default: no new parameter, so the state dict of a checkpoint without the field is unchanged."""
    assert ADVLAConfig().state_context is False
    policy = ADVLAPolicy(tiny_config())
    assert not hasattr(policy.model.expert, "state_proj") and policy.model.expert.state_dim is None
    assert not [k for k in policy.state_dict() if "state_proj" in k]
    on = ADVLAPolicy(tiny_config(state_context=True))
    extra = sorted(set(on.state_dict()) - set(policy.state_dict()))
    assert extra == ["model.expert.state_proj.bias", "model.expert.state_proj.weight"], extra
    assert on.model.expert.state_proj.weight.shape == (on.config.expert_hidden_size, STATE_DIM)


# ---- (a) drafts read the state ---------------------------------------------------------------------------------


@pytest.mark.parametrize("expert_context", CONTEXTS)
@torch.no_grad()
def test_drafts_move_with_the_state_only_when_state_context_is_on(expert_context):
    """Fixed noise and prompt, only the state tensor swapped between the rows: on, the drafts (and the executed
    chunk of `predict_action_chunk`) move by far more than the tolerance, and a second call at the original state
    repeats the first exactly; off, the drafts are bit for bit the same (the expert path alone ignores it)."""
    for state_context in (True, False):
        policy = _policy(state_context=state_context, expert_context=expert_context)
        batch, noise = _batch(policy), _noise(policy)
        other = _other_state(batch)

        def drafts(b):
            return policy.model.sample_actions(*policy.prepare_inputs(b), noise=noise,
                                               state=policy.prepare_state(b)).drafts  # (B, M, H, A)

        d0, d1 = drafts(batch), drafts(other)
        chunk0, chunk1 = (policy.predict_action_chunk(b, noise=noise) for b in (batch, other))
        if state_context:
            assert torch.equal(drafts(batch), d0)
            assert _moved(d0, d1) > MUTATION_MARGIN * TOL, f"the drafts moved by only {_moved(d0, d1):.2e}"
            assert _moved(chunk0, chunk1) > MUTATION_MARGIN * TOL
        else:
            assert torch.equal(d0, d1) and torch.equal(chunk0, chunk1)


@torch.no_grad()
def test_prefill_context_is_the_one_built_from_the_state():
    """The prefill's cached context equals `encode_context` of the prefix states and the batch's own state, and
    its velocity differs from the one of a zero state by far more than the tolerance."""
    policy = _policy()
    model, batch = policy.model, _batch(policy)
    images, ids, mask = policy.prepare_inputs(batch)
    state = policy.prepare_state(batch)
    embeds, pad_mask = model.embed_prefix(images, ids, mask)
    hidden = model.backbone.text_model(inputs_embeds=embeds, attention_mask=pad_mask.long(),
                                       position_ids=model.positions(pad_mask)).last_hidden_state  # (B, P, D)
    prefix = model.prefill(images, ids, mask, state=state)
    expected = model.expert.encode_context(hidden, pad_mask, state)
    zero = model.expert.encode_context(hidden, pad_mask, torch.zeros_like(state))
    for got, want in zip(prefix.context.keys, expected.keys, strict=True):
        torch.testing.assert_close(got, want, atol=TOL, rtol=0)
    g = torch.Generator().manual_seed(3)
    x_t, t = torch.randn(2, model.horizon, ACTION_DIM, generator=g), torch.rand(2, generator=g)
    v = model.expert(x_t, t, prefix.context)
    torch.testing.assert_close(v, model.expert(x_t, t, expected), atol=TOL, rtol=0)
    assert _moved(v, model.expert(x_t, t, zero)) > MUTATION_MARGIN * TOL


PATHS = ("diffusion", "rtc", "adaptive", "verify_rounds", "ar_fallback")


@pytest.mark.parametrize("path", PATHS)
@torch.no_grad()
def test_every_drafting_path_reads_the_state(path, monkeypatch):
    """Each way a chunk is drafted, with fixed noise and prompt, moves when only the state changes: one diffusion
    draft, RTC-guided drafts, adaptive M's drafts, `verify_rounds`' re-integrated drafts (from the same parents
    and scores, so only the re-integration can move them) and the `ar` mode's flow fallback."""
    policy = _policy()
    model, cfg = policy.model, policy.config
    batch, noise = _batch(policy), _noise(policy)
    other = _other_state(batch)
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    if path == "rtc":
        monkeypatch.setattr(cfg, "rtc_config", RTCConfig(execution_horizon=6))
        policy.init_rtc_processor()  # a fresh policy per test: nothing to undo
        prev = 0.6 * torch.sin(torch.arange(6.0)[:, None] + torch.arange(ACTION_DIM)[None])  # (6, A) leftover
    if path == "adaptive":
        monkeypatch.setattr(cfg, "adaptive_drafts", 2)
    if path == "verify_rounds":
        monkeypatch.setattr(cfg, "verify_rounds", 1)
        parents = model.draft(_prefix(policy, batch), cfg.num_drafts, noise=noise)  # (B, M, H, A), fixed
        scores = torch.arange(cfg.num_drafts, dtype=torch.float32).expand(2, -1)  # (B, M), fixed
    if path == "ar_fallback":
        monkeypatch.setattr(cfg, "max_action_tokens", 1)  # no text completes a chunk: every row falls back

    def run(b):
        if path == "diffusion":
            return model.sample_actions(*policy.prepare_inputs(b), mode="diffusion", noise=noise[:, :1],
                                        state=policy.prepare_state(b)).actions
        if path == "adaptive":
            out = model.sample_actions(*policy.prepare_inputs(b), noise=noise, state=policy.prepare_state(b))
            assert out.agreed is not None  # adaptive M ran
            return out.drafts[:, : cfg.adaptive_drafts]  # the first m0 drafts, drafted whatever the test says
        prefix = _prefix(policy, b)
        if path == "rtc":
            assert model.rtc_enabled()
            return model.draft(prefix, cfg.num_drafts, noise=noise, inference_delay=2, prev_chunk_left_over=prev)
        if path == "verify_rounds":
            pool, _, _ = model.refine_rounds(prefix, parents, scores, None, generator=gen())
            assert torch.equal(pool[:, : cfg.num_drafts], parents)
            return pool[:, cfg.num_drafts :]  # the re-integrated drafts
        out = model.decode_ar(prefix, noise=noise[:, :1])
        assert bool(out.fallback.all())
        return out.actions

    a, b = run(batch), run(other)
    assert _moved(a, b) > MUTATION_MARGIN * TOL, f"{path}: moved by only {_moved(a, b):.2e}"


@torch.no_grad()
def test_the_verify_pass_does_not_read_the_state_token():
    """The verifier scores the same drafts identically under the two states (the prompt is the same): only the
    expert got a state token."""
    policy = _policy()
    batch = _batch(policy)
    p0, p1 = _prefix(policy, batch), _prefix(policy, _other_state(batch))
    drafts = policy.model.draft(p0, policy.config.num_drafts, noise=_noise(policy))
    s0, s1 = policy.model.score_drafts(p0, drafts)[0], policy.model.score_drafts(p1, drafts)[0]
    assert torch.equal(s0, s1)


# ---- (b) training ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("expert_context", CONTEXTS)
def test_fm_loss_trains_the_state_projection(expert_context):
    """`policy.forward` (what lerobot-train calls), fixed noise and time: L_FM equals the loss recomputed from
    `encode_context` with the batch's state, moves when only the state changes, and sends a non-zero gradient into
    `state_proj`'s weight (zero if the token were fed zeros) and bias."""
    policy = _policy(expert_context=expert_context)
    model, batch = policy.model, _batch(policy)
    actions = batch["action"]
    g = torch.Generator().manual_seed(5)
    noise, time = torch.randn(actions.shape, generator=g), torch.rand(actions.shape[0], generator=g)
    loss, logs = policy.forward(batch, noise=noise, time=time)
    loss.backward()
    proj = model.expert.state_proj
    assert proj.weight.grad is not None and proj.weight.grad.abs().max() > MUTATION_MARGIN * TOL
    assert proj.bias.grad.abs().max() > MUTATION_MARGIN * TOL
    with torch.no_grad():
        images, ids, mask = policy.prepare_inputs(batch)
        prefix = model.prefill(images, ids, mask, state=policy.prepare_state(batch))  # the drafts' context
        v = model.expert(fm.interpolate(actions, noise, time), time, prefix.context)
        want = fm.masked_mse(v, fm.velocity_target(actions, noise), batch["action_is_pad"])
        assert abs(logs["loss_fm"] - want.item()) < TOL
        _, moved = policy.forward(_other_state(batch), noise=noise, time=time)
        assert abs(moved["loss_fm"] - logs["loss_fm"]) > MUTATION_MARGIN * TOL


# ---- (c) checkpoints -------------------------------------------------------------------------------------------


def test_checkpoint_round_trip_keeps_the_state_projection(tmp_path):
    policy = _policy()
    batch, noise = _batch(policy), _noise(policy)
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["state_context"] is True
    loaded = ADVLAPolicy.from_pretrained(tmp_path)
    assert loaded.config.state_context is True
    sd0, sd1 = policy.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys() and "model.expert.state_proj.weight" in sd0
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise),
                                   policy.predict_action_chunk(batch, noise=noise), atol=0, rtol=0)


def test_a_config_json_without_the_field_loads_with_state_context_off(tmp_path):
    tiny_config().save_pretrained(tmp_path)
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    assert saved.pop("state_context") is False
    path.write_text(json.dumps(saved))  # as written before the field existed
    assert PreTrainedConfig.from_pretrained(tmp_path).state_context is False


def test_lerobot_train_parser_accepts_state_context(tmp_path):
    """What `lerobot-train --policy.type=advla --policy.state_context=...` parses to (LeRobot's parser, in-process)."""
    from lerobot.configs.train import TrainPipelineConfig

    (tmp_path / "empty.json").write_text("{}")
    args = ["--policy.type=advla", "--dataset.repo_id=local/x"]

    def parse(*extra):
        return TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"), cli_args=[*args, *extra]).policy

    assert parse("--policy.state_context=true").state_context is True
    assert parse("--policy.state_context=false").state_context is False
    assert parse().state_context is False


# ---- (d) errors ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("state", "expected"), [
    (None, r"no state was given\. Expected the normalized `observation.state` of shape \(2, 4\)"),
    (torch.zeros(2, 3), r"expected .* \(2, 4\) \(floating point\), got a torch.float32 tensor of shape \(2, 3\)"),
    (torch.zeros(2, 1, 4), r"got a torch.float32 tensor of shape \(2, 1, 4\)"),
    (torch.zeros(1, 4), r"of shape \(2, 4\) \(floating point\), got a torch.float32 tensor of shape \(1, 4\)"),
    (torch.zeros(2, 4, dtype=torch.long), r"got a torch.int64 tensor"),
    (torch.tensor([[0.0, 0.1, 0.2, 0.3], [0.0, float("nan"), 0.0, float("inf")]]),
     r"2 non-finite value\(s\) in batch row\(s\) \[1\]"),
])
@torch.no_grad()
def test_a_bad_state_is_refused_saying_what_was_expected(state, expected):
    policy = _policy()
    batch = _batch(policy)
    with pytest.raises(ValueError, match=expected) as err:
        policy.model.prefill(*policy.prepare_inputs(batch), state=state)
    assert "prepare_state" in str(err.value) or "fix the source" in str(err.value)  # how to fix it
    with pytest.raises(ValueError, match=expected):  # training reads the same check
        policy.model.compute_loss(*policy.prepare_inputs(batch), batch["action"], state=state)


def test_a_batch_without_the_state_and_a_state_for_an_expert_without_a_token_are_refused():
    policy = _policy()
    batch = _batch(policy)
    no_state = {k: v for k, v in batch.items() if k != OBS_STATE}
    with pytest.raises(KeyError, match="state_context=true: the expert reads the normalized `observation.state`"):
        policy.predict_action_chunk(no_state)
    off = _policy(state_context=False)
    assert off.prepare_state(batch) is None
    with pytest.raises(ValueError, match=r"no state token \(state_context=false\), and a state was given"):
        off.model.prefill(*off.prepare_inputs(batch), state=batch[OBS_STATE])


def test_state_context_needs_a_state_feature_and_a_boolean():
    cfg = tiny_config(state_context=True)
    cfg.input_features = {k: v for k, v in cfg.input_features.items() if k != OBS_STATE}
    with pytest.raises(ValueError, match="`state_context=true` projects the normalized `observation.state`.*is none"):
        ADVLAPolicy(cfg)
    with pytest.raises(ValueError, match="`state_context` must be true or false. Got 'yes'"):
        ADVLAConfig(state_context="yes")
