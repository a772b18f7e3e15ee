"""The flow-matching drafter against what a user would pick instead (LeRobot's SmolVLA), offline, on the CPU.

    python experiments/expert_sweep.py sampler  --sweep outputs/verification_sweep --out outputs/expert_sweep
    python experiments/expert_sweep.py steps    --sweep outputs/verification_sweep --out outputs/expert_sweep \
        --euler-steps 1,2,4
    python experiments/expert_sweep.py train    --sweep outputs/verification_sweep --out outputs/expert_sweep \
        --variant layers --overrides=--policy.expert_context=layers
    python experiments/expert_sweep.py compare  --sweep outputs/verification_sweep --out outputs/expert_sweep
    python experiments/expert_sweep.py report   --sweep outputs/verification_sweep --out outputs/expert_sweep

Everything reuses `verification_sweep.py`'s data and protocol: its multi-task MetaWorld dataset (`--sweep`), its
held-out frames (`load_heldout_batches`: 256 frames of the 8 held-out episodes), its SmolVLA checkpoint, its ADVLA
training recipe (`train_command`), MSE in raw action units through each policy's own postprocessor, and the 95%
bootstrap over episodes (`cluster_ci`). SmolVLA is re-run here on the same frames in the same loop, so every
difference is paired frame by frame.

Stages (each writes JSON into --out; `report` assembles them into experiments/results/expert_sweep.{json,md}):
- `sampler`: no retraining. On the sweep's final ADVLA checkpoint, `diffusion`, `adv` (paper argmin) and
  `draft_mean` held-out chunk MSE vs the number of Euler steps (`num_steps`) and the noise temperature (the
  initial noise times T), the same M noises per frame under every setting;
- `steps`: few Euler steps (1, 2, 4) with the M drafts' spread: one step from pure noise must land every draft on
  the same chunk (the expert's E[a | obs]) if training and sampling share the time convention;
- `train`: the sweep's exact `lerobot-train` recipe plus `--overrides` (e.g. `--policy.expert_context=layers`),
  into <out>/<variant>/train, with its wall time and the box load before/after;
- `compare`: the sweep's ADVLA checkpoint and every trained variant, at the final step, against SmolVLA.
"""

from __future__ import annotations

import argparse
import json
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

RULES = ("adv (paper argmin)", "diffusion", "draft_mean")


def smolvla_rows(sweep: Path, batches: list[dict], seed: int, cache: Path) -> np.ndarray:
    """`smolvla_mse_rows`, computed once per (frames, seed) and kept in `cache` (an .npz) for the next stage."""
    frames = np.concatenate([b["index"].numpy() for b in batches])
    if cache.exists():
        kept = np.load(cache)
        if np.array_equal(kept["frames"], frames) and int(kept["seed"]) == seed:
            return kept["mse"]
    mse = smolvla_mse_rows(sweep, batches, seed)
    np.savez(cache, frames=frames, seed=seed, mse=mse)
    return mse


@torch.no_grad()
def smolvla_mse_rows(sweep: Path, batches: list[dict], seed: int) -> np.ndarray:
    """SmolVLA's (the sweep's checkpoint) per-frame raw MSE on `batches`; its own sampler noise, seeded."""
    policy, pre, post = sl.load_smolvla(sweep / "smolvla_train" / "checkpoints" / "last" / "pretrained_model")
    torch.manual_seed(seed)
    return torch.cat([sl.raw_chunk_mse(post(policy.predict_action_chunk(pre(dict(raw)))), raw["action"],
                                       raw["action_is_pad"]) for raw in batches]).numpy()


