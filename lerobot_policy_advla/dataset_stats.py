"""`advla-widen-stats`: write ADVLA's quantile widening into a dataset's `meta/stats.json`.

Why: LeRobot 0.6.1 aggregated a dataset's quantiles as the frame-weighted mean of per-episode quantiles, so a
dimension that is constant within each episode but differs between episodes (a gripper open in one task, closed
in another) got q01 == q99 in the `stats.json` it wrote (LeRobot 0.7 aggregates such data correctly). ADVLA's
processors widen such ranges to min/max wherever they receive stats (`processor_advla.widen_degenerate_quantiles`):
a fresh policy's, and, through `make_advla_pre_post_processors_from_pretrained`, the dataset stats that
`lerobot-train --policy.path=<checkpoint>` (fine-tuning) hands to a checkpoint's normalizer. This tool writes the
same widening into the file itself, for other tools that read it (it keeps the original as
`meta/stats.json.orig`).

    advla-widen-stats --dataset-root ~/.cache/huggingface/lerobot/you/your_data --policy-path <ckpt>/pretrained_model
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np


def widen_dataset_stats(dataset_root: Path, config) -> list[str]:
    """Rewrite `<dataset_root>/meta/stats.json` with `widen_degenerate_quantiles(stats, config)`.

    Returns the feature keys that changed (none: the file is left untouched). The first rewrite keeps the
    original next to it as `stats.json.orig`; running it again is a no-op.
    """
    from .processor_advla import widen_degenerate_quantiles

    path = Path(dataset_root) / "meta" / "stats.json"
    if not path.exists():
        raise FileNotFoundError(f"No {path}: --dataset-root must be a LeRobot dataset folder (with meta/stats.json).")
    stats = json.loads(path.read_text())
    arrays = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in stats.items()}
    widened = widen_degenerate_quantiles(arrays, config)
    changed = [k for k in stats if any(not np.array_equal(np.asarray(widened[k][s]), arrays[k][s]) for s in stats[k])]
    if changed:
        backup = path.with_name("stats.json.orig")
        if not backup.exists():
            shutil.copy(path, backup)
        path.write_text(json.dumps({k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in widened.items()},
                                   indent=4))
    return changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset-root", type=Path, required=True, help="the LeRobot dataset folder to fine-tune on")
    p.add_argument("--policy-path", required=True,
                   help="the ADVLA checkpoint to fine-tune (its config says which features use quantiles)")
    args = p.parse_args(argv)
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_advla  # noqa: F401  (registers the advla config type)

    changed = widen_dataset_stats(args.dataset_root, PreTrainedConfig.from_pretrained(args.policy_path))
    print(f"widened {', '.join(changed)} in {args.dataset_root / 'meta' / 'stats.json'} (original kept as stats.json.orig)"
          if changed else "no collapsed quantile range: stats.json left as it was")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
