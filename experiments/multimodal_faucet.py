"""Does verification pay where averaging fails? A two-way faucet: one scene, one instruction, two experts.

The sweep's demonstrations are scripted: the recorded chunk is (nearly) a function of the observation, so the
drafts' spread is drafter error and their mean is the best chunk (verify_mean.py). Draft-and-verify is built for
the other case, multimodal demonstrations, where a mean of two good chunks is a bad one. This benchmark makes
that case offline, from MetaWorld's own parts:

- the scene is `faucet-open-v3`'s; every episode gets the instruction `INSTRUCTION` ("Turn the faucet"), and
  its expert is MetaWorld's scripted `faucet-open` policy on even seeds and `faucet-close` on odd ones (a fair
  coin the observation does not show: the same scene distribution, the same start pose);
- an episode succeeds when the handle reaches *either* goal, each by its own env's success rule
  (`goal_distances`; 0.07 as in both envs); MetaWorld's open expert succeeds on 10/10 seeds in ~60 steps, the
  close one on 10/10 in ~65, and the average of the two experts' actions on none of 10 in 200 steps (it
  pushes the handle from above and turns it neither way): the mean of the two modes fails.

Stages (each writes into --out; `all` runs them in order, skipping what exists):
- `record`: `EPISODES` episodes (half each mode), the last `HELD_OUT` never trained on;
- `train`: the demo's `lerobot-train` recipe (`tiny` backbone, chunk 20, 10 executed, batch 8), checkpoints
  every --save-freq;
- `eval`: per checkpoint and executed rule (`--follow`: `first` = `diffusion`, `paper` = `adv`, `mean` =
  `draft_mean`, `consensus`, `oracle`), closed loop on evaluation seeds (1000.., never recorded): at every chunk
  boundary M drafts, every rule's pick among the same drafts, and both experts' next H actions from the policy's
  own state (`onpolicy_verifier.expert_chunk`), so each chunk's error is to its *nearest* mode; the executed
  chunk's mode, mode switches per episode, success and which way the handle turned; `coherent_m4`/`_m2` run
  `coherent` on the first 4/2 of the same drafts, `coherent_a1` the policy's adaptive-M coherent path;
  `--calibration` runs on seeds from `CALIBRATION_SEED` into calibration/ (never pooled into the report);
- `calibrate`: `coherent_a1`'s threshold from a `--calibration` run of `coherent` (label-free) and an open-loop
  table of what other quantiles would have done;
- `report`: experiments/results/multimodal_faucet.{json,md,png} and its block in docs/findings.md.

    python experiments/multimodal_faucet.py all [--out outputs/multimodal_faucet]
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402

logger = logging.getLogger("multimodal_faucet")
SCENE = "faucet-open-v3"
INSTRUCTION = "Turn the faucet"
MODES = ("open", "close")  # MODES[seed % 2] acts in a recorded episode
SUCCESS_RADIUS = 0.07  # both faucet envs: success = handle within 0.07 of the goal
EPISODES, HELD_OUT = 40, 4
REPO_ID = "local/metaworld_two_way_faucet"
STEPS, SAVE_FREQ = 2000, 1000
FOLLOW = {"first": "the first draft (`diffusion`)", "paper": "the paper's perplexity argmin (`adv`)",
          "mean": "the drafts' mean (`draft_mean`)", "consensus": "the draft nearest the others (`consensus`)",
          "oracle": "the draft nearest either expert's label (an upper bound for any verifier of these drafts)",
          "coherent": "the draft nearest the last executed chunk's unexecuted steps (BID-style backward coherence); "
                      "the verifier picks an episode's first chunk",
          "head": "the learned head's pick (`verify_head=value`, trained alone on the demonstrations, no LM pass)"}
FEWER_DRAFTS = (4, 2)  # `coherent` with M = m: the first m of the same drafts (drafts are independent rows)
FOLLOW.update({f"coherent_m{m}": f"`coherent` with M = {m} drafts (the first {m} of the same drafts; the first "
                                 f"chunk by perplexity among those {m})" for m in FEWER_DRAFTS})
FOLLOW["coherent_a1"] = ("`coherent` with adaptive M (`adaptive_drafts=1`, `coherence_threshold` calibrated on other "
                         "seeds): after the first chunk one draft, all M only where it strays from the plan")
ADAPTIVE_FIRST = 1  # coherent_a1's m0
CALIBRATION_SEED = 2000  # `eval --calibration` runs on seeds from here (disjoint from recording and evaluation)
CALIBRATION_QUANTILE = 0.9  # the threshold: this quantile of the executed draft's distance to the plan
ADAPTIVE_RULES = {"coherent_a1": CALIBRATION_QUANTILE, "coherent_a1_q75": 0.75, "coherent_a1_q99": 0.99}
for _name, _q in list(ADAPTIVE_RULES.items())[1:]:  # the same rule at other quantiles of the same calibration
    FOLLOW[_name] = f"`coherent_a1` with the threshold at the {100 * _q:.0f}% quantile instead of 90%"


# ---- the task ----------------------------------------------------------------------------------------------


def goal_distances(env) -> dict[str, float]:
    """How far the faucet handle is from each mode's goal, each by its own MetaWorld env's success rule.

    `SawyerFaucetOpenEnvV3`: site `handleStartOpen` (-1 cm in z) offset by (-0.04, 0, 0.03), goal = faucet base +
    (+L, 0, 0.125); `SawyerFaucetCloseEnvV3`: site `handleStartClose` (-1 cm in z), goal = base + (-L, 0, 0.125).
    """
    low = np.array([0.0, 0.0, -0.01])
    L = env._handle_length
    open_obj = env._get_site_pos("handleStartOpen") + low + np.array([-0.04, 0.0, 0.03])
    close_obj = env._get_site_pos("handleStartClose") + low
    return {"open": float(np.linalg.norm(open_obj - (env.obj_init_pos + np.array([L, 0.0, 0.125])))),
            "close": float(np.linalg.norm(close_obj - (env.obj_init_pos + np.array([-L, 0.0, 0.125]))))}


def _two_way_class():
    from metaworld.envs.sawyer_faucet_open_v3 import SawyerFaucetOpenEnvV3

    class TwoWayFaucetEnv(SawyerFaucetOpenEnvV3):
        """`faucet-open-v3` whose episode succeeds when the handle is turned either way; `mode` is the seed's
        recorded expert (`MODES[seed % 2]`), read only by `TwoWayExpert` (the policy never sees it)."""

        def reset(self, seed=None, options=None):
            self.mode = MODES[seed % 2] if seed is not None else MODES[0]
            return super().reset(seed=seed, options=options)

        def evaluate_state(self, obs, action):
            reward, info = super().evaluate_state(obs, action)
            d = goal_distances(self)
            info["open_to_goal"], info["close_to_goal"] = d["open"], d["close"]
            info["success"] = float(min(d.values()) <= SUCCESS_RADIUS)
            return reward, info

    return TwoWayFaucetEnv


class TwoWayExpert:
    """MetaWorld's scripted faucet experts in the one scene: `mode` (default: the env's seed mode) picks which.

    The close expert reads the handle where its own env reports it (site `handleStartClose`, -1 cm in z), so each
    expert sees exactly the observation it was written for.
    """

    def __init__(self, env):
        from metaworld.policies.sawyer_faucet_close_v3_policy import SawyerFaucetCloseV3Policy
        from metaworld.policies.sawyer_faucet_open_v3_policy import SawyerFaucetOpenV3Policy

        self.env, self.mode = env, None
        self.experts = {"open": SawyerFaucetOpenV3Policy(), "close": SawyerFaucetCloseV3Policy()}

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        mode = self.mode or self.env.mode
        if mode == "close":
            obs = obs.copy()
            obs[4:7] = self.env._get_site_pos("handleStartClose") + np.array([0.0, 0.0, -0.01])
        return self.experts[mode].get_action(obs)


def make_env(task: str = SCENE):
    """A `MetaworldEnv` (LeRobot's class, the recorder's kwargs) of the two-way faucet; `task` must be SCENE."""
    from lerobot_policy_advla.demo.metaworld_data import _make_recording_env

    if task != SCENE:
        raise ValueError(f"the two-way faucet lives in {SCENE!r}'s scene, got task {task!r}")
    menv = _make_recording_env(SCENE)
    menv._env.__class__ = _two_way_class()  # the same instance; only reset's mode and the success rule change
    menv.task_description = INSTRUCTION
    menv.expert_policy = TwoWayExpert(menv._env)
    return menv


def label_chunks(menv, raw_obs: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
    """Both experts' next `horizon` actions from the current state, {mode: (H, A)}; the env is restored."""

    expert = menv.expert_policy
    try:
        out = {}
        for mode in MODES:
            expert.mode = mode
            out[mode] = sl.expert_chunk(menv, raw_obs, horizon)
        return out
    finally:
        expert.mode = None