@torch.no_grad()
def advla_rows(checkpoint: Path, batches: list[dict], settings: dict[str, dict], num_drafts: int,
               seed: int, spreads: dict | None = None) -> dict[str, np.ndarray]:
    """Per-frame raw MSE of `diffusion`, `adv` (paper argmin) and `draft_mean` under each setting
    ({name: {"num_steps": k, "temperature": T}}; missing keys: the checkpoint's own num_steps, T = 1).

    `sample_actions`' own steps, shared where they coincide: one `prefill` per batch (independent of the
    sampler), per setting one `draft_with_confidence` of the M drafts, then `verify_and_select` (argmin) and
    the draft mean; `diffusion` is the first draft (its noise is the first draft's: `sample_actions(mode=
    "diffusion", noise=noise[:, :1])` computes the same chunk, drafts being independent given their noise).
    One generator (seeded like the sweep's `stage_smolvla_heldout`) draws one (B, M, H, A) noise per batch,
    shared by every setting (times T). Returns {"<setting> <rule>": (N,)}; `spreads`, when given, receives
    {"<setting>": (N,)} the M drafts' mean pairwise squared distance (normalized units, `draft_spread`).
    """
    from lerobot_policy_advla.verifier import draft_spread

    from lerobot.policies.factory import make_pre_post_processors
    from studylib import load_policy

    policy, pre = load_policy(checkpoint, "cpu")
    _, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    cfg, model = policy.config, policy.model
    default_selection = cfg.selection
    gen = torch.Generator().manual_seed(seed)
    rows: dict[str, list] = {}
    cfg.selection = "argmin"
    try:
        for raw in batches:
            target, is_pad = raw["action"], raw["action_is_pad"]
            b = pre(dict(raw))
            prefix = model.prefill(*policy.prepare_inputs(b))
            noise = torch.randn(target.shape[0], num_drafts, *target.shape[1:], generator=gen)
            for sname, s in settings.items():
                drafts, conf = model.draft_with_confidence(cfg.drafter, prefix, num_drafts,
                                                           noise=noise * s.get("temperature", 1.0),
                                                           num_steps=s.get("num_steps"))
                chunks = {"adv (paper argmin)": model.verify_and_select(prefix, drafts, confidence=conf).actions,
                          "diffusion": drafts[:, 0], "draft_mean": drafts.mean(1)}
                for rname, chunk in chunks.items():
                    rows.setdefault(f"{sname} {rname}", []).append(sl.raw_chunk_mse(post(chunk), target, is_pad))
                if spreads is not None:
                    spreads.setdefault(sname, []).append(draft_spread(drafts))
    finally:
        cfg.selection = default_selection
    if spreads is not None:
        spreads.update({k: torch.cat(v).numpy() for k, v in spreads.items()})
    return {k: torch.cat(v).numpy() for k, v in rows.items()}


def paired_summary(rows: dict[str, np.ndarray], base: np.ndarray, episodes: np.ndarray) -> dict:
    """Mean of each row, and its paired difference to `base` (SmolVLA) with a 95% CI over episodes."""
    return {k: {"mse": float(v.mean()), "minus_smolvla": float((v - base).mean()),
                "ci95_episodes": sl.cluster_ci(v - base, episodes)} for k, v in rows.items()}


def heldout(sweep: Path, args) -> tuple[list[dict], np.ndarray]:
    from lerobot.configs.policies import PreTrainedConfig

    chunk = PreTrainedConfig.from_pretrained(sl.checkpoint_dir(sweep, args.steps)).chunk_size
    batches = sl.load_heldout_batches(sweep, chunk, args.max_frames, args.batch_size)
    return batches, np.concatenate([b["episode_index"].numpy() for b in batches])


def stage_sampler(args) -> dict:
    """Euler steps x noise temperature on the sweep's final checkpoint, paired with SmolVLA."""
    batches, episodes = heldout(args.sweep, args)
    settings = {f"steps={k} T={t:g}": {"num_steps": k, "temperature": t} for k in args.euler_steps for t in (1.0,)}
    settings |= {f"steps={args.euler_steps[0]} T={t:g}": {"num_steps": args.euler_steps[0], "temperature": t}
                 for t in args.temperatures}
    t0 = time.perf_counter()
    base = smolvla_rows(args.sweep, batches, args.seed, args.out / "smolvla_rows.npz")
    rows = advla_rows(sl.checkpoint_dir(args.sweep, args.steps), batches, settings, args.num_drafts, args.seed)
    return {"checkpoint": str(sl.checkpoint_dir(args.sweep, args.steps)), "frames": int(base.size),
            "smolvla_mse": float(base.mean()), "settings": settings, "rows": paired_summary(rows, base, episodes),
            "seconds": time.perf_counter() - t0}


