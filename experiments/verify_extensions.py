"""Issue 13: the paper's verification extensions, measured against plain `adv` on the same weights and seeds.

Works on the verification sweep's outputs (experiments/verification_sweep.py: its multi-task MetaWorld dataset,
its `lerobot-train` checkpoints at several budgets, its held-out frames and the drafts stored for them):

    head      add a learned verification head (`verify_head=value`) to each budget's checkpoint and train it
              alone (`verify_head_only`: backbone, expert and codec untouched) on the sweep's training episodes,
              with the checkpoint's own processors (see "why not lerobot-train" below)
    heldout   on the sweep's held-out frames and the *same* M drafts it stored: how each rule ranks them
              (paper perplexity, head, perplexity + w * head), and multi-round verification (R = 1, 2) started
              from those drafts; chosen - random with episode-cluster CIs, rank correlation with the error
    sim       MetaWorld success of the variants on the same (task, seed) episodes (the sweep's protocol)
    latency   per-chunk latency of every variant, interleaved, batch 1
    report    experiments/results/verify_extensions.{json,md,png}

Why not `lerobot-train --policy.path=<ckpt> --policy.verify_head=value --policy.verify_head_only=true`: that
is the product's path and it works (tests/test_verify_extensions.py runs it), but on *this* dataset LeRobot
replaces the checkpoint's normalization stats by the dataset's raw ones on any `--policy.path` run, whose
gripper quantiles collapse (q01 == q99: a dimension constant per episode), so the normalized actions become
~1e8 (ADVLA refuses such a batch with an error that says so). Here the head is trained with the checkpoint's
own processors through the same `policy.forward` that lerobot-train calls.

    python experiments/verify_extensions.py all        # head + heldout + sim + latency + report
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402

HEAD_BUDGETS = (600, 1200, 3000)


def head_dir(out: Path, step: int) -> Path:
    return out / "verify_head" / f"{step:06d}" / "pretrained_model"


# ---- head: train a verification head on a frozen checkpoint ------------------------------------------------


def stage_head(out: Path, args) -> dict:
    """Train the head alone on each budget's checkpoint; saves <out>/verify_head/<step>/pretrained_model."""
    train_eps, _ = sl.episode_split()
    logs = {}
    for step in args.head_budgets:
        dest = head_dir(out, step)
        log_path = dest.parent / "train_log.json"
        if dest.exists():
            logs[step] = json.loads(log_path.read_text())
            continue
        torch.manual_seed(args.seed)
        policy, pre, post = sl.load_with_head(sl.checkpoint_dir(out, step), verify_head_only=True,
                                           verify_head_train_drafts=args.head_train_drafts)
        policy.train()
        ds = sl.demo_chunks(out, train_eps, policy.config.chunk_size)
        loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=1,
                                             drop_last=True, generator=torch.Generator().manual_seed(args.seed))
        t0 = time.perf_counter()
        history, params = sl.train_head(policy, pre, loader, steps=args.head_steps, lr=args.head_lr,
                                     desc=f"head @ {step}")
        sl.save_head_checkpoint(policy, pre, post, dest, sl.checkpoint_dir(out, step))
        logs[step] = {"steps": args.head_steps, "lr": args.head_lr, "batch_size": args.batch_size,
                      "train_drafts": args.head_train_drafts, "wall_s": time.perf_counter() - t0, "history": history,
                      "trainable_params": sum(p.numel() for p in params)}
        common.write_json(log_path, logs[step])
        print(f"head {step}: pair acc {history[-1]['head_pair_acc']:.3f} after {args.head_steps} steps "
              f"({logs[step]['wall_s']:.0f} s)", flush=True)
    return logs


# ---- heldout: the sweep's frames and stored drafts, ranked by each rule; multi-round from them --------------


ROUND_VARIANTS = {  # name -> (verify_head_weight, verify_lm): the score every round ranks by
    "perplexity (paper)": (0.0, True),
    "perplexity + head (w=1)": (1.0, True),
    "head only": (1.0, False),
}