# ---- record and train ----------------------------------------------------------------------------------------


def episode_split(n: int = EPISODES, held_out: int = HELD_OUT) -> tuple[list[int], list[int]]:
    return list(range(n - held_out)), list(range(n - held_out, n))


def stage_record(out: Path, episodes: int = EPISODES) -> None:
    from lerobot_policy_advla.demo.metaworld_data import SUMMARY_FILE, _record_tasks

    root = out / "dataset"
    if root.exists():
        print(f"record: {root} exists, kept")
        return
    t0 = time.perf_counter()
    (summary,) = _record_tasks([SCENE], root, n_episodes=episodes, seed_start=0, image_size=128, fps=80,
                               frames_after_success=10, max_steps=500, repo_id=REPO_ID, progress=True,
                               use_videos=False, summary_json=lambda s: s[0].to_dict(), make_env=make_env)
    modes = [MODES[s % 2] for s in summary.seeds]
    rec = json.loads((root / SUMMARY_FILE).read_text())
    rec["modes"] = modes
    (root / SUMMARY_FILE).write_text(json.dumps(rec, indent=2))
    print(f"record: {summary.frames} frames, {modes.count('open')} open and {modes.count('close')} close episodes, "
          f"{time.perf_counter() - t0:.0f} s")


def train_command(out: Path, steps: int, save_freq: int) -> list[str]:
    from lerobot_policy_advla.demo.cli import DemoPlan, train_command as demo_train_command

    train, _ = episode_split()
    return demo_train_command(DemoPlan(steps=steps, num_workers=1), out / "dataset", REPO_ID, out / "train",
                              episodes=train, save_freq=save_freq)


def stage_train(out: Path, steps: int, save_freq: int) -> None:
    if sl.checkpoint_dir(out, steps).exists():
        print(f"train: {sl.checkpoint_dir(out, steps)} exists, kept")
        return
    sl.run_lerobot_train(train_command(out, steps, save_freq), out, "train")


def head_dir(out: Path, budget: int) -> Path:
    return out / "head" / f"{budget:06d}" / "pretrained_model"


def stage_head(out: Path, args) -> None:
    """The learned verification head (`verify_head=value`) trained alone on the demonstrations, as
    verify_extensions.py does on the sweep: it learns each draft's error to the *recorded* chunk, whose mode the
    observation does not show. Saved as a checkpoint with the same drafter (<out>/head/<budget>)."""

    budget = args.budget or args.steps
    dest, ckpt = head_dir(out, budget), sl.checkpoint_dir(out, budget)
    if dest.exists():
        print(f"head: {dest} exists, kept")
        return
    torch.manual_seed(args.seed)
    policy, pre, post = sl.load_with_head(ckpt, verify_head_only=True, verify_head_train_drafts=args.head_train_drafts)
    policy.train()
    ds = sl.demo_chunks(out, episode_split()[0], policy.config.chunk_size, repo_id=REPO_ID)
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=1, drop_last=True,
                                         generator=torch.Generator().manual_seed(args.seed))
    t0 = time.perf_counter()
    history, _ = sl.train_head(policy, pre, loader, steps=args.head_steps, lr=args.head_lr, desc=f"head @ {budget}")
    sl.save_head_checkpoint(policy, pre, post, dest, ckpt)
    log = {"steps": args.head_steps, "lr": args.head_lr, "batch_size": args.batch_size, "history": history,
           "wall_s": time.perf_counter() - t0}
    common.write_json(dest.parent / "train_log.json", log)
    print(f"head {budget}: pair acc {history[-1]['head_pair_acc']:.3f} ({log['wall_s']:.0f} s)", flush=True)


