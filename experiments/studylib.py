"""What the studies in experiments/ share: the verification sweep's MetaWorld data and checkpoints, held-out
frames, the scoring rules, closed-loop labelling by the scripted expert, verification-head training, simulation
and latency loops, episode-cluster intervals, and the writer of the generated blocks in docs/findings.md.

Every study imports this module (and benchmarks/common.py, which this module puts on the path) and no other
study. The product benchmarks it builds on stay in benchmarks/: `verifier.py` (checkpoint loading, held-out
frames, chunk errors) and `sim_success.py` (LeRobot's `eval_policy` on MetaWorld, Wilson rows, paired
differences); they are re-exported here under the same names.

The sweep's layout (`verification_sweep.py` writes it, the other studies read it): `<out>/dataset` (four MetaWorld
v3 tasks, `EPISODES` per task, the last `HELD_OUT` of each never trained on), `<out>/train/checkpoints/<step>`.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))

import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla for checkpoints' config.json)
import sim_success  # noqa: E402
from sim_success import mode_row, paired_difference  # noqa: E402, F401  (re-exported for the studies)
from common import write_block  # noqa: E402, F401  (re-exported: the studies' blocks in FINDINGS)
from verifier import chunk_error, hold, load_frames, load_policy  # noqa: E402, F401  (re-exported)

REPO_ROOT = HERE.parent
RESULTS_DIR = HERE / "results"  # each study's <name>.{json,md,png}
FINDINGS = REPO_ROOT / "docs" / "findings.md"  # the generated blocks of the studies' headline tables

# ---- the verification sweep's data: four MetaWorld tasks, held-out episodes, checkpoints per budget ---------

TASKS = ("faucet-open-v3", "faucet-close-v3", "coffee-button-v3", "handle-press-v3")
EPISODES = 18  # recorded per task
HELD_OUT = 2  # the last episodes of each task, never trained on
REPO_ID = "local/metaworld_multitask"
STEPS, SAVE_FREQ = 3000, 300
DEFAULT_BUDGETS = (300, 600, 1200, 1800, 3000)


def episode_split(n_tasks: int = len(TASKS), per_task: int = EPISODES, held_out: int = HELD_OUT):
    """(train, held-out) episode indices: task i holds episodes i*per_task .. (i+1)*per_task - 1."""
    train, held = [], []
    for i in range(n_tasks):
        eps = list(range(i * per_task, (i + 1) * per_task))
        train += eps[: per_task - held_out]
        held += eps[per_task - held_out :]
    return train, held


def checkpoint_dir(out: Path, step: int) -> Path:
    return out / "train" / "checkpoints" / f"{step:06d}" / "pretrained_model"


def train_command(out: Path, steps: int = STEPS, save_freq: int = SAVE_FREQ) -> list[str]:
    """The demo's recipe (`advla-demo`'s `train_command`) on the multi-task data, checkpoints every save_freq."""
    from lerobot_policy_advla.demo.cli import DemoPlan, train_command as demo_train_command

    train, _ = episode_split()
    # one loader process: with one torch thread for the update (see stage_train) it overlaps the image decoding
    return demo_train_command(DemoPlan(steps=steps, num_workers=1), out / "dataset", REPO_ID, out / "train",
                              episodes=train, save_freq=save_freq)


def run_lerobot_train(cmd: list[str], out: Path, name: str) -> None:
    """Run a lerobot-train command with one torch thread; <out>/<name>_command.txt and <out>/<name>.log."""
    import subprocess

    (out / f"{name}_command.txt").write_text(" ".join(cmd) + "\n")
    t0 = time.perf_counter()
    with open(out / f"{name}.log", "wb") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True,
                       env={**os.environ, "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1"})
    print(f"{name}: {time.perf_counter() - t0:.0f} s")


def train_seconds(log: Path) -> float:
    """Wall time of a lerobot-train run from its log's first and last timestamps (INFO YYYY-MM-DD HH:MM:SS)."""
    import datetime as dt
    import re

    stamps = re.findall(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d)", log.read_text(errors="replace")) if log.exists() else []
    if len(stamps) < 2:
        return float("nan")
    t = [dt.datetime.strptime(x, "%Y-%m-%d %H:%M:%S") for x in (stamps[0], stamps[-1])]
    return (t[1] - t[0]).total_seconds()


