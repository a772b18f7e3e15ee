"""Multi-round verification (`verify_rounds`) and the learned verification head (`verify_head=value`).

Every zero-initialised layer a test reads an effect or a gradient through gets random weights first: the expert's
(helpers.randomize_expert; an untrained expert returns its noise unchanged, so re-integration and draft quality
would be untestable with it) and the head's last layer (`_randomize_head_out`; at init the head is the consensus
prior alone, blind to the observation and passing no gradient to its context).
"""

from __future__ import annotations

import copy
import json
import shutil

import pytest
import torch
from helpers import ACTION_DIM, randomize_expert, raw_batch, run_cli, tiny_config
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from safetensors.torch import load_file, save_file

from lerobot_policy_advla import flow_matching as fm
from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.verifier import draft_errors, relative_error_loss

SHARPEN = 8.0  # q_proj scale of `_sharpened`: random-init attention is near uniform
SCORE_SPREAD_MIN = 0.01  # nats/token: the verifier must separate the drafts at least this much for the check to bite
SCORE_REL_TOL = 1e-2  # re-verifying a draft in another batch moves its score by float rounding only


def _policy(**overrides):
    torch.manual_seed(0)
    cfg = tiny_config(**overrides)
    policy = ADVLAPolicy(cfg).eval()
    randomize_expert(policy.model.expert)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    return policy, batch


def _randomize_head_out(head, std=0.5, seed=0):
    """The head's last layer (zero at init) gets random weights: the network's part of the score counts."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in (head.out[-1].weight, head.out[-1].bias):
            p.copy_(torch.randn(p.shape, generator=g) * std)


def _sharpened(model, scale=SHARPEN):
    """A copy of the model whose backbone attention is peaked (q_proj * scale): random-init attention is near
    uniform, so the prefix and the draft text would barely move the verifier's scores."""
    sharp = copy.deepcopy(model)
    for layer in sharp.backbone.text_model.layers:
        layer.self_attn.q_proj.weight.data.mul_(scale)
    return sharp


