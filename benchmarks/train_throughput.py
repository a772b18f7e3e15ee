"""Training throughput (samples/s) and peak memory of an ADVLA training step against SmolVLA's, matched size and batch.

    python benchmarks/train_throughput.py                                   # CPU, tiny backbone sizes, batch 8
    python benchmarks/train_throughput.py --device cuda --size smolvlm2-500m --dtype bfloat16 --batch-size 32

Both policies train the same parts: ADVLA with its defaults (`train_vlm=True`, vision encoder trainable) and
SmolVLA with its VLM unfrozen (`train_expert_only=False`, `freeze_vision_encoder=False`; SmolVLA itself still
freezes its last VLM layer and the LM head, which its loss never reaches). Both are built on the same backbone
sizes (ADVLA's `tiny` preset / a local SmolVLM folder of the same sizes; see common.py), cameras, resolution,
chunk length and batch size, and both steps are LeRobot's own `lerobot_train.update_policy` (forward, backward,
gradient clipping at the presets' norm, AdamW step from each config's optimizer preset) under an `Accelerator`
(bf16 autocast with --dtype bfloat16). Data loading is excluded: each policy gets a batch already through its own
preprocessor (ADVLA's action-text rendering and tokenization happen inside its forward and are timed).

Steps are interleaved (one ADVLA step, one SmolVLA step, ...) after warm-up steps; throughput = batch / median
step time. Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

logger = logging.getLogger("train_throughput")


def make_step(policy, batch, accelerator):
    """One `lerobot_train.update_policy` step of `policy` on `batch` (already preprocessed), as a closure."""
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    cfg = policy.config
    optimizer = cfg.get_optimizer_preset().build([p for p in policy.parameters() if p.requires_grad])
    policy, optimizer = accelerator.prepare(policy, optimizer)
    meters = {name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(len(batch["task"]), 1000, 10, meters, initial_step=0)
    clip = cfg.get_optimizer_preset().grad_clip_norm

    def step():
        update_policy(tracker, policy, batch, optimizer, clip, accelerator=accelerator)

    return step


def trainable(policy) -> dict:
    return {"trainable_params": sum(p.numel() for p in policy.parameters() if p.requires_grad),
            "params": common.count_params(policy)}


def run(args) -> dict:
    from accelerate import Accelerator

    if args.threads:
        torch.set_num_threads(args.threads)
    device = common.resolve_device(args.device)
    cpu_memory = None
    if device.type == "cpu" and not args.skip_memory and not args.memory_probe:  # first: no models held meanwhile
        cpu_memory = common.memory_probe(Path(__file__), args.argv)
    load = common.wait_for_quiet(args.max_load, args.wait_quiet) if not args.memory_probe else common.load_average()
    info = common.machine_info(str(device))
    accelerator = Accelerator(cpu=device.type == "cpu", mixed_precision="bf16" if args.dtype == "bfloat16" else "no")
    with tempfile.TemporaryDirectory(prefix="advla_train_tp_") as tmp:
        setup = common.PolicySetup(size=args.size, chunk_size=args.chunk_size, device=str(device), dtype="float32")
        setup.features = common.Features.with_cameras(args.cameras, image_size=common.NATIVE_IMAGE_SIZE[args.size],
                                                      state_dim=args.state_dim, action_dim=args.action_dim)
        common.prepare_folder(setup, Path(tmp))
        raw = setup.features.raw_batch(args.batch_size, chunk_size=args.chunk_size, seed=0)
        backbone = {}
        if args.advla_backbone == "folder" and setup.size == "tiny":  # the SmolVLA baseline's folder, 49k vocab
            backbone = {"vlm_model_name": str(setup.folder), "load_vlm_weights": False}
        advla, advla_pre = common.build_advla(setup, **backbone)
        smolvla, smolvla_pre = common.build_smolvla(setup, train_vlm=True)
        policies = {"advla": advla, "smolvla": smolvla}
        batches = {"advla": advla_pre(dict(raw)), "smolvla": smolvla_pre(dict(raw))}
        steps = {name: make_step(p, batches[name], accelerator) for name, p in policies.items()}
        if args.memory_probe:
            common.probe_variants(steps, device, args.memory_probe)
            return {}
        info["load_avg_1min_before_timing"] = common.load_average()
        t0 = time.perf_counter()
        timings = common.interleaved_timings(steps, reps=args.reps, warmup=args.warmup, device=device)
        timing_s = time.perf_counter() - t0
        if cpu_memory is not None:
            memory = cpu_memory
        else:
            memory = {} if args.skip_memory else {n: common.peak_memory_mb(fn, device) for n, fn in steps.items()}
        sizes = {n: trainable(p) for n, p in policies.items()}
    info["load_avg_1min_wait"] = load
    common.finish_machine_info(info)
    rows = {}
    for name, secs in timings.items():
        summary = common.summarize(secs)
        rows[name] = {"step": summary, "samples_per_s": args.batch_size / (summary["median_ms"] / 1e3),
                      **sizes[name], **({"memory": memory[name]} if name in memory else {})}
    ratio = rows["advla"]["samples_per_s"] / rows["smolvla"]["samples_per_s"]
    return {
        "benchmark": "train_throughput",
        "command": " ".join(["python", *sys.argv]),
        "machine": info,
        "setup": {"size": args.size, "advla_backbone": args.advla_backbone, "device": str(device), "dtype": args.dtype, "batch_size": args.batch_size,
                  "chunk_size": args.chunk_size, "cameras": list(setup.features.camera_keys),
                  "image_size": setup.features.image_size, "reps": args.reps, "warmup": args.warmup},
        "rows": rows,
        "targets": {"advla_over_smolvla_throughput": {"value": ratio, "target": ">= 0.8", "met": ratio >= 0.8}},
        "timing_s": timing_s,
    }


def render_markdown(result: dict) -> str:
    s = result["setup"]
    header = ["policy", "samples/s", "step median ms", "step p90 ms", "trainable params (M)", "params (M)",
              "peak extra MiB"]
    table = [[n, r["samples_per_s"], r["step"]["median_ms"], r["step"]["p90_ms"], r["trainable_params"] / 1e6,
              r["params"] / 1e6, r["memory"]["peak_extra_mb"] if "memory" in r else ""] for n, r in result["rows"].items()]
    t = result["targets"]["advla_over_smolvla_throughput"]
    return "\n".join([
        f"# Training throughput: size `{s['size']}`, device `{s['device']}`, {s['dtype']}, batch {s['batch_size']}",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}; load before timing "
        f"{result['machine']['load_avg_1min_before_timing']}.",
        "",
        f"Chunk {s['chunk_size']}, cameras {s['cameras']} at {s['image_size']} px; {s['reps']} interleaved steps per "
        f"policy after {s['warmup']} warm-up steps; LeRobot's `update_policy` step (AdamW presets, grad clipping).",
        "",
        common.markdown_table(header, table),
        "",
        f"ADVLA / SmolVLA throughput: **{t['value']:.3g}** (target {t['target']}: {'met' if t['met'] else 'not met'}).",
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_setup_args(p, reps=10, warmup=2)
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="bfloat16: bf16 autocast")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--advla-backbone", choices=["tiny", "folder"], default="tiny",
                   help="size tiny: ADVLA's built-in backbone (byte tokenizer, 260 tokens) or the SmolVLA baseline's "
                        "local SmolVLM folder of the same sizes (SmolLM2 tokenizer, 49k tokens: the matched one)")
    p.add_argument("--out", type=Path)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    args.argv = argv
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    if args.memory_probe:
        return 0
    out = args.out or common.RESULTS_DIR / f"train_throughput_{torch.device(args.device).type}_{args.size}"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
