"""Training-data throughput (samples/s through lerobot-train's DataLoader) of one dataset stored two ways.

    python benchmarks/data_loading.py --root <image-stored LeRobotDataset>      # e.g. one advla-demo recorded
    python benchmarks/data_loading.py --record-episodes 6                       # record one first (MetaWorld)

Variants, all in the same run on the same frames:

- ``image``: the dataset as recorded with cameras as `image` (PNG in the parquet files), LeRobot's `LeRobotDataset`
  (LeRobot 0.7's `DatasetReader` reads each queried column through a single-column view: the future action rows
  of a chunk no longer decode their rows' camera images, which ADVLA's opt-in `column_query` did under 0.6.1).
- ``video``: a copy converted by `python -m lerobot_policy_advla.video_convert` (LeRobot's own
  `convert_image_to_video_dataset` with its default encoder: AV1, g=2, crf 30, plus the camera stats it drops),
  read with LeRobot's `LeRobotDataset` (`--video-backend`, default pyav: torchcodec needs system FFmpeg).

Each is built the way lerobot-train builds its training set (`resolve_delta_timestamps` of an `ADVLAConfig` with
`--chunk-size` (advla-demo: 20), `return_uint8=True`) and read through lerobot-train's `DataLoader` arguments
(shuffled, `--batch-size`, `--num-workers`; advla-demo: 8 and 0). A timed call pulls `--batches` batches from the
variant's own running iterator; calls are interleaved (common.interleaved_timings), samples/s = batch * batches /
median call time. On a shared machine the absolute times are upper bounds; the ratios are the result.
`--baseline <results .json>` adds a column with the samples/s recorded by an earlier run of this script (e.g. the
LeRobot 0.6.1 run in benchmarks/results/data_loading_cpu_quiet.json), matched by variant name.

`--train-steps N` also times advla-demo's own `lerobot-train` command (demo/cli.py `train_command`: tiny backbone,
chunk 20, batch 8, 0 workers) for N steps on each variant, in `--train-rounds` interleaved rounds, and reads
lerobot-train's own `data_s` / `updt_s` (means over each `--log_freq` interval; the first interval, warm-up, is
dropped): steps/s = 1 / (data_s + updt_s), medians over intervals.

`png_decodes_per_sample` counts LeRobot's PIL-to-tensor conversions (`io_utils.pil_to_chw_tensor`) over one
untimed pass of 16 samples: 1 per camera when only the current frame's image is read (0.6.1's stock reader made
1 + chunk_size), 0 for video (decoded from the MP4 instead). Exactness: the image variant's items are compared,
key by key and tensor for tensor, with a reference decode that does not go through LeRobot's reader (pyarrow reads
the parquet files, PIL decodes the PNG bytes, the delta window and its `_is_pad` flags are clamped to the episode
by hand) on those samples; the video differs by its lossy encoding: `video_pixel_error` is the largest |video -
image| frame difference, in 1/255 units (with `return_uint8` LeRobot returns video frames as uint8 and PNG images
as float in [0, 1], and lerobot-train divides uint8 by 255).
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

logger = logging.getLogger("data_loading")
VARIANTS = ("image", "video")
COLUMN_QUERY = "image + column query"  # only with --column-query-module (a LeRobot 0.6.1 baseline run)


def record(root: Path, episodes: int, image_size: int) -> Path:
    from lerobot_policy_advla.demo.metaworld_data import record_metaworld_dataset

    record_metaworld_dataset("button-press-topdown-v3", root, n_episodes=episodes, image_size=image_size,
                             progress=False, use_videos=False)
    return root


def convert_to_video(image_root: Path, video_root: Path, repo_id: str) -> float:
    """`lerobot_policy_advla.video_convert` (LeRobot's conversion + the camera stats it drops); wall seconds."""
    from lerobot_policy_advla.video_convert import convert_to_video as convert

    t0 = time.perf_counter()
    convert(image_root, video_root, repo_id=repo_id)
    return time.perf_counter() - t0


TRAIN_LOG_FREQ = 10
_LOG_FIELD = re.compile(r"\b(loss|updt_s|data_s):([0-9.]+)")


def train_once(variant: str, root: Path, repo_id: str, steps: int, out: Path) -> list[dict[str, float]]:
    """advla-demo's lerobot-train command on `root` for `steps` steps; lerobot-train's log rows (loss, updt_s,
    data_s), one per TRAIN_LOG_FREQ steps."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_policy_advla.demo.cli import DemoPlan, train_command

    plan = DemoPlan(steps=steps)
    episodes = list(range(LeRobotDatasetMetadata(repo_id, root=root).total_episodes))
    cmd = [c for c in train_command(plan, root, repo_id, out, episodes=episodes) if not c.startswith("--log_freq")]
    cmd += [f"--log_freq={TRAIN_LOG_FREQ}", "--save_checkpoint=false"]
    env = {**os.environ, "TOKENIZERS_PARALLELISM": "false"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train ({variant}) failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    rows = []
    for line in (proc.stdout + proc.stderr).splitlines():
        fields = dict(_LOG_FIELD.findall(line))
        if {"loss", "updt_s", "data_s"} <= set(fields):
            rows.append({k: float(v) for k, v in fields.items()})
    return rows


def train_throughput(roots: dict[str, Path], repo_id: str, steps: int, rounds: int, tmp: Path) -> dict:
    """Interleaved lerobot-train runs of every variant; steps/s from lerobot-train's own data_s and updt_s."""
    import numpy as np

    logs: dict[str, list[list[dict]]] = {v: [] for v in VARIANTS}
    order = np.random.default_rng(0)
    for r in range(rounds):
        for i in order.permutation(len(VARIANTS)):
            v = VARIANTS[i]
            logs[v].append(train_once(v, roots[v], repo_id, steps, tmp / f"train_{r}_{i}"))
    rows = {}
    for v, runs in logs.items():
        timed = [row for run in runs for row in run[1:]]  # drop each run's first interval (warm-up)
        data_s = float(np.median([row["data_s"] for row in timed]))
        step_s = float(np.median([row["data_s"] + row["updt_s"] for row in timed]))
        rows[v] = {"steps_per_s": 1 / step_s, "step_s_median": step_s, "data_s_median": data_s,
                   "updt_s_median": float(np.median([row["updt_s"] for row in timed])), "intervals": len(timed),
                   "losses": [row["loss"] for row in runs[0]]}
    base = rows["image"]["steps_per_s"]
    return {"steps": steps, "rounds": rounds, "log_freq": TRAIN_LOG_FREQ, "rows": rows,
            "ratios": {f"{v} / image": rows[v]["steps_per_s"] / base for v in VARIANTS[1:]}}


# ADVLAConfig's delta indices (configuration_advla.py): one current frame per camera and state, `chunk_size` actions.
def advla_delta_indices(chunk_size: int) -> SimpleNamespace:
    return SimpleNamespace(observation_delta_indices=None, action_delta_indices=list(range(chunk_size)),
                           reward_delta_indices=None)


def build(variant: str, root: Path, repo_id: str, chunk_size: int, video_backend: str, column_query=None):
    """The dataset lerobot-train would build for an ADVLA policy with `chunk_size` (its factory's arguments).

    Under a LeRobot the plugin does not import with (`--column-query-module`: a LeRobot 0.6.1 baseline run), the
    delta indices are `advla_delta_indices`; otherwise they are checked against ADVLAConfig's own.
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    indices = advla_delta_indices(chunk_size)
    if column_query is None:
        from lerobot_policy_advla import ADVLAConfig

        config = ADVLAConfig(chunk_size=chunk_size, n_action_steps=chunk_size)
        assert (config.observation_delta_indices, config.action_delta_indices, config.reward_delta_indices) == (
            indices.observation_delta_indices, indices.action_delta_indices, indices.reward_delta_indices)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    cls = column_query.ColumnQueryLeRobotDataset if variant == COLUMN_QUERY else LeRobotDataset
    return cls(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(indices, meta), return_uint8=True,
               video_backend=video_backend)


def load_column_query(path: Path | None):
    """ADVLA's 0.6.1-era `column_query.py` (deleted from the package with LeRobot 0.7), loaded from a file."""
    if path is None:
        return None
    import importlib.util

    spec = importlib.util.spec_from_file_location("column_query_061", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def loader(dataset, batch_size: int, num_workers: int, seed: int):
    """lerobot-train's DataLoader (scripts/lerobot_train.py) for a dataset without language columns, on CPU."""
    return torch.utils.data.DataLoader(
        dataset, num_workers=num_workers, batch_size=batch_size, shuffle=True, pin_memory=False, drop_last=False,
        generator=torch.Generator().manual_seed(seed),
        prefetch_factor=2 if num_workers > 0 else None, persistent_workers=num_workers > 0,
    )


def batch_puller(dl, n_batches: int):
    """A closure that pulls `n_batches` batches from `dl`, restarting the epoch when it runs out."""
    state = {"it": iter(dl)}

    def pull():
        for _ in range(n_batches):
            try:
                next(state["it"])
            except StopIteration:
                state["it"] = iter(dl)
                next(state["it"])

    return pull


def png_decodes_per_sample(dataset, indices: list[int]) -> float:
    from lerobot.datasets import io_utils

    original = io_utils.pil_to_chw_tensor
    calls = [0]

    def counting(img):
        calls[0] += 1
        return original(img)

    io_utils.pil_to_chw_tensor = counting
    try:
        for i in indices:
            dataset[i]
    finally:
        io_utils.pil_to_chw_tensor = original
    return calls[0] / len(indices)


def reference_items(root: Path, indices: list[int], delta_indices: dict[str, list[int]], camera_keys) -> list[dict]:
    """The items of an image-stored dataset decoded without LeRobot's reader: pyarrow + PIL, windows by hand.

    A key with delta indices gets the rows `idx + d` clamped to the episode and `<key>_is_pad` (True outside it);
    a camera without delta indices gets its current frame as float (C, H, W) in [0, 1] (`ToTensor`'s x / 255).
    """
    import io

    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    table = pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").rglob("*.parquet"))])
    index = table.column("index").to_numpy()
    row_of = {int(i): r for r, i in enumerate(index)}
    episode = table.column("episode_index").to_numpy()
    bounds = {int(e): (int(index[episode == e].min()), int(index[episode == e].max()) + 1) for e in np.unique(episode)}
    items = []
    for idx in indices:
        row = table.slice(row_of[idx], 1).to_pylist()[0]
        start, end = bounds[int(row["episode_index"])]
        item = {k: torch.tensor(row[k]) for k in table.column_names if k not in camera_keys and k not in delta_indices}
        for key, deltas in delta_indices.items():
            wanted = [idx + d for d in deltas]
            rows = [table.slice(row_of[min(max(w, start), end - 1)], 1).column(key).to_pylist()[0] for w in wanted]
            item[key] = torch.tensor(np.asarray(rows, dtype=np.float32))
            item[f"{key}_is_pad"] = torch.tensor([not start <= w < end for w in wanted])
        for key in camera_keys:
            if key not in delta_indices:
                pixels = np.array(Image.open(io.BytesIO(row[key]["bytes"])).convert("RGB"))  # a writable copy
                item[key] = torch.from_numpy(pixels).permute(2, 0, 1).float().div(255)
        items.append(item)
    return items


def check_items(datasets: dict, roots: dict[str, Path], indices: list[int]) -> dict:
    """Same keys in every variant; each image-stored variant equal to the reference decode, tensor for tensor, on
    every key the reference computes; the video's largest and mean pixel error against the image variant."""
    image = datasets["image"]
    camera_keys = image.meta.camera_keys
    delta_indices = image.reader.delta_indices if hasattr(image, "reader") else image.delta_indices
    references = reference_items(roots["image"], indices, delta_indices or {}, camera_keys)
    stored_as_image = [name for name in datasets if name != "video"]
    exact, mismatches = dict.fromkeys(stored_as_image, True), []
    same_keys, pixel_error, abs_sum, count = True, 0.0, 0.0, 0
    for i, ref in zip(indices, references, strict=True):
        items = {name: ds[i] for name, ds in datasets.items()}
        same_keys &= all(set(item) == set(items["image"]) for item in items.values())
        for name in stored_as_image:
            for k, expected in ref.items():
                value = torch.as_tensor(items[name][k])
                if k not in camera_keys:
                    value = value.to(expected.dtype)
                same = value.dtype == expected.dtype and value.shape == expected.shape
                if not (same and torch.equal(value, expected)):
                    exact[name] = False
                    mismatches.append(f"{name}:{i}:{k}")
        for k in camera_keys:  # return_uint8: video frames come as uint8, PNG images as float in [0, 1]
            video = items["video"][k].float() / (255.0 if items["video"][k].dtype == torch.uint8 else 1.0)
            diff = (video - items["image"][k].float()).abs() * 255
            pixel_error = max(pixel_error, float(diff.max()))
            abs_sum, count = abs_sum + float(diff.sum()), count + diff.numel()
    return {"same_keys": same_keys, "equal_to_reference_decode": exact, "mismatches": mismatches[:20],
            "reference_keys": sorted(references[0]) if references else [],
            "video_pixel_error": pixel_error, "video_pixel_mean_abs_error": abs_sum / max(count, 1),
            "samples_checked": len(indices)}


def run(args) -> dict:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="advla_data_loading_") as tmp:
        tmp = Path(tmp)
        record_s = None
        if args.root is None:
            t0 = time.perf_counter()
            args.root = record(args.record_to or tmp / "image", args.record_episodes, args.image_size)
            record_s = time.perf_counter() - t0
        repo_id = args.repo_id or "local/dataset"  # a local root needs a repo_id, but reads nothing from it
        if LeRobotDatasetMetadata(repo_id, root=args.root).video_keys:
            raise SystemExit(f"{args.root} stores its cameras as video already; pass an image-stored dataset.")
        video_root = args.video_root or tmp / "video"
        convert_s = None
        if args.video_root is None:
            convert_s = convert_to_video(args.root, video_root, repo_id)
        column_query = load_column_query(args.column_query_module)
        roots = {"image": args.root, "video": video_root, **({COLUMN_QUERY: args.root} if column_query else {})}
        datasets = {v: build(v, roots[v], repo_id, args.chunk_size, args.video_backend, column_query) for v in roots}
        n = len(datasets["image"])
        sample = [int(i) for i in torch.linspace(0, n - 1, 16).round().long()]  # episode ends included (padding)
        checks = check_items(datasets, roots, sample)
        decodes = {v: png_decodes_per_sample(ds, sample) for v, ds in datasets.items()}
        load = common.wait_for_quiet(args.max_load, args.wait_quiet)
        info = common.machine_info("cpu")
        pulls = {v: batch_puller(loader(ds, args.batch_size, args.num_workers, args.seed), args.batches)
                 for v, ds in datasets.items()}
        info["load_avg_1min_before_timing"] = common.load_average()
        t0 = time.perf_counter()
        timings = common.interleaved_timings(pulls, reps=args.reps, warmup=args.warmup, device=torch.device("cpu"))
        timing_s = time.perf_counter() - t0
        frames = n
        training = (train_throughput(roots, repo_id, args.train_steps, args.train_rounds, tmp)
                    if args.train_steps else None)
    info["load_avg_1min_wait"] = load
    common.finish_machine_info(info)
    samples_per_call = args.batch_size * args.batches
    rows = {}
    for name, secs in timings.items():
        summary = common.summarize(secs)
        rows[name] = {"call": summary, "samples_per_s": samples_per_call / (summary["median_ms"] / 1e3),
                      "ms_per_sample": summary["median_ms"] / samples_per_call,
                      "png_decodes_per_sample": decodes[name]}
    base = rows["image"]["samples_per_s"]
    ratios = {f"{name} / image": rows[name]["samples_per_s"] / base for name in rows if name != "image"}
    return {
        "benchmark": "data_loading",
        "command": " ".join(["python", *sys.argv]),
        "machine": info,
        "setup": {"root": str(roots["image"]), "frames": frames, "repo_id": repo_id, "chunk_size": args.chunk_size,
                  "batch_size": args.batch_size, "num_workers": args.num_workers, "batches_per_call": args.batches,
                  "reps": args.reps, "warmup": args.warmup, "video_backend": args.video_backend,
                  "record_s": record_s, "convert_to_video_s": convert_s},
        "rows": rows,
        "ratios": ratios,
        "checks": checks,
        "timing_s": timing_s,
        "training": training,
        "baseline": load_baseline(args.baseline),
    }


def load_baseline(path: Path | None) -> dict | None:
    """An earlier run's samples/s and steps/s per variant, with what it ran on (LeRobot version, machine)."""
    if path is None:
        return None
    import json

    old = json.loads(path.read_text())
    training = old.get("training") or {}
    return {"file": str(path), "lerobot": old["machine"].get("lerobot"), "machine": common.machine_line(old["machine"]),
            "samples_per_s": {v: r["samples_per_s"] for v, r in old["rows"].items()},
            "png_decodes_per_sample": {v: r["png_decodes_per_sample"] for v, r in old["rows"].items()},
            "steps_per_s": {v: r["steps_per_s"] for v, r in training.get("rows", {}).items()}}


def render_markdown(result: dict) -> str:
    s, c, b = result["setup"], result["checks"], result.get("baseline")
    header = ["variant", "samples/s", "ms/sample", "call median ms", "call p90 ms", "PNG decodes/sample", "vs image"]
    if b:
        header += [f"samples/s, LeRobot {b['lerobot']} (recorded)", f"PNG decodes/sample, {b['lerobot']}"]
    ratios = {"image": 1.0, **{k.split(" / ")[0]: v for k, v in result["ratios"].items()}}
    table = [[n, r["samples_per_s"], r["ms_per_sample"], r["call"]["median_ms"], r["call"]["p90_ms"],
              r["png_decodes_per_sample"], ratios[n]]
             + ([b["samples_per_s"].get(n, "-"), b["png_decodes_per_sample"].get(n, "-")] if b else [])
             for n, r in result["rows"].items()]
    if b:  # the 0.6.1-only variant (ADVLA's opt-in reader), for reference
        table += [[f"{n} (LeRobot {b['lerobot']} only)", "-", "-", "-", "-", "-", "-", v,
                   b["png_decodes_per_sample"][n]] for n, v in b["samples_per_s"].items() if n not in result["rows"]]
    lines = [
        f"# Data loading: {s['frames']} frames, chunk {s['chunk_size']}, batch {s['batch_size']}, "
        f"{s['num_workers']} workers",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}; load before timing "
        f"{result['machine']['load_avg_1min_before_timing']}.",
        "",
        f"lerobot-train's dataset and DataLoader arguments; {s['reps']} interleaved calls of {s['batches_per_call']} "
        f"batches per variant after {s['warmup']} warm-up calls; video: LeRobot's `convert_image_to_video` "
        f"defaults (lerobot_policy_advla.video_convert), decoded with {s['video_backend']}.",
        "",
        common.markdown_table(header, table),
        "",
    ]
    if b:
        lines += [f"Recorded columns: `{b['file']}` (LeRobot {b['lerobot']}; {b['machine']}).", ""]
    lines += [
        f"Checks on {c['samples_checked']} samples (episode ends included): same keys {c['same_keys']}; items "
        f"equal to a reference decode (pyarrow + PIL, windows by hand) on {', '.join(c['reference_keys'])}: "
        f"{', '.join(f'{n} {ok}' for n, ok in c['equal_to_reference_decode'].items())}"
        f"{' (mismatches: ' + ', '.join(c['mismatches']) + ')' if c['mismatches'] else ''}; "
        f"video vs image largest pixel error {c['video_pixel_error']:.0f}/255, mean "
        f"{c['video_pixel_mean_abs_error']:.2f}/255 (lossy encoding).",
        "",
        *render_training(result["training"], b),
    ]
    return "\n".join(lines)


