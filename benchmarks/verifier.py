"""The paper's verifier ablations, offline, from a trained checkpoint on held-out episodes of its local dataset.

    python benchmarks/verifier.py --checkpoint <out>/train/checkpoints/last/pretrained_model \
        --dataset-root <out>/dataset --repo-id local/metaworld_button-press-topdown-v3 [--episodes 38,39] \
        [--compare-checkpoint <a checkpoint trained with --policy.action_codec=bins>]

Held-out episodes: --episodes, or by default every episode of the dataset that the checkpoint's
`train_config.json` did not train on (`--dataset.episodes`). Frames are taken evenly from those episodes
(--max-frames); errors are mean squared errors to the recorded chunk in the policy's normalized action units
(padded steps excluded). All drafts are the checkpoint's own (`ADVLAModel.draft`, `--num-drafts`, seeded noise);
scores are `ADVLAModel.verify` (mean log-probability of the action text over the cached prompt).

Ablations (all in one pass over the frames, one prefill per batch):
1. noise robustness: one clean chunk among M-1 copies corrupted by Gaussian noise of std sigma (normalized units),
   the clean one at a random position; the rate at which the verifier picks the clean one, per sigma. Clean =
   the recorded chunk (`ground_truth`) and, separately, the model's own first draft (`draft`). Chance = 1/M.
2. K-th best: error when executing the K-th best draft by perplexity, K = 1..M.
3. selection: argmin-perplexity draft against random and against the oracle (lowest-error) draft; paired
   bootstrap interval of each difference; the mean per-frame Spearman correlation of perplexity with error, with
   its own bootstrap interval. Random is the expected error of a uniformly random draft, i.e. the mean error over
   the frame's M drafts (the only "random" baseline reported).
4. codec: the same metrics for --compare-checkpoint (e.g. trained with `--policy.action_codec=bins`, VLA-0 style
   per-step integers) side by side.
5. language sensitivity: the instruction replaced by another task's (--swap-instruction; default: another task of
   the dataset, else a different MetaWorld task description): how often the chosen draft changes, how the
   perplexity of the recorded chunk and of the drafts changes, and the error of drafts drawn from the same noise
   under the swapped instruction.

Intervals: 95% bootstrap over frames (frames of one episode are correlated: with few held-out episodes the
intervals are optimistic) and Wilson intervals for rates. Writes <out>.json and <out>.png.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla for checkpoints' config.json)

logger = logging.getLogger("verifier")
DEFAULT_SIGMAS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)
FALLBACK_SWAP_TASKS = ("drawer-open-v3", "reach-v3")  # MetaWorld tasks whose description replaces the instruction


# ---- data ----------------------------------------------------------------------------------------------------


def held_out_episodes(checkpoint: Path, total_episodes: int) -> list[int]:
    """Episodes of the dataset the checkpoint did not train on (from its train_config.json)."""
    path = Path(checkpoint) / "train_config.json"
    trained = json.loads(path.read_text()).get("dataset", {}).get("episodes") if path.is_file() else None
    if trained is None:
        raise SystemExit(
            f"Cannot tell the held-out episodes: {path} does not list `dataset.episodes` (trained on all of them?). "
            "Pass --episodes with episodes the checkpoint never saw."
        )
    held = [e for e in range(total_episodes) if e not in set(trained)]
    if not held:
        raise SystemExit(f"The checkpoint trained on all {total_episodes} episodes; pass --episodes explicitly.")
    return held


def load_frames(repo_id: str, root: Path, episodes: list[int], chunk_size: int, max_frames: int,
                batch_size: int) -> list[dict]:
    """Raw batches (before the preprocessor) of frames spread evenly over `episodes`, with action chunks.

    `max_frames` indices evenly spaced over all frames of `episodes` (every frame if there are fewer), so
    every episode contributes (a stride rounded down and then cut at `max_frames` kept only the first ones).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = LeRobotDataset(repo_id, root=root, episodes=episodes).fps
    ds = LeRobotDataset(repo_id, root=root, episodes=episodes,
                        delta_timestamps={"action": [i / fps for i in range(chunk_size)]})
    indices = np.unique(np.linspace(0, len(ds) - 1, min(max_frames, len(ds))).round().astype(int)).tolist()
    batches = []
    for start in range(0, len(indices), batch_size):
        items = [ds[i] for i in indices[start : start + batch_size]]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
        batch["task"] = [it["task"] for it in items]
        batches.append(batch)
    return batches


