"""Memory over many `select_action` calls: does a long deployment grow?

The full LeRobot inference path on the tiny backbone (preprocessor -> select_action -> postprocessor, one
observation per call, a new chunk every n_action_steps calls), with tracemalloc on. Python heap (tracemalloc)
and resident memory (RSS) are sampled every `--every` calls; the growth rate is the slope over the second half
(after warm-up), and the allocation sites that grew most between the middle and the end are listed.

    python benchmarks/memory_growth.py --calls 3000 --out benchmarks/results/memory_growth_cpu_tiny
"""

from __future__ import annotations

import argparse
import gc
import sys
import tracemalloc
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def build(chunk_size: int, n_action_steps: int):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla import ADVLAConfig
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = ADVLAConfig(
        device="cpu", chunk_size=chunk_size, n_action_steps=n_action_steps, num_drafts=4,
        input_features={"observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (4,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        tiny_hidden_size=64, tiny_num_layers=2, tiny_num_heads=2, tiny_vision_hidden_size=32, tiny_vision_layers=1,
        tiny_image_size=32, expert_hidden_size=64, expert_num_layers=2, expert_num_heads=2,
    )
    box = {k: {"min": -torch.ones(4), "max": torch.ones(4), "q01": -torch.ones(4), "q99": torch.ones(4),
               "mean": torch.zeros(4), "std": torch.ones(4)} for k in ("observation.state", "action")}
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=box)
    return policy, pre, post


def run(calls: int, every: int, chunk_size: int, n_action_steps: int) -> dict:
    policy, pre, post = build(chunk_size, n_action_steps)
    g = torch.Generator().manual_seed(0)

    def step():
        obs = {"observation.images.front": torch.rand(1, 3, 48, 64, generator=g),
               "observation.state": torch.rand(1, 4, generator=g) * 2 - 1, "task": ["press the button"]}
        return post(policy.select_action(pre(obs)))

    for _ in range(2 * n_action_steps):  # warm-up outside the trace
        step()
    gc.collect()
    tracemalloc.start()
    rows, mid_snapshot = [], None
    for i in range(1, calls + 1):
        step()
        if i % every == 0 or i == calls:
            gc.collect()
            rows.append({"call": i, "traced_mb": tracemalloc.get_traced_memory()[0] / 2**20,
                         "rss_mb": common._rss_bytes() / 2**20})
        if i == calls // 2:
            mid_snapshot = tracemalloc.take_snapshot()
    end_snapshot = tracemalloc.take_snapshot()
    tracemalloc.stop()
    top = [{"site": str(s.traceback[-1]), "size_diff_kb": s.size_diff / 1024, "count_diff": s.count_diff}
           for s in end_snapshot.compare_to(mid_snapshot, "lineno")[:5]]  # the allocating line
    half = [r for r in rows if r["call"] >= calls // 2]
    xs = [r["call"] for r in half]
    return {
        "calls": calls, "chunks": calls // n_action_steps, "chunk_size": chunk_size, "n_action_steps": n_action_steps,
        "samples": rows,
        "traced_growth_bytes_per_call_second_half": common.linear_slope(xs, [r["traced_mb"] * 2**20 for r in half]),
        "rss_growth_bytes_per_call_second_half": common.linear_slope(xs, [r["rss_mb"] * 2**20 for r in half]),
        "traced_mb_first_last": [rows[0]["traced_mb"], rows[-1]["traced_mb"]],
        "rss_mb_first_last": [rows[0]["rss_mb"], rows[-1]["rss_mb"]],
        "top_growth_sites_mid_to_end": top,
    }


def markdown(res: dict, info: dict) -> str:
    rows = [[r["call"], r["traced_mb"], r["rss_mb"]] for r in res["samples"]]
    sites = [[t["site"], t["size_diff_kb"], t["count_diff"]] for t in res["top_growth_sites_mid_to_end"]]
    return "\n".join([
        "# Memory over select_action calls (tiny backbone, CPU, tracemalloc on)", "",
        f"Machine: {common.machine_line(info)}", "",
        f"{res['calls']} calls ({res['chunks']} chunks of {res['chunk_size']}, {res['n_action_steps']} executed each), "
        "preprocessor -> select_action -> postprocessor per call. Growth = slope over the second half:", "",
        common.markdown_table(["quantity", "first sample", "last sample", "growth (bytes/call, 2nd half)"], [
            ["Python heap (tracemalloc), MB", *res["traced_mb_first_last"], res["traced_growth_bytes_per_call_second_half"]],
            ["RSS, MB", *res["rss_mb_first_last"], res["rss_growth_bytes_per_call_second_half"]],
        ]), "",
        common.markdown_table(["call", "traced MB", "RSS MB"], rows), "",
        "Allocation sites that grew most between the middle and the end:", "",
        common.markdown_table(["site", "KB", "blocks"], sites), "",
    ])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=3000)
    p.add_argument("--every", type=int, default=250)
    p.add_argument("--chunk-size", type=int, default=10)
    p.add_argument("--n-action-steps", type=int, default=10)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/memory_growth_cpu_tiny"))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    info = common.machine_info("cpu")
    res = run(a.calls, a.every, a.chunk_size, a.n_action_steps)
    common.finish_machine_info(info)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    common.write_outputs(a.out, {"machine": info, "command": " ".join(sys.argv), **res}, markdown(res, info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
