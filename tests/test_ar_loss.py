"""L_AR (`Losses.ar_loss`): the teacher-forced cross-entropy over the real action-text tokens only.

`ar_loss` sends only the real tokens through the LM head, as contiguous (N, V) rows (the faster layout of the
training step). The bugs these tests are named for: padded positions leaking into the loss or the accuracy
(a gather that keeps every position), rows and targets misaligned (a shift by one), and the value drifting from
the per-position mean the loss always had. The model's head is randomized at a large scale first, so its
distributions are far from uniform and a misalignment moves the value well past the tolerance.

Mutations checked when this file was written (each injected into losses.py once): `real = act_mask.bool()` ->
all True fails 3 of these 4 tests and the 6 training cases of tests/test_golden.py; `targets = act_ids[real]`
-> `act_ids.roll(1, 1)[real]` fails 2 of these 4.
"""

from __future__ import annotations

import pytest
import torch
from helpers import tiny_config

from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from tolerance import RTOL

MOVED = 1e-3  # a relative change this large is a different loss (RTOL itself is 0 under ADVLA_BITWISE=1)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    policy = ADVLAPolicy(tiny_config())
    head = policy.model.backbone.lm_head
    with torch.no_grad():  # far from uniform: every logit of order 3
        head.weight.normal_(0.0, 3.0 / head.weight.shape[1] ** 0.5, generator=torch.Generator().manual_seed(1))
    return policy.model.eval()


def _inputs(model, seed=0):
    """hidden (3, 7, D), ids (3, 7), mask (3, 7) with rows of 7, 5 and 2 real tokens (the rest padding)."""
    g = torch.Generator().manual_seed(seed)
    D = model.backbone.lm_head.weight.shape[1]
    V = model.backbone.lm_head.weight.shape[0]
    hidden = torch.randn(3, 7, D, generator=g)
    ids = torch.randint(0, V, (3, 7), generator=g)
    mask = torch.zeros(3, 7, dtype=torch.long)
    for row, n in enumerate((7, 5, 2)):
        mask[row, :n] = 1
    return hidden, ids, mask


def _reference(model, hidden, ids, mask):
    """The padded per-position mean, written out: log-softmax of every position, the targets' entries, masked."""
    with torch.no_grad():
        logp = torch.log_softmax(model.backbone.lm_head(hidden).double(), dim=-1)  # (B, T, V)
    nll = -logp.gather(-1, ids[..., None])[..., 0]  # (B, T)
    m = mask.double()
    acc = ((logp.argmax(-1) == ids).double() * m).sum() / m.sum()
    return (nll * m).sum() / m.sum(), acc


def test_ar_loss_equals_the_padded_per_position_mean(model):
    hidden, ids, mask = _inputs(model)
    loss, acc = model.ar_loss(hidden, ids, mask)
    ref, ref_acc = _reference(model, hidden, ids, mask)
    assert float(ref) > 1.0  # far from zero: a tolerance relative to it means something
    assert float(loss.detach()) == pytest.approx(float(ref), rel=RTOL)
    assert float(acc) == pytest.approx(float(ref_acc), abs=1e-12)
    shifted, _ = _reference(model, hidden, ids.roll(1, dims=1), mask)  # a misalignment the test must see
    assert abs(float(shifted) - float(ref)) > MOVED * float(ref)


def test_padded_positions_do_not_leak_into_the_loss_or_the_accuracy(model):
    hidden, ids, mask = _inputs(model)
    loss, acc = model.ar_loss(hidden, ids, mask)
    noisy, other = hidden.clone(), ids.clone()
    pad = ~mask.bool()
    noisy[pad] = 50.0 * torch.randn(int(pad.sum()), hidden.shape[-1], generator=torch.Generator().manual_seed(3))
    other[pad] = (ids[pad] + 1) % model.backbone.lm_head.weight.shape[0]
    loss2, acc2 = model.ar_loss(noisy, other, mask)
    assert float(loss2) == float(loss) and float(acc2) == float(acc)
    # ... while a real position does move it (the check is not vacuous)
    real_changed = hidden.clone()
    real_changed[1, 4] += 5.0
    assert float(model.ar_loss(real_changed, ids, mask)[0]) != pytest.approx(float(loss), rel=MOVED)


def test_padding_leak_would_be_seen(model):
    """The leak the padding test guards against moves the value: the padded mean over every position differs."""
    hidden, ids, mask = _inputs(model)
    ref, _ = _reference(model, hidden, ids, mask)
    leaked, _ = _reference(model, hidden, ids, torch.ones_like(mask))
    assert abs(float(leaked) - float(ref)) > MOVED * float(ref)


def test_ar_loss_gradient_reaches_the_head_only_through_real_rows(model):
    hidden, ids, mask = _inputs(model)
    hidden = hidden.clone().requires_grad_(True)
    loss, _ = model.ar_loss(hidden, ids, mask)
    loss.backward()
    pad = ~mask.bool()
    assert float(hidden.grad[pad].abs().max()) == 0.0
    assert float(hidden.grad[~pad].abs().amin(-1).max()) > 0.0


# ---- ar_loss_vocab="grammar": the softmax over the codec grammar's K tokens ----------------------------------