# ---- eval: closed loop, every rule's pick among the same drafts, errors to the nearest mode -----------------


def eval_path(out: Path, budget: int, follow: str, start_seed: int = 1000, calibration: bool = False) -> Path:
    """One eval run's file; runs on later seeds (another --start-seed) sit beside it and the report pools them.
    Calibration runs (`--calibration`) live apart, under calibration/, and are never pooled into the report."""
    name = follow if start_seed == (CALIBRATION_SEED if calibration else 1000) else f"{follow}_from{start_seed}"
    return out / ("calibration" if calibration else "eval") / f"{budget:06d}" / f"{name}.json"


def threshold_path(out: Path, budget: int) -> Path:
    return out / "calibration" / f"{budget:06d}" / "threshold.json"


def picks(model, prefix, drafts: torch.Tensor, err: np.ndarray, tail: torch.Tensor | None) -> dict[str, int]:
    """Each draft-picking rule's index among drafts (1, M, H, A), every policy rule through the policy's own
    selection registry (`selection.rule_for(name).pick`); err (M,): each draft's nearest-mode error (the oracle);
    tail (1, T, A): the executed chunk's unexecuted steps, normalized (None at an episode's first chunk)."""
    from lerobot_policy_advla.selection import Candidates, rule_for
    from lerobot_policy_advla.verifier import consensus_scores

    scores = model.verify(prefix, drafts)  # (1, M): each draft's own score (drafts are independent rows)

    def pick(rule: str, m: int = drafts.shape[1], ranking: torch.Tensor = scores, rest=None) -> int:
        """`rule`'s pick among the first m drafts, ranked by `ranking` (1, M), with the chunk's `rest` (tail)."""
        c = Candidates(drafts[:, :m], scores=ranking[:, :m], tail=rest)
        return int(rule_for(rule).pick(c, model.config).index[0])

    out = {"first": pick("first"), "paper": pick("argmin"),  # `diffusion`'s draft; the policy's `adv` rule
           "consensus": pick("argmin", ranking=consensus_scores(drafts)),  # the draft nearest the others
           "oracle": int(err.argmin())}
    # backward coherence (BID-style): the draft that continues what the last chunk would have done next; the
    # episode's first chunk has no past, so the verifier picks it. With M = m: the same rule on the first m drafts
    for name, m in (("coherent", drafts.shape[1]), *((f"coherent_m{m}", m) for m in FEWER_DRAFTS)):
        if m <= drafts.shape[1]:
            out[name] = pick("coherent", m, rest=tail)
    if model.verify_head is not None:  # the head alone (`verify_lm=false`): lowest predicted error
        out["head"] = int(model.verify_head(drafts, prefix.head_context)[0].argmin())
    return out


@torch.no_grad()
def rollout(policy, pre, post, menv, seed: int, args) -> tuple[list[dict], dict]:
    """One episode executing `args.follow`'s chunk; per chunk boundary every rule's nearest-mode error."""

    from lerobot_policy_advla.demo.metaworld_data import _reset
    from lerobot_policy_advla.selection import rule_for
    from lerobot_policy_advla.verifier import coherence_distances

    cfg, model = policy.config, policy.model
    H, A, M = cfg.chunk_size, cfg.action_feature.shape[0], args.num_drafts
    raw_obs = _reset(menv, seed)
    gen = torch.Generator().manual_seed(seed)
    rows, success, step, tail = [], False, 0, None
    while step < args.max_steps and not success:
        batch = pre(sl.policy_batch(sl.render_u8(menv, raw_obs, args.image_size), raw_obs, INSTRUCTION))
        prefix = model.prefill(*policy.prepare_inputs(batch))
        noise = torch.randn(1, M, H, A, generator=gen)
        drafts = model.draft(prefix, M, noise=noise)  # (1, M, H, A)
        raw = post(drafts[0]).numpy()  # (M, H, A) raw action units
        labels = label_chunks(menv, raw_obs, H)  # {mode: (H, A)}
        per_mode = np.stack([((raw - labels[m][None]) ** 2).mean((1, 2)) for m in MODES])  # (2, M)
        err, near = per_mode.min(0), per_mode.argmin(0)  # (M,): error to the nearest mode, which mode
        mean = raw.mean(0)  # (H, A)
        mean_per_mode = np.array([((mean - labels[m]) ** 2).mean() for m in MODES])
        tail_d = None if tail is None else coherence_distances(drafts, tail[None])[0]  # (M,) distance to the plan
        chosen = picks(model, prefix, drafts, err, None if tail is None else tail[None])
        extra = {"draft_modes": [MODES[i] for i in near]}
        if tail_d is not None:  # what `calibrate` reads
            extra["tail_d"] = tail_d.tolist()
        for name, threshold in (getattr(args, "coherence_thresholds", None) or {}).items():
            # the policy's own adaptive-M coherent path on the same noises, at each calibrated threshold
            if tail is None:
                chosen[name], extra[f"drafted {name}"] = chosen["coherent"], M
            else:
                cfg.coherence_threshold = threshold
                accept = rule_for("coherent").adaptive_test(cfg, tail[None])  # the policy's adaptive-M test
                a = model.sample_adaptive(prefix, M, accept, noise=noise, coherence_tail=tail[None])
                chosen[name], extra[f"drafted {name}"] = int(a.chosen[0]), int(a.num_drafted[0])
        row = {"step": step, "random": float(err.mean()), "mean": float(mean_per_mode.min()), **extra,
               "open_share": float((near == 0).mean()), "mode_gap": float(((labels["open"] - labels["close"]) ** 2).mean()),
               **{r: float(err[i]) for r, i in chosen.items()}, **{f"mode {r}": MODES[near[i]] for r, i in chosen.items()}}
        row["mode mean"] = MODES[int(mean_per_mode.argmin())]
        rows.append(row)
        chunk = mean if args.follow == "mean" else raw[chosen[args.follow]]
        tail = (drafts[0].mean(0) if args.follow == "mean" else drafts[0, chosen[args.follow]])[cfg.n_action_steps:]
        raw_obs, n, success = sl.execute(menv, raw_obs, chunk[: cfg.n_action_steps])
        step += n
    d = goal_distances(menv._env)
    executed = [r[f"mode {args.follow}"] for r in rows]
    ep = {"seed": seed, "success": bool(success), "steps": step, "chunks": len(rows),
          "turned": min(d, key=d.get) if success else None, "goal_distances": d,
          "mode_switches": int(sum(a != b for a, b in itertools.pairwise(executed)))}
    return rows, ep


