"""The inference pipeline and the training losses reproduce their golden outputs bit for bit.

`tests/fixtures/golden/golden.pt` was written by `tests/fixtures/make_golden.py` (its docstring lists the cases)
before the pipeline was split into drafting, scoring and selection modules; every refactor since must leave each
stored tensor exactly equal (NaN == NaN, dtypes equal), every diagnostics line identical, every refused
configuration still refused, and the state-dict keys and shapes unchanged (checkpoints saved before load as they
did). When a change is *meant* to alter an output, regenerate the file and say in the commit which cases moved
and why.

Mutations run when this test was written (each in the package's code, in a separate worktree, then reverted;
185 cases, of which 58 are refused configurations):
- `refine_rounds` scoring the parent drafts instead of the refined ones: 38 cases fail (every `rounds1` grid
  case, `adv-head-rounds1`, `adv-argmin-rounds2-keep1`);
- the verify pass's positions shifted by one (`continue_positions(next_position + 1, ...)`): 95 fail (every
  case with a verify pass, the `select-*` sequences included);
- `coherence_distances` reading the drafts one step late (`drafts[:, :, 1:T + 1]`): 8 fail (every coherent case
  with a tail or an RTC leftover, and both coherent `select_action` sequences);
- adaptive M's agreement test `<=` turned into `<`: no case moves (each threshold lies between two samples'
  values, never on one), so this test does not guard the boundary; `test_adaptive_cases_are_mixed` checks the
  precondition that makes the adaptive cases exercise both branches (agreed and not) in one batch.
"""

from __future__ import annotations

import pytest
import torch
from fixtures.make_golden import OUT, refused, run_inference, run_select_action, run_training, state_dict_record

RECORDS = torch.load(OUT, weights_only=False) if OUT.exists() else {}
RUNNERS = {"inference": run_inference, "select_action": run_select_action, "training": run_training,
           "state_dict": state_dict_record}


def assert_same(got, want, where: str) -> None:
    """Exact equality of nested records: tensors bit for bit (NaN == NaN), everything else with ==."""
    if isinstance(want, torch.Tensor):
        assert isinstance(got, torch.Tensor), f"{where}: expected a tensor, got {type(got).__name__}"
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True, msg=lambda m: f"{where}: {m}")
    elif isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), (
            f"{where}: keys differ: missing {sorted(set(want) - set(got or {}))}, "
            f"unexpected {sorted(set(got or {}) - set(want))}")
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, (list, tuple)) and want and isinstance(want[0], (torch.Tensor, dict, list, tuple)):
        assert len(got) == len(want), f"{where}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{where}[{i}]")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def test_golden_file_is_there():
    assert RECORDS, f"{OUT} is missing: run `python tests/fixtures/make_golden.py` (see its docstring)"
    assert sum("result" in r for r in RECORDS.values()) >= 120


@pytest.mark.parametrize("name", sorted(RECORDS))
def test_golden_case(name):
    rec = RECORDS[name]
    if "refused" in rec:
        assert refused(rec["overrides"]) is not None, f"{name}: the config now accepts {rec['overrides']}"
        return
    got = RUNNERS[rec["kind"]](rec["overrides"], **rec["kwargs"])
    assert_same(got, rec["result"], name)


def test_adaptive_cases_are_mixed():
    """Every adaptive grid case with a verified batch has samples that agreed and samples that did not."""
    mixed = [n for n, r in RECORDS.items() if "result" in r and r["kind"] == "inference"
             and "adaptive2" in n and r["result"]["output"]["agreed"] is not None]
    assert len(mixed) >= 20
    for n in mixed:
        agreed = RECORDS[n]["result"]["output"]["agreed"]
        assert bool(agreed.any()) and not bool(agreed.all()), f"{n}: agreed={agreed.tolist()} is not mixed"
