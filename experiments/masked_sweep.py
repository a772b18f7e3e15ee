"""The masked drafter on the verification sweep's multi-task data: flow vs masked vs both, same weights.

    python experiments/masked_sweep.py all --sweep outputs/verification_sweep --out outputs/masked_sweep
    python experiments/masked_sweep.py heldout --out outputs/masked_sweep      # one stage again

Reuses `verification_sweep.py`'s data, split, held-out frames, bootstrap and simulation code (imported, not
copied). The sweep's 3000-step ``flow`` checkpoint has no masked head, so:

- `convert`: its weights go into a ``drafter=both`` policy whose masked head (bin / [MASK] embeddings, bin head)
  is freshly initialized, saved with the checkpoint's own processors (`<out>/start/pretrained_model`);
- `train`: `lerobot-train --policy.path=<start>` fine-tunes *all* of it (L_AR + L_FM + L_MDM) on the sweep's
  training episodes for `--steps` steps (the sweep's lr, warm-up 100, cosine over the fine-tuning steps);
- `heldout`: on the sweep's held-out frames (`verification_sweep.load_heldout_batches`: 256 frames spread over the
  8 held-out episodes), per frame: M flow drafts and M masked drafts of the fine-tuned checkpoint (same prefix),
  every draft's verifier score and the masked drafts' own confidence, and the time of each drafting call. The
  three drafters are then read off the same drafts: ``flow`` = the M flow drafts, ``masked`` = the M masked
  drafts, ``both`` = the policy's split (ceil(M/2) flow + floor(M/2) masked, `draft_split`). For each: per-draft
  MSE to the demonstration, chosen - random under `argmin` and `fused` with episode-cluster bootstrap CIs, which
  drafter wins in ``both``;
- `sim`: MetaWorld success of ``flow`` / ``masked`` / ``both`` (adv, argmin) and ``both`` with `fused` on the same
  (task, seed) episodes (`verification_sweep.evaluate_variants`);
- `report`: <results>.json / .md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402

SWEEP_START_STEP = 3000


def start_dir(out: Path) -> Path:
    return out / "start" / "pretrained_model"


def stage_convert(sweep: Path, out: Path) -> None:
    """The sweep's flow checkpoint -> a drafter=both checkpoint (new masked head), processors copied as they are."""
    from lerobot.configs.policies import PreTrainedConfig
    from safetensors.torch import load_file

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    src, dst = sl.checkpoint_dir(sweep, SWEEP_START_STEP), start_dir(out)
    if (dst / "model.safetensors").exists():
        print(f"convert: {dst} exists, kept")
        return
    cfg = PreTrainedConfig.from_pretrained(src)
    if cfg.drafter != "flow":
        raise SystemExit(f"convert expects a flow checkpoint; {src} has drafter={cfg.drafter!r}")
    cfg.drafter = "both"
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg)
    missing, unexpected = policy.load_state_dict(load_file(src / "model.safetensors"), strict=False)
    if unexpected or not missing or not all(k.startswith("model.mdm.") for k in missing):
        raise SystemExit(f"convert: unexpected key mismatch (missing {missing}, unexpected {unexpected})")
    dst.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(dst)
    for f in src.iterdir():
        if f.name.startswith("policy_"):
            shutil.copy2(f, dst / f.name)
    print(f"convert: {src} -> {dst} (new: {', '.join(sorted(missing))})")


def train_command(out: Path, steps: int, save_freq: int) -> list[str]:
    from lerobot_policy_advla.demo.cli import lerobot_bin

    train, _ = sl.episode_split()
    return [
        lerobot_bin("lerobot-train"), f"--policy.path={start_dir(out)}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.scheduler_warmup_steps=100",
        f"--policy.scheduler_decay_steps={steps}", f"--dataset.repo_id={sl.REPO_ID}",
        f"--dataset.root={out / 'dataset'}", f"--dataset.episodes={json.dumps(train)}", f"--steps={steps}",
        "--batch_size=8", "--num_workers=1", f"--save_freq={save_freq}", "--log_freq=50", "--seed=1000",
        "--trackio.enable=false", f"--output_dir={out / 'train'}",
    ]


