"""Held-out chunk error against constant-action baselines: a signal even a run too short to succeed has.

On frames of the held-out episodes, the trained policy's chunk (the checkpoint's own inference mode, through its
own processors) is compared with the recorded chunk, in normalized action units, padded steps excluded. Two
baselines on the same frames: the zero action (the middle of the training range after normalization) and the
best constant action (the per-dimension mean of these held-out chunks themselves: no constant action does
better, so beating it means the policy reacts to what it sees).
"""

from __future__ import annotations

from pathlib import Path

import torch


@torch.no_grad()
def heldout_chunk_error(checkpoint: Path, dataset_root: Path, repo_id: str, episodes: list[int], *,
                        max_frames: int = 64, batch_size: int = 8, seed: int = 0) -> dict[str, float]:
    from .verifier_analysis import heldout_batches

    policy, batches = heldout_batches(checkpoint, dataset_root, repo_id, episodes, max_frames=max_frames,
                                      batch_size=batch_size)
    gen = torch.Generator().manual_seed(seed)
    preds, targets, valids = [], [], []
    for batch in batches:
        preds.append(policy.predict_action_chunk(batch, generator=gen))  # (B, H, A) normalized
        targets.append(batch["action"])
        valids.append((~batch["action_is_pad"])[..., None].float())  # (B, H, 1)
    pred, target, valid = torch.cat(preds), torch.cat(targets), torch.cat(valids)

    def mse(x: torch.Tensor) -> float:
        return float(((x - target).pow(2) * valid).sum() / (valid.sum() * target.shape[-1]))

    best_constant = (target * valid).sum((0, 1)) / valid.sum((0, 1))  # (A,)
    return {
        "frames": int(target.shape[0]),
        "inference_mode": policy.config.inference_mode,
        "mse_policy": mse(pred),
        "mse_zero_action": mse(torch.zeros_like(target)),
        "mse_best_constant": mse(best_constant.expand_as(target)),
    }


def describe(h: dict[str, float]) -> str:
    """One sentence, true whichever way the numbers fall."""
    ratio = h["mse_best_constant"] / max(h["mse_policy"], 1e-12)
    verdict = (f"{ratio:.1f}x lower than the best constant action's {h['mse_best_constant']:.3f}" if ratio > 1
               else f"not below the best constant action's {h['mse_best_constant']:.3f} (ratio {ratio:.2f})")
    return (f"held-out chunk error (MSE, normalized units, {h['frames']} frames of the untrained episodes, "
            f"{h['inference_mode']} mode): policy {h['mse_policy']:.3f}, {verdict}; zero action "
            f"{h['mse_zero_action']:.3f}")
