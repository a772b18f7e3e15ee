"""Convert an image-stored LeRobotDataset into a video-stored copy that lerobot-train can train on.

    python -m lerobot_policy_advla.video_convert <image dataset folder> <new folder>

LeRobot has the conversion (`lerobot-edit-dataset --operation.type convert_image_to_video`, i.e.
`lerobot.datasets.dataset_tools.convert_image_to_video_dataset`, which this calls with its default encoder:
AV1, g=2, crf 30, yuv420p), but it drops the cameras' entries from `meta/stats.json`,
and `lerobot-train` then fails in `make_dataset` with ``KeyError: 'observation.image'`` (it writes ImageNet stats into those entries,
`--dataset.use_imagenet_stats`, on by default). This copies the cameras' stats back from the source (they
describe the same frames before encoding, which is also how LeRobot's recorder computes the stats of a video
dataset) and keeps this project's recording summary (`meta/advla_recording.json`) when there is one.

Video decoding is lossy: on advla-demo's 128 px MetaWorld frames the default encoder changes pixels by ~3/255 on
average (4% of them by more than 10/255). For exact pixels keep the images: LeRobot 0.7 reads an image-stored
dataset one PNG per camera per sample (docs/data.md).
"""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

RECORDING_SUMMARY = "meta/advla_recording.json"


def convert_to_video(src_root: Path, dst_root: Path, *, repo_id: str = "local/dataset", num_workers: int = 1) -> Path:
    """Write a video-stored copy of the image dataset at `src_root` to `dst_root` (must not exist); returns it."""
    from lerobot.datasets.dataset_tools import convert_image_to_video_dataset
    from lerobot.datasets.io_utils import write_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src_root, dst_root = Path(src_root), Path(dst_root)
    if dst_root.exists():
        raise FileExistsError(f"{dst_root} already exists; pass a new folder (nothing was overwritten).")
    source = LeRobotDataset(repo_id, root=src_root, video_backend="pyav")
    cameras = [k for k in source.meta.camera_keys if k not in source.meta.video_keys]
    if not cameras:
        raise ValueError(f"{src_root} has no image-stored camera (cameras: {source.meta.camera_keys}); nothing to convert.")
    converted = convert_image_to_video_dataset(source, output_dir=dst_root, repo_id=repo_id, num_workers=num_workers)
    stats = dict(converted.meta.stats or {})
    stats.update({k: source.meta.stats[k] for k in cameras if source.meta.stats and k in source.meta.stats})
    write_stats(stats, dst_root)
    if (src_root / RECORDING_SUMMARY).is_file():
        shutil.copyfile(src_root / RECORDING_SUMMARY, dst_root / RECORDING_SUMMARY)
    return dst_root


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="an image-stored LeRobotDataset folder (meta/, data/)")
    p.add_argument("dst", type=Path, help="the new video-stored dataset folder (must not exist)")
    p.add_argument("--repo-id", default="local/dataset", help="the new dataset's repo_id (a name for a local folder)")
    p.add_argument("--num-workers", type=int, default=1, help="LeRobot's encoding threads")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    out = convert_to_video(args.src, args.dst, repo_id=args.repo_id, num_workers=args.num_workers)
    print(f"video dataset written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
