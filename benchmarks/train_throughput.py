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


def make_step(policy, batch, accelerator, *, fused: bool | None = None):
    """One `lerobot_train.update_policy` step of `policy` on `batch` (already preprocessed), as a closure.
    `fused`: override the preset's AdamW `fused` flag (None: the preset's own)."""
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    cfg = policy.config
    preset = cfg.get_optimizer_preset()
    if fused is not None:
        preset.fused = fused
    optimizer = preset.build([p for p in policy.parameters() if p.requires_grad])
    policy, optimizer = accelerator.prepare(policy, optimizer)
    meters = {name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(len(batch["task"]), 1000, 10, meters, initial_step=0)
    clip = cfg.get_optimizer_preset().grad_clip_norm

    def step():
        update_policy(tracker, policy, batch, optimizer, clip, accelerator=accelerator)

    return step


BREAKDOWN_CATEGORIES = (
    "LM head over the vocabulary", "log-softmax + cross-entropy", "attention", "other matmuls and convolutions",
    "dense zero-fills (embedding / head gradients)", "elementwise, copies, the rest", "AdamW",
)


def _phase(event) -> str:
    """forward | backward (under the autograd engine) | optimizer (under `Optimizer.step` / `zero_grad`)."""
    parent = event
    while parent is not None:
        if parent.name.startswith("Optimizer."):
            return "optimizer"
        if parent.name.startswith("autograd::engine::evaluate_function"):
            return "backward"
        parent = parent.cpu_parent
    return "forward"


def _category(event, phase: str, vocab: int) -> str:
    name = event.name
    if phase == "optimizer":
        return "AdamW"
    if "log_softmax" in name or "nll_loss" in name or "cross_entropy" in name:
        return "log-softmax + cross-entropy"
    if "scaled_dot_product" in name or "flash_attention" in name:
        return "attention"
    if name in ("aten::mm", "aten::addmm", "aten::bmm", "aten::linear", "aten::matmul") or "convolution" in name:
        shapes = getattr(event, "input_shapes", None) or []
        if any(vocab in shape for shape in shapes if isinstance(shape, (list, tuple))):
            return "LM head over the vocabulary"
        return "other matmuls and convolutions"
    if name in ("aten::fill_", "aten::zero_"):
        return "dense zero-fills (embedding / head gradients)"
    return "elementwise, copies, the rest"


def step_breakdown(step, *, steps: int, vocab: int) -> dict:
    """Where one training step's time goes: torch.profiler over `steps` calls, every aten op's self time put in
    one (phase, category) cell, in ms per step. Exclusive times, so the cells add up without double counting;
    `outside_ops_ms` is the profiled wall not spent in any op (Python: the action-text rendering and
    tokenization, module glue, the profiler's own overhead). `profiled_step_ms` is the wall per step under the
    profiler (above the unprofiled median)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        wall_ms = (time.perf_counter() - t0) * 1e3 / steps
    cells: dict[str, dict[str, float]] = {c: {"forward": 0.0, "backward": 0.0, "optimizer": 0.0}
                                          for c in BREAKDOWN_CATEGORIES}
    for event in prof.events():
        if not event.name.startswith("aten::") or event.self_cpu_time_total <= 0:
            continue
        phase = _phase(event)
        cells[_category(event, phase, vocab)][phase] += event.self_cpu_time_total / 1e3 / steps
    in_ops = sum(sum(v.values()) for v in cells.values())
    return {"steps": steps, "profiled_step_ms": wall_ms, "cells_ms": cells, "outside_ops_ms": wall_ms - in_ops}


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
        if args.ar_loss_vocab == "grammar":  # L_AR over the codec grammar's K tokens (needs grammar_mean scoring)
            backbone.update(ar_loss_vocab="grammar", verify_score="grammar_mean")
        advla, advla_pre = common.build_advla(setup, **backbone)
        smolvla, smolvla_pre = common.build_smolvla(setup, train_vlm=True)
        policies = {"advla": advla, "smolvla": smolvla}
        batches = {"advla": advla_pre(dict(raw)), "smolvla": smolvla_pre(dict(raw))}
        steps = {name: make_step(p, batches[name], accelerator) for name, p in policies.items()}
        if args.smolvla_fused_reference:  # SmolVLA again with ADVLA's optimizer implementation (fused AdamW)
            policies["smolvla_fused_adamw"], _ = common.build_smolvla(setup, train_vlm=True)
            batches["smolvla_fused_adamw"] = batches["smolvla"]
            steps["smolvla_fused_adamw"] = make_step(policies["smolvla_fused_adamw"], batches["smolvla"],
                                                     accelerator, fused=True)
        if args.memory_probe:
            common.probe_variants(steps, device, args.memory_probe)
            return {}
        info["load_avg_1min_before_timing"] = common.load_average()
        t0 = time.perf_counter()
        timings = common.interleaved_timings(steps, reps=args.reps, warmup=args.warmup, device=device)
        timing_s = time.perf_counter() - t0
        breakdown = {}
        if args.breakdown_steps and device.type == "cpu":
            vocab = {n: (p.model.backbone.lm_head if n == "advla" else p.model.vlm_with_expert.vlm.lm_head).weight.shape[0]
                     for n, p in policies.items()}
            breakdown = {n: step_breakdown(fn, steps=args.breakdown_steps, vocab=vocab[n]) for n, fn in steps.items()}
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
                      **sizes[name], **({"memory": memory[name]} if name in memory else {}),
                      **({"breakdown": breakdown[name]} if name in breakdown else {})}
    ratio = rows["advla"]["samples_per_s"] / rows["smolvla"]["samples_per_s"]
    ratios = {f"advla_over_{n}": rows["advla"]["samples_per_s"] / r["samples_per_s"] for n, r in rows.items()
              if n != "advla"}
    return {
        "benchmark": "train_throughput",
        "command": " ".join(["python", *sys.argv]),
        "machine": info,
        "setup": {"size": args.size, "advla_backbone": args.advla_backbone,
                  "ar_loss_vocab": args.ar_loss_vocab, "device": str(device), "dtype": args.dtype, "batch_size": args.batch_size,
                  "chunk_size": args.chunk_size, "cameras": list(setup.features.camera_keys),
                  "image_size": setup.features.image_size, "reps": args.reps, "warmup": args.warmup},
        "rows": rows,
        "targets": {"advla_over_smolvla_throughput": {"value": ratio, "target": ">= 0.8", "met": ratio >= 0.8}},
        "ratios": ratios,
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
        f"ADVLA backbone: `{s.get('advla_backbone', 'tiny')}` ("
        + ("the SmolVLA baseline's SmolVLM folder: the same 49k tokenizer" if s.get("advla_backbone") == "folder"
           else "built-in, byte tokenizer of 260 tokens, against SmolVLA's 49k: **tokenizers differ**")
        + f"); L_AR softmax over `{s.get('ar_loss_vocab', 'full')}`.",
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
        *([f"ADVLA / SmolVLA with fused AdamW (the optimizer implementation ADVLA's preset uses; not SmolVLA's "
           f"stock preset): {result['ratios']['advla_over_smolvla_fused_adamw']:.3g}."]
          if "advla_over_smolvla_fused_adamw" in result.get("ratios", {}) else []),
        "",
        *breakdown_markdown(result),
    ])


def breakdown_markdown(result: dict) -> list[str]:
    rows = {n: r["breakdown"] for n, r in result["rows"].items() if "breakdown" in r}
    if not rows:
        return []
    lines = ["## Where a step's time goes (ms per step, torch.profiler, exclusive op times)", "",
             "Each aten op's self time in one cell: phase (forward, backward under the autograd engine, the AdamW "
             "step) by kind. 'LM head over the vocabulary': the matmuls with the vocabulary as a dimension. "
             "'outside ops': Python (the action-text rendering and tokenization, module glue) and the profiler's "
             "overhead; the profiled step is slower than the unprofiled median above.", ""]
    for name, b in rows.items():
        table = [[c, v["forward"], v["backward"], v["optimizer"], sum(v.values())] for c, v in b["cells_ms"].items()
                 if sum(v.values()) > 0]
        table.append(["outside ops", "", "", "", b["outside_ops_ms"]])
        table.append(["**profiled step**", "", "", "", b["profiled_step_ms"]])
        lines += [f"**{name}** ({b['steps']} profiled steps)", "",
                  common.markdown_table(["kind", "forward", "backward", "optimizer", "total"], table), ""]
    return lines


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_setup_args(p, reps=10, warmup=2)
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="bfloat16: bf16 autocast")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--advla-backbone", choices=["tiny", "folder"], default="tiny",
                   help="size tiny: ADVLA's built-in backbone (byte tokenizer, 260 tokens) or the SmolVLA baseline's "
                        "local SmolVLM folder of the same sizes (SmolLM2 tokenizer, 49k tokens: the matched one)")
    p.add_argument("--ar-loss-vocab", choices=["full", "grammar"], default="full",
                   help="ADVLA's L_AR softmax: the full vocabulary (default) or the codec grammar's tokens")
    p.add_argument("--smolvla-fused-reference", action=argparse.BooleanOptionalAction, default=True,
                   help="also time SmolVLA with fused AdamW (ADVLA's preset's optimizer implementation)")
    p.add_argument("--breakdown-steps", type=int, default=5,
                   help="profiled steps per policy for the per-part breakdown (CPU; 0: skip)")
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
