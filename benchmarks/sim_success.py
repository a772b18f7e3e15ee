"""MetaWorld success rate of `adv`, `diffusion` and `ar` on the same weights (the paper's matched comparison).

    python benchmarks/sim_success.py --checkpoint <out>/train/checkpoints/last/pretrained_model \
        --tasks button-press-topdown-v3 --episodes 20 --max-steps 500

Every mode runs the same tasks and seeds (seeds start_seed .. start_seed + episodes - 1 per task), through
LeRobot's own evaluation loop (`lerobot_eval.eval_policy`: `make_env`'s `LocalVectorEnv`,
`prepare_canonical_observation`, the env and policy processors, `select_action`), with no video rendering. Only the inference mode (and nothing else) is
switched on the one loaded policy between runs.

Budget: --max-steps caps each episode (`eval_policy(max_episode_steps=...)`, what `--eval.max_episode_steps`
sets in lerobot-eval; MetaWorld's own limit is 500; an episode succeeds as soon as the task does), --episodes sets the number of seeds per task. Renderer: `fast` lowers the shadow-map resolution to 1024
and turns off multisampling; at the policy's input size the frames stay within a few 1/255 of MetaWorld's
default render (measured per task, `renderer_check` in the JSON), at about 2-3x fewer ms per step. `default`
renders exactly as lerobot-eval does (what the demo's recorder trains on).

`ar` is reported as two rows: `ar (with fallback)` (every episode; a chunk whose action text is invalid is
replaced by a flow draft, `ar_invalid_fallback=diffusion`) and `ar (pure)` (only the episodes in which no chunk fell
back), each with the fallback rate (fallback chunks / `ar` chunks) and the share of pure episodes beside it.

Intervals: 95% Wilson per mode; adv - diffusion, adv - ar (every episode) and adv - ar pure (the same seeds, only
the episodes `ar` decoded without fallback) as paired bootstraps over (task, seed) episodes.
Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla for checkpoints' config.json)

logger = logging.getLogger("sim_success")
RENDERERS = {"fast": {"shadowsize": 1024, "offsamples": 0}, "default": {}}


# ---- env -----------------------------------------------------------------------------------------------------


def metaworld_envs(vec_env) -> list:
    """The `lerobot.sim.integrations.metaworld.MetaworldEnv` objects a LeRobot `LocalVectorEnv` steps.

    LeRobot 0.7 exposes no accessor: `LocalVectorEnv._envs` holds them (built when the vector env is created,
    their MuJoCo sims lazily on the first reset), unwrapped.
    """
    envs = [getattr(env, "unwrapped", env) for env in vec_env._envs]
    if not envs or not all(hasattr(env, "_ensure_env") for env in envs):
        raise TypeError(f"expected a LocalVectorEnv of MetaworldEnv (built, in this process), got {envs or vec_env}")
    return envs


def configure(vec_env, renderer: str) -> None:
    """Apply the renderer quality to every sub-env of a LeRobot MetaWorld vector env.

    The render quality must be set before MuJoCo's offscreen context exists (it is created on the first render),
    so it is applied right after the lazy `MetaworldEnv._ensure_env` builds the simulator. The step budget is
    `evaluate`'s (`eval_policy(max_episode_steps=...)`).
    """
    settings = RENDERERS[renderer]
    if not settings:
        return
    for env in metaworld_envs(vec_env):
        build = env._ensure_env

        def ensure(env=env, build=build):
            fresh = env._env is None
            build()
            if fresh:
                quality = env._env.model.vis.quality
                for key, value in settings.items():
                    setattr(quality, key, value)

        env._ensure_env = ensure


def make_vec_env(task: str, n_envs: int, renderer: str):
    """(LeRobot's MetaWorld config with its features from the sim, as lerobot-eval fills them; the vector env)."""
    from dataclasses import replace

    from lerobot.envs import descriptor_features
    from lerobot.envs.configs import MetaworldEnvConfig
    from lerobot.envs.factory import make_env

    env_cfg = MetaworldEnvConfig(task=task)
    envs = make_env(env_cfg, n_envs=n_envs, use_async_envs=False)  # {task: {0: LocalVectorEnv}}
    vec_env = envs[task][0]
    configure(vec_env, renderer)
    return replace(env_cfg, features=descriptor_features(vec_env.descriptor)), vec_env


def renderer_check(task: str, renderer: str, image_size: int) -> dict:
    """Largest and mean |renderer - default| of the seed-0 reset frame at the policy's input size, in 1/255."""
    from lerobot.sim.integrations.metaworld import MetaworldEnv

    from lerobot_policy_advla.demo.metaworld_data import policy_image

    frames = []
    for name in (renderer, "default"):
        env = MetaworldEnv(task=task, obs_type="pixels_agent_pos")
        if RENDERERS[name]:
            env._ensure_env()
            for key, value in RENDERERS[name].items():
                setattr(env._env.model.vis.quality, key, value)
        obs, _ = env.reset(seed=0)
        frames.append(policy_image(obs["pixels"], image_size))
        env.close()
    diff = (frames[0] - frames[1]).abs() * 255
    return {"renderer": renderer, "mean_abs_diff_255": float(diff.mean()), "max_abs_diff_255": float(diff.max()),
            "image_size": image_size}


# ---- evaluation ----------------------------------------------------------------------------------------------


def load_policy(checkpoint: Path, env_cfg, device: str):
    """As lerobot-eval does: `make_policy(cfg, env_cfg)` and the checkpoint's processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path = str(checkpoint)
    cfg.device = device
    policy = make_policy(cfg=cfg, env_cfg=env_cfg).eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": device}, "rename_observations_processor": {"rename_map": {}}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=cfg)
    return policy, pre, post, env_pre, env_post


def evaluate(policy, procs, vec_env, mode: str, episodes: int, start_seed: int, max_steps: int = 500) -> dict:
    """`episodes` episodes of one mode, one batched rollout at a time (seeds start_seed.. as one eval_policy call).

    In `ar` mode also the chunks per episode and how many of them fell back to a flow draft (invalid action text,
    `ar_invalid_fallback="diffusion"`), read from the policy's per-row tally after each rollout.
    """
    from lerobot.scripts.lerobot_eval import eval_policy

    pre, post, env_pre, env_post = procs
    policy.config.inference_mode = mode
    n_envs = vec_env.num_envs
    out = {"successes": [], "seeds": [], **({"ar_chunks": [], "ar_fallbacks": []} if mode == "ar" else {})}
    t0 = time.perf_counter()
    for start in range(start_seed, start_seed + episodes, n_envs):
        chunks0 = policy.ar_chunk_count if mode == "ar" else 0  # ADVLA's tally; other policy types have none
        with torch.no_grad():
            info = eval_policy(vec_env, policy, env_pre, env_post, pre, post, n_episodes=n_envs,
                               max_episodes_rendered=0, start_seed=start, max_episode_steps=max_steps)
        out["successes"] += [bool(e["success"]) for e in info["per_episode"]]
        out["seeds"] += [int(e["seed"]) for e in info["per_episode"]]
        if mode == "ar":  # every row of a batched rollout is asked for the same number of chunks
            tally = policy.episode_ar_fallbacks
            out["ar_chunks"] += [(policy.ar_chunk_count - chunks0) // n_envs] * n_envs
            out["ar_fallbacks"] += tally.tolist() if tally is not None else [0] * n_envs
    out["wall_s"] = time.perf_counter() - t0
    return out


def mode_row(successes: list[bool], wall_s: float, **extra) -> dict:
    lo, hi = common.wilson_interval(sum(successes), len(successes))
    rate = sum(successes) / len(successes) if successes else float("nan")
    return {"success_rate": rate, "ci95": [lo, hi], "successes": int(sum(successes)), "episodes": len(successes),
            "wall_s": wall_s, **extra}


def ar_rows(per_task: dict, tasks: list[str]) -> dict:
    """`ar` as two rows: with fallback (every episode) and pure (only the episodes with no fallback chunk).

    Both carry the fallback rate (fallback chunks / `ar` chunks over the episodes of the row) and the share of
    episodes that were pure AR, so no `ar` success rate is read without knowing how much of it was diffusion.
    """
    runs = [per_task[t]["ar"] for t in tasks]
    succ = [s for r in runs for s in r["successes"]]
    fb = [f for r in runs for f in r["ar_fallbacks"]]
    ch = [c for r in runs for c in r["ar_chunks"]]
    pure = [s for s, f in zip(succ, fb, strict=True) if f == 0]
    shared = {"ar_fallback_chunks": int(sum(fb)), "ar_chunks": int(sum(ch)),
              "ar_fallback_rate": sum(fb) / max(sum(ch), 1), "pure_episodes": len(pure),
              "pure_episode_rate": len(pure) / max(len(succ), 1), "all_episodes": len(succ)}
    wall = sum(r["wall_s"] for r in runs)
    return {"ar (with fallback)": mode_row(succ, wall, **shared),
            "ar (pure)": mode_row(pure, wall, **shared)}


def paired_difference(a: list[bool], b: list[bool]) -> dict:
    if not a:
        return {"points": float("nan"), "ci95_points": [float("nan")] * 2, "n": 0}
    d = np.asarray(a, float) - np.asarray(b, float)
    lo, hi = common.bootstrap_ci(d)
    return {"points": 100 * float(d.mean()), "ci95_points": [100 * lo, 100 * hi], "n": int(d.size)}


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    info = common.machine_info(args.device)
    per_task: dict[str, dict] = {}
    checks = []
    for task in args.tasks:
        env_cfg, vec_env = make_vec_env(task, args.batch_size, args.renderer)
        policy, *procs = load_policy(args.checkpoint, env_cfg, args.device)
        image_size = policy.config.image_size or policy.model.backbone.native_image_size
        if args.renderer != "default":
            checks.append({"task": task, **renderer_check(task, args.renderer, image_size)})
        per_task[task] = {mode: evaluate(policy, procs, vec_env, mode, args.episodes, args.start_seed,
                                         args.max_steps) for mode in args.modes}
        vec_env.close()
    common.finish_machine_info(info)
    modes = {}
    for mode in args.modes:
        if mode == "ar":
            modes.update(ar_rows(per_task, args.tasks))
            continue
        succ = [s for task in args.tasks for s in per_task[task][mode]["successes"]]
        modes[mode] = mode_row(succ, sum(per_task[t][mode]["wall_s"] for t in args.tasks))
    flat = {m: [s for t in args.tasks for s in per_task[t][m]["successes"]] for m in args.modes}
    diffs = {f"adv_minus_{m}": paired_difference(flat["adv"], flat[m]) for m in args.modes if m != "adv"
             and "adv" in flat}
    if "adv" in flat and "ar" in flat:  # the same seeds, restricted to the episodes `ar` decoded without fallback
        pure = [f == 0 for t in args.tasks for f in per_task[t]["ar"]["ar_fallbacks"]]
        diffs["adv_minus_ar_pure"] = paired_difference([a for a, p in zip(flat["adv"], pure, strict=True) if p],
                                                       [b for b, p in zip(flat["ar"], pure, strict=True) if p])
        diffs["adv_minus_ar"]["note"] = "ar with fallback: every episode"
    targets = {}
    if "adv_minus_diffusion" in diffs:
        d = diffs["adv_minus_diffusion"]
        targets["adv_minus_diffusion_points"] = {"value": d["points"], "ci95": d["ci95_points"], "target": ">= 3",
                                                 "met": d["points"] >= 3}
    return {"benchmark": "sim_success", "command": " ".join(["python", *sys.argv]), "machine": info,
            "setup": {"checkpoint": str(args.checkpoint), "tasks": args.tasks, "modes": args.modes,
                      "episodes_per_task": args.episodes, "start_seed": args.start_seed, "max_steps": args.max_steps,
                      "renderer": args.renderer, "batch_size": args.batch_size},
            "renderer_check": checks, "modes": modes, "paired_differences": diffs, "per_task": per_task,
            "targets": targets}


def _pct(rate: float) -> str:
    return "n/a" if rate != rate else f"{100 * rate:.1f}%"


def _fallback(row: dict) -> str:
    if "ar_fallback_rate" not in row:
        return ""
    return (f"{100 * row['ar_fallback_rate']:.1f}% of {row['ar_chunks']} chunks; "
            f"{row['pure_episodes']}/{row['all_episodes']} episodes pure")


def render_markdown(result: dict) -> str:
    s = result["setup"]
    rows = [[m, _pct(r["success_rate"]), f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]",
             f"{r['successes']}/{r['episodes']}", _fallback(r), r["wall_s"]] for m, r in result["modes"].items()]
    drows = [[k, d["points"], f"[{d['ci95_points'][0]:.1f}, {d['ci95_points'][1]:.1f}]", d["n"]]
             for k, d in result["paired_differences"].items()]
    checks = "; ".join(f"{c['task']}: mean {c['mean_abs_diff_255']:.2f}/255, max {c['max_abs_diff_255']:.0f}/255"
                       for c in result["renderer_check"]) or "default renderer"
    return "\n".join([
        f"# MetaWorld success: {', '.join(s['tasks'])}",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}.",
        "",
        f"{s['episodes_per_task']} seeds per task from {s['start_seed']}, at most {s['max_steps']} steps, renderer "
        f"`{s['renderer']}` (vs default frame: {checks}).",
        "",
        common.markdown_table(["mode", "success", "95% CI (Wilson)", "successes", "ar fallback", "wall s"], rows),
        "",
        "`ar (with fallback)`: every episode, including chunks whose invalid action text was replaced by a flow "
        "draft (`ar_invalid_fallback=diffusion`); `ar (pure)`: only the episodes in which no chunk fell back. "
        "ar fallback = fallback chunks / `ar` chunks over all `ar` episodes, and pure episodes / episodes.",
        "",
        common.markdown_table(["paired difference", "points", "95% CI", "episodes"], drows),
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--tasks", type=lambda s: s.split(","), default=["button-press-topdown-v3"])
    p.add_argument("--modes", type=lambda s: s.split(","), default=["adv", "diffusion", "ar"])
    p.add_argument("--episodes", type=int, default=10, help="seeds per task")
    p.add_argument("--start-seed", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--renderer", choices=sorted(RENDERERS), default="fast")
    p.add_argument("--batch-size", type=int, default=1, help="envs stepped together (batched inference)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", type=Path, help="output stem (default benchmarks/results/sim_success)")
    args = p.parse_args(argv)
    if args.episodes % args.batch_size:
        p.error(f"--episodes ({args.episodes}) must be a multiple of --batch-size ({args.batch_size})")
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    out = args.out or common.RESULTS_DIR / "sim_success"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