def render_training(t: dict | None, b: dict | None = None) -> list[str]:
    if t is None:
        return []
    ratios = {"image": 1.0, **{k.split(" / ")[0]: v for k, v in t["ratios"].items()}}
    header = ["variant", "steps/s", "step s", "data_s", "updt_s", "vs image"]
    recorded = b and b["steps_per_s"]
    if recorded:
        header.append(f"steps/s, LeRobot {b['lerobot']} (recorded)")
    table = [[n, r["steps_per_s"], r["step_s_median"], r["data_s_median"], r["updt_s_median"], ratios[n]]
             + ([b["steps_per_s"].get(n, "-")] if recorded else []) for n, r in t["rows"].items()]
    return [
        f"## advla-demo's lerobot-train: {t['rounds']} interleaved round(s) of {t['steps']} steps per variant",
        "",
        f"Medians over lerobot-train's {t['log_freq']}-step log intervals (first interval of each run dropped).",
        "",
        common.markdown_table(header, table),
        "",
    ]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, help="an image-stored LeRobotDataset (default: record one)")
    p.add_argument("--repo-id", help="its repo_id (only a name for a local root)")
    p.add_argument("--video-root", type=Path, help="an existing video copy of --root (default: convert one)")
    p.add_argument("--record-episodes", type=int, default=6)
    p.add_argument("--record-to", type=Path, help="keep the recorded dataset there (default: a temporary folder)")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--chunk-size", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--batches", type=int, default=5, help="batches per timed call")
    p.add_argument("--video-backend", default="pyav")
    p.add_argument("--reps", type=int, default=15)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-steps", type=int, default=0, help="also time advla-demo's lerobot-train (0: skip)")
    p.add_argument("--train-rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--max-load", type=float, default=None)
    p.add_argument("--wait-quiet", type=float, default=0.0)
    p.add_argument("--column-query-module", type=Path,
                   help="ADVLA's 0.6.1 column_query.py (git show b33474c^:lerobot_policy_advla/column_query.py): adds "
                        "its variant; for a run under LeRobot 0.6.1 (PYTHONPATH=<unpacked lerobot-0.6.1 wheel>)")
    p.add_argument("--baseline", type=Path, help="an earlier run's results .json to set beside these numbers")
    p.add_argument("--out", type=Path)
    return p.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    out = args.out or common.RESULTS_DIR / "data_loading_cpu"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
