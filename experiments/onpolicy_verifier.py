"""Verification on the states the policy visits, labelled by the scripted expert (DAgger-style, offline).

The sweep's held-out frames are states of the expert's own trajectories; in simulation the policy drives itself
into other states. There the paper's verifier may rank drafts differently, which would explain why `adv` beats a
random draft on held-out frames and still solves fewer episodes than `diffusion` (verification_sweep.md,
pooled rows). MetaWorld's scripted expert can label *any* state, so this script rolls the policy out and, at
every chunk boundary, asks the expert what it would do from there:

    at a chunk boundary: render the frame as the recorder does (default renderer, 128 px, uint8), draft M chunks,
    verify them; save the MuJoCo state (mj_getState, integration state incl. mocap) and the env's Python-side
    counters, run the expert H steps from it (its actions, clipped, are the label), restore, check that the
    restore is exact (the expert's first action and the observation agree), then execute the `--follow` chunk's
    first n_action_steps actions.

Per chunk, raw action units: chosen (paper argmin) / random (mean over drafts) / mean of drafts / oracle error,
chosen - random and mean - chosen paired, 95% CI over episodes; also the rank correlation of the score with the
error. Same seeds and tasks as the sweep's `sim` stage.

    python experiments/onpolicy_verifier.py --steps 1200 [--follow adv|diffusion] [--episodes 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402


@torch.no_grad()
def rollout(policy, pre, post, menv, task_desc: str, seed: int, args) -> tuple[list[dict], bool]:
    from lerobot_policy_advla.demo.metaworld_data import _reset
    from lerobot_policy_advla.verifier import draft_spread

    cfg, model = policy.config, policy.model
    H, M, n_exec = cfg.chunk_size, args.num_drafts, cfg.n_action_steps
    raw_obs = _reset(menv, seed)
    gen = torch.Generator().manual_seed(seed)
    rows, success, step = [], False, 0
    while step < args.max_steps and not success:
        batch = pre(sl.policy_batch(sl.render_u8(menv, raw_obs, args.image_size), raw_obs, task_desc))
        prefix = model.prefill(*policy.prepare_inputs(batch))
        drafts = model.draft(prefix, M, noise=torch.randn(1, M, H, cfg.action_feature.shape[0], generator=gen))
        scores = model.verify(prefix, drafts)[0]  # (M,)
        raw = post(drafts[0]).numpy()  # (M, H, A) raw action units
        label = sl.expert_chunk(menv, raw_obs, H)  # (H, A)
        err = ((raw - label[None]) ** 2).mean((1, 2))  # (M,)
        mean_err = float(((raw.mean(0) - label) ** 2).mean())
        chosen = int(scores.argmax())
        rows.append({"chosen": float(err[chosen]), "random": float(err.mean()), "mean": mean_err,
                     "oracle": float(err.min()), "first": float(err[0]), "step": step,
                     "spread": float(draft_spread(drafts)[0]), "rho": sl.spearman(scores.numpy(), -err)})
        chunk = raw[chosen] if args.follow == "adv" else raw[0]
        raw_obs, n, success = sl.execute(menv, raw_obs, chunk[:n_exec])
        step += n
    return rows, success


def render_markdown(s: dict) -> str:
    ci = lambda d: f"{d['mean']:+.4f} [{d['ci95_episodes'][0]:+.4f}, {d['ci95_episodes'][1]:+.4f}]"  # noqa: E731
    return "\n".join([
        f"# Verification on policy-visited states (checkpoint `{s['checkpoint']}`, executing `{s['follow']}`)", "",
        f"Command: `{s['command']}`", "", f"Machine: {common.machine_line(s['machine'])}.", "",
        f"{len(s['episodes'])} episodes ({s['successes']} solved), {s['chunks']} chunks; at each chunk boundary the "
        "scripted expert labels the next H actions from the policy's own state. Raw action units, 95% CI over "
        "episodes.", "",
        common.markdown_table(["quantity", "value"], [
            ["MSE chosen / random draft / mean of drafts / oracle", " / ".join(
                f"{s['mse'][k]:.4f}" for k in ("chosen", "random", "mean", "oracle"))],
            ["chosen - random (< 0: verification helps)", ci(s["chosen_minus_random"])],
            ["mean of drafts - chosen (< 0: the mean is better)", ci(s["mean_minus_chosen"])],
            ["rank correlation score vs -error (mean over chunks)", f"{s['rank_corr_score_vs_minus_error']:+.3f}"],
            ["drafts' spread (normalized)", f"{s['spread']:.4f}"]]), ""])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", type=Path, default=Path("outputs/verification_sweep"))
    p.add_argument("--steps", type=int, default=1200, help="the sweep checkpoint (training budget)")
    p.add_argument("--follow", choices=["adv", "diffusion"], default="adv",
                   help="which chunk is executed: the verified one or the first draft")
    p.add_argument("--episodes", type=int, default=5, help="seeds per task, from --start-seed (the sweep's sim)")
    p.add_argument("--start-seed", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--results", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS
    from lerobot.policies.factory import make_pre_post_processors
    from studylib import load_policy

    from lerobot_policy_advla.demo.metaworld_data import _make_recording_env

    info = common.machine_info("cpu")
    ckpt = sl.checkpoint_dir(args.sweep, args.steps)
    policy, pre = load_policy(ckpt, "cpu")
    _, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    rows, episodes, t0 = [], [], time.perf_counter()
    for task in sl.TASKS:
        menv = _make_recording_env(task)
        if not sl.restore_is_exact(menv, args.start_seed, policy.config.chunk_size):
            raise RuntimeError(f"{task}: labelling twice from one state gave two chunks; the snapshot misses state")
        for seed in range(args.start_seed, args.start_seed + args.episodes):
            r, ok = rollout(policy, pre, post, menv, TASK_DESCRIPTIONS[task], seed, args)
            ep = len(episodes)
            rows += [{**x, "episode": ep} for x in r]
            episodes.append({"task": task, "seed": seed, "success": ok, "chunks": len(r)})
        menv.close()
    a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    summary = {"checkpoint": str(ckpt), "follow": args.follow, "chunks": len(rows), "episodes": episodes,
               "successes": sum(e["success"] for e in episodes), "seconds": time.perf_counter() - t0,
               "mse": {k: float(a[k].mean()) for k in ("chosen", "random", "mean", "oracle", "first")},
               "chosen_minus_random": {"mean": float((a["chosen"] - a["random"]).mean()),
                                       "ci95_episodes": sl.cluster_ci(a["chosen"] - a["random"], a["episode"])},
               "mean_minus_chosen": {"mean": float((a["mean"] - a["chosen"]).mean()),
                                     "ci95_episodes": sl.cluster_ci(a["mean"] - a["chosen"], a["episode"])},
               "rank_corr_score_vs_minus_error": float(np.nanmean(a["rho"])),
               "spread": float(a["spread"].mean()),
               "command": " ".join(["python", *sys.argv]), "machine": common.finish_machine_info(info)}
    out = args.results or sl.RESULTS_DIR / f"onpolicy_verifier_{args.steps:06d}_{args.follow}"
    common.write_outputs(out, summary, render_markdown(summary))
    print({k: summary[k] for k in ("successes", "chunks", "mse", "chosen_minus_random", "mean_minus_chosen",
                                   "rank_corr_score_vs_minus_error", "spread", "seconds")}, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
