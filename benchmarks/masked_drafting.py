"""Per-chunk drafting latency and tokens/s: masked diffusion vs flow matching vs AR decoding, same weights.

    python benchmarks/masked_drafting.py                    # CPU, built-in tiny backbone, M = 1, 2, 4, 8, 16
    python benchmarks/masked_drafting.py --reps 3 --threads 1

One ADVLA model built with ``drafter=both`` (so it has the flow expert *and* the masked head) on the tiny backbone.
Every variant is one chunk for a batch of 1 from a preprocessed batch, the VLM prefill included:
- `masked M=m`: prefill + `draft_masked` (T = --mdm-steps rounds of all B*M blocks over the cached prefix);
- `flow M=m`: prefill + `draft` (--num-steps Euler steps of the expert, M drafts in one batch);
- `ar@T`: prefill + AR decoding of the chunk's Textual FAST text with the KV cache, teacher-forced on the text of a
  smooth chunk (`latency.ar_teacher_forced`: the per-token work of `decode_ar` for a text of T tokens: an
  untrained LM would decode arbitrary text, so its free-running length is meaningless);
- `prefill`: the shared first phase alone, so drafting-only time is `variant - prefill`.
tokens/s counts action tokens produced: M * H * A bins (masked), M * H * A values (flow, for comparison), T text
tokens (ar). The comparison that matters is per chunk: `ar / masked M=1` (the issue's target: >= 3x on CPU).

Random-init caveat: masked / flow drafts of an untrained model are arbitrary, but their cost does not depend on
the weights (fixed T rounds / Euler steps); AR cost grows with the text length, reported as `ar_tokens`.
Timings are interleaved rounds (`common.interleaved_timings`), medians over rounds. Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import latency  # noqa: E402


def build(args):
    setup = common.PolicySetup(size="tiny", chunk_size=args.chunk_size, device=args.device,
                               features=common.Features.with_cameras(args.cameras, image_size=128,
                                                                     state_dim=args.state_dim,
                                                                     action_dim=args.action_dim))
    policy, pre = common.build_advla(setup, drafter="both", num_steps=args.num_steps, mdm_steps=args.mdm_steps,
                                     mdm_num_bins=args.mdm_num_bins)
    batch = pre(setup.features.raw_batch(1))
    return setup, policy, batch


def variants(args, policy, batch) -> tuple[dict, dict]:
    model = policy.model
    inputs = tuple(policy.prepare_inputs(batch))  # (images, prompt ids, prompt mask)
    g = torch.Generator().manual_seed(0)
    chunk = latency.smooth_noise(1, 1, args.chunk_size, args.action_dim, g)[:, 0]  # (1, H, A)
    text_ids, text_mask = model.tokenize_action_text(model.codec.encode(chunk), torch.device(args.device))
    N = args.chunk_size * args.action_dim
    fns = {"prefill": lambda: model.prefill(*inputs)}
    tokens = {"prefill": 0}

    def drafting(method, m):
        def call():
            with torch.no_grad():
                prefix = model.prefill(*inputs)
                return method(prefix, m, generator=torch.Generator().manual_seed(m))
        return call

    for m in args.drafts:
        fns[f"masked M={m}"], tokens[f"masked M={m}"] = drafting(model.draft_masked, m), m * N
        fns[f"flow M={m}"], tokens[f"flow M={m}"] = drafting(model.draft, m), m * N
    T = int(text_mask.sum())
    fns[f"ar@T={T}"] = lambda: latency.ar_teacher_forced(model, *inputs, text_ids, text_mask)
    tokens[f"ar@T={T}"] = T
    return fns, {"tokens": tokens, "ar_tokens": T, "block_tokens": N}


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    device = common.resolve_device(args.device)
    info = common.machine_info(str(device))
    t0 = time.perf_counter()
    setup, policy, batch = build(args)
    fns, counts = variants(args, policy, batch)
    build_s = time.perf_counter() - t0
    info["load_avg_1min_before_timing"] = common.wait_for_quiet(args.max_load, args.wait_quiet)
    timings = common.interleaved_timings(fns, reps=args.reps, warmup=args.warmup, device=device)
    rows = {name: {"total": common.summarize(sec)} for name, sec in timings.items()}
    prefill = rows["prefill"]["total"]["median_ms"]
    for name, row in rows.items():
        n = counts["tokens"][name]
        ms = row["total"]["median_ms"]
        row["action_tokens"] = n
        row["drafting_ms"] = ms - prefill if name != "prefill" else 0.0
        row["tokens_per_s"] = n / (ms / 1e3) if n else None
    ar = f"ar@T={counts['ar_tokens']}"
    result = {
        "command": "python benchmarks/masked_drafting.py " + " ".join(args.argv),
        "machine": common.finish_machine_info(info),
        "setup": {"size": "tiny", "device": str(device), "chunk_size": args.chunk_size, "action_dim": args.action_dim,
                  "cameras": args.cameras, "drafts": args.drafts, "mdm_steps": args.mdm_steps,
                  "mdm_num_bins": args.mdm_num_bins, "num_steps": args.num_steps, "reps": args.reps,
                  "warmup": args.warmup, "block_tokens": counts["block_tokens"], "ar_tokens": counts["ar_tokens"],
                  "build_s": build_s},
        "rows": rows,
        "ratios": {
            f"{ar}_over_masked_M1": rows[ar]["total"]["median_ms"] / rows["masked M=1"]["total"]["median_ms"],
            "masked_over_flow_M1": rows["masked M=1"]["total"]["median_ms"] / rows["flow M=1"]["total"]["median_ms"],
            **{f"masked_over_flow_M{m}": rows[f"masked M={m}"]["total"]["median_ms"]
               / rows[f"flow M={m}"]["total"]["median_ms"] for m in args.drafts},
            f"masked_tokens_per_s_M1_over_{ar}": rows["masked M=1"]["tokens_per_s"] / rows[ar]["tokens_per_s"],
        },
        "targets": {"masked_M1_3x_faster_than_ar_per_chunk": {
            "value": rows[ar]["total"]["median_ms"] / rows["masked M=1"]["total"]["median_ms"], "target": ">= 3",
            "met": rows[ar]["total"]["median_ms"] / rows["masked M=1"]["total"]["median_ms"] >= 3}},
    }
    return result


def render_markdown(result: dict) -> str:
    s = result["setup"]
    table = [[name, r["total"]["median_ms"], r["total"]["p90_ms"], r["drafting_ms"], r["action_tokens"],
              r["tokens_per_s"] if r["tokens_per_s"] is not None else ""] for name, r in result["rows"].items()]
    ratios = [[k, v] for k, v in result["ratios"].items()]
    return "\n".join([
        f"# Masked vs flow drafting vs AR decoding: size `tiny`, device `{s['device']}`",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}; load before timing "
        f"{result['machine']['load_avg_1min_before_timing']}.",
        "",
        f"Batch 1, chunk {s['chunk_size']} x action {s['action_dim']} = {s['block_tokens']} block tokens, "
        f"{s['mdm_steps']} masked rounds ({s['mdm_num_bins']} bins), {s['num_steps']} Euler steps, AR text "
        f"{s['ar_tokens']} tokens (teacher-forced); prefill included in every row; {s['reps']} timed rounds after "
        f"{s['warmup']} warm-up rounds, interleaved.",
        "",
        common.markdown_table(["variant", "median ms", "p90 ms", "drafting ms (- prefill)", "action tokens",
                               "tokens/s"], table),
        "",
        common.markdown_table(["ratio", "value"], ratios),
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_setup_args(p, reps=20, warmup=2)
    p.add_argument("--drafts", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 4, 8, 16])
    p.add_argument("--num-steps", type=int, default=4, help="flow Euler steps")
    p.add_argument("--mdm-steps", type=int, default=10, help="masked-diffusion rounds T")
    p.add_argument("--mdm-num-bins", type=int, default=256)
    p.add_argument("--out", type=Path, help="output stem (default benchmarks/results/masked_drafting_<device>_tiny)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    args.argv = argv
    if 1 not in args.drafts:
        p.error("--drafts must include 1 (the per-chunk comparison with AR decoding is at M=1)")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    result = run(args)
    out = args.out or common.RESULTS_DIR / f"masked_drafting_{torch.device(args.device).type}_tiny"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
