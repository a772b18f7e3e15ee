"""The inference pipeline and the training losses reproduce their golden outputs, on any CPU.

`tests/fixtures/golden/golden.pt` was written by `tests/fixtures/make_golden.py` (its docstring lists the cases).
Every refactor must leave each stored output within the tolerances of `tests/tolerance.py`: continuous tensors
within 1e-5 of their per-sample signal (a kernel difference between AVX-512, AVX2 and `ATEN_CPU_CAPABILITY=default`
moves them by <= 5.7e-7), every discrete output (chosen draft, adaptive agreement, AR texts, validity, refusals,
state-dict keys and shapes) exactly, every diagnostics line with its strings and integers exact and its floats
within 1e-4; every refused configuration still refused. A discrete decision that differs where its stored margin
was a near-tie (below 1e-4 of its signal) skips the case, saying so; none of the stored cases is one
(`test_no_stored_decision_is_a_near_tie`). `ADVLA_BITWISE=1` compares bit for bit instead (the refactor guard on the
machine that wrote the file). When a change is *meant* to alter an output, regenerate the file
(`--only REGEX` for the cases it moves) and say in the commit which cases moved and why.

Mutations, each injected into the package's code in a separate worktree and reverted (185 cases, of which 58 are
refused configurations), with the tolerances above:
- `refine_rounds` scoring the parent drafts instead of the refined ones: 38 cases fail (every `rounds1` grid
  case, `adv-head-rounds1`, `adv-argmin-rounds2-keep1`), as under the bit-for-bit comparison;
- the verify pass's positions shifted by one (`continue_positions(next_position + 1, ...)`): 95 fail (every
  case with a verify pass, the `select-*` sequences included), as before;
- `coherence_distances` reading the drafts one step late (`drafts[:, :, 1:T + 1]`): 8 fail (every coherent case
  with a tail or an RTC leftover, and both coherent `select_action` sequences), as before;
- adaptive M's agreement test `<=` turned into `<`: no case moves (each threshold lies between two samples'
  values, never on one: a threshold on a value would be a near-tie on another CPU), as before; the boundary is
  pinned in exact arithmetic by `tests/test_selection.py::test_adaptive_agreement_includes_its_threshold`.
  `test_adaptive_cases_are_mixed` checks the precondition that makes the adaptive cases exercise both branches
  (agreed and not) in one batch.

The stored file was rewritten on an AVX2 CPU; the records it replaced, written on an AVX-512 CPU, passed these
comparisons natively (AVX2) and under `ATEN_CPU_CAPABILITY=default` before they were replaced (187 passed each).
"""

from __future__ import annotations

import pytest
import torch
from fixtures.make_golden import OUT, refused, run_inference, run_select_action, run_training, state_dict_record
from tolerance import (
    BITWISE, RTOL, TIE_RTOL, assert_close_to_signal, assert_decision, assert_json_close, sample_scale, skip_near_tie,
)

RECORDS = torch.load(OUT, weights_only=False) if OUT.exists() else {}
ZERO_GRAD = 1e-6  # a gradient norm below this fraction of the case's largest is rounding noise (see assert_training)
RUNNERS = {"inference": run_inference, "select_action": run_select_action, "training": run_training,
           "state_dict": state_dict_record}


