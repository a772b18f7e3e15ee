"""`advla-widen-stats`: fine-tuning (`lerobot-train --policy.path`) on data whose quantiles collapsed.

LeRobot's fine-tuning path replaces the checkpoint's normalization stats by the dataset's raw ones; on a dimension
constant within each episode those have q01 == q99 and the normalized actions become ~1e8. The real CLI must refuse
that with the cause and the fix, and train normally once the fix (the widened stats written into the dataset) ran.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import TINY_TRAIN_EPISODES, cli, run_cli, write_dataset


def _finetune(src, dataset, out, cwd):
    return [cli("lerobot-train"), f"--policy.path={src}", "--policy.device=cpu", "--dataset.repo_id=local/advla_const",
            f"--dataset.root={dataset}", f"--dataset.episodes={json.dumps(TINY_TRAIN_EPISODES)}", "--steps=2",
            "--batch_size=4", "--num_workers=0", "--save_freq=2", "--log_freq=1", f"--output_dir={out}",
            "--trackio.enable=false", "--seed=1000"]


@pytest.mark.slow  # heavy tier: three CLI runs (77 s); the refusal itself is in test_verify_extensions.py
def test_finetuning_on_collapsed_quantiles_is_refused_then_fixed_by_advla_widen_stats(tmp_path, tiny_checkpoint):
    dataset = write_dataset(tmp_path / "ds", n_episodes=4, episode_len=24, repo_id="local/advla_const",
                            constant_action_dim=3)
    stats_path = dataset / "meta" / "stats.json"
    raw = json.loads(stats_path.read_text())["action"]
    assert raw["q01"][3] == pytest.approx(raw["q99"][3]) and raw["min"][3] == -1.0 and raw["max"][3] == 1.0
    with pytest.raises(AssertionError, match="advla-widen-stats"):  # run_cli raises with the CLI's output
        run_cli(_finetune(tiny_checkpoint["ckpt"], dataset, tmp_path / "before", tmp_path), cwd=tmp_path)
    proc = run_cli([cli("advla-widen-stats"), f"--dataset-root={dataset}", f"--policy-path={tiny_checkpoint['ckpt']}"],
                   cwd=tmp_path)
    assert "widened action" in proc.stdout
    fixed = json.loads(stats_path.read_text())["action"]
    assert (fixed["q01"][3], fixed["q99"][3]) == (-1.0, 1.0)
    assert np.allclose(fixed["q01"][:3], raw["q01"][:3])  # the other dimensions are untouched
    assert json.loads((dataset / "meta" / "stats.json.orig").read_text())["action"] == raw
    again = run_cli([cli("advla-widen-stats"), f"--dataset-root={dataset}", f"--policy-path={tiny_checkpoint['ckpt']}"],
                    cwd=tmp_path)
    assert "left as it was" in again.stdout
    done = run_cli(_finetune(tiny_checkpoint["ckpt"], dataset, tmp_path / "after", tmp_path), cwd=tmp_path)
    assert "loss_fm:" in done.stdout + done.stderr