@torch.no_grad()
def measure_extensions(step: int, out: Path, args) -> dict[str, np.ndarray]:
    """Per held-out frame: the head's score of each stored draft, and each round variant's pool errors/scores.

    The frames and the M drafts are the sweep's (`<out>/heldout/<step>.npz`); a frame is matched by episode and
    target chunk, so a change of frame selection fails loudly instead of pairing wrong rows.
    """
    from lerobot_policy_advla.verifier import draft_errors
    from studylib import hold, load_policy

    a = dict(np.load(out / "heldout" / f"{step:06d}.npz"))
    policy, pre = load_policy(head_dir(out, step), "cpu")
    model, cfg = policy.model, policy.config
    cfg.verify_rounds, cfg.verify_keep, cfg.renoise_time = args.rounds, args.keep, args.renoise_time
    batches = sl.load_heldout_batches(out, cfg.chunk_size, args.max_frames, args.batch_size)[: args.max_batches]
    rec: dict[str, list] = {"head": [], "lm": []}
    for name in ROUND_VARIANTS:
        rec[f"{name}/errors"], rec[f"{name}/scores"] = [], []
    n0 = 0
    for i, (raw, batch, prefix) in enumerate(sl.heldout_prefixes(policy, pre, batches)):
        target, is_pad = batch["action"], batch["action_is_pad"]
        B = target.shape[0]
        if not (np.array_equal(raw["episode_index"].numpy(), a["episode"][n0 : n0 + B])
                and np.allclose(hold(target, is_pad).numpy(), a["target"][n0 : n0 + B], atol=1e-6)):
            raise RuntimeError(f"held-out batch {i} does not match the sweep's stored frames {n0}..{n0 + B}")
        drafts = torch.from_numpy(a["drafts"][n0 : n0 + B])  # (B, M, H, A)
        head = -model.verify_head(drafts, prefix.head_context)  # (B, M)
        lm = model.verify(prefix, drafts)
        rec["head"].append(head.numpy())
        rec["lm"].append(lm.numpy())
        for name, (w, use_lm) in ROUND_VARIANTS.items():
            cfg.verify_head_weight, cfg.verify_lm = w, use_lm
            scores = lm + w * head if use_lm else head
            gen = torch.Generator().manual_seed(1000 * args.seed + i)  # the same re-noising for every variant
            pool, pool_scores, _ = model.refine_rounds(prefix, drafts, scores, head, generator=gen)
            rec[f"{name}/errors"].append(draft_errors(pool, hold(target, is_pad), is_pad).numpy())
            rec[f"{name}/scores"].append(pool_scores.numpy())
        n0 += B
    return {k: np.concatenate(v) for k, v in rec.items()}


def _rule_row(chosen: np.ndarray, random: np.ndarray, oracle: np.ndarray, episodes: np.ndarray,
              score: np.ndarray | None, errors: np.ndarray) -> dict:
    d = chosen - random
    return {"mse": float(chosen.mean()), "minus_random": float(d.mean()),
            "ci95_episodes": sl.cluster_ci(d, episodes), "beats_random_rate": float((d < 0).mean()),
            "share_of_oracle_gap": float(-d.mean() / max((random - oracle).mean(), 1e-12)),
            "rank_corr_with_error": None if score is None else -sl.spearman_rows(score, errors)}