def swap_instruction(batches: list[dict], explicit: str | None) -> str:
    if explicit:
        return explicit
    tasks = sorted({t for b in batches for t in b["task"]})
    if len(tasks) > 1:
        return tasks[1]
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

    return next(TASK_DESCRIPTIONS[k] for k in FALLBACK_SWAP_TASKS if TASK_DESCRIPTIONS[k] != tasks[0])


def load_policy(checkpoint: Path, device: str):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy = ADVLAPolicy.from_pretrained(checkpoint).to(device).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint),
                                      preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre


# ---- per-frame measurements ----------------------------------------------------------------------------------


def chunk_error(drafts: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """MSE of each draft (B, M, H, A) to target (B, H, A) over valid steps (is_pad (B, H) True = padded): (B, M)."""
    valid = (~is_pad)[:, None, :, None].to(drafts.dtype)  # (B, 1, H, 1)
    sq = (drafts - target[:, None]).pow(2) * valid
    return sq.sum((2, 3)) / (valid.sum((2, 3)) * target.shape[-1]).clamp_min(1)


@dataclass
class Records:
    """Per-frame arrays, concatenated over batches."""

    scores: list = field(default_factory=list)  # (B, M) mean log-prob of each draft
    errors: list = field(default_factory=list)  # (B, M)
    picked_clean: dict = field(default_factory=dict)  # (source, sigma) -> list of (B,) bool
    swap_scores: list = field(default_factory=list)  # (B, M) same drafts, swapped instruction
    gt_score: list = field(default_factory=list)  # (B,)
    gt_score_swap: list = field(default_factory=list)  # (B,)
    swap_draft_errors: list = field(default_factory=list)  # (B, M) drafts from the same noise, swapped instruction

    def array(self, name: str) -> np.ndarray:
        return torch.cat(getattr(self, name)).cpu().numpy()


@torch.no_grad()
def noise_robustness(model, prefix, clean: torch.Tensor, M: int, sigmas, gen: torch.Generator, rec: Records,
                     source: str) -> None:
    """One clean chunk (B, H, A) among M-1 noisy copies per sigma; records whether the verifier picks it.

    Heavily corrupted chunks render to long texts (many large DCT coefficients); `max_action_tokens` only caps
    what training and AR decoding produce, so it is lifted here to let the verifier score them all.
    """
    B = clean.shape[0]
    old_cap = model.config.max_action_tokens
    model.config.max_action_tokens = max(old_cap, 4096)
    try:
        _noise_robustness(model, prefix, clean, M, sigmas, gen, rec, source, B)
    finally:
        model.config.max_action_tokens = old_cap


def _noise_robustness(model, prefix, clean, M, sigmas, gen, rec, source, B) -> None:
    for sigma in sigmas:
        noise = torch.randn(B, M - 1, *clean.shape[1:], generator=gen).to(clean.device) * sigma
        pos = torch.randint(0, M, (B,), generator=gen)
        cands = []
        for b in range(B):
            noisy = clean[b][None] + noise[b]  # (M-1, H, A)
            p = int(pos[b])
            cands.append(torch.cat([noisy[:p], clean[b][None], noisy[p:]]))  # (M, H, A), clean at index p
        scores = model.verify(prefix, torch.stack(cands))  # (B, M)
        rec.picked_clean.setdefault((source, float(sigma)), []).append((scores.argmax(1).cpu() == pos))


@torch.no_grad()
def measure_batch(policy, pre, raw: dict, swap_task: str, args, gen: torch.Generator, rec: Records) -> None:
    model = policy.model
    batch = pre(dict(raw))
    images, ids, mask = policy.prepare_inputs(batch)
    target, is_pad = batch["action"], batch["action_is_pad"]  # normalized (B, H, A), (B, H)
    B, H, A = target.shape
    M = args.num_drafts
    prefix = model.prefill(images, ids, mask)
    noise = torch.randn(B, M, H, A, generator=gen).to(target.device)
    drafts = model.draft(prefix, M, noise=noise)  # (B, M, H, A)
    rec.scores.append(model.verify(prefix, drafts).cpu())
    rec.errors.append(chunk_error(drafts, target, is_pad).cpu())
    held = hold(target, is_pad)
    noise_robustness(model, prefix, held, M, args.sigmas, gen, rec, "ground_truth")
    noise_robustness(model, prefix, drafts[:, 0], M, args.sigmas, gen, rec, "draft")
    # language: the same images/state, another task's instruction
    swapped = pre({**dict(raw), "task": [swap_task] * B})
    swapped_inputs = policy.prepare_inputs(swapped)
    prefix2 = model.prefill(images, swapped_inputs.prompt_ids, swapped_inputs.prompt_mask)
    rec.swap_scores.append(model.verify(prefix2, drafts).cpu())
    rec.gt_score.append(model.verify(prefix, held[:, None])[:, 0].cpu())
    rec.gt_score_swap.append(model.verify(prefix2, held[:, None])[:, 0].cpu())
    rec.swap_draft_errors.append(chunk_error(model.draft(prefix2, M, noise=noise), target, is_pad).cpu())


def hold(target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    from lerobot_policy_advla.modeling_advla import hold_padded_steps

    return hold_padded_steps(target, is_pad)


# ---- summaries -----------------------------------------------------------------------------------------------


def _paired(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean of a - b with a bootstrap interval, and the rate a < b."""
    d = a - b
    lo, hi = common.bootstrap_ci(d)
    return {"mean_diff": float(d.mean()), "ci95": [lo, hi], "rate_lower": float((d < 0).mean()), "n": int(d.size)}


def _spearman_per_row(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman correlation of x[i] with y[i] for every row with variation in both (rows without it are left out)."""
    from scipy.stats import spearmanr

    return np.array([spearmanr(a, b).statistic for a, b in zip(x, y, strict=True) if np.ptp(a) > 0 and np.ptp(b) > 0])


def _spearman_rows(x: np.ndarray, y: np.ndarray) -> float:
    vals = _spearman_per_row(x, y)
    return float(np.mean(vals)) if vals.size else float("nan")


def selection_stats(scores: np.ndarray, errors: np.ndarray) -> dict:
    """`kth_best` and `selection` from the per-frame scores and errors (N, M) of the drafts."""
    M = scores.shape[1]
    order = np.argsort(-scores, axis=1, kind="stable")  # best (highest log-prob) first, as select_drafts
    ranked = np.take_along_axis(errors, order, axis=1)  # (N, M): error of the K-th best draft
    argmin_err = ranked[:, 0]
    random, oracle = errors.mean(1), errors.min(1)  # random: the expected error of a uniformly random draft
    kth = [common.mean_ci(ranked[:, k]) for k in range(M)]
    return {
        "kth_best": {"mse": kth, "spearman_K_vs_mean_error": _spearman_rows(
            np.arange(M)[None].astype(float), np.array([[k["mean"] for k in kth]])),
            "last_minus_first": _paired(ranked[:, -1], ranked[:, 0])},
        "selection": {
            "argmin": common.mean_ci(argmin_err), "random": common.mean_ci(random), "oracle": common.mean_ci(oracle),
            "argmin_minus_random": _paired(argmin_err, random),
            "argmin_minus_oracle": _paired(argmin_err, oracle),
            "spearman_ppl_vs_error": common.mean_ci(_spearman_per_row(-scores, errors)),
        },
    }


def summarize(rec: Records, args) -> dict:
    scores, errors = rec.array("scores"), rec.array("errors")  # (N, M)
    n, M = scores.shape
    noise = {}
    for (source, sigma), picks in sorted(rec.picked_clean.items()):
        hits = torch.cat(picks).numpy()
        lo, hi = common.wilson_interval(int(hits.sum()), hits.size)
        noise.setdefault(source, []).append({"sigma": sigma, "pick_rate": float(hits.mean()), "ci95": [lo, hi],
                                             "n": int(hits.size)})
    swap_scores = rec.array("swap_scores")
    gt, gt_swap = rec.array("gt_score"), rec.array("gt_score_swap")
    swap_err = rec.array("swap_draft_errors")
    return {
        "frames": n,
        "num_drafts": M,
        "noise_robustness": {"chance": 1.0 / M, **noise},
        **selection_stats(scores, errors),
        "language": {
            "swap_instruction": args.swap_task,
            "chosen_changed_rate": float((swap_scores.argmax(1) != scores.argmax(1)).mean()),
            "gt_logppl_swap_minus_orig": _paired(-gt_swap, -gt),
            "drafts_logppl_swap_minus_orig": _paired((-swap_scores).mean(1), (-scores).mean(1)),
            "swapped_drafts_mse_minus_orig": _paired(swap_err.mean(1), errors.mean(1)),
        },
        "per_frame": {"scores": scores, "errors": errors, "gt_score": gt, "gt_score_swap": gt_swap},
    }


def analyze(checkpoint: Path, args, batches: list[dict]) -> dict:
    policy, pre = load_policy(checkpoint, args.device)
    gen = torch.Generator().manual_seed(args.seed)
    rec = Records()
    t0 = time.perf_counter()
    for raw in batches:
        measure_batch(policy, pre, raw, args.swap_task, args, gen, rec)
    out = summarize(rec, args)
    out["checkpoint"] = str(checkpoint)
    out["action_codec"] = policy.config.action_codec
    out["analysis_s"] = time.perf_counter() - t0
    return out


def codec_row(res: dict, sigma: float = 0.5) -> dict:
    gt = {r["sigma"]: r for r in res["noise_robustness"]["ground_truth"]}
    sel = res["selection"]
    return {"action_codec": res["action_codec"], "checkpoint": res["checkpoint"],
            f"pick_rate_sigma{sigma}": gt.get(sigma, {}).get("pick_rate"),
            "argmin_minus_random": sel["argmin_minus_random"]["mean_diff"],
            "argmin_minus_random_ci95": sel["argmin_minus_random"]["ci95"],
            "argmin_mse": sel["argmin"]["mean"], "spearman_ppl_vs_error": sel["spearman_ppl_vs_error"]["mean"],
            "spearman_ppl_vs_error_ci95": sel["spearman_ppl_vs_error"]["ci95"]}


def targets(res: dict) -> dict:
    gt = {r["sigma"]: r for r in res["noise_robustness"]["ground_truth"]}
    sel, kth = res["selection"], res["kth_best"]
    out = {}
    if 0.5 in gt:
        out["clean_pick_rate_sigma0.5"] = {"value": gt[0.5]["pick_rate"], "ci95": gt[0.5]["ci95"], "target": ">= 0.9",
                                           "met": gt[0.5]["pick_rate"] >= 0.9}
    d = sel["argmin_minus_random"]
    out["argmin_below_random"] = {"value": d["mean_diff"], "ci95": d["ci95"], "quantity": "MSE argmin - random",
                                  "target": "< 0 with the interval",
                                  "met": d["ci95"][1] < 0}
    r = kth["last_minus_first"]  # the value and the interval are both MSE(K=M) - MSE(K=1), paired per frame
    out["error_rises_with_K"] = {"value": r["mean_diff"], "ci95": r["ci95"], "quantity": "MSE(K=M) - MSE(K=1)",
                                 "target": "> 0 with the interval", "met": r["ci95"][0] > 0}
    return out


# ---- plot ----------------------------------------------------------------------------------------------------


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = result["main"]
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    nr = main["noise_robustness"]
    for source, color in (("ground_truth", "tab:blue"), ("draft", "tab:orange")):
        rows = nr[source]
        s = [r["sigma"] for r in rows]
        p = [r["pick_rate"] for r in rows]
        err = np.array([[r["pick_rate"] - r["ci95"][0], r["ci95"][1] - r["pick_rate"]] for r in rows]).T
        ax[0, 0].errorbar(s, p, yerr=err, marker="o", capsize=3, color=color, label=f"clean = {source}")
    ax[0, 0].axhline(nr["chance"], ls="--", color="gray", label="chance 1/M")
    ax[0, 0].set(xlabel="sigma of the corruption (normalized units)", ylabel="clean draft picked",
                 title="noise robustness", ylim=(0, 1.05))
    ax[0, 0].legend()
    kth = main["kth_best"]["mse"]
    ks = np.arange(1, len(kth) + 1)
    m = np.array([k["mean"] for k in kth])
    ci = np.array([k["ci95"] for k in kth])
    ax[0, 1].errorbar(ks, m, yerr=[m - ci[:, 0], ci[:, 1] - m], marker="o", capsize=3)
    ax[0, 1].set(xlabel="K (K-th best draft by perplexity)", ylabel="MSE to the recorded chunk", title="K-th best")
    sel = main["selection"]
    names = ["argmin", "random", "oracle"]
    vals = np.array([sel[n]["mean"] for n in names])
    cis = np.array([sel[n]["ci95"] for n in names])
    ax[0, 2].bar(names, vals, yerr=[vals - cis[:, 0], cis[:, 1] - vals], capsize=4,
                 color=["tab:blue", "tab:orange", "tab:green"])
    ax[0, 2].set(ylabel="MSE to the recorded chunk", title="selection rule")
    pf = main["per_frame"]
    ax[1, 0].scatter(-np.asarray(pf["scores"]).ravel(), np.asarray(pf["errors"]).ravel(), s=6, alpha=0.4)
    ax[1, 0].set(xlabel="log-perplexity of the draft's text", ylabel="draft MSE",
                 title=f"perplexity vs error (per-frame Spearman {sel['spearman_ppl_vs_error']['mean']:.2f})")
    gt, gts = -np.asarray(pf["gt_score"]), -np.asarray(pf["gt_score_swap"])
    ax[1, 1].scatter(gt, gts, s=8)
    lim = [min(gt.min(), gts.min()), max(gt.max(), gts.max())]
    ax[1, 1].plot(lim, lim, ls="--", color="gray")
    lang = main["language"]
    ax[1, 1].set(xlabel="log-ppl of the recorded chunk, true instruction", ylabel="... swapped instruction",
                 title=f"language swap: chosen draft changes {lang['chosen_changed_rate']:.0%}")
    codecs = result.get("codec_ablation", [])
    if len(codecs) > 1:
        labels = [c["action_codec"] for c in codecs]
        ax[1, 2].bar(np.arange(len(codecs)) - 0.2, [c["pick_rate_sigma0.5"] for c in codecs], 0.4,
                     label="clean picked at sigma 0.5")
        ax[1, 2].bar(np.arange(len(codecs)) + 0.2, [-c["argmin_minus_random"] for c in codecs], 0.4,
                     label="MSE gain over random (mean of the M drafts)")
        ax[1, 2].set_xticks(np.arange(len(codecs)), labels)
        ax[1, 2].legend()
        ax[1, 2].set_title("codec ablation")
    else:
        ax[1, 2].text(0.5, 0.5, "codec ablation: pass --compare-checkpoint\n(a checkpoint trained with "
                      "--policy.action_codec=bins)", ha="center", va="center")
        ax[1, 2].axis("off")
    fig.suptitle(f"ADVLA verifier ablations, {main['frames']} held-out frames, M={main['num_drafts']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ---- main ----------------------------------------------------------------------------------------------------


def run(args) -> dict:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if args.threads:
        torch.set_num_threads(args.threads)
    info = common.machine_info(args.device)
    cfg = PreTrainedConfig.from_pretrained(args.checkpoint)
    total = LeRobotDatasetMetadata(args.repo_id, root=args.dataset_root).total_episodes
    episodes = args.episodes or held_out_episodes(args.checkpoint, total)
    args.num_drafts = args.num_drafts or cfg.num_drafts
    batches = load_frames(args.repo_id, args.dataset_root, episodes, cfg.chunk_size, args.max_frames, args.batch_size)
    args.swap_task = swap_instruction(batches, args.swap_instruction)
    main = analyze(args.checkpoint, args, batches)
    result = {"benchmark": "verifier", "command": " ".join(["python", *sys.argv]), "machine": info,
              "setup": {"checkpoint": str(args.checkpoint), "dataset_root": str(args.dataset_root),
                        "repo_id": args.repo_id, "episodes": episodes, "max_frames": args.max_frames,
                        "num_drafts": args.num_drafts, "sigmas": list(args.sigmas), "seed": args.seed},
              "main": main, "targets": targets(main)}
    codecs = [codec_row(main)]
    if args.compare_checkpoint:
        other = analyze(args.compare_checkpoint, args, batches)
        result["compare"] = other
        codecs.append(codec_row(other))
    result["codec_ablation"] = codecs
    common.finish_machine_info(info)
    return result


def _ci(ci) -> str:
    return f"[{ci[0]:.3g}, {ci[1]:.3g}]"


def _diff(d: dict) -> str:
    return f"{d['mean_diff']:+.3g} {_ci(d['ci95'])}"


def render_markdown(result: dict) -> str:
    main, t = result["main"], result["targets"]
    rows = [[r["sigma"], r["pick_rate"], _ci(r["ci95"]), r["n"]]
            for r in main["noise_robustness"]["ground_truth"]]
    sel = main["selection"]
    sel_rows = [[n, sel[n]["mean"], _ci(sel[n]["ci95"])] for n in ("argmin", "random", "oracle")]
    sel_rows += [["argmin - random (paired)", sel["argmin_minus_random"]["mean_diff"],
                  _ci(sel["argmin_minus_random"]["ci95"])],
                 ["argmin - oracle (paired)", sel["argmin_minus_oracle"]["mean_diff"],
                  _ci(sel["argmin_minus_oracle"]["ci95"])],
                 ["Spearman perplexity vs error (mean per frame)", sel["spearman_ppl_vs_error"]["mean"],
                  _ci(sel["spearman_ppl_vs_error"]["ci95"])]]
    kth = [[k + 1, r["mean"], _ci(r["ci95"])] for k, r in enumerate(main["kth_best"]["mse"])]
    lang = main["language"]
    trows = [[name, v.get("quantity", ""), v["value"], _ci(v["ci95"]) if "ci95" in v else "", v["target"],
              "yes" if v["met"] else "no"] for name, v in t.items()]
    codec = [[c["action_codec"], c["pick_rate_sigma0.5"], c["argmin_minus_random"], _ci(c["argmin_minus_random_ci95"]),
              c["argmin_mse"], c["spearman_ppl_vs_error"], _ci(c["spearman_ppl_vs_error_ci95"])]
             for c in result["codec_ablation"]]
    return "\n".join([
        f"# Verifier ablations ({main['frames']} held-out frames, M={main['num_drafts']})",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}.",
        "",
        *([f"{result['rerendered']}.", ""] if result.get("rerendered") else []),
        "Noise robustness (clean = the recorded chunk among M-1 noisy copies; chance = 1/M; at sigma = 0 all M are "
        "identical, a chance check):",
        "",
        common.markdown_table(["sigma", "clean picked", "95% CI", "n"], rows),
        "",
        "Selection (MSE to the recorded chunk, normalized units). Random = the expected error of a uniformly random "
        "draft: the mean over the frame's M drafts. Each value sits beside its own 95% bootstrap interval over frames:",
        "",
        common.markdown_table(["rule", "MSE", "95% CI"], sel_rows),
        "",
        "K-th best:",
        "",
        common.markdown_table(["K", "MSE", "95% CI"], kth),
        "",
        f"Spearman of K with the mean MSE of the K-th best (a rank correlation of the M means above; no interval): "
        f"{main['kth_best']['spearman_K_vs_mean_error']:.3g}.",
        "",
        f"Language swap to \"{lang['swap_instruction']}\" (same images and state): the chosen draft changes in "
        f"{lang['chosen_changed_rate']:.1%} of frames; log-perplexity of the recorded chunk "
        f"{_diff(lang['gt_logppl_swap_minus_orig'])}, of the drafts {_diff(lang['drafts_logppl_swap_minus_orig'])}; "
        f"MSE of drafts drawn from the same noise under the swapped instruction "
        f"{_diff(lang['swapped_drafts_mse_minus_orig'])}.",
        "",
        "Codec ablation:",
        "",
        common.markdown_table(["codec", "clean picked @0.5", "argmin - random MSE", "95% CI", "argmin MSE",
                               "Spearman ppl~err", "95% CI"], codec),
        "",
        common.markdown_table(["target", "quantity", "value", "95% CI", "threshold", "met"], trows),
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--dataset-root", type=Path, required=True)
    p.add_argument("--repo-id", required=True)
    p.add_argument("--episodes", type=lambda s: [int(x) for x in s.split(",")], default=None)
    p.add_argument("--compare-checkpoint", type=Path, help="e.g. trained with --policy.action_codec=bins")
    p.add_argument("--num-drafts", type=int, default=None, help="default: the checkpoint's num_drafts")
    p.add_argument("--sigmas", type=lambda s: [float(x) for x in s.split(",")], default=list(DEFAULT_SIGMAS))
    p.add_argument("--max-frames", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--swap-instruction", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", type=Path, help="output stem (default benchmarks/results/verifier)")
    return p.parse_args(argv)


def rerender(path: Path) -> dict:
    """A result .json written by an earlier version, its selection statistics recomputed from its own per-frame
    scores and errors (same drafts, nothing re-run); the noise and language ablations are kept as recorded."""
    result = json.loads(Path(path).read_text())
    runs = [result["main"], *([result["compare"]] if "compare" in result else [])]
    for res in runs:
        pf = res["per_frame"]
        res.update(selection_stats(np.asarray(pf["scores"], np.float32), np.asarray(pf["errors"], np.float32)))
    result["targets"] = targets(result["main"])
    result["codec_ablation"] = [codec_row(res) for res in runs]
    result["rerendered"] = f"selection statistics recomputed from per_frame by: python benchmarks/verifier.py " \
                           f"--rerender {path}"
    return result


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--rerender"]:  # python benchmarks/verifier.py --rerender <result.json>
        path = Path(argv[1])
        result = rerender(path)
        plot(result, path.with_suffix(".png"))
        common.write_outputs(path.with_suffix(""), result, render_markdown(result))
        return 0
    args = parse_args(argv)
    result = run(args)
    out = args.out or common.RESULTS_DIR / "verifier"
    plot(result, out.with_suffix(".png"))
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
