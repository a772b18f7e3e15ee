"""Does verification beat the cheap ensemble? The M drafts' mean as one more candidate for the verifier.

On the verification sweep's held-out frames the mean of the M drafts (`selection=draft_mean`, no verify pass)
beats the paper's argmin-perplexity draft at every budget, by more than verification beats a random draft.
That is what a scripted, deterministic demonstrator predicts: its chunk given the observation has (nearly) no
spread, so the drafts' spread is the drafter's error and averaging removes it; picking one draft cannot.
Verification earns its cost only if it adds something on top of the mean. This script measures exactly that, on
the *same* drafts the sweep stored (experiments/verification_sweep.py `heldout`):

    candidates  = the M stored drafts + their mean (+ the one-Euler-step draft: the expert's own E[a | obs])
    rules       argmin perplexity over the M drafts (the paper; recomputed, checked against the stored scores),
                over drafts + mean, over drafts + mean + one-step
    baselines   draft_mean, the one-step draft (both need no verify pass)

Every rule is paired per frame with `draft_mean` and with the paper's rule; 95% CIs resample whole held-out
episodes (`cluster_ci`). The paper's score (mean log-likelihood over the full vocabulary) throughout.

    python experiments/verify_mean.py [--sweep outputs/verification_sweep] [--budgets 300,600,1200,1800,3000]

It writes experiments/results/verify_mean.{json,md} and the VERIFY-MEAN block of docs/findings.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402

RULES = ("paper (argmin over drafts)", "argmin over drafts + mean", "argmin over drafts + mean + one-step",
         "draft_mean (no verify)", "one-step draft (no verify)")


@torch.no_grad()
def measure_budget(sweep: Path, step: int, args) -> dict[str, np.ndarray]:
    """Per frame: the error of every candidate and its verify score, on the drafts stored for `step`."""
    from studylib import chunk_error, load_policy

    stored = dict(np.load(sweep / "heldout" / f"{step:06d}.npz"))
    policy, pre = load_policy(sl.checkpoint_dir(sweep, step), "cpu")
    model, cfg = policy.model, policy.config
    batches = sl.load_heldout_batches(sweep, cfg.chunk_size, args.max_frames, args.batch_size)
    rec: dict[str, list] = {"errors": [], "scores": [], "episode": []}
    start = 0
    for raw, batch, prefix in sl.heldout_prefixes(policy, pre, batches):
        target, is_pad = batch["action"], batch["action_is_pad"]
        B = target.shape[0]
        drafts = torch.from_numpy(stored["drafts"][start:start + B])  # (B, M, H, A) the sweep's own drafts
        if not np.array_equal(stored["episode"][start:start + B], raw["episode_index"].numpy()):
            raise RuntimeError(f"held-out frames differ from the stored ones at budget {step}: rerun its heldout stage")
        start += B
        # one Euler step from pure noise: x_0 = x_1 - v(x_1, 1) ~ E[a | obs] whatever x_1
        one = model.draft(prefix, 1, num_steps=1, noise=torch.randn(B, 1, *drafts.shape[2:],
                                                                     generator=torch.Generator().manual_seed(start)))
        cand = torch.cat([drafts, drafts.mean(1, keepdim=True), one], dim=1)  # (B, M + 2, H, A)
        rec["scores"].append(model.verify(prefix, cand).numpy())
        rec["errors"].append(chunk_error(cand, target, is_pad).numpy())
        rec["episode"].append(raw["episode_index"].numpy())
    out = {k: np.concatenate(v) for k, v in rec.items()}
    M = stored["drafts"].shape[1]
    ref = stored["errors"]  # the sweep's per-draft errors: the same drafts, the same targets
    if not np.allclose(out["errors"][:, :M], ref, rtol=1e-4, atol=1e-7):
        raise RuntimeError(f"recomputed draft errors differ from the stored ones at budget {step}")
    out["num_drafts"] = np.array(M)
    return out


def summarize(a: dict[str, np.ndarray]) -> dict:
    errors, scores, M = a["errors"], a["scores"], int(a["num_drafts"])
    N = errors.shape[0]
    rows = np.arange(N)
    pick = {RULES[0]: scores[:, :M].argmax(1), RULES[1]: scores[:, :M + 1].argmax(1), RULES[2]: scores.argmax(1)}
    chosen = {k: errors[rows, v] for k, v in pick.items()}
    chosen[RULES[3]] = errors[:, M]
    chosen[RULES[4]] = errors[:, M + 1]
    base_mean, base_paper = chosen[RULES[3]], chosen[RULES[0]]
    out = {"frames": N, "episodes": int(np.unique(a["episode"]).size), "num_drafts": M,
           "random_draft_mse": float(errors[:, :M].mean()), "rules": {}}
    for name, err in chosen.items():
        out["rules"][name] = {
            "mse": float(err.mean()),
            "minus_draft_mean": float((err - base_mean).mean()),
            "ci95_minus_draft_mean": sl.cluster_ci(err - base_mean, a["episode"]),
            "minus_paper": float((err - base_paper).mean()),
            "ci95_minus_paper": sl.cluster_ci(err - base_paper, a["episode"]),
            **({"picked_mean": float((pick[name] == M).mean()), "picked_one_step": float((pick[name] == M + 1).mean())}
               if name in pick else {}),
        }
    # does the verifier prefer the mean because it is better, or because it is smoother? The mean's score rank
    out["mean_score_rank"] = float((scores[:, :M] > scores[:, [M]]).sum(1).mean())  # drafts scoring above it
    out["mean_error_rank"] = float((errors[:, :M] < errors[:, [M]]).sum(1).mean())  # drafts closer than it
    return out


def render_markdown(result: dict) -> str:
    lines = ["# Verification against the cheap ensemble: the drafts' mean as a candidate", "",
             f"Command: `{result['command']}`", "", f"Machine: {common.machine_line(result['machine'])}.", "",
             "Held-out frames and drafts of `experiments/verification_sweep.py` (its `heldout` stage, stored per "
             "budget), the paper's score (mean log-likelihood, full vocabulary). MSE in normalized action units; "
             "differences paired per frame, 95% CI over held-out episodes. `one-step draft` = one Euler step from "
             "noise (the expert's estimate of E[a | obs]). `mean rank` = how many of the M drafts score above "
             "their mean / lie closer to the target than it (0 = the mean is the verifier's favourite / the best).",
             ""]
    for step, r in result["budgets"].items():
        lines += [f"## {step} steps ({r['frames']} frames of {r['episodes']} episodes, M = {r['num_drafts']})", "",
                  f"Random draft (= `diffusion`) {r['random_draft_mse']:.4f}; mean rank by score "
                  f"{r['mean_score_rank']:.2f}, by error {r['mean_error_rank']:.2f} of {r['num_drafts']}.", "",
                  common.markdown_table(
                      ["rule", "MSE", "minus draft_mean [95% CI]", "minus paper [95% CI]", "picked mean / one-step"],
                      [[k, f"{v['mse']:.4f}", f"{v['minus_draft_mean']:+.4f} {_ci(v['ci95_minus_draft_mean'])}",
                        f"{v['minus_paper']:+.4f} {_ci(v['ci95_minus_paper'])}",
                        f"{100 * v['picked_mean']:.0f}% / {100 * v['picked_one_step']:.0f}%" if "picked_mean" in v
                        else "-"] for k, v in r["rules"].items()]), ""]
    return "\n".join(lines)


README_BEGIN = "<!-- VERIFY-MEAN:BEGIN (experiments/verify_mean.py) -->"
README_END = "<!-- VERIFY-MEAN:END -->"


def readme_summary(result: dict) -> str:
    """The block in docs/findings.md: every rule minus `draft_mean` per budget (the table a user should read first)."""
    names = {RULES[0]: "paper `adv` (argmin)", RULES[1]: "argmin over drafts + their mean",
             RULES[4]: "one Euler step (`diffusion`, `num_steps=1`)"}
    rows = []
    for step, r in sorted(result["budgets"].items(), key=lambda kv: int(kv[0])):
        rr = r["rules"]
        rows.append([step, f"{rr[RULES[3]]['mse']:.3f}", f"{r['random_draft_mse'] - rr[RULES[3]]['mse']:+.3f}",
                     *(f"{rr[k]['minus_draft_mean']:+.4f} {_ci(rr[k]['ci95_minus_draft_mean'])}" for k in names),
                     f"{100 * rr[RULES[1]]['picked_mean']:.0f}%"])
    machine = common.machine_line(result["machine"])
    return "\n".join([
        "", "Every rule minus `draft_mean` (the mean of the same M = 8 drafts, no verify pass), held-out MSE in "
        "normalized units, paired per frame, 95% CI over the 8 held-out episodes (> 0: worse than the mean; "
        "[full report](../experiments/results/verify_mean.md); machine: " + machine + "):", "",
        common.markdown_table(["steps", "draft_mean MSE", "random draft - mean", *names.values(),
                               "verifier picked the mean"], rows), ""])


def update_readme(readme: Path, summary: str) -> None:
    sl.write_block(readme, README_BEGIN, README_END, summary)


def _ci(ci) -> str:
    return f"[{ci[0]:+.4f}, {ci[1]:+.4f}]"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", type=Path, default=Path("outputs/verification_sweep"))
    p.add_argument("--budgets", type=lambda s: [int(x) for x in s.split(",")], default=list(sl.DEFAULT_BUDGETS))
    p.add_argument("--max-frames", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--results", type=Path, default=sl.RESULTS_DIR / "verify_mean")
    p.add_argument("--readme", type=lambda v: Path(v) if v else None,
                   default=sl.FINDINGS,
                   help="rewrite its VERIFY-MEAN block ('' to skip)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    info = common.machine_info("cpu")
    budgets = {}
    for step in args.budgets:
        t0 = time.perf_counter()
        budgets[step] = summarize(measure_budget(args.sweep, step, args))
        print(f"{step}: " + ", ".join(f"{k} {v['mse']:.4f}" for k, v in budgets[step]["rules"].items())
              + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    result = {"benchmark": "verify_mean", "budgets": budgets, "machine": common.finish_machine_info(info),
              "command": " ".join(["python", *sys.argv])}
    common.write_outputs(args.results, result, render_markdown(result))
    if args.readme:
        update_readme(args.readme, readme_summary(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
