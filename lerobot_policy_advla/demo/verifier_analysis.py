"""What the verifier does on held-out data: does the draft it picks have a lower error than a random draft?

For held-out frames of a dataset, the trained policy drafts M chunks and verifies them (exactly the `adv` path
of `predict_action_chunk`). Each draft's error is its mean squared distance to the recorded chunk in normalized
action units (padded steps excluded).

"The chosen draft has a lower perplexity than the rejected ones" is true by construction of argmin, so it is not
reported. What is reported, per frame and then over frames:
- random: the expected error of a uniformly random draft, i.e. the mean error over the frame's M drafts (the one
  definition of "random" in this report);
- chosen - random, paired per frame, with a 95% bootstrap interval over frames (< 0: verification helps);
- the oracle gap chosen - oracle (oracle = the frame's lowest-error draft): what a perfect verifier would gain;
- the mean per-frame Spearman rank correlation of perplexity with error (> 0: lower perplexity, lower error);
- what verification has to beat, on the same frames: the mean of the M drafts (`selection=draft_mean`, no verify
  pass) and one Euler step from noise (`inference_mode=diffusion`, `num_steps=1`: the expert's estimate of
  E[a | obs]), each minus chosen (< 0: the cheap rule is the better chunk). On scripted, deterministic
  demonstrations both usually win (docs/verification.md); verification can only pay where they do not.
- `adv` against `diffusion`: chosen minus one draft's expected error, with the interval over held-out episodes
  (resampling whole episodes), the one that holds when frames of an episode are correlated.
The other intervals resample frames: frames of one episode are correlated, so with few held-out episodes they are
optimistic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch

BOOTSTRAP_SAMPLES = 2000


@dataclass
class VerifierStats:
    frames: int
    num_drafts: int
    perplexity: list[list[float]]  # (frames, M) perplexity of each draft's text
    error: list[list[float]]  # (frames, M) MSE of each draft to the recorded chunk
    chosen: list[int]  # (frames,) the draft the policy executed (argmin perplexity)
    mean_error: list[float] | None = None  # (frames,) MSE of the mean of the M drafts
    one_step_error: list[float] | None = None  # (frames,) MSE of a one-Euler-step draft
    episodes: list[int] | None = None  # (frames,) the episode of each frame (None in old report.json files)

    def summary(self) -> dict[str, float | list[float]]:
        error, chosen = torch.tensor(self.error), torch.tensor(self.chosen)
        s = selection_summary(torch.tensor(self.perplexity), error, chosen)
        s |= cheap_rules_summary(error, chosen, self.mean_error, self.one_step_error)
        if self.episodes is not None:
            s |= adv_vs_diffusion_summary(error, chosen, torch.tensor(self.episodes))
        return s

    def to_dict(self) -> dict:
        return {**asdict(self), "summary": self.summary()}


def _rank(x: torch.Tensor) -> torch.Tensor:
    return torch.argsort(torch.argsort(x)).float()


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = _rank(a.flatten()), _rank(b.flatten())
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()).clamp_min(1e-12))


def bootstrap_mean_ci(x: torch.Tensor, *, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> list[float]:
    """95% percentile bootstrap interval of the mean of x (N,), resampling the N frames."""
    g = torch.Generator().manual_seed(seed)
    means = x.double()[torch.randint(0, x.numel(), (samples, x.numel()), generator=g)].mean(1)
    return [float(means.quantile(0.025)), float(means.quantile(0.975))]


def episode_bootstrap_ci(x: torch.Tensor, episodes: torch.Tensor, *, samples: int = BOOTSTRAP_SAMPLES,
                         seed: int = 0) -> list[float]:
    """95% percentile bootstrap interval of the mean of x (N,) over frames, resampling whole episodes (the
    frames of one episode are correlated; resampling frames would make the interval too narrow).
    episodes (N,) the episode of each frame."""
    ids = episodes.unique()
    sums = torch.stack([x.double()[episodes == e].sum() for e in ids])  # (E,)
    counts = torch.stack([(episodes == e).sum().double() for e in ids])
    g = torch.Generator().manual_seed(seed)
    pick = torch.randint(0, ids.numel(), (samples, ids.numel()), generator=g)
    means = sums[pick].sum(1) / counts[pick].sum(1)
    return [float(means.quantile(0.025)), float(means.quantile(0.975))]


def adv_vs_diffusion_summary(error: torch.Tensor, chosen: torch.Tensor, episodes: torch.Tensor) -> dict:
    """`adv` against `diffusion` on the same held-out frames: the chosen draft's error minus one draft's expected
    error (the mean over the frame's M drafts: `diffusion` runs one draft from the same distribution), paired per
    frame, with the 95% interval over episodes. error (N, M); chosen (N,); episodes (N,)."""
    diff = error[torch.arange(error.shape[0]), chosen] - error.mean(1)
    return {"adv_minus_diffusion": {"mean": float(diff.double().mean()), "ci95": episode_bootstrap_ci(diff, episodes),
                                    "episodes": int(episodes.unique().numel())}}


def _mean_ci(x: torch.Tensor) -> dict[str, float | list[float]]:
    return {"mean": float(x.double().mean()), "ci95": bootstrap_mean_ci(x)}


def selection_summary(perplexity: torch.Tensor, error: torch.Tensor, chosen: torch.Tensor) -> dict:
    """Per-frame selection statistics over frames. perplexity, error (N, M); chosen (N,) the executed draft."""
    rows = torch.arange(error.shape[0])
    err_chosen = error[rows, chosen]
    err_random = error.mean(1)  # expected error of a uniformly random draft
    err_oracle = error.min(1).values
    rho = torch.tensor([spearman(p, e) for p, e in zip(perplexity, error, strict=True)])
    return {
        "frames": int(error.shape[0]),
        "num_drafts": int(error.shape[1]),
        "mse_chosen": float(err_chosen.mean()),
        "mse_random": float(err_random.mean()),
        "mse_oracle": float(err_oracle.mean()),
        "chosen_minus_random": _mean_ci(err_chosen - err_random),
        "chosen_minus_oracle": _mean_ci(err_chosen - err_oracle),
        "chosen_beats_random_rate": float((err_chosen < err_random).double().mean()),
        "spearman_ppl_vs_error": _mean_ci(rho),
    }


def cheap_rules_summary(error: torch.Tensor, chosen: torch.Tensor, mean_error, one_step_error) -> dict:
    """`draft_mean_minus_chosen` / `one_step_minus_chosen` (paired per frame, 95% CI), each only where its error
    list is given (None, as in report.json files of the old format, leaves it out). error (N, M); chosen (N,);
    mean_error / one_step_error (N,) lists or None."""
    err_chosen = error[torch.arange(error.shape[0]), chosen]
    out = {}
    for key, errs in (("draft_mean", mean_error), ("one_step", one_step_error)):
        if errs is not None:
            e = torch.tensor(errs, dtype=err_chosen.dtype)
            out[f"mse_{key}"] = float(e.mean())
            out[f"{key}_minus_chosen"] = _mean_ci(e - err_chosen)
    return out


def heldout_batches(checkpoint: Path, dataset_root: Path, repo_id: str, episodes: list[int], *, max_frames: int,
                    batch_size: int):
    """(policy, preprocessed batches) for frames of `episodes` with their action chunks, through the checkpoint's
    own processors on the CPU. `max_frames` frames evenly spaced over all frames of `episodes` (every episode
    contributes, not only the first ones); each batch holds `action` and `action_is_pad` (normalized).
    `heldout_frames` also gives each frame's episode."""
    policy, batches, _ = heldout_frames(checkpoint, dataset_root, repo_id, episodes, max_frames=max_frames,
                                        batch_size=batch_size)
    return policy, batches


def heldout_frames(checkpoint: Path, dataset_root: Path, repo_id: str, episodes: list[int], *, max_frames: int,
                   batch_size: int):
    """`heldout_batches` and the episode index of every frame, in batch order: (policy, batches, episodes)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from ..modeling_advla import ADVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy = ADVLAPolicy.from_pretrained(checkpoint).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint),
                                      preprocessor_overrides={"device_processor": {"device": "cpu"}})
    # pyav named: the reading backend the recorder wrote for (no torchcodec probe and its FFmpeg warnings)
    fps = LeRobotDataset(repo_id, root=dataset_root, episodes=episodes, video_backend="pyav").fps
    ds = LeRobotDataset(repo_id, root=dataset_root, episodes=episodes, video_backend="pyav",
                        delta_timestamps={"action": [i / fps for i in range(cfg.chunk_size)]})
    indices = torch.linspace(0, len(ds) - 1, min(max_frames, len(ds))).round().long().unique().tolist()
    batches, frame_episodes = [], []
    for start in range(0, len(indices), batch_size):
        items = [ds[i] for i in indices[start : start + batch_size]]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
        batch["task"] = [it["task"] for it in items]
        frame_episodes += [int(it["episode_index"]) for it in items]
        batches.append(pre(batch))
    return policy, batches, frame_episodes


@torch.no_grad()
def analyze_verifier(
    checkpoint: Path,
    dataset_root: Path,
    repo_id: str,
    episodes: list[int],
    *,
    num_drafts: int = 8,
    max_frames: int = 64,
    batch_size: int = 8,
    seed: int = 0,
) -> VerifierStats:
    """Draft and verify on frames of `episodes` (held out from training) with the checkpoint's processors."""
    policy, batches, frame_episodes = heldout_frames(checkpoint, dataset_root, repo_id, episodes,
                                                     max_frames=max_frames, batch_size=batch_size)
    gen = torch.Generator().manual_seed(seed)
    one_gen = torch.Generator().manual_seed(seed + 1)  # its own stream: the M drafts do not depend on it
    model = policy.model
    ppl_rows, err_rows, chosen, mean_err, one_err = [], [], [], [], []
    for batch in batches:
        inputs = policy.prepare_inputs(batch)
        out = model.sample_actions(*inputs, mode="adv", num_drafts=num_drafts, generator=gen)
        target = batch["action"][:, None]  # (B, 1, H, A) normalized
        valid = (~batch["action_is_pad"])[:, None, :, None].float()  # (B, 1, H, 1)

        def mse(chunks: torch.Tensor) -> torch.Tensor:  # (B, K, H, A) -> (B, K)
            return ((chunks - target).pow(2) * valid).sum((2, 3)) / (valid.sum((2, 3)) * target.shape[-1])

        # one Euler step from noise, the same prefix the drafts had
        one = model.draft(model.prefill(*inputs), 1, num_steps=1, generator=one_gen)  # (B, 1, H, A)
        ppl_rows += torch.exp(-out.scores).tolist()
        err_rows += mse(out.drafts).tolist()
        chosen += out.chosen.tolist()
        mean_err += mse(out.drafts.mean(1, keepdim=True))[:, 0].tolist()
        one_err += mse(one)[:, 0].tolist()
    return VerifierStats(frames=len(chosen), num_drafts=num_drafts, perplexity=ppl_rows, error=err_rows, chosen=chosen,
                         mean_error=mean_err, one_step_error=one_err, episodes=frame_episodes)