def stage_eval(out: Path, args) -> dict:
    from lerobot.policies.factory import make_pre_post_processors
    from tqdm import tqdm
    from studylib import load_policy

    budget = args.budget or args.steps
    ckpt = head_dir(out, budget) if args.follow == "head" else sl.checkpoint_dir(out, budget)
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint at {ckpt}: run the train stage (or pass --budget of a saved step)")
    start = CALIBRATION_SEED if args.calibration else args.start_seed
    path = eval_path(out, budget, args.follow, start, args.calibration)
    seeds = range(start, start + (args.calibration_episodes if args.calibration else args.episodes))
    if set(seeds) & set(range(EPISODES * 3)):
        raise ValueError(f"evaluation seeds {seeds} overlap the recorded seeds (< {EPISODES * 3})")
    info = common.machine_info("cpu")
    policy, pre = load_policy(ckpt, "cpu")
    _, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    args.coherence_thresholds = {}
    if args.follow in ADAPTIVE_RULES or threshold_path(out, budget).exists():  # every run then logs their picks
        table = {t["quantile"]: t["threshold"] for t in load_threshold(out, budget)["table"]}
        args.coherence_thresholds = {name: table[q] for name, q in ADAPTIVE_RULES.items()}
        policy.config.adaptive_drafts = ADAPTIVE_FIRST
    menv = make_env()
    rows, episodes, t0 = [], [], time.perf_counter()
    for seed in tqdm(seeds, desc=f"eval {budget} {args.follow}"):
        r, ep = rollout(policy, pre, post, menv, seed, args)
        rows += [{**x, "episode": len(episodes)} for x in r]
        episodes.append(ep)
    menv.close()
    a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    rules = {}
    for rule in (r for r in (*FOLLOW, "random") if r in a):
        d = a[rule] - a["random"]
        rules[rule] = {"mse": float(a[rule].mean()), "minus_random": float(d.mean()),
                       "ci95_episodes": sl.cluster_ci(d, a["episode"])}
    summary = {"budget": budget, "follow": args.follow, "follow_text": FOLLOW[args.follow], "checkpoint": str(ckpt),
               "coherence_thresholds": args.coherence_thresholds,
               "episodes": episodes, "successes": sum(e["success"] for e in episodes), "chunks": len(rows),
               "seconds": time.perf_counter() - t0, "rules": rules, "rows": rows,
               "command": " ".join(["python", *sys.argv]), "machine": common.finish_machine_info(info)}
    common.write_json(path, summary)
    print(json.dumps({k: summary[k] for k in ("budget", "follow", "successes", "chunks", "seconds")}), flush=True)
    return summary



def load_threshold(out: Path, budget: int) -> dict:
    path = threshold_path(out, budget)
    if not path.exists():
        raise FileNotFoundError(
            f"no coherence threshold at {path}: run `eval --follow coherent --calibration --budget {budget}` and "
            f"then `calibrate --budget {budget}` (seeds from {CALIBRATION_SEED}, never evaluated)")
    return json.loads(path.read_text())


def stage_calibrate(out: Path, args) -> dict:
    """The threshold of `coherent_a1` from a fixed-M `coherent` run on calibration seeds, label-free: the
    `CALIBRATION_QUANTILE` of the executed draft's distance to the plan (what the policy logs as
    `coherence_distance`). Beside it, per quantile, what adaptive M with one first draft would have done on those
    chunks (open loop): how often the first draft is accepted, the drafts per chunk, and, from the experts'
    labels (which a user does not have), how often an accepted first draft is on the other mode than the plan."""
    budget = args.budget or args.steps
    run = json.loads(eval_path(out, budget, "coherent", CALIBRATION_SEED, calibration=True).read_text())
    M = len(run["rows"][0]["draft_modes"])
    later = [(prev, x) for prev, x in itertools.pairwise(run["rows"]) if "tail_d" in x and prev["episode"] == x["episode"]]
    executed = np.array([min(x["tail_d"]) for _, x in later])
    first = np.array([x["tail_d"][0] for _, x in later])
    plan_mode = [prev["mode coherent"] for prev, _ in later]  # the mode of the chunk whose tail is the plan

    def on_other_mode(pick, keep) -> float:  # share of the kept later chunks whose picked draft leaves the plan's mode
        hits = [x["draft_modes"][pick(x)] != m for (_, x), m, k in zip(later, plan_mode, keep, strict=True) if k]
        return float(np.mean(hits)) if hits else float("nan")

    table = []
    for q in (0.5, 0.75, 0.9, 0.95, 0.99):
        thr = float(np.quantile(executed, q))
        acc = first <= thr
        table.append({"quantile": q, "threshold": thr, "first_accepted": float(acc.mean()),
                      "drafts_per_later_chunk": float(acc.mean() * ADAPTIVE_FIRST + (1 - acc.mean()) * M),
                      "accepted_on_other_mode": on_other_mode(lambda x: 0, acc)})
    chosen = next(t for t in table if t["quantile"] == CALIBRATION_QUANTILE)
    # the same label check for what fixed M runs (the nearest of M) and for the first draft unthresholded: a
    # draft far from both labels gets an arbitrary "mode", so these are the rates to compare with
    every = [True] * len(later)
    baselines = {"nearest_of_m": on_other_mode(lambda x: int(np.argmin(x["tail_d"])), every),
                 "first_draft": on_other_mode(lambda x: 0, every)}
    result = {"budget": budget, "threshold": chosen["threshold"], "quantile": CALIBRATION_QUANTILE,
              "on_other_mode_baselines": baselines,
              "later_chunks": len(later), "episodes": len(run["episodes"]), "num_drafts": M, "table": table,
              "seeds": [min(e["seed"] for e in run["episodes"]), max(e["seed"] for e in run["episodes"])],
              "run_commit": run["machine"]["git_commit"]}
    common.write_json(threshold_path(out, budget), result)
    print(json.dumps({k: result[k] for k in ("budget", "threshold", "later_chunks")} | {"table": table}), flush=True)
    return result


