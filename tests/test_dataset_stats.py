"""Fine-tuning (`lerobot-train --policy.path`) on data whose quantiles collapsed, and `advla-widen-stats`.

LeRobot's fine-tuning path replaces the checkpoint's normalization stats by the dataset's raw ones (normalizer
overrides); on a dimension constant within each episode those have q01 == q99 and the normalized actions would
become ~1e8 (which ADVLA's training step refuses). Since LeRobot 0.7 the checkpoint's processors are rebuilt by
ADVLA's own hook (`make_advla_pre_post_processors_from_pretrained`), which widens such ranges as a fresh
pipeline does, so the fine-tune trains as it is. `advla-widen-stats` writes the same widening into a dataset's
`meta/stats.json` for tools that read the file directly. LeRobot 0.7's own aggregation no longer collapses such a
dimension: the case left is a dataset whose stats were written by LeRobot 0.6.1.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import TINY_TRAIN_EPISODES, cli, run_cli, write_dataset


def _finetune(src, dataset, out):
    return [cli("lerobot-train"), f"--policy.path={src}", "--policy.device=cpu", "--dataset.repo_id=local/advla_const",
            f"--dataset.root={dataset}", f"--dataset.episodes={json.dumps(TINY_TRAIN_EPISODES)}", "--steps=2",
            "--batch_size=4", "--num_workers=0", "--save_freq=2", "--log_freq=1", f"--output_dir={out}",
            "--trackio.enable=false", "--seed=1000"]


@pytest.fixture
def collapsed(tmp_path):
    """A dataset whose action dimension 3 is +1 or -1 per episode, with the stats.json LeRobot 0.6.1 wrote for it
    (q01 = q99 = the frame-weighted mean of the per-episode quantiles, 0 here). LeRobot 0.7 aggregates the
    quantiles of such data correctly (-1 and 1, checked below), so this is the case of data recorded with 0.6.1."""
    dataset = write_dataset(tmp_path / "ds", n_episodes=4, episode_len=24, repo_id="local/advla_const",
                            constant_action_dim=3)
    path = dataset / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    raw = stats["action"]
    assert raw["q01"][3] == pytest.approx(-1.0) and raw["q99"][3] == pytest.approx(1.0)  # 0.7's aggregation
    raw["q01"][3] = raw["q99"][3] = 0.0  # 0.6.1's
    path.write_text(json.dumps(stats, indent=4))
    assert raw["min"][3] == -1.0 and raw["max"][3] == 1.0
    return dataset, raw


@pytest.mark.slow  # heavy tier: a lerobot-train fine-tune (~40 s alone)
def test_finetuning_on_collapsed_quantiles_trains_with_the_range_widened_to_min_max(collapsed, tmp_path, tiny_checkpoint):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    dataset, raw = collapsed
    done = run_cli(_finetune(tiny_checkpoint["ckpt"], dataset, tmp_path / "out"), cwd=tmp_path)
    log = done.stdout + done.stderr
    assert "loss_fm:" in log and "collapse to one value on dimension(s) [3]" in log
    ckpt = tmp_path / "out" / "checkpoints" / "000002" / "pretrained_model"
    pre, _ = make_pre_post_processors(PreTrainedConfig.from_pretrained(ckpt), pretrained_path=str(ckpt))
    saved = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep)).stats["action"]
    assert (float(saved["q01"][3]), float(saved["q99"][3])) == (-1.0, 1.0)  # min/max of the data
    assert np.allclose(np.asarray(saved["q01"][:3]), raw["q01"][:3])  # the other dimensions as the dataset's
    assert json.loads((dataset / "meta" / "stats.json").read_text())["action"] == raw  # the dataset is untouched


def test_advla_widen_stats_rewrites_the_dataset_stats_once_and_keeps_the_original(collapsed, tmp_path):
    from lerobot_policy_advla.dataset_stats import main
    from helpers import tiny_config

    dataset, raw = collapsed
    ckpt = tmp_path / "cfg"
    tiny_config().save_pretrained(ckpt)
    assert main([f"--dataset-root={dataset}", f"--policy-path={ckpt}"]) == 0
    fixed = json.loads((dataset / "meta" / "stats.json").read_text())["action"]
    assert (fixed["q01"][3], fixed["q99"][3]) == (-1.0, 1.0)
    assert np.allclose(fixed["q01"][:3], raw["q01"][:3])  # the other dimensions are untouched
    assert json.loads((dataset / "meta" / "stats.json.orig").read_text())["action"] == raw
    main([f"--dataset-root={dataset}", f"--policy-path={ckpt}"])
    assert json.loads((dataset / "meta" / "stats.json.orig").read_text())["action"] == raw  # a second run: no-op
    assert json.loads((dataset / "meta" / "stats.json").read_text())["action"] == fixed
