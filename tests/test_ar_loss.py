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
    assert float(loss) == pytest.approx(float(ref), rel=RTOL)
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