LATENCY_VARIANTS = {"diffusion": {"inference_mode": "diffusion", "selection": "argmin"},
                    "adv (paper)": {"inference_mode": "adv", "selection": "argmin"},
                    "adv draft_mean": {"inference_mode": "adv", "selection": "draft_mean"},
                    "adv coherent (a later chunk)": {"inference_mode": "adv", "selection": "coherent"},
                    **{f"adv (paper) M={m}": {"inference_mode": "adv", "selection": "argmin", "num_drafts": m}
                       for m in FEWER_DRAFTS},
                    **{f"adv coherent M={m} (a later chunk)": {"inference_mode": "adv", "selection": "coherent",
                                                               "num_drafts": m} for m in FEWER_DRAFTS},
                    # adaptive M after the first chunk: the first draft accepted (threshold above any distance) or
                    # not (below any): the two costs a later chunk of `coherent_a1` can have
                    **{f"adv coherent_a1 {k} (a later chunk)": {"inference_mode": "adv", "selection": "coherent",
                                                                "adaptive_drafts": ADAPTIVE_FIRST,
                                                                "coherence_threshold": thr}
                       for k, thr in (("accepted", 1e9), ("not accepted", 1e-12))}}


def stage_latency(out: Path, args) -> dict:
    """Per-chunk latency (batch 1, interleaved rounds, `verification_sweep.time_variants`) on held-out frames:
    `diffusion`, the paper's `adv` (at M = 8 and `FEWER_DRAFTS`), the drafts' mean, and `coherent` on a chunk
    after the first (tail given, so no verify pass) at those M and with adaptive M, its first draft accepted
    or not; an episode's first chunk costs what `adv (paper)` at its M does (`episode_latency`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from studylib import load_policy

    budget = args.budget or args.steps
    policy, pre = load_policy(sl.checkpoint_dir(out, budget), "cpu")
    cfg = policy.config
    ds = LeRobotDataset(REPO_ID, root=out / "dataset", episodes=episode_split()[1])
    batches = []
    for i in np.linspace(0, len(ds) - 1, args.latency_frames).astype(int):
        item = ds[int(i)]
        batches.append({k: (v[None] if isinstance(v, torch.Tensor) else [v]) for k, v in item.items()
                        if k in ("observation.image", "observation.state", "task")})
    tail = torch.zeros(1, cfg.chunk_size - cfg.n_action_steps, cfg.action_feature.shape[0])
    info = common.machine_info("cpu")
    rows = sl.time_variants(policy, pre, batches, LATENCY_VARIANTS, args.latency_rounds, args.num_drafts,
                            sample_kwargs={k: {"coherence_tail": tail} for k in LATENCY_VARIANTS if "later" in k})
    base = rows["diffusion"]["median_ms"]
    for r in rows.values():
        r["median_vs_diffusion"] = r["median_ms"] / base
    result = {"budget": budget, "frames": len(batches), "rounds": args.latency_rounds, "variants": rows,
              "machine": common.finish_machine_info(info)}
    common.write_json(out / "latency.json", result)
    print(json.dumps({k: round(v["median_ms"], 1) for k, v in rows.items()}), flush=True)
    return result


# ---- report ------------------------------------------------------------------------------------------------

README_BEGIN = "<!-- MULTIMODAL-FAUCET:BEGIN (experiments/multimodal_faucet.py report) -->"
README_END = "<!-- MULTIMODAL-FAUCET:END -->"
BASELINE = "first"  # `diffusion`: every difference is against one draft, executed unverified


def run_files(out: Path) -> list[dict]:
    """One line per eval file: what ran, on which commit and load (the report lists them all)."""
    rows = []
    for path in sorted((out / "eval").glob("*/*.json")):
        r = json.loads(path.read_text())
        seeds = [e["seed"] for e in r["episodes"]]
        rows.append({"file": str(path.relative_to(out)), "budget": r["budget"], "follow": r["follow"],
                     "seeds": f"{min(seeds)}-{max(seeds)}", "solved": r["successes"], "episodes": len(seeds),
                     "commit": r["machine"]["git_commit"], "load_1min_start": r["machine"]["load_avg_1min_start"],
                     "seconds": round(r["seconds"])})
    return rows


def load_runs(out: Path) -> dict[int, dict[str, dict]]:
    """{budget: {follow: eval summary}} of every eval run on disk; runs of one rule on other seeds are pooled."""
    runs: dict[int, dict[str, dict]] = {}
    for path in sorted((out / "eval").glob("*/*.json")):
        r = json.loads(path.read_text())
        rs = runs.setdefault(r["budget"], {})
        rs[r["follow"]] = pool_runs(rs[r["follow"]], r) if r["follow"] in rs else r
    if not runs:
        raise FileNotFoundError(f"no eval runs under {out / 'eval'}: run the eval stage first")
    return runs


def pool_runs(a: dict, b: dict) -> dict:
    """Two eval runs of one rule and checkpoint on disjoint seeds as one (episode indices of b shifted)."""
    overlap = {e["seed"] for e in a["episodes"]} & {e["seed"] for e in b["episodes"]}
    if overlap:
        raise ValueError(f"{a['follow']} at {a['budget']}: seeds {sorted(overlap)[:5]} are in two eval files")
    n = len(a["episodes"])
    return {**a, "episodes": a["episodes"] + b["episodes"], "successes": a["successes"] + b["successes"],
            "rows": a["rows"] + [{**x, "episode": x["episode"] + n} for x in b["rows"]],
            "chunks": a["chunks"] + b["chunks"], "seconds": a["seconds"] + b["seconds"]}


def budget_summary(runs: dict[str, dict]) -> dict:
    """Success of each executed rule over the seeds it ran, paired differences over the seeds both rules ran
    (by seed, never by position), and the ranking over every run's chunks."""

    success, diffs, modes = {}, {}, {}
    by_seed = {f: {e["seed"]: e for e in r["episodes"]} for f, r in runs.items()}
    for f in (f for f in FOLLOW if f in runs):
        eps = [by_seed[f][s] for s in sorted(by_seed[f])]
        success[f] = sl.mode_row([e["success"] for e in eps], runs[f]["seconds"],
                                          seeds=[min(by_seed[f]), max(by_seed[f])])
        modes[f] = {"turned_open": sum(e["turned"] == "open" for e in eps),
                    "turned_close": sum(e["turned"] == "close" for e in eps),
                    "mode_switches_per_episode": float(np.mean([e["mode_switches"] for e in eps])),
                    "mode_switches_solved": float(np.mean([e["mode_switches"] for e in eps if e["success"]] or [np.nan])),
                    "mode_switches_failed": float(np.mean([e["mode_switches"] for e in eps if not e["success"]] or [np.nan])),
                    "steps_per_episode": float(np.mean([e["steps"] for e in eps])),
                    "chunks_per_episode": float(np.mean([e["chunks"] for e in eps]))}
        if f in ADAPTIVE_RULES:  # adaptive M: the drafts it made, and how often a later chunk's first draft ran
            later = [x[f"drafted {f}"] == ADAPTIVE_FIRST for x in runs[f]["rows"] if "tail_d" in x]
            modes[f] |= {"drafts_per_chunk": float(np.mean([x[f"drafted {f}"] for x in runs[f]["rows"]])),
                         "later_first_accepted": float(np.mean(later)),
                         "threshold": runs[f].get("coherence_thresholds", {}).get(f, runs[f].get("coherence_threshold"))}
    for b in (BASELINE, "mean"):  # every rule against one unverified draft, and every selection against the mean
        for f in (f for f in FOLLOW if f in runs and b in runs and f not in (b, BASELINE)):
            seeds = sorted(set(by_seed[f]) & set(by_seed[b]))
            diffs[f"{f} - {b}"] = sl.paired_difference(
                [by_seed[f][s]["success"] for s in seeds], [by_seed[b][s]["success"] for s in seeds])
    for f in (f for f in runs if f.startswith("coherent_") and "coherent" in runs):  # fewer drafts vs fixed M
        seeds = sorted(set(by_seed[f]) & set(by_seed["coherent"]))
        diffs[f"{f} - coherent"] = sl.paired_difference(
            [by_seed[f][s]["success"] for s in seeds], [by_seed["coherent"][s]["success"] for s in seeds])
    rows = [{**x, "cluster": i * 10_000 + x["episode"]} for i, r in enumerate(runs.values()) for x in r["rows"]]
    a = {k: np.array([x[k] for x in rows]) for k in ("random", "cluster", "open_share")}
    ranking = {}
    for rule in FOLLOW:  # over the chunks where the rule was scored (`head`: only the runs of the head checkpoint)
        sub = [x for x in rows if rule in x]
        if not sub:
            continue
        d = np.array([x[rule] - x["random"] for x in sub])
        split = [x for x in sub if 0 < x["open_share"] < 1 and x["open_share"] != 0.5]
        ranking[rule] = {"mse": float(np.mean([x[rule] for x in sub])), "minus_random": float(d.mean()),
                         "ci95_episodes": sl.cluster_ci(d, np.array([x["cluster"] for x in sub])), "chunks": len(sub),
                         # where the drafts split between the modes: how often the pick is on the drafts' majority
                         "majority_mode_share": float(np.mean([(x[f"mode {rule}"] == "open") == (x["open_share"] > 0.5)
                                                               for x in split])) if split else float("nan")}
    split = (a["open_share"] > 0) & (a["open_share"] < 1)
    return {"success": success, "paired": diffs, "modes": modes, "ranking": ranking,
            "chunks": len(rows), "random_mse": float(a["random"].mean()),
            "split_chunks": float(split.mean()),
            "first_chunk_open_share": float(np.mean([x["open_share"] for x in rows if x["step"] == 0]))}