def stage_steps(args) -> dict:
    """Few Euler steps on the sweep's final checkpoint, with the drafts' spread: the sampler check of the time
    convention. For x_t = t * noise + (1 - t) * a, the exact velocity at t = 1 is noise - E[a | obs], so ONE Euler
    step from t = 1 lands on E[a | obs] whatever the noise: 1-step drafts must (nearly) coincide (spread ~ 0) and
    score like the mean of many drafts. A mirrored time convention (the expert trained with t = 0 as noise)
    would leave them spread out. More steps then trade that mean for samples of the learned distribution."""
    batches, episodes = heldout(args.sweep, args)
    settings = {f"steps={k} T=1": {"num_steps": k} for k in args.euler_steps}
    t0 = time.perf_counter()
    base = smolvla_rows(args.sweep, batches, args.seed, args.out / "smolvla_rows.npz")
    spreads: dict = {}
    rows = advla_rows(sl.checkpoint_dir(args.sweep, args.steps), batches, settings, args.num_drafts, args.seed,
                      spreads=spreads)
    return {"checkpoint": str(sl.checkpoint_dir(args.sweep, args.steps)), "frames": int(base.size),
            "smolvla_mse": float(base.mean()), "settings": settings, "rows": paired_summary(rows, base, episodes),
            "spread": {k: {"mean": float(v.mean()), "median": float(np.median(v))} for k, v in spreads.items()},
            "seconds": time.perf_counter() - t0}


def stage_train(args) -> dict:
    """The sweep's ADVLA recipe plus `--overrides`, into <out>/<variant>/train (log and command beside it)."""
    import subprocess

    run = args.out / args.variant
    run.mkdir(parents=True, exist_ok=True)
    cmd = sl.train_command(args.sweep, args.steps, args.save_freq)
    cmd = [c for c in cmd if not c.startswith("--output_dir=")] + [*args.overrides, f"--output_dir={run / 'train'}"]
    (run / "train_command.txt").write_text(" ".join(cmd) + "\n")
    load0, t0 = os.getloadavg(), time.perf_counter()
    with open(run / "train.log", "wb") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True,
                       env={**os.environ, "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1"})
    info = {"variant": args.variant, "overrides": args.overrides, "command": " ".join(cmd),
            "wall_s": time.perf_counter() - t0, "loadavg_start": load0, "loadavg_end": os.getloadavg()}
    common.write_json(run / "train.json", info)
    return info


BASELINE = "baseline (expert_context=final, the sweep's run)"


def variant_checkpoint(args, variant: str) -> Path:
    if variant == BASELINE:
        return sl.checkpoint_dir(args.sweep, args.steps)
    return args.out / variant / "train" / "checkpoints" / f"{args.steps:06d}" / "pretrained_model"


def stage_compare(args) -> dict:
    """At step --steps (the same point of the same lr schedule in every run): the sweep's checkpoint and every
    variant trained under --out that has reached it, against SmolVLA (always its final, 3000-step checkpoint)."""
    batches, episodes = heldout(args.sweep, args)
    variants = [BASELINE, *sorted(p.parent.name for p in args.out.glob("*/train_command.txt")
                                  if variant_checkpoint(args, p.parent.name).exists())]
    base = smolvla_rows(args.sweep, batches, args.seed, args.out / "smolvla_rows.npz")
    rows, per_variant = {}, {}
    for v in variants:
        r = advla_rows(variant_checkpoint(args, v), batches, {v: {}}, args.num_drafts, args.seed)
        rows |= r
        per_variant[v] = r
    np.savez(args.out / f"compare_{args.steps:06d}_rows.npz", smolvla=base, episodes=episodes,
             **{k.replace(" ", "_"): v for k, v in rows.items()})  # per frame, for any later paired analysis
    out = {"steps": args.steps, "frames": int(base.size), "smolvla_mse": float(base.mean()), "rows": paired_summary(rows, base, episodes),
           "train": {v: train_info(args, v) for v in variants}, "minus_baseline": {}}
    for v in variants[1:]:  # paired variant - baseline, per rule
        for rname in RULES:
            d = per_variant[v][f"{v} {rname}"] - per_variant[variants[0]][f"{variants[0]} {rname}"]
            out["minus_baseline"][f"{v} {rname}"] = {"mean": float(d.mean()),
                                                     "ci95_episodes": sl.cluster_ci(d, episodes)}
    return out