def summarize_extensions(a: dict[str, np.ndarray], m: dict[str, np.ndarray], weights: list[float]) -> dict:
    """One-shot rules on the stored drafts, then per-round rows of each multi-round variant (same frames)."""
    errors = a["errors"]  # (N, M)
    N, M = errors.shape
    rows_idx = np.arange(N)
    random, oracle, episodes = errors.mean(1), errors.min(1), a["episode"]
    sweep_rules = sl.rule_scores(a)
    paper = sweep_rules["mean (paper)"]
    scores = {"mean (paper)": paper, "consensus (no VLM)": sweep_rules["consensus (no VLM)"], "head only": m["head"]}
    for w in weights:
        scores[f"mean + {w:g} * head"] = paper + w * m["head"]
    chosen = {name: errors[rows_idx, s.argmax(1)] for name, s in scores.items()}
    rules = {name: _rule_row(chosen[name], random, oracle, episodes, s, errors) for name, s in scores.items()}
    for name, row in rules.items():  # paired against the paper's rule and against consensus, same frames
        for ref in ("mean (paper)", "consensus (no VLM)"):
            if name != ref:
                d = chosen[name] - chosen[ref]
                row[f"minus {ref}"] = {"mean": float(d.mean()), "ci95_episodes": sl.cluster_ci(d, episodes)}
    rules["draft_mean (no VLM; not a draft)"] = _rule_row(
        sl.chunk_mse(a["drafts"].mean(1), a["target"], a["is_pad"]), random, oracle, episodes, None, errors)
    rounds = {}
    for name in ROUND_VARIANTS:
        pe, ps = m[f"{name}/errors"], m[f"{name}/scores"]
        R = pe.shape[1] // M - 1
        rounds[name] = []
        first = pe[rows_idx, ps[:, :M].argmax(1)]  # round 0: the one-shot rule on the stored drafts
        for r in range(R + 1):
            k = (r + 1) * M
            chosen = pe[rows_idx, ps[:, :k].argmax(1)]
            row = _rule_row(chosen, random, oracle, episodes, None, errors)
            row.update(round=r, drafts_verified=k, pool_oracle=float(pe[:, :k].min(1).mean()),
                       new_drafts_mse=float(pe[:, r * M : k].mean()),
                       minus_round0={"mean": float((chosen - first).mean()),
                                     "ci95_episodes": sl.cluster_ci(chosen - first, episodes)})
            rounds[name].append(row)
    return {"frames": N, "episodes": int(np.unique(episodes).size), "num_drafts": M,
            "mse": {"expected_random (= diffusion, one draft)": float(random.mean()), "oracle": float(oracle.mean())},
            "rules": rules, "rounds": rounds,
            "lm_recomputed_vs_stored": float(np.nanmax(np.abs(np.where(np.isfinite(m["lm"]), m["lm"] - paper, 0))))}


def stage_heldout(out: Path, args) -> dict:
    results = {}
    for step in args.head_budgets:
        path = out / "verify_head" / f"{step:06d}_heldout.npz"
        if not path.exists():
            t0 = time.perf_counter()
            np.savez_compressed(path, **measure_extensions(step, out, args))
            print(f"heldout {step}: {time.perf_counter() - t0:.0f} s", flush=True)
        m = dict(np.load(path))
        n = m["head"].shape[0]  # all frames, or the first --max-batches' worth (a smoke run)
        a = {k: v[:n] if v.ndim and v.shape[0] >= n and k != "task_names" else v
             for k, v in np.load(out / "heldout" / f"{step:06d}.npz").items()}
        results[step] = summarize_extensions(a, m, args.weights)
    return results


# ---- simulation and latency: the same variants, the same weights --------------------------------------------


def variants(rounds: int) -> dict[str, dict]:
    """Name -> policy config overrides. The head checkpoint carries the head; `adv` ignores it (weight 0)."""
    plain = {"inference_mode": "adv", "verify_head_weight": 0.0, "verify_lm": True, "verify_rounds": 0}
    return {
        "diffusion": {**plain, "inference_mode": "diffusion"},
        "adv (paper)": plain,
        "adv + head (w=1)": {**plain, "verify_head_weight": 1.0},
        "head only (no LM pass)": {**plain, "verify_lm": False},
        f"adv, R={rounds}": {**plain, "verify_rounds": rounds},
        f"adv + head, R={rounds}": {**plain, "verify_head_weight": 1.0, "verify_rounds": rounds},
    }


def stage_sim(out: Path, args) -> dict:
    results = {}
    for step in args.sim_budgets:
        path = out / "verify_head" / f"{step:06d}_sim.json"
        if not path.exists():
            t0 = time.perf_counter()
            chosen = {k: v for k, v in variants(args.rounds).items() if not args.sim_variants or k in args.sim_variants}
            res = sl.evaluate_variants(head_dir(out, step), chosen, args)
            res["paired_differences"] = sl.all_paired(res)
            common.write_json(path, res)
            print(f"sim {step}: {time.perf_counter() - t0:.0f} s " + ", ".join(
                f"{m} {r['successes']}/{r['episodes']}" for m, r in res["modes"].items()), flush=True)
        results[step] = json.loads(path.read_text())
    return results


def stage_latency(out: Path, args) -> dict:
    from studylib import load_policy

    step = max(args.head_budgets)
    policy, pre = load_policy(head_dir(out, step), "cpu")
    policy.config.verify_keep, policy.config.renoise_time = args.keep, args.renoise_time
    batches = sl.load_heldout_batches(out, policy.config.chunk_size, args.latency_frames, 1)
    rows = sl.time_variants(policy, pre, batches, variants(args.rounds), args.latency_rounds, args.num_drafts)
    base = rows["diffusion"]["median_ms"]
    for r in rows.values():
        r["median_vs_diffusion"] = r["median_ms"] / base
    return {"checkpoint_step": step, "frames": len(batches), "rounds": args.latency_rounds, "variants": rows}