def widen_dataset_stats(dataset: Path, checkpoint: Path) -> list[str]:
    """Write `widen_degenerate_quantiles`' stats into the (copied) dataset's meta/stats.json; the keys changed.

    `lerobot-train --policy.path` (fine-tuning, not resuming) replaces the checkpoint's normalizer stats by the
    dataset's raw `meta.stats` (LeRobot 0.6.1 lerobot_train.py, `preprocessor_overrides`), bypassing the
    plugin's quantile widening: the gripper's collapsed q01 == q99 came back and L_FM was ~1e16 at step 50.
    With the widened stats in the dataset, fine-tuning normalizes like the sweep's training run did.
    """
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_advla.processor_advla import widen_degenerate_quantiles

    path = dataset / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    arrays = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in stats.items()}
    widened = widen_degenerate_quantiles(arrays, PreTrainedConfig.from_pretrained(checkpoint))
    changed = [k for k in stats if any(not np.array_equal(np.asarray(widened[k][s]), arrays[k][s]) for s in stats[k])]
    path.write_text(json.dumps({k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in widened.items()},
                               indent=2))
    return changed


def stage_train(sweep: Path, out: Path, steps: int, save_freq: int) -> None:
    if not (out / "dataset").exists():
        shutil.copytree(sweep / "dataset", out / "dataset")
        print(f"train: dataset copied, stats widened for {widen_dataset_stats(out / 'dataset', start_dir(out))}")
    if sl.checkpoint_dir(out, steps).exists():
        print(f"train: {sl.checkpoint_dir(out, steps)} exists, kept")
        return
    sl.run_lerobot_train(train_command(out, steps, save_freq), out, "train")


# ---- held-out frames: flow and masked drafts of the same checkpoint ------------------------------------------


def final_checkpoint(out: Path, steps: int) -> Path:
    return sl.checkpoint_dir(out, steps)


@torch.no_grad()
def measure_heldout(checkpoint: Path, out: Path, args) -> dict[str, np.ndarray]:
    """Per frame: M flow and M masked drafts (same prefix), all 2M verifier scores, the masked drafts' confidence,
    every draft's MSE to the recorded chunk (normalized units, padded steps excluded)."""
    from studylib import chunk_error, load_policy

    policy, pre = load_policy(checkpoint, "cpu")
    model, cfg = policy.model, policy.config
    batches = sl.load_heldout_batches(out, cfg.chunk_size, args.max_frames, args.batch_size)
    gen = torch.Generator().manual_seed(args.seed)
    M, H = args.num_drafts, cfg.chunk_size
    rec: dict[str, list] = {k: [] for k in ("flow", "masked", "scores", "confidence", "errors", "episode", "task")}
    tasks = sorted({t for b in batches for t in b["task"]})
    for raw, batch, prefix in sl.heldout_prefixes(policy, pre, batches):
        target, is_pad = batch["action"], batch["action_is_pad"]
        B, _, A = target.shape
        flow = model.draft(prefix, M, noise=torch.randn(B, M, H, A, generator=gen))  # (B, M, H, A)
        masked, conf = model.masked_drafts(prefix, M, generator=gen)  # (B, M, H, A), (B, M)
        drafts = torch.cat([flow, masked], dim=1)  # (B, 2M, H, A)
        rec["flow"].append(flow.numpy())
        rec["masked"].append(masked.numpy())
        rec["scores"].append(model.verify(prefix, drafts).numpy())  # cfg.verify_score: the paper's mean
        rec["confidence"].append(conf.numpy())
        rec["errors"].append(chunk_error(drafts, target, is_pad).numpy())
        rec["episode"].append(raw["episode_index"].numpy())
        rec["task"].append(np.array([tasks.index(t) for t in raw["task"]]))
    arrays = {k: np.concatenate(v) for k, v in rec.items()}
    arrays["task_names"] = np.array(tasks)
    return arrays


