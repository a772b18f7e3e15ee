"""`advla-widen-stats`: write ADVLA's quantile widening into a dataset's `meta/stats.json` before fine-tuning.

Why: LeRobot aggregates a dataset's quantiles as the frame-weighted mean of per-episode quantiles, so a dimension
that is constant within each episode but differs between episodes (a gripper open in one task, closed in another)
gets q01 == q99. ADVLA's own processors widen such ranges to min/max (`processor_advla.widen_degenerate_quantiles`)
when a policy is trained from scratch, but `lerobot-train --policy.path=<checkpoint>` (fine-tuning, not
`--resume`) replaces the checkpoint's normalization stats by the dataset's raw `meta/stats.json`, and the
collapsed range comes back: normalized actions ~1e8, which ADVLA's training step refuses. Run this once on the
dataset (it keeps the original as `meta/stats.json.orig`), then fine-tune as usual.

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