def _count_calls(monkeypatch, obj, name):
    calls = []
    original = getattr(obj, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(obj, name, counted)
    return calls


# ---- flow matching: integration from an intermediate time ----------------------------------------------------


def _velocity(x, t):  # a nonlinear, time-dependent field: Euler's path depends on every time it visits
    return torch.sin(3 * x) * (1 + 2 * t[:, None, None]) + x * t[:, None, None] ** 2


def test_integrate_from_visits_the_last_steps_of_a_full_integration():
    """Integrating k steps from t = k/n retraces the last k steps of an n-step integration.

    Injected once in `fm.integrate_from` (time shifted by one step): this test fails, max diff 0.096 vs atol 1e-6.
    """
    x1 = torch.randn(3, 5, 2, generator=torch.Generator().manual_seed(0))
    n, k = 8, 3
    x = x1
    for step in range(n - k):  # the first n - k steps of an n-step integration, by hand
        t = torch.full((3,), 1 - step / n)
        x = x - _velocity(x, t) / n
    full = fm.euler_integrate(_velocity, x1, n)
    torch.testing.assert_close(fm.integrate_from(_velocity, x, k / n, k), full, rtol=1e-5, atol=1e-6)
    # mutation: one step's worth of time off -> another path, far beyond the tolerance
    assert (fm.integrate_from(_velocity, x, (k + 1) / n, k) - full).abs().max() > 1e-2
    with pytest.raises(ValueError, match="t_start"):
        fm.integrate_from(_velocity, x, 0.0, 1)


# ---- multi-round verification --------------------------------------------------------------------------------


@torch.no_grad()
def test_zero_rounds_is_plain_draft_and_verify():
    policy, batch = _policy()
    model = policy.model
    M = policy.config.num_drafts
    noise = torch.randn(2, M, policy.config.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(4))
    inputs = policy.prepare_inputs(batch)
    out = model.sample_actions(*inputs, noise=noise)
    prefix = model.prefill(*inputs)  # by hand: draft, verify, argmax
    drafts = model.draft(prefix, M, noise=noise)
    scores = model.verify(prefix, drafts)
    torch.testing.assert_close(out.scores, scores)
    torch.testing.assert_close(out.actions, drafts[torch.arange(2), scores.argmax(1)])
    assert out.verify_passes == 1 and out.drafts.shape[1] == M


@torch.no_grad()
def test_rounds_keep_the_first_verification_run_one_pass_each_and_are_deterministic(monkeypatch):
    """One prefill, 1 + R verify passes, round 0 kept, and the re-noising drawn from the caller's generator.

    Injected once in `refine_rounds` (re-noising without `generator`): this test fails (the rerun differs).
    """
    policy, batch = _policy(verify_rounds=2, verify_keep=2, renoise_time=0.5)
    model = policy.model
    M, H = policy.config.num_drafts, policy.config.chunk_size
    noise = torch.randn(2, M, H, ACTION_DIM, generator=torch.Generator().manual_seed(4))
    prefills = _count_calls(monkeypatch, model, "prefill")
    passes = _count_calls(monkeypatch, model, "verify")
    inputs = policy.prepare_inputs(batch)
    out = model.sample_actions(*inputs, noise=noise, generator=torch.Generator().manual_seed(7))
    assert len(prefills) == 1 and len(passes) == 3 and out.verify_passes == 3  # 1 + R verify passes, one prefill
    assert out.drafts.shape[1] == 3 * M and out.scores.shape == (2, 3 * M)
    plain = model.draft(model.prefill(*inputs), M, noise=noise)
    torch.testing.assert_close(out.drafts[:, :M], plain)  # round 0 is the plain drafts
    assert torch.equal(out.actions, out.drafts[torch.arange(2), out.scores.argmax(1)])  # best of every draft verified
    again = model.sample_actions(*inputs, noise=noise, generator=torch.Generator().manual_seed(7))
    assert torch.equal(again.actions, out.actions) and torch.equal(again.drafts, out.drafts)
    other = model.sample_actions(*inputs, noise=noise, generator=torch.Generator().manual_seed(8))
    assert not torch.equal(other.drafts[:, M:], out.drafts[:, M:])  # the re-noising comes from the generator


@torch.no_grad()
def test_each_round_refines_the_best_drafts_not_others():
    """The new drafts of round 1 descend from the `verify_keep` best of round 0: with little re-noising each one
    is nearest to one of them. Mutation: refining the *worst* drafts instead must fail this check.

    Injected once in `refine_rounds` (ascending sort: the worst kept): this test fails (parents [0, 2], [1, 2]
    where the best are [3, 1], [0, 3]).
    """
    policy, batch = _policy(verify_rounds=1, verify_keep=2, renoise_time=0.25, num_steps=4)
    model = policy.model
    M = policy.config.num_drafts
    prefix = model.prefill(*policy.prepare_inputs(batch))
    drafts = model.draft(prefix, M, noise=torch.randn(2, M, 8, ACTION_DIM, generator=torch.Generator().manual_seed(1)))
    scores, head = model.score_drafts(prefix, drafts)

    def parents_of_new(scores_used):
        pool, _, _ = model.refine_rounds(prefix, drafts, scores_used, head, generator=torch.Generator().manual_seed(2))
        dist = torch.cdist(pool[:, M:].flatten(2), drafts.flatten(2))  # (B, M new, M old)
        return dist.argmin(-1)  # (B, M)

    best = scores.argsort(1, descending=True)[:, :2]
    nearest = parents_of_new(scores)
    assert all(set(nearest[b].tolist()) == set(best[b].tolist()) for b in range(2)), (nearest.tolist(), best.tolist())
    worst_first = parents_of_new(-scores)  # mutation: the same call ranking by the inverted score
    assert not all(set(worst_first[b].tolist()) <= set(best[b].tolist()) for b in range(2))


@torch.no_grad()
def test_each_rounds_scores_belong_to_its_own_drafts():
    """The pool's scores are the verify pass of the pool's own drafts: re-verifying every returned draft in one
    pass gives the reported scores, up to a tolerance far below their spread (the signal a mix-up would move).

    On the sharpened backbone the verifier tells drafts apart (score spread ~ SCORE_SPREAD_MIN or more), and a
    refined draft scores differently from the parent it was re-noised from.

    Injected once in `refine_rounds` (each round scores its parents, not its refined drafts): this test fails,
    the reported scores differ from `verify()` by 0.042 (tolerance 2e-4 = 1 % of the spread 0.021); passes at 0.
    """
    policy, batch = _policy(verify_rounds=2, verify_keep=2, renoise_time=0.5)
    model = _sharpened(policy.model)
    M = policy.config.num_drafts
    prefix = model.prefill(*policy.prepare_inputs(batch))
    drafts = model.draft(prefix, M, noise=torch.randn(2, M, 8, ACTION_DIM, generator=torch.Generator().manual_seed(1)))
    scores, head = model.score_drafts(prefix, drafts)
    pool, pool_scores, _ = model.refine_rounds(prefix, drafts, scores, head, generator=torch.Generator().manual_seed(2))
    assert pool.shape[1] == 3 * M and torch.equal(pool_scores[:, :M], scores)
    spread = (scores.amax(1) - scores.amin(1)).min()  # the first verification's smallest per-sample score range
    assert spread > SCORE_SPREAD_MIN, f"the verifier barely separates the drafts (spread {spread:.4f})"
    rescored = model.verify(prefix, pool)  # (B, 3M): every draft of every round, in one pass
    err = (rescored - pool_scores).abs().max()
    assert err <= SCORE_REL_TOL * spread, f"reported scores differ from verify() by {err:.2e} (spread {spread:.3f})"


def test_round_settings_are_validated_with_the_field_name():
    for bad, field in ((dict(verify_rounds=-1), "verify_rounds"), (dict(verify_keep=0), "verify_keep"),
                       (dict(verify_keep=99), "verify_keep"), (dict(renoise_time=0.0), "renoise_time"),
                       (dict(renoise_time=1.5), "renoise_time"),
                       (dict(verify_rounds=1, selection="draft_mean"), "verify_rounds"),
                       (dict(verify_lm=False), "verify_lm"), (dict(verify_head_only=True), "verify_head_only"),
                       (dict(verify_head="mlp"), "verify_head"),
                       (dict(verify_head="value", verify_head_train_drafts=1), "verify_head_train_drafts")):
        with pytest.raises(ValueError, match=field):
            tiny_config(**bad)


# ---- learned verification head -----------------------------------------------------------------------------


@torch.no_grad()
def test_head_weight_zero_is_the_papers_score_and_the_mix_is_lm_plus_w_head():
    policy, batch = _policy(verify_head="value", verify_head_weight=0.0)
    model = policy.model
    _randomize_head_out(model.verify_head)  # the network's part counts: a wrong context would change the score
    M = policy.config.num_drafts
    prefix = model.prefill(*policy.prepare_inputs(batch))
    drafts = model.draft(prefix, M, noise=torch.randn(2, M, 8, ACTION_DIM, generator=torch.Generator().manual_seed(3)))
    lm = model.verify(prefix, drafts)
    head = -model.verify_head(drafts, prefix.head_context)
    assert head.std() > 1e-3  # the head does score the drafts differently
    scores, got_head = model.score_drafts(prefix, drafts)
    assert torch.equal(scores, lm) and torch.equal(got_head, head)
    model.config.verify_head_weight = 2.5
    torch.testing.assert_close(model.score_drafts(prefix, drafts)[0], lm + 2.5 * head)


@torch.no_grad()
def test_head_only_ranks_by_the_head_and_runs_no_verify_pass(monkeypatch):
    policy, batch = _policy(verify_head="value", verify_lm=False)
    model = policy.model
    _randomize_head_out(model.verify_head)
    passes = _count_calls(monkeypatch, model, "verify")
    out = model.sample_actions(*policy.prepare_inputs(batch), generator=torch.Generator().manual_seed(0))
    assert passes == [] and out.verify_passes == 0
    assert torch.equal(out.scores, out.head_scores)
    assert torch.equal(out.chosen, out.head_scores.argmax(1))


@torch.no_grad()
def test_an_untrained_head_ranks_like_consensus_and_depends_on_the_observation_once_trained():
    """At init the head is the consensus prior; with its last layer random it reads the prompt (swapped prompts).

    Injected once in `DraftValueHead.encode_context` (the head reads 0 * f_c): this test fails, the swapped prompt
    moves the prediction by 2.6e-6 (needs > 1e-3).
    """
    from lerobot_policy_advla.verifier import consensus_scores

    policy, batch = _policy(verify_head="value")
    model = policy.model
    prefix = model.prefill(*policy.prepare_inputs(batch))
    drafts = model.draft(prefix, 4, noise=torch.randn(2, 4, 8, ACTION_DIM, generator=torch.Generator().manual_seed(3)))
    head = -model.verify_head(drafts, prefix.head_context)
    assert torch.equal(head.argsort(1), consensus_scores(drafts).argsort(1))  # the prior alone at init
    torch.nn.init.normal_(model.verify_head.out[-1].weight, std=1.0)  # as if trained: the network's part counts
    flipped = {**batch, OBS_LANGUAGE_TOKENS: batch[OBS_LANGUAGE_TOKENS].flip(0),
               OBS_LANGUAGE_ATTENTION_MASK: batch[OBS_LANGUAGE_ATTENTION_MASK].flip(0)}  # the prompts swapped
    other = model.prefill(*policy.prepare_inputs(flipped))
    a = model.verify_head(drafts, prefix.head_context)
    b = model.verify_head(drafts, other.head_context)  # the same drafts under the other sample's prompt
    assert (a - b).abs().max() > 1e-3


def test_draft_errors_and_relative_error_loss():
    target = torch.zeros(1, 4, 2)
    drafts = torch.stack([torch.ones(4, 2), 2 * torch.ones(4, 2), 3 * torch.ones(4, 2)])[None]  # (1, 3, 4, 2)
    is_pad = torch.tensor([[False, False, True, True]])
    drafts[0, 0, 2:] = 100.0  # padded steps never count
    torch.testing.assert_close(draft_errors(drafts, target, is_pad), torch.tensor([[1.0, 4.0, 9.0]]))
    err = torch.tensor([[1.0, 4.0, 9.0]])
    exact = torch.log(err + 1e-4)
    assert relative_error_loss(exact + 5.0, err) < 1e-10  # a per-frame offset is free: only differences count
    assert relative_error_loss(exact.flip(1), err) > 0.5  # the reversed order is not
    with pytest.raises(ValueError, match="M >= 2"):
        relative_error_loss(torch.zeros(2, 1), torch.zeros(2, 1))


def test_head_learns_to_rank_drafts_and_never_touches_the_other_weights():
    """verify_head_only: a short fit on one batch makes the head order the expert's own drafts like their true
    errors (pair accuracy from ~0.5 to > 0.8), and no parameter outside the head changes."""
    policy, batch = _policy(verify_head="value", verify_head_only=True, verify_head_train_drafts=6)
    policy.train()
    before = {k: v.clone() for k, v in policy.state_dict().items() if not k.startswith("model.verify_head.")}
    params = policy.get_optim_params()
    assert params and all(p is q for p, q in zip(params, policy.model.verify_head.parameters(), strict=True))
    opt = torch.optim.Adam(params, lr=3e-3)
    first = None
    for _ in range(60):
        torch.manual_seed(0)  # the same drafts every step: the head must fit them
        loss, logs = policy.forward(batch)
        first = first or logs
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert logs["loss_head"] < 0.3 * first["loss_head"] and logs["head_pair_acc"] > 0.8, (first, logs)
    assert loss.item() == pytest.approx(logs["loss_head"])  # verify_head_only: the loss is L_head alone
    after = policy.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())