def seconds_to_step(log: Path, step: int) -> float:
    """Wall time of a lerobot-train run from its first log timestamp to its "Checkpoint policy after step N"."""
    import datetime as dt
    import re

    text = log.read_text(errors="replace")
    first = re.search(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d)", text)
    done = re.search(rf"INFO (\d{{4}}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ Checkpoint policy after step {step}\b", text)
    if not (first and done):
        return float("nan")
    t = [dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S") for m in (first, done)]
    return (t[1] - t[0]).total_seconds()


def train_info(args, variant: str) -> dict:
    """Command and wall time to reach --steps; the box load where it was recorded (`train`'s train.json, or
    the load samples `load.log` beside the run, one line per poll, if any)."""
    run = args.sweep if variant == BASELINE else args.out / variant
    info = {"command": (run / "train_command.txt").read_text().strip(),
            "wall_s_to_step": seconds_to_step(run / "train.log", args.steps)}
    if (run / "train.json").exists():
        info |= {k: v for k, v in json.loads((run / "train.json").read_text()).items() if k.startswith("loadavg")}
    if (run / "load.log").exists():
        info["load_samples"] = (run / "load.log").read_text().strip().splitlines()
    if variant == BASELINE:
        info["loadavg"] = "not recorded by the sweep"
    return info


def _load(t: dict) -> str:
    if "load_samples" in t:
        loads = [float(x.split()[1]) for x in t["load_samples"]]
        return (f"1-min load {min(loads):.1f}..{max(loads):.1f} (mean {np.mean(loads):.1f}, {len(loads)} samples, one a "
                f"minute from step ~300 to this comparison)")
    return str(t.get("loadavg_start", t.get("loadavg", "")))


def _ci(ci) -> str:
    return f"[{ci[0]:+.4f}, {ci[1]:+.4f}]"


def render_markdown(result: dict) -> str:
    lines = ["# The flow-matching drafter against SmolVLA (expert_sweep)", "",
             f"Report: `{result['command']}`; each stage's own command, commit and machine below.", ""]
    for name, part in result["stages"].items():
        lines += [f"## {name}", "", f"Command: `{part['command']}`.",
                  "", f"Machine: {common.machine_line(part['machine'])}.", "",
                  *render_stage(name, part)]
    return "\n".join(lines)


def render_stage(name: str, part: dict) -> list[str]:
    lines = []
    if name == "steps":
        s = part
        lines += [f"### Few Euler steps and the drafts' spread ({s['frames']} held-out frames, checkpoint "
                  f"`{s['checkpoint']}`)", "", "The time-convention check (`stage_steps`): one Euler step from t = 1 "
                  "lands on the expert's estimate of E[a | obs] whatever the noise, so 1-step drafts must nearly "
                  "coincide. Spread = the M drafts' mean pairwise squared distance, normalized units.", "",
                  common.markdown_table(["setting", "spread (mean / median)", *(f"{r} MSE" for r in RULES)],
                                        [[k, f"{v['mean']:.2e} / {v['median']:.2e}",
                                          *(f"{s['rows'][f'{k} {r}']['mse']:.4f}" for r in RULES)]
                                         for k, v in s["spread"].items()]), ""]
    elif name == "sampler":
        s = part
        lines += [f"### Sampler settings, no retraining ({s['frames']} held-out frames, checkpoint `{s['checkpoint']}`)",
                  "", f"SmolVLA (same frames, same loop, its default 10 Euler steps): {s['smolvla_mse']:.4f}. "
                  "Raw action units; minus SmolVLA paired per frame, 95% CI over the 8 held-out episodes.", "",
                  common.markdown_table(["setting / rule", "MSE", "minus SmolVLA", "95% CI"],
                                        [[k, f"{r['mse']:.4f}", f"{r['minus_smolvla']:+.4f}", _ci(r["ci95_episodes"])]
                                         for k, r in s["rows"].items()]), ""]
    else:
        c = part
        lines += [f"### Expert variants at step {c['steps']} of the same 3000-step schedule ({c['frames']} held-out "
                  "frames)", "", f"SmolVLA (its 3000-step checkpoint; same frames, same loop): {c['smolvla_mse']:.4f}.",
                  "",
                  common.markdown_table(["variant / rule", "MSE", "minus SmolVLA", "95% CI"],
                                        [[k, f"{r['mse']:.4f}", f"{r['minus_smolvla']:+.4f}", _ci(r["ci95_episodes"])]
                                         for k, r in c["rows"].items()]), "",
                  "Variant minus the baseline ADVLA checkpoint, same noises, paired per frame:", "",
                  common.markdown_table(["variant / rule", "minus baseline", "95% CI"],
                                        [[k, f"{r['mean']:+.4f}", _ci(r["ci95_episodes"])]
                                         for k, r in c["minus_baseline"].items()]), "",
                  "Training (the sweep's recipe; wall time on the shared 2-core box, load = 1/5/15-min averages):", "",
                  common.markdown_table(["variant", f"wall s to step {c['steps']}", "box load", "command"],
                                        [[v, f"{t['wall_s_to_step']:.0f}", _load(t), f"`{t['command']}`"]
                                         for v, t in c["train"].items()]), ""]
    return lines


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["sampler", "steps", "train", "compare", "report"])
    p.add_argument("--sweep", type=Path, default=Path("outputs/verification_sweep"),
                   help="verification_sweep.py's --out: dataset, checkpoints, SmolVLA")
    p.add_argument("--out", type=Path, default=Path("outputs/expert_sweep"))
    p.add_argument("--steps", type=int, default=sl.STEPS)
    p.add_argument("--save-freq", type=int, default=sl.SAVE_FREQ)
    p.add_argument("--variant", default="layers", help="train: the run's folder name under --out")
    p.add_argument("--overrides", action="append", default=[],
                   help="train: one extra lerobot-train flag, as --overrides=--policy.x=1 (repeat for more)")
    p.add_argument("--euler-steps", type=lambda s: [int(x) for x in s.split(",")], default=[4, 10, 20])
    p.add_argument("--temperatures", type=lambda s: [float(x) for x in s.split(",")], default=[0.5, 0.8])
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--max-frames", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--results", type=Path, default=sl.RESULTS_DIR / "expert_sweep")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.stage == "train":
        stage_train(args)
        return 0
    if args.stage in ("sampler", "steps", "compare"):
        info = common.machine_info("cpu")
        res = {"sampler": stage_sampler, "steps": stage_steps, "compare": stage_compare}[args.stage](args)
        res["machine"] = common.finish_machine_info(info)
        res["command"] = " ".join(["python", *sys.argv])
        name = args.stage if args.stage != "compare" else f"compare_{args.steps:06d}"
        common.write_json(args.out / f"{name}.json", res)
        return 0
    parts = {p.stem: json.loads(p.read_text()) for p in sorted(args.out.glob("sampler.json"))
             + sorted(args.out.glob("steps.json")) + sorted(args.out.glob("compare_*.json"))}
    result = {"benchmark": "expert_sweep", "stages": parts,
              "command": " ".join(["python", *sys.argv])}
    result = json.loads(json.dumps(result, default=str))
    common.write_outputs(args.results, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
