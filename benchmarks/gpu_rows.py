"""The GPU rows of the targets in one short run: per-chunk latency of ADVLA's modes against LeRobot's SmolVLA, and
training throughput, at SmolVLM2-500M size, bf16, on one GPU.

    PYTHONUNBUFFERED=1 python benchmarks/gpu_rows.py --out $OUT/gpu_rows_cuda_smolvlm2-500m       # GPU, ~2-4 min
    python benchmarks/gpu_rows.py --vlm-path /models/SmolVLM2-500M-Video-Instruct                 # real VLM weights
    python benchmarks/gpu_rows.py --device cpu --backbone tiny --rounds 2 --warmup 1              # CPU smoke

Backbone. `--vlm-path <folder>` builds both policies from a local SmolVLM folder with its weights
(`load_vlm_weights=True`); nothing is downloaded. Without it, `--backbone smolvlm2-500m` writes a folder with
SmolVLM2-500M's architecture (`common.SMOLVLM2_500M`: SmolLM2-360M text model, SigLIP-B/16-512 vision tower,
pixel shuffle 4) and the real SmolLM2 tokenizer, and both policies are random-initialized from it; `--backbone tiny`
writes the same kind of folder at the tiny preset's sizes (the CPU smoke). For a fixed number of tokens a forward
costs the same on random and trained weights; ADVLA's expert is random-init in every case.

What is timed, batch 1, one chunk per call, on a batch already through each policy's preprocessor (latency.py's
variants, `--drafts 8`): `adv M=8` (4 Euler steps), its phases (prefill / draft / render / verify / select and the
verify compute floor), `adv M=8 grammar_mean`, `diffusion` (one draft), `ar@T=<n>` (AR decoding teacher-forced on
the median draft text: n grammar-constrained steps; free decoding is not timed, as its length on an untrained LM is
arbitrary), and SmolVLA with 10 flow steps with all text layers (`smolvla 10 steps`, the matched baseline) and
with its default first 16 (a detail). `--warmup` untimed rounds, then `--rounds` timed rounds; each round calls
every variant once in a fresh seeded random order (`common.interleaved_timings`). Medians are over rounds, ratios
are ratios of medians. Training: LeRobot's `update_policy` step of ADVLA and of SmolVLA (VLM unfrozen), bf16
autocast, interleaved the same way (train_throughput.py's steps); samples/s = batch / median step.

`--max-seconds` bounds the timed rounds (latency rounds stop at 60% of it, training steps at 85%, counted from the
start); the rounds actually run are recorded. Writes <out>.json and <out>.md (default
benchmarks/results/gpu_rows_<device>_<backbone>); the JSON records the commit, whether the tree was clean, the GPU,
the driver and the torch / CUDA versions.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import latency  # noqa: E402
import train_throughput  # noqa: E402

logger = logging.getLogger("gpu_rows")

M = 8  # the targets are stated at M = 8
SMOLVLA_MATCHED = "smolvla 10 steps"  # all text layers: the baseline of the `adv <= SmolVLA` target
ADV_MS_TARGET = 25.0  # ms per chunk, `adv` M=8 on an H100 at SmolVLM2-500M size


# ---- where it ran -----------------------------------------------------------------------------------------------


def _git(*argv: str) -> str | None:
    try:
        out = subprocess.run(["git", *argv], cwd=common.REPO_ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_state() -> dict:
    """The commit and whether the tree is clean (`git status --porcelain`, untracked files included), read at start.

    Without a git checkout (a copied tree) the commit comes from `ADVLA_GIT_COMMIT` if set, else it is None.
    """
    full = _git("rev-parse", "HEAD")
    if full is None:
        return {"git_commit_full": os.environ.get("ADVLA_GIT_COMMIT"), "git_tree_clean": None,
                "git_commit_source": "ADVLA_GIT_COMMIT" if os.environ.get("ADVLA_GIT_COMMIT") else "unknown (no git)"}
    status = _git("status", "--porcelain") or ""
    lines = status.splitlines()
    return {"git_commit_full": full, "git_tree_clean": not lines, "git_status": lines[:30],
            "git_commit_source": "git"}


def machine(device: torch.device) -> dict:
    """`common.machine_info` plus the git state, Python, CUDA / cuDNN, the GPU's memory and capability, the driver."""
    info = common.machine_info(str(device))
    info.update(git_state())
    if info.get("git_commit") is None and info.get("git_commit_full"):
        info["git_commit"] = info["git_commit_full"][:7]
    info.update(python=platform.python_version(), torch_cuda=torch.version.cuda, cuda_available=torch.cuda.is_available())
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1),
                    gpu_capability=f"{props.major}.{props.minor}", gpu_count=torch.cuda.device_count(),
                    cudnn=torch.backends.cudnn.version())
        try:
            smi = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=20)
            info["nvidia_driver"] = smi.stdout.strip().splitlines()[0] if smi.returncode == 0 and smi.stdout else None
        except (OSError, subprocess.SubprocessError, IndexError):
            info["nvidia_driver"] = None
    return info