def test_joint_training_adds_l_head_without_changing_the_other_gradients():
    """The head trains on detached inputs: every VLM and expert gradient is the same with or without it.

    The head's last layer is randomized first: at init it is zero, so no gradient reaches f_c through the head
    whether or not its input is detached, and the check would be blind to a missing `.detach()`.

    Injected once in `DraftValueHead.encode_context` (no `.detach()`): this test fails, 41 of the 94 VLM and
    expert gradients change (with the layer still zero, none did and the test passed).
    """
    cfg = dict(chunk_size=8)
    grads = {}
    for head in ("none", "value"):
        policy, batch = _policy(verify_head=head, **cfg)
        if head == "value":
            _randomize_head_out(policy.model.verify_head)
        policy.train()
        noise = torch.randn(2, 8, ACTION_DIM, generator=torch.Generator().manual_seed(5))
        time = torch.tensor([0.3, 0.8])
        loss, logs = policy.forward(batch, noise=noise, time=time)
        loss.backward()
        grads[head] = {k: p.grad.clone() for k, p in policy.named_parameters() if p.grad is not None}
        if head == "value":
            assert loss.item() == pytest.approx(logs["loss_ar"] + logs["loss_fm"] + logs["loss_head"], rel=1e-5)
            assert all(k in grads[head] for k, _ in policy.model.verify_head.named_parameters(prefix="model.verify_head"))
            # the path is live: L_head's gradient reaches the head's context projection (what reads f_c)
            assert grads[head]["model.verify_head.ctx_proj.0.weight"].abs().max() > 1e-6
    shared = [k for k in grads["none"]]
    changed = [k for k in shared if not torch.allclose(grads["none"][k], grads["value"][k], rtol=1e-4, atol=1e-7)]
    assert shared and not changed, f"{len(changed)} of {len(shared)} gradients changed with the head: {changed[:4]}"