@pytest.fixture(scope="module")
def grammar_model(model):
    """The same weights with `ar_loss_vocab="grammar"` (config fields are read at call time)."""
    import copy

    m = copy.deepcopy(model)
    m.config.ar_loss_vocab, m.config.verify_score = "grammar", "grammar_mean"
    return m


def _grammar_inputs(model, seed=0):
    hidden, _, mask = _inputs(model, seed)
    grammar = model.grammar_token_ids("cpu")
    pick = torch.randint(0, grammar.numel(), mask.shape, generator=torch.Generator().manual_seed(seed + 7))
    return hidden, grammar[pick], mask, pick


def test_grammar_ar_loss_is_the_cross_entropy_over_the_grammar_rows(grammar_model, model):
    hidden, ids, mask, pick = _grammar_inputs(grammar_model)
    grammar = grammar_model.grammar_token_ids("cpu")
    loss, acc = grammar_model.ar_loss(hidden, ids, mask)
    with torch.no_grad():  # written out: the head's K grammar rows, log-softmax over them, the targets' entries
        logp = torch.log_softmax(grammar_model.backbone.lm_head(hidden).double()[..., grammar], dim=-1)  # (B, T, K)
    m = mask.double()
    ref = (-logp.gather(-1, pick[..., None])[..., 0] * m).sum() / m.sum()
    ref_acc = ((logp.argmax(-1) == pick).double() * m).sum() / m.sum()
    assert float(loss) == pytest.approx(float(ref), rel=RTOL) and float(acc) == pytest.approx(float(ref_acc))
    full, _ = model.ar_loss(hidden, ids, mask)  # the full-vocabulary loss of the same tokens is another number
    assert float(full) > float(loss) * (1 + MOVED)


def test_grammar_ar_loss_trains_only_the_grammar_rows_of_the_head(grammar_model):
    hidden, ids, mask, _ = _grammar_inputs(grammar_model)
    head = grammar_model.backbone.lm_head
    head.weight.grad = None
    grammar_model.ar_loss(hidden, ids, mask)[0].backward()
    rows = head.weight.grad.abs().sum(-1) > 0  # (V,)
    expected = torch.zeros_like(rows)
    expected[grammar_model.grammar_token_ids("cpu")] = True
    assert torch.equal(rows, expected)
    head.weight.grad = None


def test_grammar_ar_loss_refuses_a_token_outside_the_grammar(grammar_model):
    hidden, ids, mask, _ = _grammar_inputs(grammar_model)
    outside = next(t for t in range(grammar_model.backbone.lm_head.weight.shape[0])
                   if t not in set(grammar_model.grammar_token_ids("cpu").tolist()))
    ids[0, 0] = outside
    with pytest.raises(ValueError, match="outside the codec grammar"):
        grammar_model.ar_loss(hidden, ids, mask)


def test_grammar_ar_loss_vocab_needs_the_grammar_score():
    with pytest.raises(ValueError, match="verify_score='grammar_mean'"):
        tiny_config(ar_loss_vocab="grammar")
    with pytest.raises(ValueError, match="ar_loss_vocab"):
        tiny_config(ar_loss_vocab="bytes")
    assert tiny_config(ar_loss_vocab="grammar", verify_score="grammar_mean").ar_loss_vocab == "grammar"


def test_policy_forward_uses_the_configured_softmax():
    """policy.forward's L_AR follows the field end to end (same weights and batch, full vs grammar)."""
    from lerobot_policy_advla import make_advla_pre_post_processors

    from helpers import raw_batch

    torch.manual_seed(0)
    cfg = tiny_config()
    policy = ADVLAPolicy(cfg)
    batch = make_advla_pre_post_processors(cfg, dataset_stats=None)[0](raw_batch(2, cfg.chunk_size))
    g = torch.Generator().manual_seed(0)
    noise, t = torch.randn(2, cfg.chunk_size, 4, generator=g), torch.full((2,), 0.5)
    _, full = policy.forward(batch, noise=noise, time=t)
    policy.config.ar_loss_vocab, policy.config.verify_score = "grammar", "grammar_mean"
    _, grammar = policy.forward(batch, noise=noise, time=t)
    assert grammar["loss_ar"] < full["loss_ar"] * (1 - MOVED)  # K << V: a random head's grammar CE is lower
    assert grammar["loss_fm"] == pytest.approx(full["loss_fm"], rel=RTOL)  # the expert's loss does not change


def test_a_config_json_without_the_new_fields_loads_the_old_behaviour(tmp_path):
    import json

    from lerobot.configs.policies import PreTrainedConfig

    tiny_config().save_pretrained(tmp_path)
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    assert saved.pop("ar_loss_vocab") == "full"
    saved.pop("optimizer_fused")
    path.write_text(json.dumps(saved))  # as written before the fields existed
    cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert cfg.ar_loss_vocab == "full" and cfg.optimizer_fused is True


def test_the_optimizer_preset_is_torchs_fused_adamw():
    params = [torch.nn.Parameter(torch.randn(3))]
    opt = tiny_config().get_optimizer_preset().build(params)
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["fused"] is True
    assert tiny_config(optimizer_fused=None).get_optimizer_preset().build(params).defaults["fused"] is None