# ---- timing -----------------------------------------------------------------------------------------------------


def timed_rounds(fns: dict, *, rounds: int, warmup: int, device: torch.device, deadline: float) -> dict[str, list[float]]:
    """`common.interleaved_timings`, one round at a time (round r in the order of seed r), stopping once
    `time.monotonic()` passes `deadline` (at least one timed round always runs)."""
    common.interleaved_timings(fns, reps=0, warmup=warmup, device=device)
    out: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(rounds):
        if r and time.monotonic() > deadline:
            logger.warning("stopped after %d of %d rounds: --max-seconds share reached", r, rounds)
            break
        for name, secs in common.interleaved_timings(fns, reps=1, warmup=0, device=device, seed=r).items():
            out[name] += secs
    return out


# ---- the latency rows -------------------------------------------------------------------------------------------


def latency_args(args) -> SimpleNamespace:
    """The fields latency.py's builders and `latency.assemble` / `latency.targets` read."""
    return SimpleNamespace(checkpoint=None, drafts=[M], ar_max_tokens=None, skip_smolvla=False, skip_memory=args.skip_memory,
                           smolvla_steps=args.smolvla_steps, num_steps=args.num_steps, task=args.task,
                           advla_backbone="folder", reps=args.rounds, warmup=args.warmup)


def advla_backbone(args, setup: common.PolicySetup) -> dict:
    return {"vlm_model_name": str(setup.folder), "load_vlm_weights": bool(args.vlm_path)}


def run_latency(args, setup: common.PolicySetup, device: torch.device, deadline: float) -> dict:
    """latency.py's variants (M = 8, free `ar` left out) timed in interleaved rounds; latency.py's result dict."""
    largs = latency_args(args)
    t0 = time.perf_counter()
    policy, pre = common.build_advla(setup, num_steps=args.num_steps, **advla_backbone(args, setup))
    batch = pre(setup.features.raw_batch(1, seed=0, task=args.task))
    smolvla = {}
    for layers in [None] + ([16] if common.text_layers(setup) > 16 else []):
        sv, sv_pre = build_smolvla(args, setup, num_vlm_layers=layers, num_steps=args.smolvla_steps)
        name = SMOLVLA_MATCHED.replace("10", str(args.smolvla_steps)) + (f" ({layers} VLM layers, its default)" if layers else "")
        smolvla[name] = (sv, sv_pre(setup.features.raw_batch(1, seed=0, task=args.task)), sv_pre)
    build_s = time.perf_counter() - t0
    inputs = tuple(policy.prepare_inputs(batch))
    latency.check_recipe_matches(policy, inputs, latency.draft_noise(largs, 1, M, setup.chunk_size,
                                                                     policy.model.action_dim, device))
    clocks: dict[int, latency.PhaseClock] = {}
    fns = latency.build_variants(largs, setup, device, policy, batch, inputs, clocks, smolvla, [])
    fns.pop("ar")  # free decoding of an untrained LM: arbitrary length; `ar@T=` is the fixed-length row
    info_load = common.load_average()
    t0 = time.perf_counter()
    timings = timed_rounds(fns, rounds=args.rounds, warmup=args.warmup, device=device, deadline=deadline)
    timing_s = time.perf_counter() - t0
    largs.reps = len(timings[f"adv M={M}"])
    untimed = {n: f for n, f in fns.items() if not n.endswith("phases")}
    memory = latency.measure_memory(largs, untimed, device)
    ar_t = next(n for n in fns if n.startswith("ar@T="))
    ar_info = {"tokens": [int(ar_t.split("=")[1])], "valid": ["teacher-forced"],
               "text": "not timed: free decoding of a random-init LM has an arbitrary length"}
    sizes = latency.model_sizes(policy, smolvla)
    info = {"load_avg_1min_before_timing": info_load}
    result = latency.assemble(largs, setup, info, timings, clocks, memory, ar_info, sizes, build_s, timing_s, [])
    del policy, smolvla, fns, untimed
    return result