def stage_report(out: Path, args) -> dict:
    runs = load_runs(out)
    rec = json.loads((out / "dataset" / "meta" / "advla_recording.json").read_text())
    result = {"budgets": {b: budget_summary(r) for b, r in sorted(runs.items())},
              "recording": {k: rec[k] for k in ("episodes", "frames", "seeds", "modes", "steps_to_success")},
              "follow": FOLLOW, "instruction": INSTRUCTION, "held_out": HELD_OUT,
              "machine": next(iter(next(iter(runs.values())).values()))["machine"], "runs": run_files(out),
              "eval_seconds": {b: {f: r["seconds"] for f, r in rs.items()} for b, rs in runs.items()}}
    if (out / "latency.json").exists():
        result["latency"] = json.loads((out / "latency.json").read_text())
        result["episode_latency"] = episode_latency(result)
    stem = sl.RESULTS_DIR / "multimodal_faucet"
    common.write_outputs(stem, result, render_markdown(result))
    plot(result, stem.with_suffix(".png"))
    if args.readme:
        sl.write_block(args.readme, README_BEGIN, README_END, readme_summary(result))
    return result


def _pts(d: dict) -> str:
    return f"{d['points']:+.1f} [{d['ci95_points'][0]:+.1f}, {d['ci95_points'][1]:+.1f}] (n={d['n']})"


def _mse_ci(r: dict) -> str:
    return f"{r['minus_random']:+.4f} [{r['ci95_episodes'][0]:+.4f}, {r['ci95_episodes'][1]:+.4f}]"