def assert_same(got, want, where: str) -> None:
    """Nested records: tensors within `RTOL` of their per-sample signal (integer and bool tensors exactly),
    diagnostics JSON by `assert_json_close`, everything else with ==."""
    if isinstance(want, torch.Tensor):
        assert_close_to_signal(got, want, where)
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
    elif isinstance(want, str) and want.startswith("{"):
        assert_json_close(got, want, where)
    elif isinstance(want, list) and want and isinstance(want[0], str) and want[0].startswith("{"):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: {len(got)} diagnostics != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_json_close(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert isinstance(got, float) and abs(got - want) <= RTOL * abs(want), f"{where}: {got!r} != {want!r}"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def ranking_signal(output: dict) -> torch.Tensor | None:
    """(B,) the size of what a sample's margin separates: its largest |score| (verify, head, confidence)."""
    parts = [output[k] for k in ("scores", "head_scores", "confidence") if output.get(k) is not None]
    return torch.stack([sample_scale(p).flatten() for p in parts]).amax(0) if parts else None


def assert_inference(got: dict, want: dict, ties: dict, where: str) -> None:
    """An inference record: its decisions first (a near-tie raises NearTie), then every field."""
    out, ref = got["output"], want["output"]
    signal = ranking_signal(ref)
    if ref.get("chosen") is not None and ref.get("margin") is not None and signal is not None:
        assert_decision(out["chosen"], ref["chosen"], f"{where}.output.chosen", ref["margin"] / signal, 1.0)
    if ref.get("agreed") is not None and "agreed" in ties:
        assert_decision(out["agreed"], ref["agreed"], f"{where}.output.agreed", ties["agreed"], 1.0)
    if ref.get("texts") is not None and "texts" in ties and out.get("texts") != ref["texts"]:
        assert_decision(torch.tensor([1]), torch.tensor([0]), f"{where}.output.texts {out.get('texts')!r} vs "
                        f"{ref['texts']!r}", torch.tensor([ties["texts"]]), 1.0)
    margin_scale = signal[:, None] if signal is not None and ref.get("margin") is not None else None
    for key in ref:
        if key == "margin" and margin_scale is not None:  # a difference of scores: relative to the scores
            assert_close_to_signal(out[key], ref[key], f"{where}.output.margin", scale=margin_scale.flatten())
        else:
            assert_same(out[key], ref[key], f"{where}.output.{key}")
    assert out.keys() == ref.keys(), f"{where}.output: fields {sorted(out)} != {sorted(ref)}"
    assert_same(got["chunk"], want["chunk"], f"{where}.chunk")
    assert_json_close(got["diagnostics"], want["diagnostics"], f"{where}.diagnostics")


def assert_training(got: dict, want: dict, where: str) -> None:
    """Loss and logs within RTOL of their value; each parameter's gradient record (make_golden.grad_record: norm,
    max |element|, four fixed elements) with the norm relative to itself and the rest relative to the max.

    A gradient that is zero in exact arithmetic (the vision tower's key bias: softmax ignores a shift shared by
    every key; the value head's output bias under a ranking loss) is stored as rounding noise, ~1e-8, which any
    kernel moves by its whole size: below `ZERO_GRAD` of the case's largest gradient norm, it must stay there.
    """
    assert got.keys() == want.keys() and got["grads"].keys() == want["grads"].keys(), (
        f"{where}: parameters with a gradient differ: {sorted(set(got['grads']) ^ set(want['grads']))[:6]}")
    assert_same(got["loss"], want["loss"], f"{where}.loss")
    assert_same(got["logs"], want["logs"], f"{where}.logs")
    largest = max(r[0].item() for r in want["grads"].values())
    for name, ref in want["grads"].items():
        g = got["grads"][name]
        if not BITWISE and ref[0].item() <= ZERO_GRAD * largest:
            assert g[0].item() <= ZERO_GRAD * largest, (
                f"{where}.grads[{name}]: zero in exact arithmetic (stored norm {ref[0].item():.3g}, the largest "
                f"{largest:.3g}), now {g[0].item():.3g}")
            continue
        assert_close_to_signal(g[:1], ref[:1], f"{where}.grads[{name}].norm")
        assert_close_to_signal(g[1:], ref[1:], f"{where}.grads[{name}] (max, elements)", scale=ref[1].abs())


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
    got.pop("ar_gap", None)  # what make_golden stores under "ties"; not an output
    if rec["kind"] == "inference":
        assert set(got) == set(rec["result"]), f"{name}: {sorted(got)} != {sorted(rec['result'])}"
        skip_near_tie(lambda: assert_inference(got, rec["result"], rec.get("ties", {}), name))
    elif rec["kind"] == "training":
        assert_training(got, rec["result"], name)
    else:
        assert_same(got, rec["result"], name)


def test_adaptive_cases_are_mixed():
    """Every adaptive grid case with a verified batch has samples that agreed and samples that did not."""
    mixed = [n for n, r in RECORDS.items() if "result" in r and r["kind"] == "inference"
             and "adaptive2" in n and r["result"]["output"]["agreed"] is not None]
    assert len(mixed) >= 20
    for n in mixed:
        agreed = RECORDS[n]["result"]["output"]["agreed"]
        assert bool(agreed.any()) and not bool(agreed.all()), f"{n}: agreed={agreed.tolist()} is not mixed"


def test_no_stored_decision_is_a_near_tie():
    """The near-tie skip is for other CPUs' rounding, not a hiding place: no stored decision is within TIE_RTOL
    of flipping (chosen-draft margins, adaptive agreement distances, AR logit gaps), except where the tied
    candidates are the same draft (greedy masked drafting: every draft equal, margin 0; any pick is the same
    chunk, which is compared)."""
    near = []
    for name, rec in RECORDS.items():
        if rec.get("kind") != "inference" or "result" not in rec:
            continue
        out, ties = rec["result"]["output"], rec.get("ties", {})
        signal = ranking_signal(out)
        if out.get("margin") is not None and signal is not None:
            rel = out["margin"].double().abs() / signal.double()
            drafts = out["drafts"]
            identical = torch.stack([(drafts[b] == drafts[b, :1]).all() for b in range(drafts.shape[0])])
            if bool((rel[~identical] <= TIE_RTOL).any()):
                near.append(f"{name}.chosen {rel.tolist()}")
        if "agreed" in ties and bool((ties["agreed"] <= TIE_RTOL).any()):
            near.append(f"{name}.agreed {ties['agreed'].tolist()}")
        if "texts" in ties and ties["texts"] <= TIE_RTOL:
            near.append(f"{name}.texts {ties['texts']}")
    assert not near, f"stored near-ties (regenerate with other noise or weights): {near}"


def test_decisions_carry_their_tie_margins():
    """Every adaptive grid case with a used threshold and every AR case stores how far its decision was from a tie."""
    adaptive = [n for n, r in RECORDS.items() if "result" in r and "adaptive2" in n
                and r["result"]["output"]["agreed"] is not None]
    assert adaptive and all("agreed" in RECORDS[n].get("ties", {}) for n in adaptive)
    ar = [n for n, r in RECORDS.items() if "result" in r and r["overrides"].get("inference_mode") == "ar"]
    assert ar and all("texts" in RECORDS[n].get("ties", {}) for n in ar)