def build_smolvla(args, setup: common.PolicySetup, **kwargs):
    """`common.build_smolvla`, reading the folder's weights when --vlm-path is given."""
    if not args.vlm_path:
        return common.build_smolvla(setup, **kwargs)
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    cfg = common.smolvla_config(setup, load_vlm_weights=True, **kwargs)
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg)
    if setup.dtype == "bfloat16":
        policy.model.vlm_with_expert.vlm.to(torch.bfloat16)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=None)
    return policy.to(setup.device).eval(), pre


# ---- the training rows ------------------------------------------------------------------------------------------


def run_training(args, setup: common.PolicySetup, device: torch.device, deadline: float) -> dict:
    """train_throughput.py's steps (LeRobot's `update_policy`, bf16 autocast with --dtype bfloat16), interleaved."""
    from accelerate import Accelerator

    accelerator = Accelerator(cpu=device.type == "cpu", mixed_precision="bf16" if args.dtype == "bfloat16" else "no")
    tsetup = common.PolicySetup(size=setup.size, features=setup.features, chunk_size=setup.chunk_size,
                                device=setup.device, dtype="float32", folder=setup.folder)  # weights fp32, autocast
    raw = tsetup.features.raw_batch(args.train_batch_size, chunk_size=tsetup.chunk_size, seed=0)
    advla, advla_pre = common.build_advla(tsetup, **advla_backbone(args, tsetup))
    smolvla, smolvla_pre = build_smolvla(args, tsetup, train_vlm=True)
    policies = {"advla": advla.train(), "smolvla": smolvla.train()}
    batches = {"advla": advla_pre(dict(raw)), "smolvla": smolvla_pre(dict(raw))}
    steps = {name: train_throughput.make_step(p, batches[name], accelerator) for name, p in policies.items()}
    t0 = time.perf_counter()
    timings = timed_rounds(steps, rounds=args.train_rounds, warmup=args.train_warmup, device=device, deadline=deadline)
    timing_s = time.perf_counter() - t0
    memory = ({} if args.skip_memory or device.type != "cuda"
              else {n: common.peak_memory_mb(fn, device) for n, fn in steps.items()})
    rows = {}
    for name, secs in timings.items():
        summary = common.summarize(secs)
        rows[name] = {"step": summary, "samples_per_s": args.train_batch_size / (summary["median_ms"] / 1e3),
                      **train_throughput.trainable(policies[name]), **({"memory": memory[name]} if name in memory else {})}
    ratio = rows["advla"]["samples_per_s"] / rows["smolvla"]["samples_per_s"]
    return {"batch_size": args.train_batch_size, "rounds": len(timings["advla"]), "warmup": args.train_warmup,
            "autocast": "bf16" if args.dtype == "bfloat16" else "none", "rows": rows, "timing_s": timing_s,
            "targets": {"advla_over_smolvla_throughput": {"value": ratio, "target": ">= 0.8", "met": ratio >= 0.8,
                                                          "baseline": "smolvla"}}}


# ---- targets ----------------------------------------------------------------------------------------------------


def _ratio_rows(name: str, rows: dict) -> tuple[str | None, str | None]:
    """(numerator row, baseline row) of one of latency.py's ratio targets: value = numerator / baseline medians."""
    if name.startswith("verify_over_"):  # medians of the phases of `adv M=8`'s recipe
        return "adv M=8 phases: verify", "adv M=8 phases: " + ("lm_forward_floor" if "lm_forward" in name else "verify_floor")
    if name.endswith("_over_adv_M8"):
        return name[: -len("_over_adv_M8")], f"adv M={M}"
    if name.startswith("adv_M8_over_"):
        return f"adv M={M}", name[len("adv_M8_over_"):]
    return None, None


def gpu_targets(lat: dict, setup: common.PolicySetup, info: dict) -> dict:
    """latency.py's targets at M = 8, each with its numerator and baseline row (value = numerator median / baseline
    median), plus `adv` M=8 <= 25 ms; `applies` says whether the run is the one the target is stated for (a GPU,
    SmolVLM2-500M size; for the 25 ms, an H100)."""
    on_gpu = setup.device.startswith("cuda") and setup.size == "smolvlm2-500m"
    out = {}
    for name, t in lat["targets"].items():
        if name.startswith("latency_vs_M"):
            continue
        numerator, baseline = _ratio_rows(name, lat["rows"])
        out[name] = {**t, "numerator": numerator, "baseline": baseline, "applies": on_gpu}
    adv = lat["rows"][f"adv M={M}"]["total"]["median_ms"]
    out["adv_M8_ms"] = {"value": adv, "target": f"<= {ADV_MS_TARGET:g} ms (H100, smolvlm2-500m)",
                        "met": adv <= ADV_MS_TARGET, "numerator": f"adv M={M}", "baseline": None,
                        "applies": on_gpu and "H100" in str(info.get("gpu", ""))}
    return out


