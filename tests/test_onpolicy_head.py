"""experiments/onpolicy_head.py's bookkeeping: sim rows from several files paired by (task, seed), and the head's
training mixture drawn at its shares (synthetic data, no model, no simulator)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import onpolicy_head as oh  # noqa: E402

pytestmark = pytest.mark.slow  # a study, not the product: the heavy tier (`pytest -m slow`)


def _sim(seeds: list[int], succ: dict[str, list[bool]], tasks=("t1", "t2")) -> dict:
    return {"per_task": {t: {n: {"successes": list(v), "seeds": list(seeds)} for n, v in succ.items()} for t in tasks}}


def test_sim_files_pair_by_task_and_seed_not_by_position_and_refuse_an_episode_counted_twice():
    """The head's sim listed its seeds in another order than the stored rows and solved exactly the episodes the
    stored `diffusion` solved: paired by seed every difference is 0 (CI [0, 0]); paired by list position
    (the bug) the differences would be -1, 0, +1 per task and the interval would not be a point."""
    stored = _sim([0, 1, 2], {"adv": [True, True, False], "diffusion": [True, False, False]})
    head = _sim([2, 1, 0], {"head dagger": [False, False, True]})
    table = oh.by_seed([stored, head])
    assert table["head dagger"]["t1"] == {0: True, 1: False, 2: False}
    rows, diffs = oh.paired_rows(table, ["adv", "diffusion", "head dagger"])
    assert rows["head dagger"]["successes"] == 2 and rows["head dagger"]["episodes"] == 6
    d = diffs["head dagger - diffusion"]
    assert d["n"] == 6 and d["points"] == 0 and d["ci95_points"] == [0, 0]
    positional = np.subtract([False, False, True] * 2, [True, False, False] * 2, dtype=float)
    assert np.ptp(positional) == 2  # what zipping the lists would pair
    with pytest.raises(ValueError, match="in two sim files"):
        oh.by_seed([stored, _sim([2, 3], {"adv": [True, True]})])


def test_paired_rows_use_only_the_episodes_every_variant_ran():
    table = oh.by_seed([_sim([0, 1, 2, 3], {"adv": [True] * 4, "diffusion": [False] * 4}),
                        _sim([0, 1], {"head demos": [True, False]})])
    rows, diffs = oh.paired_rows(table, ["adv", "diffusion", "head demos"])
    assert {r["episodes"] for r in rows.values()} == {4}  # 2 seeds x 2 tasks, not the adv rows' 8
    assert diffs["head demos - diffusion"]["points"] == pytest.approx(50.0)


def test_mixture_loader_draws_each_part_at_its_share_whatever_its_size():
    """10 on-policy states beside 990 demonstration frames at share 0.5: about half of every epoch comes from
    the small part (uniform sampling over the concatenation would give 1%)."""
    small = torch.utils.data.TensorDataset(torch.ones(10))
    large = torch.utils.data.TensorDataset(torch.zeros(990))
    loader = oh.mixture_loader([large, small], [0.5, 0.5], batch_size=50, num_samples=4000, seed=0)
    drawn = torch.cat([b[0] for b in loader])
    assert drawn.numel() == 4000
    assert abs(float(drawn.mean()) - 0.5) < 0.05
    loader = oh.mixture_loader([large, small], [0.9, 0.1], batch_size=50, num_samples=4000, seed=0)
    assert abs(float(torch.cat([b[0] for b in loader]).mean()) - 0.1) < 0.03


def test_onpolicy_states_come_in_the_recorded_datasets_keys_and_units(tmp_path):
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "s.npz", image=rng.integers(0, 256, (3, 3, 8, 8), dtype=np.uint8),
             state=rng.normal(size=(3, 4)).astype(np.float32), label=rng.normal(size=(3, 5, 4)).astype(np.float32),
             task=np.array(["open the faucet", "press", "b"]))
    ds = oh.OnPolicyStates(tmp_path / "s.npz")
    item = ds[1]
    assert set(item) == set(oh.Keys.KEYS)
    img = item["observation.image"]
    assert img.shape == (3, 8, 8) and img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1
    assert torch.equal(img * 255, torch.from_numpy(np.load(tmp_path / "s.npz")["image"][1]).float())
    assert item["action"].shape == (5, 4) and not item["action_is_pad"].any() and item["task"] == "press"