def success_table(b: dict) -> str:
    rows = []
    for f, row in b["success"].items():
        m = b["modes"][f]
        rows.append([f"`{f}`: {FOLLOW[f]}", f"{row['successes']}/{row['episodes']}",
                     f"[{100 * row['ci95'][0]:.0f}, {100 * row['ci95'][1]:.0f}] %",
                     f"{m['turned_open']} / {m['turned_close']}", f"{m['mode_switches_per_episode']:.2f}",
                     f"{m['mode_switches_solved']:.2f} / {m['mode_switches_failed']:.2f}",
                     f"{m['steps_per_episode']:.0f}"])
    return common.markdown_table(["executed chunk", "solved", "95% CI (Wilson)", "turned open / close",
                                  "mode switches per episode", "... solved / failed episodes", "steps per episode"],
                                 rows)


def ranking_table(b: dict) -> str:
    return common.markdown_table(
        ["rule", "nearest-mode MSE", "minus a random draft (95% CI)",
         "pick on the drafts' majority mode (chunks where they split)"],
        [[f"`{r}`", f"{v['mse']:.4f}", _mse_ci(v), f"{100 * v['majority_mode_share']:.0f}%"]
         for r, v in b["ranking"].items()])


def render_markdown(r: dict) -> str:
    rec = r["recording"]
    out = ["# Two-way faucet: draft-and-verify on multimodal demonstrations (`experiments/multimodal_faucet.py`)", "",
           f"Machine (the first eval run's; every run's commit and load: the last table): "
           f"{common.machine_line(r['machine'])}.", "",
           f"Recording: {rec['episodes']} episodes ({rec['modes'].count('open')} open, {rec['modes'].count('close')} "
           f"close; {rec['frames']} frames), the last {r['held_out']} not trained on; instruction "
           f"\"{r['instruction']}\" for both. Closed loop on evaluation seeds; at each chunk boundary both "
           "scripted experts label the next H actions from the policy's own state; a chunk's error is to the "
           "nearer of the two (raw action units).", ""]
    for budget, b in r["budgets"].items():
        out += [f"## {budget} training steps", "", success_table(b), "",
                "Paired differences, points (95% CI over seeds): " + ", ".join(
                    f"{k} {_pts(v)}" for k, v in b["paired"].items()) + ".", "",
                f"Ranking over every run's chunk boundaries ({b['chunks']} chunks; the same M drafts per rule; "
                f"random draft {b['random_mse']:.4f}; drafts split between the modes at {100 * b['split_chunks']:.0f}% "
                f"of chunks, open share at the first chunk {b['first_chunk_open_share']:.2f}):", "",
                ranking_table(b), ""]
    out += ["## Eval runs", "", "Every file the tables pool (a rule's later seeds sit in a second file):", "",
            common.markdown_table(["file", "seeds", "solved", "commit", "load (1 min) at start", "seconds"],
                                  [[f"`{x['file']}`", x["seeds"], f"{x['solved']}/{x['episodes']}", x["commit"],
                                    x["load_1min_start"], x["seconds"]] for x in r.get("runs", [])]), ""]
    return "\n".join([*out, latency_line(r), ""])


def latency_line(r: dict) -> str:
    lat = r.get("latency")
    if not lat:
        return ""
    parts = [f"{k} {v['median_ms']:.0f} ms ({v['median_vs_diffusion']:.2f}x)" for k, v in lat["variants"].items()]
    line = (f"Latency per chunk at {lat['budget']} steps (median, batch 1, {lat['frames']} held-out frames x "
            f"{lat['rounds']} interleaved rounds; {common.machine_line(lat['machine'])}): " + ", ".join(parts) + ".")
    episode = episode_latency(r)
    if episode:
        line += (" Per executed chunk over an episode (`coherent` verifies only the first chunk; the eval runs' own "
                 "chunks per episode): " + ", ".join(f"`{f}` {v['ms']:.0f} ms ({v['vs_diffusion']:.2f}x, "
                                                     f"{v['chunks_per_episode']:.1f} chunks per episode)"
                                                     for f, v in episode.items()) + ".")
    return line


def episode_latency(r: dict) -> dict:
    """For each `coherent` rule run at the latency budget: the mean latency of an executed chunk over its episodes,
    (first-chunk median + (k - 1) * later-chunk median) / k with k its mean chunks per episode."""
    lat = r.get("latency")
    budgets = {int(k): v for k, v in (r.get("budgets") or {}).items()}  # int keys, or str from the JSON
    b = budgets.get(int(lat["budget"])) if lat else None
    if not b:
        return {}
    v, base, out = lat["variants"], lat["variants"]["diffusion"]["median_ms"], {}
    for f, m in (("coherent", ""), *((f"coherent_m{m}", f" M={m}") for m in FEWER_DRAFTS)):
        first, later = v.get(f"adv (paper){m}"), v.get(f"adv coherent{m} (a later chunk)")
        if f not in b["modes"] or not first or not later:
            continue
        k = b["modes"][f]["chunks_per_episode"]
        ms = (first["median_ms"] + (k - 1) * later["median_ms"]) / k
        out[f] = {"ms": ms, "vs_diffusion": ms / base, "chunks_per_episode": k}
    acc, rej = (v.get(f"adv coherent_a1 {k} (a later chunk)") for k in ("accepted", "not accepted"))
    for f in (f for f in ADAPTIVE_RULES if f in b["modes"] and acc and rej):  # a later chunk costs one or the other
        m, k = b["modes"][f], b["modes"][f]["chunks_per_episode"]  # at the run's own acceptance rate
        later = m["later_first_accepted"] * acc["median_ms"] + (1 - m["later_first_accepted"]) * rej["median_ms"]
        ms = (v["adv (paper)"]["median_ms"] + (k - 1) * later) / k
        out[f] = {"ms": ms, "vs_diffusion": ms / base, "chunks_per_episode": k,
                              "later_first_accepted": m["later_first_accepted"]}
    return out


