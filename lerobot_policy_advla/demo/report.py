"""The demo's report: `report.json` (everything measured), `report.md` (for people) and `report.png` (the plot)."""

from __future__ import annotations

import json
from pathlib import Path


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

    v = result["verifier"]
    axes[1].hist([v["perplexity_rejected"], v["perplexity_chosen"]], bins=30, label=["rejected", "chosen"],
                 color=["tab:gray", "tab:blue"], density=True)
    axes[1].set_xlabel("perplexity of the draft's action text")
    axes[1].set_ylabel("density")
    axes[1].set_title(f"verifier on held-out frames (M={v['num_drafts']})")
    axes[1].legend()

    s = v["summary"]
    labels = ["chosen", "random draft", "rejected", "oracle"]
    values = [s["mse_chosen"], s["mse_random_draft"], s["mse_rejected"], s["mse_oracle"]]
    bars = axes[2].bar(labels, values, color=["tab:blue", "tab:orange", "tab:gray", "tab:green"])
    axes[2].bar_label(bars, fmt="%.3f")
    axes[2].set_ylabel("MSE to the recorded chunk (normalized)")
    axes[2].set_title("draft error by how it was picked")

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _every(rows: list, n: int) -> list:
    """About n rows spread over `rows`, always with the last one (and never twice)."""
    picked = rows[:: max(1, len(rows) // n)]
    return picked + rows[-1:] if rows and picked[-1] is not rows[-1] else picked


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
        f"Episodes end at success or after {plan.get('eval_episode_length', 500)} steps "
        "(`--env.type=advla_metaworld`; LeRobot's own MetaWorld env always allows 500, so a policy that succeeds "
        "later than the cap counts as a failure here). Seeds start at the eval seed, disjoint from the recorded ones.",
        "",
        f"Verifier on {s['frames']} held-out frames, M={s['num_drafts']} drafts each "
        f"(MSE in normalized action units):",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| median perplexity, chosen draft | {s['median_ppl_chosen']:.3f} |",
        f"| median perplexity, rejected drafts | {s['median_ppl_rejected']:.3f} |",
        f"| MSE chosen | {s['mse_chosen']:.4f} |",
        f"| MSE random draft | {s['mse_random_draft']:.4f} |",
        f"| MSE rejected | {s['mse_rejected']:.4f} |",
        f"| MSE oracle (best of M) | {s['mse_oracle']:.4f} |",
        f"| chosen beats a random draft | {100 * s['chosen_better_than_random_rate']:.0f}% of frames |",
        f"| rank correlation perplexity vs error (per frame) | {s['spearman_ppl_vs_error']:.3f} |",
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
        *[f"| {k.removesuffix('_s')} | {v:.0f} |" for k, v in t.items()],
        f"| **total** | **{result['total_s']:.0f}** |",
        "",
        "## Reproduce each step",
        "",
        *[f"- {name}:\n\n  ```\n  {cmd}\n  ```\n" for name, cmd in result["commands"].items()],
    ]
    return "\n".join(lines) + "\n"


def write_report(result: dict, out: Path) -> dict[str, Path]:
    paths = {"json": out / "report.json", "markdown": out / "report.md", "plot": out / "report.png"}
    paths["json"].write_text(json.dumps(result, indent=2))
    _plot(result, paths["plot"])
    paths["markdown"].write_text(_markdown(result, paths["plot"].name))
    return paths
