"""The demo's report: `report.json` (every number the run produced), `report.md` (for people) and `report.png` (the plot)."""

from __future__ import annotations

import json
from pathlib import Path

import torch


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    modes = list(result["eval"])
    rates = [result["eval"][m]["pc_success"] for m in modes]
    n = result["eval"][modes[0]]["n_episodes"]
    bars = axes[0].bar(modes, rates, color=["tab:blue", "tab:gray"][: len(modes)])
    axes[0].bar_label(bars, fmt="%.0f%%")
    axes[0].set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%)")
    cap = result["plan"].get("eval_episode_length", 500)
    axes[0].set_title(f"lerobot-eval {result['plan']['task']}\n{n} episode(s) per mode (<= {cap} steps), same weights")

    v, s = result["verifier"], result["verifier"]["summary"]
    err = torch.tensor(v["error"])  # (frames, M)
    diff = err[torch.arange(err.shape[0]), torch.tensor(v["chosen"])] - err.mean(1)  # chosen - random, per frame
    d = s["chosen_minus_random"]
    axes[1].hist(diff.numpy(), bins=30, color="tab:blue")
    axes[1].axvline(0, color="black", lw=1)
    axes[1].axvline(d["mean"], color="tab:red", label=f"mean {d['mean']:+.4f}")
    axes[1].axvspan(*d["ci95"], color="tab:red", alpha=0.2, label="95% bootstrap CI")
    axes[1].set_xlabel("MSE chosen - MSE random, per frame (< 0: verification helps)")
    axes[1].set_ylabel("frames")
    axes[1].set_title(f"verifier on {s['frames']} held-out frames (M={s['num_drafts']})")
    axes[1].legend()

    labels = ["chosen", "random", "oracle"]
    values = [s["mse_chosen"], s["mse_random"], s["mse_oracle"]]
    bars = axes[2].bar(labels, values, color=["tab:blue", "tab:orange", "tab:green"])
    axes[2].bar_label(bars, fmt="%.4f")
    axes[2].set_ylabel("MSE to the recorded chunk (normalized)")
    rho = s["spearman_ppl_vs_error"]
    axes[2].set_title(f"draft error by how it was picked\nSpearman perplexity~error {rho['mean']:+.2f} "
                      f"[{rho['ci95'][0]:+.2f}, {rho['ci95'][1]:+.2f}]")

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _every(rows: list, n: int) -> list:
    """About n rows spread over `rows`, always with the last one (and never twice)."""
    picked = rows[:: max(1, len(rows) // n)]
    return picked + rows[-1:] if rows and picked[-1] is not rows[-1] else picked


def _ci_row(x: dict, fmt: str) -> str:
    """'value | [lo, hi]' of a {"mean", "ci95"} statistic: the value beside its own interval."""
    return f"{x['mean']:{fmt}} | [{x['ci95'][0]:{fmt}}, {x['ci95'][1]:{fmt}}]"


def _markdown(result: dict, plot_name: str) -> str:
    plan, ev, s, t = result["plan"], result["eval"], result["verifier"]["summary"], result["timings_s"]
    losses = result["losses"]
    rec = result["recording"]
    lines = [
        f"# ADVLA demo: {plan['task']}",
        "",
        f"![report]({plot_name})",
        "",
        *result.get("summary_lines", []),  # what the run shows and what it cannot (demo/cli.py)
        "## Results",
        "",
        "| inference mode | success | episodes | eval wall (s) |",
        "|---|---|---|---|",
        *[f"| {m} | {e['pc_success']:.0f}% | {e['n_episodes']} | {e['eval_s']:.0f} |" for m, e in ev.items()],
        "",
        *([f"Paired by eval seed: both succeed {p['both']}, only adv {p['only_adv']}, only diffusion "
           f"{p['only_diffusion']}, neither {p['neither']}.", ""] if (p := result.get("paired_success")) else []),
        f"Episodes end at success or after {plan.get('eval_episode_length', 500)} steps "
        "(`--eval.max_episode_steps`; MetaWorld's own limit is 500, so a policy that succeeds later than the cap "
        "counts as a failure here). Seeds start at the eval seed, disjoint from the recorded ones.",
        "",
        f"Verifier on {s['frames']} held-out frames, M={s['num_drafts']} drafts each (MSE in normalized action "
        "units). Random = the expected error of a uniformly random draft: the mean over the frame's M drafts. "
        "Differences are paired per frame, with 95% bootstrap intervals over frames (frames of one episode are "
        "correlated: with few held-out episodes the intervals are optimistic). The chosen draft's perplexity is "
        "the lowest of its M by construction of argmin, so perplexities are not compared.",
        "",
        "| quantity | value | 95% CI |",
        "|---|---|---|",
        f"| MSE chosen / random / oracle (best of M) | {s['mse_chosen']:.4f} / {s['mse_random']:.4f} / "
        f"{s['mse_oracle']:.4f} | |",
        f"| chosen - random (< 0: verification helps) | {_ci_row(s['chosen_minus_random'], '+.4f')} |",
        *([f"| **adv - diffusion** (chosen - one draft's expected error; 95% CI over "
           f"{s['adv_minus_diffusion']['episodes']} held-out episodes, whole episodes resampled) | "
           f"{_ci_row(s['adv_minus_diffusion'], '+.4f')} |"] if "adv_minus_diffusion" in s else []),
        f"| oracle gap: chosen - oracle | {_ci_row(s['chosen_minus_oracle'], '+.4f')} |",
        f"| chosen beats random | {100 * s['chosen_beats_random_rate']:.0f}% of frames | |",
        f"| rank correlation perplexity vs error (Spearman, mean over frames) | "
        f"{_ci_row(s['spearman_ppl_vs_error'], '+.3f')} |",
        *([f"| what verification must beat: mean of the drafts - chosen (< 0: the mean is better; MSE "
           f"{s['mse_draft_mean']:.4f}) | {_ci_row(s['draft_mean_minus_chosen'], '+.4f')} |"]
          if "draft_mean_minus_chosen" in s else []),
        *([f"| one Euler step (`diffusion`, `num_steps=1`) - chosen (MSE {s['mse_one_step']:.4f}) | "
           f"{_ci_row(s['one_step_minus_chosen'], '+.4f')} |"] if "one_step_minus_chosen" in s else []),
        *(["", f"_{result['verifier']['note']}_"] if result["verifier"].get("note") else []),
        "",
        "## Training",
        "",
        f"{rec['episodes']} expert episodes ({rec['frames']} frames, seeds {rec['seeds'][:1]}..{rec['seeds'][-1:]}), "
        f"{plan['held_out']} held out; {plan['steps']} steps at batch {plan['batch_size']}.",
        "",
        "| step | loss | L_AR | L_FM | AR token accuracy |",
        "|---|---|---|---|---|",
        *[f"| {r['step']} | {r['loss']:.3f} | {r.get('loss_ar', float('nan')):.3f} | {r.get('loss_fm', float('nan')):.3f} "
          f"| {r.get('ar_token_acc', float('nan')):.3f} |"
          for r in _every(losses, 8)],
        "",
        "## Time",
        "",
        "| stage | seconds |",
        "|---|---|",
        *[f"| {k.removesuffix('_s')}{' (side by side)' if k in result.get('side_by_side', ()) else ''} | {v:.0f} |"
          for k, v in t.items()],
        f"| **total** (wall clock) | **{result['total_s']:.0f}** |",
        *(["", "The two `lerobot-eval` runs and the verifier analysis ran side by side, one thread each: the total "
           "is the wall clock, not the sum of the rows."] if result.get("side_by_side") else []),
        "",
        "## Reproduce each step",
        "",
        *[f"- {name}:\n\n  ```\n  {cmd}\n  ```\n" for name, cmd in result["commands"].items()],
    ]
    return "\n".join(lines) + "\n"


def upgrade_legacy_verifier(v: dict) -> dict:
    """A report.json `verifier` section of the old format (chosen / rejected lists) in the current format.

    The old format kept, per frame, the chosen draft's perplexity and error and those of the M-1 others in draft
    order; the chosen draft's index was not stored. Every statistic reported is invariant to the order of a frame's
    drafts, so the chosen draft is put first (index 0). The old `error_random` (draft 0) is dropped: random is
    the mean over the M drafts.
    """
    from .verifier_analysis import VerifierStats

    M, k = v["num_drafts"], v["num_drafts"] - 1
    rows = range(v["frames"])
    stats = VerifierStats(
        frames=v["frames"], num_drafts=M,
        perplexity=[[v["perplexity_chosen"][i], *v["perplexity_rejected"][i * k : (i + 1) * k]] for i in rows],
        error=[[v["error_chosen"][i], *v["error_rejected"][i * k : (i + 1) * k]] for i in rows],
        chosen=[0] * v["frames"],
    )
    note = ("Converted from the demo run's per-frame lists (chosen / rejected drafts) by "
            "`python -m lerobot_policy_advla.demo.report`; the drafts were not re-run.")
    return {**stats.to_dict(), "note": note}


def write_report(result: dict, out: Path) -> dict[str, Path]:
    paths = {"json": out / "report.json", "markdown": out / "report.md", "plot": out / "report.png"}
    paths["json"].write_text(json.dumps(result, indent=2))
    _plot(result, paths["plot"])
    paths["markdown"].write_text(_markdown(result, paths["plot"].name))
    return paths


README_BEGIN = "<!-- DEMO-REPORT:BEGIN (python -m lerobot_policy_advla.demo.report docs/demo_report/report.json --readme README.md) -->"
README_END = "<!-- DEMO-REPORT:END -->"


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s ({seconds / 60:.1f} min)"


def readme_table(result: dict) -> str:
    """The README's stage table of one demo run, every number read from its report.json."""
    plan, rec, ev, t = result["plan"], result["recording"], result["eval"], result["timings_s"]
    s, first, last = result["verifier"]["summary"], result["losses"][0], result["losses"][-1]
    train_eps = plan["episodes"] - plan["held_out"]
    cameras = {True: ", cameras as video (MP4)", False: ", cameras as PNG images"}.get(rec.get("use_videos"), "")
    per_step = t["train_s"] / plan["steps"]

    def loss(r: dict) -> str:
        return f"{r['loss']:.3f} (L_AR {r['loss_ar']:.3f}, L_FM {r['loss_fm']:.3f})"

    evals = ", ".join(f"**{m}: {round(e['pc_success'] * e['n_episodes'] / 100)}/{e['n_episodes']} "
                      f"({e['pc_success']:.0f}%)**" for m, e in ev.items())
    rows = [
        ("record", f"{rec['episodes']} scripted `{plan['task']}` episodes, seeds {rec['seeds'][0]}-{rec['seeds'][-1]}, "
                   f"{rec['frames']} frames at {plan['image_size']} px{cameras}",
         f"{rec['successes']}/{rec['attempts']} expert successes; {_minutes(t['record_s'])} "
         f"({rec['seconds_per_frame']:.2f} s/frame, rendering {rec['render_s'] / rec['wall_s']:.0%} of it)"),
        ("train", f"`lerobot-train`, `tiny` backbone, {plan['steps']} steps, batch {plan['batch_size']}, "
                  f"episodes 0-{train_eps - 1}",
         f"loss {loss(first)} at step {first['step']} -> {loss(last)}, AR token accuracy {first['ar_token_acc']:.2f} "
         f"-> {last['ar_token_acc']:.2f}; {_minutes(t['train_s'])}, {per_step:.2f} s/step"),
        ("eval", f"`lerobot-eval --env.type=metaworld --eval.max_episode_steps={plan['eval_episode_length']}`, "
                 f"{plan['eval_episodes']} seeds from {plan['seed']}, same weights",
         f"{evals}; " + " and ".join(f"{t[f'eval_{m}_s']:.0f} s" for m in ev)),
        ("verifier, held out", f"{s['frames']} frames of the untrained episodes {train_eps}-{plan['episodes'] - 1}, "
                               f"M = {s['num_drafts']} drafts",
         f"chosen - random **{s['chosen_minus_random']['mean']:+.4f}, 95% CI [{s['chosen_minus_random']['ci95'][0]:+.4f},"
         f" {s['chosen_minus_random']['ci95'][1]:+.4f}]** (chosen {s['mse_chosen']:.4f}, random {s['mse_random']:.4f}, "
         f"oracle {s['mse_oracle']:.4f}); rank correlation perplexity vs error "
         f"{s['spearman_ppl_vs_error']['mean']:+.2f} [{s['spearman_ppl_vs_error']['ci95'][0]:+.2f}, "
         f"{s['spearman_ppl_vs_error']['ci95'][1]:+.2f}]"),
        *([("adv vs diffusion", f"the same held-out frames; {d['episodes']} held-out episodes",
            f"adv - diffusion chunk MSE **{d['mean']:+.4f}, 95% CI over episodes [{d['ci95'][0]:+.4f}, "
            f"{d['ci95'][1]:+.4f}]**" + (f"; eval seeds: both succeed {p['both']}, only adv {p['only_adv']}, only "
                                          f"diffusion {p['only_diffusion']}, neither {p['neither']}"
                                          if (p := result.get("paired_success")) else ""))]
          if (d := s.get("adv_minus_diffusion")) else []),
        *([("held-out chunk error", f"the same frames, `{h['inference_mode']}` mode",
            f"MSE {h['mse_policy']:.4f} vs {h['mse_best_constant']:.4f} for the best constant action "
            f"({h['mse_best_constant'] / h['mse_policy']:.0f}x lower)")] if (h := result.get("heldout")) else []),
        ("total", "", f"**{_minutes(result['total_s'])}**"),
    ]
    return "\n".join(["| stage | what | measured |", "|---|---|---|", *(f"| {a} | {b} | {c} |" for a, b, c in rows)])


def update_readme(readme: Path, result: dict) -> None:
    """Rewrite the block between README_BEGIN and README_END of `readme` with `readme_table(result)`."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise SystemExit(f"{readme} has no demo-report markers; expected the lines\n{README_BEGIN}\n{README_END}\n"
                         "where the table belongs.")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(f"{head}{README_BEGIN}\n{readme_table(result)}\n{README_END}{tail}")


def main(argv=None) -> int:
    """Re-render report.md / report.png (and report.json, upgraded to the current format) from a report.json;
    with `--readme README.md` also the README's stage table of that run."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("report_json", type=Path)
    parser.add_argument("--readme", type=Path, default=None)
    args = parser.parse_args(argv)
    result = json.loads(args.report_json.read_text())
    if "perplexity_chosen" in result["verifier"]:
        result["verifier"] = upgrade_legacy_verifier(result["verifier"])
    write_report(result, args.report_json.parent)
    if args.readme:
        update_readme(args.readme, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