# ---- held-out frames: the same drafts under every scoring rule ---------------------------------------------


def load_heldout_batches(out: Path, chunk_size: int, max_frames: int, batch_size: int) -> list[dict]:
    """Raw batches of frames spread evenly over the held-out episodes, with their episode index."""
    _, held = episode_split()
    batches = load_frames(REPO_ID, out / "dataset", held, chunk_size, max_frames, batch_size)
    return batches


def heldout_prefixes(policy, pre, batches: list[dict]):
    """Per raw held-out batch: (raw, the preprocessed batch, the policy's cached VLM prefix of it)."""
    for raw in batches:
        batch = pre(dict(raw))
        yield raw, batch, policy.model.prefill(*policy.prepare_inputs(batch))


def chunk_mse(chunks: np.ndarray, target: np.ndarray, is_pad: np.ndarray) -> np.ndarray:
    """MSE of chunks (N, H, A) to the target (N, H, A) over valid steps (is_pad (N, H) True = padded): (N,)."""
    valid = (~is_pad.astype(bool))[:, :, None]
    return (((chunks - target) ** 2) * valid).sum((1, 2)) / (valid.sum((1, 2)) * target.shape[-1]).clip(min=1)


def raw_chunk_mse(chunk: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """Per-frame MSE over the valid steps, raw units: chunk, target (B, H, A), is_pad (B, H) -> (B,)."""
    valid = (~is_pad)[..., None].float()
    return (((chunk.float() - target) ** 2) * valid).sum((1, 2)) / (valid.sum((1, 2)) * target.shape[-1])


def load_smolvla(path: Path):
    """(SmolVLA policy in eval mode, its preprocessor on the CPU, its postprocessor) from a pretrained_model folder."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(cfg.type).from_pretrained(path).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path),
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


# ---- scores and statistics ----------------------------------------------------------------------------------


def _masked_sum(lp: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return (lp * mask).sum(-1)


def consensus(drafts: np.ndarray) -> np.ndarray:
    """The policy's `verifier.consensus_scores` on numpy drafts (N, M, H, A) -> (N, M), float64."""
    from lerobot_policy_advla.verifier import consensus_scores

    return consensus_scores(torch.from_numpy(drafts).double()).numpy()


def spread(drafts: np.ndarray) -> np.ndarray:
    """The policy's `verifier.draft_spread` (what `draft_agreement` is compared with): (N, M, H, A) -> (N,)."""
    from lerobot_policy_advla.verifier import draft_spread

    return draft_spread(torch.from_numpy(drafts).double()).numpy()


def _one_hot_choice(score: np.ndarray, drafts: np.ndarray) -> np.ndarray:
    """The policy's own `select_drafts(..., "verified_consensus")` as a score: 1 for the chosen draft, else 0."""
    from lerobot_policy_advla.verifier import select_drafts

    idx = select_drafts(torch.from_numpy(score), "verified_consensus", drafts=torch.from_numpy(drafts)).index.numpy()
    out = np.zeros_like(score)
    out[np.arange(score.shape[0]), idx] = 1.0
    return out


def _zscore(x: np.ndarray) -> np.ndarray:
    sd = x.std(1, keepdims=True)
    return (x - x.mean(1, keepdims=True)) / np.where(sd > 0, sd, 1.0)


def rule_scores(a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every candidate score of the same M drafts, (N, M), higher = chosen. VLM-free rules are marked."""
    mask = a["tok_mask"]
    count = mask.sum(-1).clip(min=1)
    numbers = (a["tok_number"].max(-1) + 2).clip(min=1)  # numbers + the end marker
    s = {
        "mean (paper)": _masked_sum(a["lp_full"], mask) / count,
        "sum": _masked_sum(a["lp_full"], mask),
        "grammar_mean": _masked_sum(a["lp_grammar"], mask) / count,
        "grammar_sum": _masked_sum(a["lp_grammar"], mask),
        "per_number_mean": _masked_sum(a["lp_full"], mask) / numbers,
    }
    cons = consensus(a["drafts"])
    s["consensus (no VLM)"] = cons
    s["verified_consensus (mean)"] = _one_hot_choice(s["mean (paper)"], a["drafts"])
    s["verified_consensus (sum)"] = _one_hot_choice(s["sum"], a["drafts"])
    s["z(mean) + z(consensus)"] = _zscore(s["mean (paper)"]) + _zscore(cons)
    s["z(sum) + z(consensus)"] = _zscore(s["sum"]) + _zscore(cons)
    valid = a["ar_valid"][:, None]
    ar_dist = -((a["drafts"] - a["ar_actions"][:, None]) ** 2).mean((2, 3))
    s["nearest AR decode (reference)"] = np.where(valid, ar_dist, cons)
    return s


def spearman_rows(x: np.ndarray, y: np.ndarray) -> float:
    """Mean over frames of the rank correlation of x (N, M) with y (N, M); frames where either is constant skip."""
    from scipy.stats import spearmanr

    vals = [spearmanr(a, b).statistic for a, b in zip(x, y, strict=True)
            if np.ptp(a[np.isfinite(a)]) > 0 and np.ptp(b) > 0 and np.isfinite(a).all()]
    return float(np.mean(vals)) if vals else float("nan")


def cluster_ci(values: np.ndarray, clusters: np.ndarray, n_boot: int = 2000, seed: int = 0) -> list[float]:
    """95% bootstrap interval of the mean, resampling whole clusters (episodes: their frames are correlated)."""
    rng = np.random.default_rng(seed)
    ids = np.unique(clusters)
    groups = [values[clusters == c] for c in ids]
    means = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(ids), len(ids))
        means.append(np.concatenate([groups[i] for i in pick]).mean())
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic) if np.ptp(a) > 0 and np.ptp(b) > 0 else float("nan")


# ---- simulation and latency ---------------------------------------------------------------------------------


def evaluate_variants(checkpoint: Path, variants: dict[str, dict], args) -> dict:
    """MetaWorld success of each variant on the same (task, seed) episodes (LeRobot's `eval_policy`)."""
    per_task: dict[str, dict] = {}
    for task in TASKS:
        env_cfg, vec_env = sim_success.make_vec_env(task, 1, "fast")
        policy, *procs = sim_success.load_policy(checkpoint, env_cfg, "cpu")
        saved = {k: getattr(policy.config, k) for o in variants.values() for k in o}
        per_task[task] = {}
        for name, overrides in variants.items():
            for k, v in overrides.items():
                setattr(policy.config, k, v)
            mode = getattr(policy.config, "inference_mode", name)  # another policy type (SmolVLA): its own name
            per_task[task][name] = sim_success.evaluate(policy, procs, vec_env, mode, args.sim_episodes,
                                                        args.sim_start_seed, args.sim_max_steps)
            for k, v in saved.items():
                setattr(policy.config, k, v)
        vec_env.close()
    modes, flat = {}, {}
    for name in variants:
        succ = [s for t in TASKS for s in per_task[t][name]["successes"]]
        flat[name] = succ
        modes[name] = mode_row(succ, sum(per_task[t][name]["wall_s"] for t in TASKS),
                                           overrides=variants[name])
        if "ar_chunks" in per_task[TASKS[0]][name]:  # ar: chunks whose invalid text ran a flow draft instead
            chunks = [c for t in TASKS for c in per_task[t][name]["ar_chunks"]]
            falls = [f for t in TASKS for f in per_task[t][name]["ar_fallbacks"]]
            pure = [s for s, f in zip(succ, falls, strict=True) if f == 0]
            modes[name].update(ar_chunks=sum(chunks), ar_fallback_chunks=sum(falls),
                               ar_fallback_rate=sum(falls) / max(sum(chunks), 1),
                               pure_episodes=len(pure), pure_successes=int(sum(pure)))
    diffs = {f"{a} - {b}": paired_difference(flat[a], flat[b])
             for a in variants for b in variants if a != b and b in ("diffusion", "adv") and a != "diffusion"}
    return {"checkpoint": str(checkpoint), "modes": modes, "paired_differences": diffs, "per_task": per_task}


def all_paired(res: dict) -> dict:
    names = list(res["modes"])
    flat = {n: [s for t in TASKS for s in res["per_task"][t][n]["successes"]] for n in names}
    return {f"{a} - {b}": paired_difference(flat[a], flat[b])
            for a in names for b in names if a != b and b in ("diffusion", "adv") and a != "diffusion"}


@torch.no_grad()
def time_variants(policy, pre, batches: list[dict], variants: dict[str, dict], rounds: int, num_drafts: int,
                  sample_kwargs: dict[str, dict] | None = None) -> dict:
    """Per-chunk latency of each variant (policy config overrides) on the same frames (batch 1): every frame runs
    every variant once per round, in a rotated order (interleaved), with the same generator seed per frame.
    sample_kwargs: per variant name, extra keyword arguments of `sample_actions` (e.g. a `coherence_tail`).
    A variant's `num_drafts` override is its M (else `num_drafts`)."""
    model = policy.model
    defaults = {k: getattr(model.config, k) for o in variants.values() for k in o}  # unset keys keep these
    times: dict[str, list[float]] = {k: [] for k in variants}
    drafts: dict[str, list[int]] = {k: [] for k in variants}
    names = list(variants)
    for r in range(rounds):
        for i, raw in enumerate(batches):
            batch = pre(dict(raw))
            images, ids, mask = policy.prepare_inputs(batch)
            for j in range(len(names)):
                name = names[(i + j + r) % len(names)]
                for k, v in {**defaults, **variants[name]}.items():
                    setattr(model.config, k, v)
                gen = torch.Generator().manual_seed(1000 * r + i)
                t0 = time.perf_counter()
                res = model.sample_actions(images, ids, mask, generator=gen,
                                           num_drafts=variants[name].get("num_drafts", num_drafts),
                                           **(sample_kwargs or {}).get(name, {}))
                times[name].append(1000 * (time.perf_counter() - t0))
                drafts[name].append(int(res.num_drafted[0]) if res.num_drafted is not None else 1)
    rows = {k: {"mean_ms": float(np.mean(v)), "median_ms": float(np.median(v)), "p90_ms": float(np.quantile(v, 0.9)),
                "calls": len(v), "drafts_per_chunk": float(np.mean(drafts[k])), "overrides": variants[k]}
            for k, v in times.items()}
    for k, v in defaults.items():
        setattr(model.config, k, v)
    return rows


# ---- closed loop: the scripted expert labels the states the policy visits ----------------------------------


class Snapshot:
    """The raw MetaWorld env's full integration state plus the Python attributes `step` reads and writes."""

    ATTRS = ("_prev_obs", "_last_stable_obs", "curr_path_length", "_did_see_sim_exception")

    def __init__(self, env):
        import mujoco

        self.spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state = np.empty(mujoco.mj_stateSize(env.model, self.spec))
        mujoco.mj_getState(env.model, env.data, self.state, self.spec)
        self.attrs = {a: _copy(getattr(env, a)) for a in self.ATTRS if hasattr(env, a)}

    def restore(self, env) -> None:
        import mujoco

        mujoco.mj_setState(env.model, env.data, self.state, self.spec)
        mujoco.mj_forward(env.model, env.data)
        for a, v in self.attrs.items():
            setattr(env, a, _copy(v))


def _copy(v):
    return v.copy() if isinstance(v, np.ndarray) else v


def expert_chunk(menv, raw_obs: np.ndarray, horizon: int) -> np.ndarray:
    """The scripted expert's next `horizon` actions from the current state (clipped, as recorded); env restored."""
    from lerobot_policy_advla.demo.metaworld_data import _expert_action

    env = menv._env
    snap = Snapshot(env)
    obs, actions = raw_obs, []
    for _ in range(horizon):
        a = _expert_action(menv, obs)
        actions.append(a)
        obs, *_ = env.step(a)
    snap.restore(env)
    return np.stack(actions)  # (H, A)


def render_u8(menv, raw_obs: np.ndarray, image_size: int) -> np.ndarray:
    """The policy's camera frame of the current state as the demo recorder stores it: (3, S, S) uint8."""
    from lerobot_policy_advla.demo.metaworld_data import policy_image, to_uint8_hwc

    pixels = menv._format_raw_obs(raw_obs)["pixels"]
    return np.ascontiguousarray(to_uint8_hwc(policy_image(pixels, image_size)).transpose(2, 0, 1))


def policy_batch(image_u8: np.ndarray, raw_obs: np.ndarray, task_desc: str) -> dict:
    """One unnormalized observation batch (B = 1) in the recorded dataset's keys, for the policy's preprocessor."""
    return {"observation.image": torch.from_numpy(image_u8).float()[None] / 255,
            "observation.state": torch.from_numpy(raw_obs[:4]).float()[None], "task": [task_desc]}


def execute(menv, raw_obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """Step the raw env through `actions` (T, A), clipped to [-1, 1], stopping at the first success:
    (the last observation, the steps taken, success)."""
    for i, a in enumerate(actions):
        raw_obs, _, _, _, info = menv._env.step(np.clip(a, -1, 1).astype(np.float32))
        if info["success"]:
            return raw_obs, i + 1, True
    return raw_obs, len(actions), False


def restore_is_exact(menv, seed: int, horizon: int) -> bool:
    """Label twice from the same state: the two chunks must be identical (the snapshot restores everything the
    expert and the physics read)."""
    from lerobot_policy_advla.demo.metaworld_data import _expert_action, _reset

    raw_obs = _reset(menv, seed)
    for _ in range(7):
        raw_obs, *_ = menv._env.step(_expert_action(menv, raw_obs))
    first = expert_chunk(menv, raw_obs, horizon)
    second = expert_chunk(menv, raw_obs, horizon)
    return bool(np.array_equal(first, second))


# ---- a verification head trained on a frozen checkpoint ----------------------------------------------------


def load_with_head(checkpoint: Path, **overrides):
    """The checkpoint as a policy with a (fresh) verification head, and the checkpoint's own preprocessor."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    for k, v in {"verify_head": "value", **overrides}.items():
        setattr(cfg, k, v)
    cfg.__post_init__()  # validate the overrides like the CLI would
    policy = ADVLAPolicy.from_pretrained(checkpoint, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint),
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


def train_head(policy, pre, loader, *, steps: int, lr: float, desc: str) -> tuple[list[dict], list]:
    """AdamW on the policy's trainable parameters (the head alone under `verify_head_only`) through the same
    `policy.forward` lerobot-train calls: 50 warm-up steps, cosine decay to 0 at `steps`, grad-norm clip 1.
    Returns the history (every 100 steps: mean loss_head and head_pair_acc) and the trained parameters."""
    from tqdm import tqdm

    params = policy.get_optim_params()
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: min(1.0, (i + 1) / 50) * 0.5 * (1 + math.cos(
        math.pi * min(i, steps) / steps)))
    history, window, i = [], [], 0
    bar = tqdm(total=steps, desc=desc, leave=False)
    while i < steps:
        for raw in loader:
            loss, info = policy.forward(pre(raw))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            sched.step()
            window.append((info["loss_head"], info["head_pair_acc"]))
            i += 1
            bar.update(1)
            if i % 100 == 0 or i == steps:
                lh, acc = np.mean(window, axis=0)
                history.append({"step": i, "loss_head": float(lh), "head_pair_acc": float(acc)})
                bar.set_postfix(loss=f"{lh:.3f}", pair_acc=f"{acc:.3f}")
                window = []
            if i >= steps:
                break
    bar.close()
    return history, params


def save_head_checkpoint(policy, pre, post, dest: Path, source: Path) -> None:
    """The policy with its trained head as a normal checkpoint (runs and fine-tunes like any other)."""
    policy.config.verify_head_only = False
    dest.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(dest)
    pre.save_pretrained(dest)
    post.save_pretrained(dest)
    if (source / "train_config.json").exists():
        shutil.copy(source / "train_config.json", dest / "train_config.json")


def demo_chunks(out: Path, episodes: list[int], chunk_size: int, repo_id: str = REPO_ID):
    """The recorded episodes in <out>/dataset (default: the sweep's) as a LeRobotDataset whose `action` is the next
    `chunk_size` actions."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = LeRobotDataset(repo_id, root=out / "dataset", episodes=episodes).fps
    return LeRobotDataset(repo_id, root=out / "dataset", episodes=episodes,
                          delta_timestamps={"action": [i / fps for i in range(chunk_size)]})


def add_head_training_args(p: argparse.ArgumentParser) -> None:
    """The head-training flags (`train_head`'s schedule, `verify_head_train_drafts`, batch, seed) of both scripts."""
    p.add_argument("--head-steps", type=int, default=800)
    p.add_argument("--head-lr", type=float, default=1e-3)
    p.add_argument("--head-train-drafts", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)