def test_absurd_normalized_actions_are_refused_with_the_cause():
    policy, batch = _policy()
    batch = dict(batch)
    batch["action"] = batch["action"].clone()
    batch["action"][..., 3] = 7.7e7  # what q01 == q99 on a gripper dimension produces
    with pytest.raises(ValueError, match=r"q01 == q99.*\n?.*|q01"):
        policy.forward(batch)


# ---- checkpoints ---------------------------------------------------------------------------------------------


def test_head_checkpoint_round_trip_and_loading_across_head_settings(tmp_path, caplog):
    """Save/load with a head, without one, across `verify_head` settings; any other missing key still raises.

    Injected once in `ADVLAPolicy._load_as_safetensor` (every missing key forgiven, not only the head's): this
    test fails (the checkpoint without `out_proj` loads: DID NOT RAISE).
    """
    policy, batch = _policy(verify_head="value", verify_head_weight=0.5, verify_rounds=1)
    policy.save_pretrained(tmp_path / "head")
    loaded = ADVLAPolicy.from_pretrained(tmp_path / "head")
    assert loaded.config.verify_head == "value" and loaded.config.verify_head_weight == 0.5
    assert loaded.config.verify_rounds == 1
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    # a checkpoint without a head, run with one: a fresh head, said in one warning line
    plain, _ = _policy()
    plain.save_pretrained(tmp_path / "plain")
    cfg = tiny_config(verify_head="value")
    with caplog.at_level("WARNING"):
        fresh = ADVLAPolicy.from_pretrained(tmp_path / "plain", config=cfg)
    assert fresh.model.verify_head is not None and "no verification head" in caplog.text
    assert torch.equal(fresh.model.expert.out_proj.weight, plain.model.expert.out_proj.weight)
    # a head checkpoint run without it: the head is dropped
    nohead = ADVLAPolicy.from_pretrained(tmp_path / "head", config=tiny_config(verify_head="none"))
    assert nohead.model.verify_head is None
    # any other missing key still fails loudly (mutation: drop one expert tensor from the file)
    shutil.copytree(tmp_path / "plain", tmp_path / "broken")
    weights = load_file(tmp_path / "broken" / "model.safetensors")
    weights.pop("model.expert.out_proj.weight")
    save_file(weights, tmp_path / "broken" / "model.safetensors")
    with pytest.raises(RuntimeError, match="out_proj"):
        ADVLAPolicy.from_pretrained(tmp_path / "broken")