FUSION_WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)


def drafter_views(a: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """The three drafters read off the same drafts: (errors, scores, confidence, is_masked), each (N, M') .

    ``both`` is the policy's split at M (`draft_split`): the first ceil(M/2) flow drafts, the first floor(M/2)
    masked drafts. Flow drafts' confidence is NaN (they have none), as in the policy.
    """
    from lerobot_policy_advla.modeling_advla import draft_split

    M = a["flow"].shape[1]
    nf, nm = draft_split(M)
    nan = np.full_like(a["confidence"], np.nan)
    conf = np.concatenate([nan, a["confidence"]], axis=1)  # (N, 2M)
    is_masked = np.concatenate([np.zeros(M, bool), np.ones(M, bool)])
    cols = {"flow": np.arange(M), "masked": np.arange(M, 2 * M),
            "both": np.concatenate([np.arange(nf), M + np.arange(nm)])}
    return {name: {"errors": a["errors"][:, c], "scores": a["scores"][:, c], "confidence": conf[:, c],
                   "is_masked": is_masked[c]} for name, c in cols.items()}


def _chosen(v: dict[str, np.ndarray], weight: float | None) -> np.ndarray:
    """Index of the executed draft per frame: argmin (weight None) or the policy's `fused_scores` at `weight`."""
    from lerobot_policy_advla.verifier import fused_scores

    if weight is None or not np.isfinite(v["confidence"]).any():
        score = v["scores"]
    else:
        score = fused_scores(torch.from_numpy(v["scores"]), torch.from_numpy(v["confidence"]), weight).numpy()
    return np.argmax(score, axis=1)  # the policy's argmin of perplexity = argmax of score (ties: first)


def _paired(d: np.ndarray, episodes: np.ndarray) -> dict:
    lo, hi = common.bootstrap_ci(d)
    return {"mean": float(d.mean()), "ci95_frames": [lo, hi], "ci95_episodes": sl.cluster_ci(d, episodes)}


def summarize_drafters(a: dict[str, np.ndarray]) -> dict:
    episodes = a["episode"]
    N = episodes.shape[0]
    rows, chosen_err = {}, {}
    for name, v in drafter_views(a).items():
        e = v["errors"]
        random = e.mean(1)  # the expected error of one draft picked at random (= `diffusion` for that drafter)
        row = {"drafts": int(e.shape[1]), "per_draft_mse": float(random.mean()),
               "per_draft_mse_ci95_episodes": sl.cluster_ci(random, episodes), "oracle_mse": float(e.min(1).mean())}
        idx = _chosen(v, None)
        chosen = e[np.arange(N), idx]
        chosen_err[name] = chosen
        row["argmin"] = {"mse": float(chosen.mean()), "minus_random": _paired(chosen - random, episodes)}
        if v["is_masked"].any():
            row["masked_confidence_mean"] = float(np.nanmean(v["confidence"]))
            row["fused"] = {}
            for w in FUSION_WEIGHTS:
                fi = _chosen(v, w)
                fe = e[np.arange(N), fi]
                row["fused"][f"{w:g}"] = {"mse": float(fe.mean()), "minus_random": _paired(fe - random, episodes),
                                          "minus_argmin": _paired(fe - chosen, episodes),
                                          "masked_chosen_rate": float(v["is_masked"][fi].mean()),
                                          "same_as_argmin_rate": float((fi == idx).mean())}
        if name == "both":  # who wins: the verifier's pick, and the lowest-error draft
            row["masked_chosen_rate_argmin"] = float(v["is_masked"][idx].mean())
            row["masked_is_best_draft_rate"] = float(v["is_masked"][e.argmin(1)].mean())
        rows[name] = row
    comparisons = {
        "masked - flow (argmin)": _paired(chosen_err["masked"] - chosen_err["flow"], episodes),
        "both - flow (argmin)": _paired(chosen_err["both"] - chosen_err["flow"], episodes),
        "both - masked (argmin)": _paired(chosen_err["both"] - chosen_err["masked"], episodes),
    }
    per_task = {}
    for i, task in enumerate(a["task_names"].tolist()):
        sel = a["task"] == i
        per_task[task] = {name: float(chosen_err[name][sel].mean()) for name in chosen_err} | {"frames": int(sel.sum())}
    return {"frames": int(N), "episodes": int(np.unique(episodes).size), "drafters": rows,
            "comparisons": comparisons, "per_task_argmin_mse": per_task}


def stage_heldout(out: Path, args) -> dict:
    path = out / "heldout.npz"
    if not path.exists():
        t0 = time.perf_counter()
        np.savez_compressed(path, **measure_heldout(final_checkpoint(out, args.steps), out, args))
        print(f"heldout: {time.perf_counter() - t0:.0f} s", flush=True)
    return summarize_drafters(dict(np.load(path)))


# ---- latency per chunk (batch 1, held-out frames, interleaved) ------------------------------------------------


LATENCY_VARIANTS = {  # "M" is --num-drafts
    "diffusion (flow, 1 draft)": {"inference_mode": "diffusion", "drafter": "flow", "selection": "argmin"},
    "flow M argmin": {"inference_mode": "adv", "drafter": "flow", "selection": "argmin"},
    "masked M argmin": {"inference_mode": "adv", "drafter": "masked", "selection": "argmin"},
    "both M argmin": {"inference_mode": "adv", "drafter": "both", "selection": "argmin"},
    "both M fused": {"inference_mode": "adv", "drafter": "both", "selection": "fused"},
}


@torch.no_grad()
def stage_latency(out: Path, args) -> dict:
    """`sample_actions` per chunk for each variant on the same frames, rotated order per frame and round."""
    from studylib import load_policy

    policy, pre = load_policy(final_checkpoint(out, args.steps), "cpu")
    batches = sl.load_heldout_batches(out, policy.config.chunk_size, args.latency_frames, 1)
    rows = sl.time_variants(policy, pre, batches, LATENCY_VARIANTS, args.latency_rounds, args.num_drafts)
    base = rows["flow M argmin"]["median_ms"]
    for row in rows.values():
        row["median_vs_flow_M"] = row["median_ms"] / base
    return {"frames": len(batches), "rounds": args.latency_rounds, "num_drafts": args.num_drafts, "variants": rows}


# ---- simulation -----------------------------------------------------------------------------------------------


SIM_VARIANTS = {
    "flow": {"inference_mode": "adv", "drafter": "flow", "selection": "argmin"},
    "masked": {"inference_mode": "adv", "drafter": "masked", "selection": "argmin"},
    "both": {"inference_mode": "adv", "drafter": "both", "selection": "argmin"},
    "both fused w=1": {"inference_mode": "adv", "drafter": "both", "selection": "fused", "fusion_weight": 1.0},
}


def stage_sim(out: Path, args) -> dict:
    """MetaWorld success of each drafter on the same (task, seed) episodes (`verification_sweep.evaluate_variants`)."""
    path = out / "sim.json"
    if not path.exists():
        t0 = time.perf_counter()
        res = sl.evaluate_variants(final_checkpoint(out, args.steps), SIM_VARIANTS, args)

        flat = {n: [s for t in sl.TASKS for s in res["per_task"][t][n]["successes"]] for n in SIM_VARIANTS}
        res["paired_differences"] = {f"{x} - {y}": sl.paired_difference(flat[x], flat[y])
                                     for x in SIM_VARIANTS for y in ("flow", "masked") if x != y}
        res["wall_s"] = time.perf_counter() - t0
        common.write_json(path, res)
    return json.loads(path.read_text())


# ---- report ---------------------------------------------------------------------------------------------------


def _ci(c: dict, digits: int = 4) -> str:
    lo, hi = c["ci95_episodes"]
    return f"{c['mean']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def render_markdown(result: dict) -> str:
    h = result["heldout"]
    lines = [
        "# Masked vs flow vs both drafters on the verification sweep's held-out frames",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}.",
        "",
        f"Checkpoint: the sweep's 3000-step flow checkpoint with a new masked head, fine-tuned {result['steps']} "
        f"steps with `drafter=both` (`{result['train_command']}`); training log: {result.get('train_summary')}.",
        "",
        f"Held-out: {h['frames']} frames of {h['episodes']} held-out episodes, M = {result['num_drafts']} drafts per "
        "drafter (the same prefix; `both` = the first ceil(M/2) flow + first floor(M/2) masked drafts). MSE to the "
        "recorded chunk in normalized units; differences paired per frame, 95% bootstrap intervals over whole "
        f"episodes ({h['episodes']} clusters: wide, and the honest ones).",
        "",
    ]
    table = []
    for name, r in h["drafters"].items():
        table.append([name, r["drafts"], f"{r['per_draft_mse']:.4f}", f"{r['oracle_mse']:.4f}",
                      f"{r['argmin']['mse']:.4f}", _ci(r["argmin"]["minus_random"])])
    lines += [common.markdown_table(["drafter", "drafts", "per-draft MSE (= random)", "oracle", "argmin MSE",
                                     "argmin - random [episode CI]"], table), ""]
    fused = []
    for name, r in h["drafters"].items():
        for w, f in r.get("fused", {}).items():
            fused.append([name, w, f"{f['mse']:.4f}", _ci(f["minus_argmin"]), _ci(f["minus_random"]),
                          f"{f['masked_chosen_rate']:.2f}", f"{f['same_as_argmin_rate']:.2f}"])
    lines += ["Fused selection (verifier score + w x masked confidence):", "",
              common.markdown_table(["drafter", "w", "MSE", "fused - argmin", "fused - random", "masked chosen",
                                     "same pick as argmin"], fused), ""]
    b = h["drafters"]["both"]
    lines += [f"`both`: the verifier (argmin) executes a masked draft on {b['masked_chosen_rate_argmin']:.0%} of "
              f"frames; the lowest-error draft is a masked one on {b['masked_is_best_draft_rate']:.0%}.", ""]
    lines += [common.markdown_table(["comparison (argmin MSE)", "mean [episode CI]"],
                                    [[k, _ci(v)] for k, v in h["comparisons"].items()]), ""]
    lines += [common.markdown_table(["task", "frames", *h["drafters"]],
                                    [[t, r["frames"], *(f"{r[n]:.4f}" for n in h["drafters"])]
                                     for t, r in h["per_task_argmin_mse"].items()]), ""]
    if "latency" in result:
        lat = result["latency"]
        lines += [f"Latency per chunk, batch 1, `sample_actions` (prefill included), M = {lat['num_drafts']}, "
                  f"{lat['frames']} held-out frames x {lat['rounds']} rounds, variants interleaved "
                  f"(load {lat['machine']['load_avg_1min_start']} .. {lat['machine']['load_avg_1min_end']}):", "",
                  common.markdown_table(["variant", "median ms", "mean ms", "p90 ms", "median / flow M"],
                                        [[k, f"{v['median_ms']:.1f}", f"{v['mean_ms']:.1f}", f"{v['p90_ms']:.1f}",
                                          f"{v['median_vs_flow_M']:.2f}"] for k, v in lat["variants"].items()]), ""]
    if "sim" in result:
        sim = result["sim"]
        lines += [f"Simulation: MetaWorld, {len(sl.TASKS)} tasks x {result['sim_episodes']} seeds (from "
                  f"{result['sim_start_seed']}), <= {result['sim_max_steps']} steps, same (task, seed) episodes for "
                  "every variant:", "",
                  common.markdown_table(["variant", "successes", "rate", "Wilson 95%"],
                                        [[k, f"{m['successes']}/{m['episodes']}", f"{m['success_rate']:.2f}",
                                          f"[{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}]"]
                                         for k, m in sim["modes"].items()]), "",
                  common.markdown_table(["paired difference", "points [95% CI]"],
                                        [[k, f"{d['points']:+.0f} [{d['ci95_points'][0]:+.0f}, "
                                             f"{d['ci95_points'][1]:+.0f}]"]
                                         for k, d in sim["paired_differences"].items()]), ""]
    return "\n".join(lines)