# ---- the run ----------------------------------------------------------------------------------------------------


def run(args) -> dict:
    t_start = time.monotonic()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = common.resolve_device(args.device)
    info = machine(device)
    size = "tiny" if args.backbone == "tiny" else "smolvlm2-500m"
    with tempfile.TemporaryDirectory(prefix="advla_gpu_rows_") as tmp:
        setup = common.PolicySetup(size=size, chunk_size=args.chunk_size, device=str(device), dtype=args.dtype)
        image = common.NATIVE_IMAGE_SIZE[size]
        if args.vlm_path:
            setup.folder = Path(args.vlm_path)
            vision = json.loads((setup.folder / "config.json").read_text()).get("vision_config", {})
            image = int(vision.get("image_size", image))
        else:
            common.prepare_folder(setup, Path(tmp))
        setup.features = common.Features.with_cameras(args.cameras, image_size=image, state_dim=args.state_dim,
                                                      action_dim=args.action_dim)
        lat = run_latency(args, setup, device, deadline=t_start + 0.60 * args.max_seconds)
        if device.type == "cuda":
            torch.cuda.empty_cache()
        train = None if args.skip_train else run_training(args, setup, device, deadline=t_start + 0.85 * args.max_seconds)
    info["load_avg_1min_before_timing"] = lat["machine"]["load_avg_1min_before_timing"]
    common.finish_machine_info(info)
    lat["machine"] = info
    result = {
        "benchmark": "gpu_rows",
        "command": " ".join(["python", *sys.argv]),
        "machine": info,
        "setup": {**lat["setup"], "backbone": args.backbone, "vlm_path": args.vlm_path,
                  "vlm_weights": "pretrained (--vlm-path)" if args.vlm_path else "random init from the architecture",
                  "rounds_asked": args.rounds, "rounds_done": lat["setup"]["reps"], "num_drafts": M,
                  "ar": f"teacher-forced at T={lat['ar_decoding']['tokens'][0]} tokens (the median draft text); "
                        "free decoding not timed"},
        "model_sizes": lat["model_sizes"],
        "rows": lat["rows"],
        "targets": gpu_targets(lat, setup, info),
        "training": train,
        "build_s": lat["build_s"],
        "latency_timing_s": lat["timing_s"],
        "elapsed_s": time.monotonic() - t_start,
    }
    result["ar_decoding"] = lat["ar_decoding"]
    return result


# ---- output -----------------------------------------------------------------------------------------------------


def _met(t: dict) -> str:
    return "" if t.get("met") is None else ("yes" if t["met"] else "no")