@pytest.mark.slow  # heavy tier (22 s): the head's training/loading are tested in-process above
def test_lerobot_train_adds_and_trains_a_head_on_a_checkpoint(tmp_path, tiny_checkpoint):
    """`lerobot-train --policy.path=<ckpt> --policy.verify_head=value --policy.verify_head_only=true`: the real CLI
    logs L_head, and the saved policy has the source's weights bit-exact plus a trained head."""
    from helpers import TINY_TRAIN_EPISODES, cli

    src = tiny_checkpoint["ckpt"]
    out = tmp_path / "out"
    proc = run_cli([cli("lerobot-train"), f"--policy.path={src}", "--policy.verify_head=value",
                    "--policy.verify_head_only=true", "--policy.verify_head_train_drafts=3", "--policy.device=cpu",
                    "--dataset.repo_id=local/advla_tiny", f"--dataset.root={tiny_checkpoint['dataset']}",
                    f"--dataset.episodes={json.dumps(TINY_TRAIN_EPISODES)}", "--steps=6", "--batch_size=4",
                    "--num_workers=0", "--save_freq=6", "--log_freq=3", f"--output_dir={out}",
                    "--trackio.enable=false", "--seed=1000"], cwd=tmp_path)
    assert "loss_head:" in proc.stdout + proc.stderr and "head_pair_acc:" in proc.stdout + proc.stderr
    saved = load_file(out / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    source = load_file(src / "model.safetensors")
    assert set(saved) - set(source) and all(k.startswith("model.verify_head.") for k in set(saved) - set(source))
    assert all(torch.equal(saved[k], v) for k, v in source.items())


def test_hub_card_lists_the_head_and_its_loss(monkeypatch):
    from huggingface_hub import ModelCard

    from lerobot_policy_advla.hub import generate_model_card

    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)  # the network: a Hub POST
    text = str(generate_model_card(tiny_config(verify_head="value", verify_head_loss_weight=0.5, verify_rounds=2)))
    assert "| `verify_head` | `value` |" in text and "| `verify_rounds` | `2` |" in text
    assert "+ 0.5 * L_head" in text
    plain = str(generate_model_card(tiny_config()))
    assert "L_head" not in plain and "| `verify_head` | `none` |" in plain