def train_summary(log: Path) -> dict:
    """First and last logged losses of the fine-tuning run (LeRobot's log lines) and its wall time."""
    import re

    text = log.read_text() if log.exists() else ""
    rows = [dict(re.findall(r"(\w+):([0-9.e+-]+)", line.split("ot_train.py")[-1]))
            for line in text.splitlines() if " step:" in line and "loss:" in line]
    keys = ("step", "loss", "loss_ar", "loss_fm", "loss_mdm", "mdm_token_acc")
    return {"first": {k: rows[0].get(k) for k in keys} if rows else None,
            "last": {k: rows[-1].get(k) for k in keys} if rows else None, "wall_s": sl.train_seconds(log)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["convert", "train", "heldout", "latency", "sim", "report", "all"])
    p.add_argument("--sweep", type=Path, default=Path("outputs/verification_sweep"),
                   help="the verification sweep's folder (dataset/, train/checkpoints/): read only")
    p.add_argument("--out", type=Path, default=Path("outputs/masked_sweep"))
    p.add_argument("--steps", type=int, default=800, help="fine-tuning steps of the drafter=both checkpoint")
    p.add_argument("--save-freq", type=int, default=400)
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--max-frames", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency-frames", type=int, default=16)
    p.add_argument("--latency-rounds", type=int, default=2)
    p.add_argument("--sim-episodes", type=int, default=3, help="seeds per task (paired across variants)")
    p.add_argument("--sim-start-seed", type=int, default=1000)
    p.add_argument("--sim-max-steps", type=int, default=150)
    p.add_argument("--results", type=Path, default=sl.RESULTS_DIR / "masked_sweep")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.stage in ("convert", "train", "all"):
        stage_convert(args.sweep, out)
    if args.stage in ("train", "all"):
        stage_train(args.sweep, out, args.steps, args.save_freq)
    if args.stage in ("latency", "all"):
        info = common.machine_info("cpu")
        lat = stage_latency(out, args)
        common.write_json(out / "latency.json", {"machine": common.finish_machine_info(info), **lat})
    if args.stage in ("sim", "all"):
        stage_sim(out, args)
    if args.stage in ("heldout", "report", "all"):
        info = common.machine_info("cpu")
        result = {"benchmark": "masked_sweep", "command": " ".join(["python", *sys.argv]), "machine": info,
                  "steps": args.steps, "num_drafts": args.num_drafts,
                  "train_command": (out / "train_command.txt").read_text().strip(),
                  "train_summary": train_summary(out / "train.log"), "heldout": stage_heldout(out, args),
                  "sim_episodes": args.sim_episodes, "sim_start_seed": args.sim_start_seed,
                  "sim_max_steps": args.sim_max_steps}
        if (out / "latency.json").exists():
            result["latency"] = json.loads((out / "latency.json").read_text())
        if (out / "sim.json").exists():
            result["sim"] = json.loads((out / "sim.json").read_text())
        common.finish_machine_info(info)
        result = json.loads(json.dumps(result, default=str))
        common.write_outputs(args.results, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