# ---- report ----------------------------------------------------------------------------------------------------

README_BEGIN = "<!-- VERIFY-EXTENSIONS:BEGIN (experiments/verify_extensions.py report) -->"
README_END = "<!-- VERIFY-EXTENSIONS:END -->"


def _f(x, digits: int = 4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:+.{digits}f}" if isinstance(
        x, float) and x < 0 else f"{x:.{digits}f}"


def _ci(ci) -> str:
    return f"[{ci[0]:+.4f}, {ci[1]:+.4f}]"


def render_markdown(result: dict) -> str:
    lines = ["# Verification extensions (issue 13): learned verification head and multi-round verification", "",
             f"Command: `{result['command']}`", "", f"Machine: {common.machine_line(result['machine'])}.", "",
             "Weights: the verification sweep's checkpoints (experiments/verification_sweep.py), each with a "
             "`verify_head=value` head trained alone on the sweep's training episodes (backbone and expert frozen). "
             "Held-out: the sweep's frames and the *same* M = 8 drafts it stored; chosen - random is the chosen "
             "draft's MSE minus the mean MSE of the frame's drafts (= one unverified draft, `diffusion`), 95% CI "
             "resampling held-out episodes.", ""]
    for step, log in sorted(result.get("head_training", {}).items(), key=lambda kv: int(kv[0])):
        h = log["history"]
        lines.append(f"- head at budget {step}: {log['steps']} steps, batch {log['batch_size']} x "
                     f"{log['train_drafts']} drafts, {log['trainable_params']} parameters, {log['wall_s']:.0f} s; "
                     f"training pair accuracy {h[0]['head_pair_acc']:.3f} (first 100 steps) -> "
                     f"{h[-1]['head_pair_acc']:.3f} (last 100)")
    lines.append("")
    for step, res in sorted(result.get("heldout", {}).items(), key=lambda kv: int(kv[0])):
        lines += [f"## Held-out, budget {step} ({res['frames']} frames, {res['episodes']} episodes)", "",
                  f"random (= diffusion) {res['mse']['expected_random (= diffusion, one draft)']:.4f}, oracle "
                  f"{res['mse']['oracle']:.4f}", "",
                  "| rule (same drafts) | MSE | chosen - random | 95% CI (episodes) | share of oracle gap | "
                  "rank corr. with error | minus paper [95% CI] | minus consensus [95% CI] |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in res["rules"].items():
            paired = [f"{r[k]['mean']:+.4f} {_ci(r[k]['ci95_episodes'])}" if k in r else "-"
                      for k in ("minus mean (paper)", "minus consensus (no VLM)")]
            lines.append(f"| {name} | {r['mse']:.4f} | {r['minus_random']:+.4f} | {_ci(r['ci95_episodes'])} | "
                         f"{r['share_of_oracle_gap']:+.2f} | {_f(r['rank_corr_with_error'], 3)} | {paired[0]} | "
                         f"{paired[1]} |")
        lines += ["", "| multi-round variant | round | drafts verified | MSE | chosen - random | 95% CI | "
                  "minus round 0 [95% CI] | new drafts' mean MSE | pool oracle |", "|---|---|---|---|---|---|---|---|---|"]
        for name, rows in res["rounds"].items():
            for r in rows:
                d0 = r["minus_round0"]
                lines.append(f"| {name} | {r['round']} | {r['drafts_verified']} | {r['mse']:.4f} | "
                             f"{r['minus_random']:+.4f} | {_ci(r['ci95_episodes'])} | {d0['mean']:+.4f} "
                             f"{_ci(d0['ci95_episodes'])} | {r['new_drafts_mse']:.4f} | {r['pool_oracle']:.4f} |")
        lines.append("")
    for step, sim in sorted(result.get("sim", {}).items(), key=lambda kv: int(kv[0])):
        lines += [f"## Simulation, budget {step} (MetaWorld, the same (task, seed) episodes for every variant, "
                  f"<= {result['sim_max_steps']} steps)", "", "| variant | success | 95% CI |", "|---|---|---|"]
        for name, r in sim["modes"].items():
            lines.append(f"| {name} | {r['successes']}/{r['episodes']} | [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] |")
        lines += ["", "| paired difference | points | 95% CI |", "|---|---|---|"]
        for name, d in sim["paired_differences"].items():
            if name.endswith("- diffusion"):
                lines.append(f"| {name} | {d['points']:+.0f} | [{d['ci95_points'][0]:+.0f}, {d['ci95_points'][1]:+.0f}] |")
        lines.append("")
    lat = result.get("latency")
    if lat:
        lines += [f"## Latency per chunk (batch 1, budget {lat['checkpoint_step']}, {lat['frames']} frames x "
                  f"{lat['rounds']} interleaved rounds)", "", "| variant | median ms | x diffusion |", "|---|---|---|"]
        for name, r in lat["variants"].items():
            lines.append(f"| {name} | {r['median_ms']:.1f} | {r['median_vs_diffusion']:.2f} |")
    return "\n".join(lines) + "\n"


def readme_summary(result: dict) -> str:
    """The block in docs/findings.md: every budget's headline rows, written by `report` (never by hand)."""
    steps = sorted(result["heldout"], key=int)
    res0 = result["heldout"][steps[-1]]
    rows = ["", f"Held-out chunk error on the verification sweep's checkpoints ({res0['frames']} frames of the held-out "
            "episodes, the same 8 drafts under every rule; chosen - random MSE [95% CI over episodes], < 0 = better "
            f"than `diffusion`; [full report](../experiments/results/verify_extensions.md); machine: "
            f"{common.machine_line(result['machine'])}):", "",
            "| steps | paper (perplexity) | consensus (no VLM) | head only (no LM pass) | perplexity + 1 x head | "
            "head only - paper | head only - consensus | rank corr. paper / consensus / head |",
            "|---|---|---|---|---|---|---|---|"]
    for step in steps:
        r = result["heldout"][step]["rules"]
        cells = [f"{r[n]['minus_random']:+.4f} {_ci(r[n]['ci95_episodes'])}"
                 for n in ("mean (paper)", "consensus (no VLM)", "head only", "mean + 1 * head")]
        h = r["head only"]
        paired = [f"{h[k]['mean']:+.4f} {_ci(h[k]['ci95_episodes'])}" for k in ("minus mean (paper)",
                                                                              "minus consensus (no VLM)")]
        corr = " / ".join(f"{r[n]['rank_corr_with_error']:.2f}" for n in ("mean (paper)", "consensus (no VLM)",
                                                                          "head only"))
        rows.append(f"| {step} | " + " | ".join(cells + paired) + f" | {corr} |")
    rows += ["", "Multi-round verification from the same drafts (R = 2 extra rounds, 24 drafts verified), minus "
             "round 0 (the one-shot rule): " + "; ".join(
                 f"{step}: " + ", ".join(f"{name} {rr[-1]['minus_round0']['mean']:+.4f} "
                                         f"{_ci(rr[-1]['minus_round0']['ci95_episodes'])}"
                                         for name, rr in result["heldout"][step]["rounds"].items())
                 for step in steps) + "."]
    for step, sim in sorted(result.get("sim", {}).items(), key=lambda kv: int(kv[0])):
        rows += ["", f"MetaWorld success at {step} steps (the same 20 (task, seed) episodes per variant): " + ", ".join(
            f"{n} {r['successes']}/{r['episodes']}" for n, r in sim["modes"].items()) + "."]
    lat = result.get("latency")
    if lat:
        rows += ["", f"Latency per chunk (median ms, batch 1, {lat['frames']} frames x {lat['rounds']} interleaved "
                 "rounds): " + ", ".join(f"{n} {r['median_ms']:.0f} ({r['median_vs_diffusion']:.2f}x diffusion)"
                                          for n, r in lat["variants"].items()) + "."]
    return "\n".join(rows) + "\n"


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = sorted(result["heldout"], key=int)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name in ("mean (paper)", "consensus (no VLM)", "head only", "mean + 1 * head",
                 "draft_mean (no VLM; not a draft)"):
        ys = [result["heldout"][s]["rules"].get(name) for s in steps]
        if all(ys):
            axes[0].errorbar([int(s) for s in steps], [y["minus_random"] for y in ys], marker="o", capsize=3,
                             yerr=np.abs(np.array([y["ci95_episodes"] for y in ys]).T - [y["minus_random"] for y in ys]),
                             label=name)
    axes[0].axhline(0, color="grey", lw=0.8)
    axes[0].set(xlabel="training steps (budget)", ylabel="chosen - random draft MSE", title="one-shot rules")
    axes[0].legend(fontsize=7)
    last = result["heldout"][steps[-1]]["rounds"]
    for name, rows in last.items():
        axes[1].plot([r["drafts_verified"] for r in rows], [r["minus_random"] for r in rows], marker="o", label=name)
    axes[1].axhline(0, color="grey", lw=0.8)
    axes[1].set(xlabel="drafts verified (rounds)", ylabel="chosen - random draft MSE",
                title=f"multi-round verification, budget {steps[-1]}")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# ---- command line ------------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["head", "heldout", "sim", "latency", "report", "all"])
    p.add_argument("--out", type=Path, default=Path("outputs/verification_sweep"))
    p.add_argument("--head-budgets", type=lambda s: [int(x) for x in s.split(",")], default=list(HEAD_BUDGETS))
    sl.add_head_training_args(p)
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--max-frames", type=int, default=256, help="must be the sweep's (its stored drafts are reused)")
    p.add_argument("--max-batches", type=int, default=None, help="only the first held-out batches (smoke runs)")
    p.add_argument("--weights", type=lambda s: [float(x) for x in s.split(",")], default=[0.3, 1.0, 3.0],
                   help="verify_head_weight values of the 'perplexity + w * head' rules")
    p.add_argument("--rounds", type=int, default=2, help="multi-round verification: rounds measured 1..R")
    p.add_argument("--keep", type=int, default=2)
    p.add_argument("--renoise-time", type=float, default=0.5)
    p.add_argument("--sim-budgets", type=lambda s: [int(x) for x in s.split(",")], default=[3000])
    p.add_argument("--sim-episodes", type=int, default=5, help="seeds per task (paired across variants)")
    p.add_argument("--sim-variants", nargs="*", default=None, help="names from variants() (default: all)")
    p.add_argument("--sim-start-seed", type=int, default=1000)
    p.add_argument("--sim-max-steps", type=int, default=150)
    p.add_argument("--latency-frames", type=int, default=32)
    p.add_argument("--latency-rounds", type=int, default=3)
    p.add_argument("--results", type=Path, default=sl.RESULTS_DIR / "verify_extensions")
    p.add_argument("--readme", type=lambda v: Path(v) if v else None,
                   default=sl.FINDINGS,
                   help="the file (docs/findings.md) whose VERIFY-EXTENSIONS block `report` rewrites ('' to skip)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    out = args.out
    if args.stage in ("head", "all"):
        stage_head(out, args)
    if args.stage in ("heldout", "report", "all"):
        common.write_json(out / "verify_head" / "heldout.json", stage_heldout(out, args))
    if args.stage in ("sim", "all"):
        stage_sim(out, args)
    if args.stage in ("latency", "all"):
        info = common.machine_info("cpu")
        lat = stage_latency(out, args)
        common.finish_machine_info(info)
        common.write_json(out / "verify_head" / "latency.json", {"machine": info, **lat})
    if args.stage in ("report", "all"):
        info = common.machine_info("cpu")
        vh = out / "verify_head"
        result = {"benchmark": "verify_extensions", "command": " ".join(["python", *sys.argv]), "machine": info,
                  "head_training": {int(p.parent.name): json.loads(p.read_text()) for p in vh.glob("*/train_log.json")},
                  "heldout": json.loads((vh / "heldout.json").read_text()), "sim_max_steps": args.sim_max_steps,
                  "sim": {int(p.stem.split("_")[0]): json.loads(p.read_text()) for p in vh.glob("*_sim.json")}}
        if (vh / "latency.json").exists():
            result["latency"] = json.loads((vh / "latency.json").read_text())
        common.finish_machine_info(info)
        result = json.loads(json.dumps(result, default=str))
        common.write_outputs(args.results, result, render_markdown(result))
        plot(result, args.results.with_suffix(".png"))
        if args.readme:
            sl.write_block(args.readme, README_BEGIN, README_END, readme_summary(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