def render_markdown(result: dict) -> str:
    s, rows, info = result["setup"], result["rows"], result["machine"]
    vers = (f"python {info.get('python')}, torch {info['torch']} (CUDA {info.get('torch_cuda')}), "
            f"transformers {info['transformers']}, lerobot {info.get('lerobot')}")
    where = (f"GPU {info['gpu']} ({info.get('gpu_memory_gib')} GiB, driver {info.get('nvidia_driver')})"
             if "gpu" in info else f"{info['cpu']} ({info['cpu_count']} cores, torch threads {info['torch_threads']})")
    clean = {True: "clean tree", False: "tree NOT clean", None: "tree state unknown"}[info.get("git_tree_clean")]
    header = ["variant", "median ms", "p90 ms", "n", "prefill ms", "draft ms", "render ms", "verify ms",
              "lm_forward_floor ms", "action tokens", "peak extra MiB"]
    table = []
    for name, row in rows.items():
        ph = row.get("phases", {})
        table.append([name, row["total"]["median_ms"], row["total"]["p90_ms"], row["total"]["n"],
                      *[ph[p]["median_ms"] if p in ph else "" for p in
                        ("prefill", "draft", "render", "verify", "lm_forward_floor")],
                      row.get("action_tokens", ""), row["memory"]["peak_extra_mb"] if "memory" in row else ""])
    trows = [[n, t["value"], t.get("baseline") or "", t["target"], _met(t), "yes" if t.get("applies") else "no"]
             for n, t in result["targets"].items()]
    lines = [
        f"# GPU rows: `{s['backbone']}` backbone ({s['vlm_weights']}), device `{s['device']}`, {s['dtype']}",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {where}, device `{info['device']}`; {vers}; commit {info.get('git_commit_full') or info.get('git_commit')} "
        f"({clean}); load average (1 min) {info['load_avg_1min_start']} at start / {info.get('load_avg_1min_end')} at end.",
        "",
        f"Batch 1, chunk {s['chunk_size']}, cameras {s['cameras']} at {s['image_size']} px, state {s['state_dim']}, "
        f"action {s['action_dim']}; ADVLA M = {s['num_drafts']}, {s['num_steps']} Euler steps; SmolVLA "
        f"{s['smolvla_steps']} flow steps; {s['rounds_done']} timed rounds (of {s['rounds_asked']} asked) after "
        f"{s['warmup']} warm-up rounds, interleaved; draft inputs: {s['draft_inputs']}; ar: {s['ar']}.",
        "",
        common.markdown_table(header, table),
        "",
        "Ratios are ratios of medians (value = row / baseline); `applies`: the run is the one the target is stated for.",
        "",
        common.markdown_table(["target / ratio", "value", "baseline", "threshold", "met", "applies"], trows),
        "",
    ]
    tr = result["training"]
    if tr:
        t = tr["targets"]["advla_over_smolvla_throughput"]
        lines += [
            f"Training: LeRobot's `update_policy`, batch {tr['batch_size']}, autocast {tr['autocast']}, "
            f"{tr['rounds']} interleaved steps per policy after {tr['warmup']} warm-up steps.",
            "",
            common.markdown_table(
                ["policy", "samples/s", "step median ms", "step p90 ms", "trainable params (M)", "peak extra MiB"],
                [[n, r["samples_per_s"], r["step"]["median_ms"], r["step"]["p90_ms"], r["trainable_params"] / 1e6,
                  r["memory"]["peak_extra_mb"] if "memory" in r else ""] for n, r in tr["rows"].items()]),
            "",
            f"ADVLA / SmolVLA throughput: **{t['value']:.3g}** (target {t['target']}: {'met' if t['met'] else 'not met'}).",
            "",
        ]
    lines += ["Model sizes: " + "; ".join(f"{k}: {v['params'] / 1e6:.1f} M params, vocabulary {v.get('vocab', '?')}"
                                          for k, v in result["model_sizes"].items()),
              "", f"Elapsed {result['elapsed_s']:.0f} s (build {result['build_s']:.0f} s).", ""]
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--backbone", choices=["smolvlm2-500m", "tiny"], default="smolvlm2-500m",
                   help="architecture of the random-init backbone folder (ignored with --vlm-path)")
    p.add_argument("--vlm-path", help="a local SmolVLM folder with weights (config, processor, tokenizer, safetensors)")
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--num-steps", type=int, default=4, help="ADVLA Euler steps")
    p.add_argument("--smolvla-steps", type=int, default=10)
    p.add_argument("--chunk-size", type=int, default=10)
    p.add_argument("--cameras", type=int, default=1)
    p.add_argument("--state-dim", type=int, default=8)
    p.add_argument("--action-dim", type=int, default=7)
    p.add_argument("--task", default="pick up the red cube and place it in the bowl")
    p.add_argument("--train-batch-size", type=int, default=8)
    p.add_argument("--train-rounds", type=int, default=8)
    p.add_argument("--train-warmup", type=int, default=2)
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--max-seconds", type=float, default=420.0,
                   help="time bound: latency rounds stop at 60%% of it, training steps at 85%% (from the start)")
    p.add_argument("--out", type=Path, help="output stem (default benchmarks/results/gpu_rows_<device>_<backbone>)")
    args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.vlm_path and not (Path(args.vlm_path) / "config.json").is_file():
        p.error(f"--vlm-path must be a local SmolVLM folder with a config.json; got {args.vlm_path!r} (no download is "
                "attempted). Leave it out to time a random-init model of SmolVLM2-500M's architecture.")
    if args.vlm_path:
        args.backbone = "smolvlm2-500m"
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    out = args.out or common.RESULTS_DIR / f"gpu_rows_{torch.device(args.device).type}_{args.backbone}"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