def readme_summary(r: dict) -> str:
    """The block in docs/findings.md: one row per executed rule, each budget's successes and its paired
    difference to `first`."""
    budgets = list(r["budgets"])
    header = ["executed chunk"]
    for b in budgets:
        header += [f"{b} steps: solved", f"minus `{BASELINE}`, points (95% CI)"]
    header.append("mode switches / episode (" + " / ".join(str(b) for b in budgets) + ")")
    rows = []
    for f in FOLLOW:
        if not any(f in r["budgets"][b]["success"] for b in budgets):
            continue
        row = [f"`{f}`: {FOLLOW[f]}"]
        for b in budgets:
            bb = r["budgets"][b]
            s = bb["success"].get(f)
            d = bb["paired"].get(f"{f} - {BASELINE}")
            row += [f"{s['successes']}/{s['episodes']}" if s else "-", _pts(d) if d else "-"]
        row.append(" / ".join(f"{r['budgets'][b]['modes'][f]['mode_switches_per_episode']:.1f}"
                              if f in r["budgets"][b]["modes"] else "-" for b in budgets))
        rows.append(row)
    rank = [f"{b} steps: " + ", ".join(f"`{k}` {_mse_ci(v)}" for k, v in r["budgets"][b]["ranking"].items())
            for b in budgets]
    return "\n".join([
        f"[Full report](../experiments/results/multimodal_faucet.md) (every eval file's commit and load); machine of the "
        f"first eval run: {common.machine_line(r['machine'])}.", "",
        "Closed loop on the same evaluation seeds for every rule (the first M = 8 drafts of each chunk come from the "
        "same noise per seed), paired by seed:", "", common.markdown_table(header, rows), "",
        "Ranking the same drafts at every chunk boundary of every run (nearest-mode chunk MSE minus a random draft, "
        "raw action units, 95% CI over episodes; < 0 = better than `diffusion`): " + "; ".join(rank) + ".", "",
        latency_line(r), ""])


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = list(r["budgets"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / len(FOLLOW)
    for i, f in enumerate(FOLLOW):
        xs, ys, lo, hi = [], [], [], []
        for j, b in enumerate(budgets):
            row = r["budgets"][b]["success"].get(f)
            if row:
                xs.append(j + (i - len(FOLLOW) / 2 + 0.5) * width)
                ys.append(100 * row["success_rate"])
                lo.append(100 * (row["success_rate"] - row["ci95"][0]))
                hi.append(100 * (row["ci95"][1] - row["success_rate"]))
        axes[0].bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=f)
        for j, b in enumerate(budgets):
            v = r["budgets"][b]["ranking"].get(f)
            if v is None:
                continue
            axes[1].errorbar([j + (i - len(FOLLOW) / 2 + 0.5) * width], [v["minus_random"]],
                             yerr=[[v["minus_random"] - v["ci95_episodes"][0]], [v["ci95_episodes"][1] - v["minus_random"]]],
                             fmt="o", color=f"C{i}", capsize=3)
    for ax in axes:
        ax.set_xticks(range(len(budgets)), [f"{b} steps" for b in budgets])
    axes[0].set_ylabel("episodes solved, % (95% Wilson CI)")
    axes[0].set_title("closed loop: which chunk is executed")
    axes[0].set_ylim(0, 130)
    axes[0].legend(fontsize=7, ncol=4, loc="upper center")
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].set_ylabel("nearest-mode chunk MSE minus a random draft")
    axes[1].set_title("ranking the same drafts (< 0: better than random)")
    fig.suptitle(f"Two-way faucet (\"{r['instruction']}\"): open or close, either succeeds; the mean of both fails")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv=None):

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["record", "train", "head", "eval", "calibrate", "latency", "report", "all"])
    p.add_argument("--out", type=Path, default=Path("outputs/multimodal_faucet"))
    p.add_argument("--steps", type=int, default=STEPS, help="training steps (the last checkpoint)")
    p.add_argument("--save-freq", type=int, default=SAVE_FREQ)
    p.add_argument("--budget", type=int, default=None, help="eval: the checkpoint (default --steps)")
    p.add_argument("--follow", choices=list(FOLLOW), default="first", help="eval: the executed rule")
    p.add_argument("--episodes", type=int, default=60, help="eval: seeds from --start-seed")
    p.add_argument("--start-seed", type=int, default=1000)
    p.add_argument("--calibration", action="store_true",
                   help=f"eval: on calibration seeds (from {CALIBRATION_SEED}), written apart for `calibrate`")
    p.add_argument("--calibration-episodes", type=int, default=40)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--latency-frames", type=int, default=32)
    p.add_argument("--latency-rounds", type=int, default=3)
    sl.add_head_training_args(p)
    p.add_argument("--readme", type=lambda v: Path(v) if v else None, default=sl.FINDINGS,
                   help="the file (docs/findings.md) whose MULTIMODAL-FAUCET block `report` rewrites ('' to skip)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    warnings.filterwarnings("ignore", message="Constant", category=UserWarning)  # every MetaWorld expert warns
    args.out.mkdir(parents=True, exist_ok=True)
    if args.stage in ("record", "all"):
        stage_record(args.out)
    if args.stage in ("train", "all"):
        stage_train(args.out, args.steps, args.save_freq)
    if args.stage in ("head", "all"):
        stage_head(args.out, args)
    if args.stage == "eval":
        stage_eval(args.out, args)
    if args.stage == "calibrate":
        stage_calibrate(args.out, args)
    if args.stage == "all":
        budget = args.budget or args.steps
        if not threshold_path(args.out, budget).exists():  # coherent_a1's threshold, from other seeds
            args.follow, args.calibration = "coherent", True
            stage_eval(args.out, args)
            stage_calibrate(args.out, args)
            args.calibration = False
        for follow in FOLLOW:
            args.follow = follow
            if not eval_path(args.out, args.budget or args.steps, follow, args.start_seed).exists():
                stage_eval(args.out, args)
    if args.stage == "latency" or (args.stage == "all" and not (args.out / "latency.json").exists()):
        stage_latency(args.out, args)
    if args.stage in ("report", "all"):
        stage_report(args.out, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
