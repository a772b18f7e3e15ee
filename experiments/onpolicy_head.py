"""Issue 9: a verifier trained on the states the policy visits, with DAgger-style labels from the scripted expert.

`onpolicy_verifier.py` measured that on policy-visited states the paper's verifier ranks the drafts no better than
chance, while on the expert's own (held-out) states it ranks them well: the verifier is trained only on the
demonstrations' state distribution, and success is decided off it. The fix tested here: the learned verification
head (`verify_head=value`, trained alone with `verify_head_only`: backbone, expert and codec unchanged, so every
variant below executes drafts of the *same* drafter) trained on the policy's own states, labelled by MetaWorld's
scripted expert (the next H actions from that state; `onpolicy_verifier.expert_chunk`). The control is the same
head, steps, batch, learning rate and seed trained on the demonstrations alone.

    collect  roll the sweep checkpoint out on *training* seeds (--collect-seed, never the evaluation seeds 1000..);
             every --label-every steps store the policy's input (image as recorded, state, task) and the expert's
             label chunk; executed: the verified draft on even seeds, the first draft on odd ones. `--round 2`:
             the dagger head's own rollouts (seeds 3000..), the states the deployed rule visits
    train    heads on that checkpoint: `demos` (the sweep's training episodes), `dagger` (the same episodes and
             round 1's states, --onpolicy-share of every batch), `dagger2` (both rounds), and `consensus`, the head
             untrained: its output layer starts at zero, so it scores by its consensus prior alone (no VLM)
    rank     on the evaluation seeds' policy-visited states: chosen - random of the paper's perplexity and every
             head on the same drafts, mean of drafts, oracle; `--follow` picks the executed chunk (a head's pick,
             `paper`, `first`, `mean`, or `oracle`: the draft nearest the expert's label, the most any verifier of
             these drafts could do), and its successes make the report's closed-loop table
    sim      MetaWorld success of `adv` selecting by each head alone (`verify_lm=false`: no LM pass) through LeRobot's
             eval_policy on the sweep's (task, seed) episodes (its `sim` protocol, fast renderer)
    report   the sim rows beside the stored `adv` / `diffusion` / draft-mean rows of the same 80 episodes (the sweep's
             seeds 1000-1004 and sweep_seeds' 1005-1019), paired by (task, seed); the closed-loop rows of every
             `rank --follow` run; experiments/results/onpolicy_head_<steps>.{json,md,png} and its block in
             docs/findings.md

    python experiments/onpolicy_head.py collect|train|rank|sim|report [--steps 1200]
"""

from __future__ import annotations

import argparse
import json
import logging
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

HEADS = ("consensus", "demos", "dagger", "dagger2")  # consensus: an untrained head, i.e. its prior alone
COLLECT_FILES = {1: "onpolicy.npz", 2: "onpolicy_round2.npz"}  # DAgger rounds: 1 rolls out the checkpoint, 2 the dagger head
HEAD_VARIANT = {"inference_mode": "adv", "verify_lm": False, "verify_head_weight": 1.0}  # select by the head alone


def work_dir(args) -> Path:
    return args.out / "onpolicy_head" / f"{args.steps:06d}"


def head_checkpoint(args, name: str) -> Path:
    return work_dir(args) / name / "pretrained_model"


# ---- collect: policy-visited states with the expert's labels -------------------------------------------------


@torch.no_grad()
def collect_episode(policy, pre, post, menv, task_desc: str, seed: int, args, *, pick: str) -> tuple[list, bool]:
    """One rollout of the policy; every `label_every` steps (image, state, expert label chunk (H, A) raw).
    pick: which draft is executed: `paper` (perplexity argmax), `head` (the policy's head alone), `first`."""
    from lerobot_policy_advla.demo.metaworld_data import _reset

    cfg, model = policy.config, policy.model
    H, A = cfg.chunk_size, cfg.action_feature.shape[0]
    raw_obs = _reset(menv, seed)
    gen = torch.Generator().manual_seed(seed)
    samples, queue, success, step = [], [], False, 0
    while step < args.max_steps and not success:
        image = sl.render_u8(menv, raw_obs, args.image_size) if (not queue or step % args.label_every == 0) else None
        if step % args.label_every == 0:
            samples.append({"image": image, "state": raw_obs[:4].astype(np.float32), "step": step,
                            "label": sl.expert_chunk(menv, raw_obs, H).astype(np.float32)})
        if not queue:
            batch = pre(sl.policy_batch(image, raw_obs, task_desc))
            prefix = model.prefill(*policy.prepare_inputs(batch))
            drafts = model.draft(prefix, args.num_drafts, noise=torch.randn(1, args.num_drafts, H, A, generator=gen))
            idx = 0 if pick == "first" else int((model.verify(prefix, drafts) if pick == "paper" else
                                                 -model.verify_head(drafts, prefix.head_context))[0].argmax())
            queue = list(post(drafts[0]).numpy()[idx][: cfg.n_action_steps])
        raw_obs, n, success = sl.execute(menv, raw_obs, [queue.pop(0)])
        step += n
    return samples, success


def stage_collect(args) -> dict:
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS
    from lerobot.policies.factory import make_pre_post_processors
    from tqdm import tqdm
    from studylib import load_policy

    from lerobot_policy_advla.demo.metaworld_data import _make_recording_env

    if args.collect_seed < args.eval_seed + args.eval_episodes and args.collect_seed + args.collect_episodes > args.eval_seed:
        raise SystemExit(f"--collect-seed {args.collect_seed}..{args.collect_seed + args.collect_episodes - 1} "
                         f"overlaps the evaluation seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}")
    # round 1: the sweep checkpoint, verified draft on even seeds and first draft on odd ones; round 2: the round-1
    # (dagger) head's own picks, i.e. the states the deployed rule visits
    ckpt = sl.checkpoint_dir(args.out, args.steps) if args.round == 1 else head_checkpoint(args, "dagger")
    policy, pre = load_policy(ckpt, "cpu")
    _, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    rec: dict[str, list] = {k: [] for k in ("image", "state", "label", "step", "task", "episode")}
    episodes, t0 = [], time.perf_counter()
    bar = tqdm(total=len(sl.TASKS) * args.collect_episodes, desc="collect")
    for task in sl.TASKS:
        menv = _make_recording_env(task)
        if not sl.restore_is_exact(menv, args.collect_seed, policy.config.chunk_size):
            raise RuntimeError(f"{task}: labelling twice from one state gave two chunks; the snapshot misses state")
        for seed in range(args.collect_seed, args.collect_seed + args.collect_episodes):
            samples, ok = collect_episode(policy, pre, post, menv, TASK_DESCRIPTIONS[task], seed, args,
                                          pick="head" if args.round == 2 else "paper" if seed % 2 == 0 else "first")
            for s in samples:
                for k in ("image", "state", "label", "step"):
                    rec[k].append(s[k])
                rec["task"].append(TASK_DESCRIPTIONS[task])
                rec["episode"].append(len(episodes))
            episodes.append({"task": task, "seed": seed, "success": ok, "samples": len(samples)})
            bar.update(1)
        menv.close()
    bar.close()
    path = work_dir(args) / COLLECT_FILES[args.round]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in rec.items()})
    summary = {"checkpoint": str(ckpt), "samples": len(rec["step"]), "episodes": episodes,
               "successes": sum(e["success"] for e in episodes), "label_every": args.label_every,
               "seeds": [args.collect_seed, args.collect_seed + args.collect_episodes - 1],
               "seconds": time.perf_counter() - t0}
    common.write_json(path.with_suffix(".json"), summary)
    print(f"collected {summary['samples']} labelled states from {len(episodes)} episodes "
          f"({summary['successes']} solved) in {summary['seconds']:.0f} s", flush=True)
    return summary


# ---- train: the two heads ------------------------------------------------------------------------------------


class OnPolicyStates(torch.utils.data.Dataset):
    """The collected states in the recorded dataset's keys (the label chunk is the `action`, never padded)."""

    def __init__(self, path: Path):
        a = np.load(path)
        self.image, self.state, self.label, self.task = a["image"], a["state"], a["label"], a["task"]

    def __len__(self) -> int:
        return len(self.label)

    def __getitem__(self, i: int) -> dict:
        return {"observation.image": torch.from_numpy(self.image[i]).float() / 255,
                "observation.state": torch.from_numpy(self.state[i]), "action": torch.from_numpy(self.label[i]),
                "action_is_pad": torch.zeros(len(self.label[i]), dtype=torch.bool), "task": str(self.task[i])}


class Keys(torch.utils.data.Dataset):
    """A LeRobotDataset restricted to the keys both sources share (one collate for the mixture)."""

    KEYS = ("observation.image", "observation.state", "action", "action_is_pad", "task")

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        item = self.ds[i]
        return {k: item[k] for k in self.KEYS}


def mixture_loader(parts: list, shares: list[float], *, batch_size: int, num_samples: int, seed: int):
    """Batches drawn with replacement, each part at its share of the samples (uniform within a part)."""
    data = torch.utils.data.ConcatDataset(parts)
    weights = torch.cat([torch.full((len(p),), s / len(p), dtype=torch.double) for p, s in zip(parts, shares, strict=True)])
    sampler = torch.utils.data.WeightedRandomSampler(weights, num_samples, replacement=True,
                                                     generator=torch.Generator().manual_seed(seed))
    return torch.utils.data.DataLoader(data, batch_size=batch_size, sampler=sampler, num_workers=1, drop_last=True)


def stage_train(args) -> dict:
    train_eps, _ = sl.episode_split()
    ckpt = sl.checkpoint_dir(args.out, args.steps)
    logs = {}
    for name in args.heads:
        dest = head_checkpoint(args, name)
        if dest.exists():
            logs[name] = json.loads((dest.parent / "train_log.json").read_text())
            continue
        torch.manual_seed(args.seed)
        policy, pre, post = sl.load_with_head(ckpt, verify_head_only=True, verify_head_train_drafts=args.head_train_drafts)
        if name == "consensus":  # no training: the head's prior alone
            sl.save_head_checkpoint(policy, pre, post, dest, ckpt)
            logs[name] = {"steps": 0, "history": []}
            common.write_json(dest.parent / "train_log.json", logs[name])
            continue
        policy.train()
        demos = Keys(sl.demo_chunks(args.out, train_eps, policy.config.chunk_size))
        parts, shares = [demos], [1.0]
        if name in ("dagger", "dagger2"):  # dagger2: both rounds' states, half each of the on-policy share
            rounds = [COLLECT_FILES[1]] if name == "dagger" else list(COLLECT_FILES.values())
            parts += [OnPolicyStates(work_dir(args) / f) for f in rounds]
            shares = [1 - args.onpolicy_share] + [args.onpolicy_share / len(rounds)] * len(rounds)
        loader = mixture_loader(parts, shares, batch_size=args.batch_size, num_samples=args.head_steps * args.batch_size,
                                seed=args.seed)
        t0 = time.perf_counter()
        history, params = sl.train_head(policy, pre, loader, steps=args.head_steps, lr=args.head_lr, desc=f"head {name}")
        sl.save_head_checkpoint(policy, pre, post, dest, ckpt)
        logs[name] = {"steps": args.head_steps, "lr": args.head_lr, "batch_size": args.batch_size,
                      "train_drafts": args.head_train_drafts, "sources": [type(p).__name__ for p in parts],
                      "shares": shares, "wall_s": time.perf_counter() - t0, "history": history,
                      "trainable_params": sum(p.numel() for p in params)}
        common.write_json(dest.parent / "train_log.json", logs[name])
        print(f"head {name}: pair acc {history[-1]['head_pair_acc']:.3f} after {args.head_steps} steps "
              f"({logs[name]['wall_s']:.0f} s)", flush=True)
    return logs


def same_drafter(a, b) -> None:
    """Every weight outside the heads is identical (the head was trained alone), else the comparison is void."""
    sa, sb = a.state_dict(), b.state_dict()
    bad = [k for k in sa if not k.startswith("model.verify_head.") and not torch.equal(sa[k], sb[k])]
    if bad:
        raise RuntimeError(f"{len(bad)} non-head weights differ between the head checkpoints, e.g. {bad[:3]}")


# ---- rank: the rules on the policy's own states ----------------------------------------------------------------


@torch.no_grad()
def rank_episode(pols: dict, pre, post, menv, task_desc: str, seed: int, args) -> tuple[list[dict], bool]:
    """At every chunk boundary: the same M drafts scored by perplexity and by both heads; errors vs the expert."""
    from lerobot_policy_advla.demo.metaworld_data import _reset

    dag = pols["dagger"]
    cfg, model = dag.config, dag.model
    H, A, M = cfg.chunk_size, cfg.action_feature.shape[0], args.num_drafts
    raw_obs = _reset(menv, seed)
    gen = torch.Generator().manual_seed(seed)
    rows, success, step = [], False, 0
    while step < args.max_steps and not success:
        batch = pre(sl.policy_batch(sl.render_u8(menv, raw_obs, args.image_size), raw_obs, task_desc))
        prefixes = {n: p.model.prefill(*p.prepare_inputs(batch)) for n, p in pols.items()}  # heads of one checkpoint
        drafts = model.draft(prefixes["dagger"], M, noise=torch.randn(1, M, H, A, generator=gen))  # (1, M, H, A)
        scores = {"perplexity (paper)": model.verify(prefixes["dagger"], drafts)[0]}
        for n, p in pols.items():
            scores[f"head {n}"] = -p.model.verify_head(drafts, prefixes[n].head_context)[0]
        raw = post(drafts[0]).numpy()  # (M, H, A)
        label = sl.expert_chunk(menv, raw_obs, H)
        err = ((raw - label[None]) ** 2).mean((1, 2))  # (M,)
        row = {"random": float(err.mean()), "oracle": float(err.min()), "step": step,
               "mean": float(((raw.mean(0) - label) ** 2).mean())}
        for n, s in scores.items():
            row[n] = float(err[int(s.argmax())])
            row[f"rho {n}"] = sl.spearman(s.numpy(), -err)
        rows.append(row)
        raw_obs, n, success = sl.execute(menv, raw_obs, executed(args.follow, raw, err, scores)[: cfg.n_action_steps])
        step += n
    return rows, success


FOLLOW = {"oracle": "the draft nearest the expert's label (an upper bound for any verifier of these drafts)",
          "first": "the first draft (`diffusion`)", "mean": "the drafts' mean (`draft_mean`)",
          "paper": "the paper's perplexity argmin (`adv`)", **{n: f"the {n} head's pick" for n in HEADS}}


def executed(follow: str, raw: np.ndarray, err: np.ndarray, scores: dict) -> np.ndarray:
    """The chunk (H, A) the rollout executes: raw (M, H, A) drafts, err (M,) their errors to the label."""
    if follow == "oracle":
        return raw[int(err.argmin())]
    if follow == "first":
        return raw[0]
    if follow == "mean":
        return raw.mean(0)
    return raw[int(scores["perplexity (paper)" if follow == "paper" else f"head {follow}"].argmax())]


def stage_rank(args) -> dict:
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS
    from lerobot.policies.factory import make_pre_post_processors
    from tqdm import tqdm
    from studylib import load_policy

    from lerobot_policy_advla.demo.metaworld_data import _make_recording_env

    info = common.machine_info("cpu")
    pols, pre = {}, None
    for name in [h for h in HEADS if head_checkpoint(args, h).exists() or h == "dagger"]:  # dagger2 when trained
        pols[name], p = load_policy(head_checkpoint(args, name), "cpu")
        pre = pre or p
    for name in pols:
        same_drafter(pols[name], pols["dagger"])
    _, post = make_pre_post_processors(pols["dagger"].config, pretrained_path=str(head_checkpoint(args, "dagger")))
    rows, episodes, t0 = [], [], time.perf_counter()
    bar = tqdm(total=len(sl.TASKS) * args.eval_episodes, desc="rank")
    for task in sl.TASKS:
        menv = _make_recording_env(task)
        for seed in range(args.eval_seed, args.eval_seed + args.eval_episodes):
            r, ok = rank_episode(pols, pre, post, menv, TASK_DESCRIPTIONS[task], seed, args)
            rows += [{**x, "episode": len(episodes)} for x in r]
            episodes.append({"task": task, "seed": seed, "success": ok, "chunks": len(r)})
            bar.update(1)
        menv.close()
    bar.close()
    a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    rules = {}
    for n in ["perplexity (paper)", *(f"head {h}" for h in pols)]:
        d = a[n] - a["random"]
        rules[n] = {"mse": float(a[n].mean()), "minus_random": float(d.mean()),
                    "ci95_episodes": sl.cluster_ci(d, a["episode"]),
                    "mean_minus_chosen": float((a["mean"] - a[n]).mean()),
                    "mean_minus_chosen_ci95": sl.cluster_ci(a["mean"] - a[n], a["episode"]),
                    "rank_corr_score_vs_minus_error": float(np.nanmean(a[f"rho {n}"]))}
    pairs = [(x, y) for x, y in (("dagger", "demos"), ("dagger2", "dagger"), ("dagger2", "demos")) if x in pols]
    diffs = {f"head {x} - head {y}": a[f"head {x}"] - a[f"head {y}"] for x, y in pairs}
    summary = {"follow": args.follow, "follow_text": FOLLOW[args.follow], "chunks": len(rows), "episodes": episodes,
               "successes": sum(e["success"] for e in episodes), "seconds": time.perf_counter() - t0,
               "mse": {k: float(a[k].mean()) for k in ("random", "mean", "oracle")}, "rules": rules,
               "head_differences": {k: {"mean": float(d.mean()), "ci95_episodes": sl.cluster_ci(d, a["episode"])}
                                    for k, d in diffs.items()},
               "machine": common.finish_machine_info(info)}
    common.write_json(work_dir(args) / f"rank_{args.follow}.json", summary)
    print(json.dumps({k: summary[k] for k in ("successes", "chunks", "rules", "head_differences")}, indent=1),
          flush=True)
    return summary


# ---- sim and report ----------------------------------------------------------------------------------------


def stage_sim(args) -> None:
    for name in args.heads:
        path = work_dir(args) / f"sim_{name}.json"
        if path.exists():
            continue
        t0 = time.perf_counter()
        sim_args = argparse.Namespace(sim_episodes=args.eval_episodes, sim_start_seed=args.eval_seed,
                                      sim_max_steps=args.max_steps)
        res = sl.evaluate_variants(head_checkpoint(args, name), {f"head {name}": HEAD_VARIANT}, sim_args)
        common.write_json(path, res)
        m = res["modes"][f"head {name}"]
        print(f"sim head {name}: {m['successes']}/{m['episodes']} ({time.perf_counter() - t0:.0f} s)", flush=True)


def by_seed(results: list[dict]) -> dict[str, dict[str, dict[int, bool]]]:
    """variant -> task -> seed -> success, over several sim JSONs of the same checkpoint's drafter; a (task, seed)
    that two files both ran for one variant is refused (it would be counted twice)."""
    table: dict[str, dict[str, dict[int, bool]]] = {}
    for res in results:
        for task, variants in res["per_task"].items():
            for name, r in variants.items():
                cell = table.setdefault(name, {}).setdefault(task, {})
                for seed, ok in zip(r["seeds"], r["successes"], strict=True):
                    if seed in cell:
                        raise ValueError(f"{name} / {task} / seed {seed} is in two sim files")
                    cell[seed] = bool(ok)
    return table


def paired_rows(table: dict, names: list[str], baselines=("diffusion", "adv")) -> tuple[dict, dict]:
    """Success rows and the paired differences of every name against each of `baselines`, over the (task, seed)
    episodes every name ran (the intersection; its size is in every row)."""

    keys = sorted(set.intersection(*[{(t, s) for t, c in table[n].items() for s in c} for n in names]))
    flat = {n: [table[n][t][s] for t, s in keys] for n in names}
    rows = {n: sl.mode_row(flat[n], float("nan")) for n in names}
    diffs = {f"{a} - {b}": sl.paired_difference(flat[a], flat[b])
             for a in names for b in baselines if b in names and a != b and a not in baselines[:1]}
    return rows, diffs


def stage_report(args) -> dict:
    work = work_dir(args)
    stored = [args.out / "sim" / f"{args.steps:06d}.json", *(p / "sim" / f"{args.steps:06d}.json" for p in args.pool)]
    sims = [json.loads(p.read_text()) for p in stored if p.exists()]
    sims += [json.loads((work / f"sim_{n}.json").read_text()) for n in HEADS if (work / f"sim_{n}.json").exists()]
    table = by_seed(sims)
    names = [n for n in ("adv", "diffusion", "adv_draft_mean", "adv_coherent", *(f"head {h}" for h in HEADS))
             if n in table]  # adv_coherent: selection='coherent' on the same episodes (outputs/sweep_coherent)
    rows, diffs = paired_rows(table, names)
    info = common.machine_info("cpu")
    result = {"benchmark": "onpolicy_head", "steps": args.steps, "sim_files": [str(p) for p in stored],
              "collect": [json.loads((work / f).with_suffix(".json").read_text()) for f in COLLECT_FILES.values()
                          if (work / f).with_suffix(".json").exists()],
              "head_training": {n: json.loads((work / n / "train_log.json").read_text()) for n in HEADS
                                if (work / n / "train_log.json").exists()},
              "rank": ranking_run(work), "closed_loop": closed_loop(work),
              "sim": {"modes": rows, "paired_differences": diffs}, "command": " ".join(["python", *sys.argv]),
              "machine": common.finish_machine_info(info)}
    stem = sl.RESULTS_DIR / f"onpolicy_head_{args.steps:06d}"
    common.write_outputs(stem, result, render_markdown(result))
    plot(result, stem.with_suffix(".png"))
    if args.readme:
        sl.write_block(args.readme, README_BEGIN, README_END, readme_summary(result, stem))
    return result


README_BEGIN, README_END = "<!-- ONPOLICY-HEAD:BEGIN (experiments/onpolicy_head.py report) -->", "<!-- ONPOLICY-HEAD:END -->"


def readme_summary(r: dict, stem: Path) -> str:
    """The block in docs/findings.md: ranking on policy-visited states, success in both harnesses, paired differences."""
    ci = lambda v, c: f"{v:+.4f} [{c[0]:+.4f}, {c[1]:+.4f}]"  # noqa: E731
    pts = lambda d: f"{d['points']:+.1f} [{d['ci95_points'][0]:+.1f}, {d['ci95_points'][1]:+.1f}]"  # noqa: E731
    rel = Path(os.path.relpath(stem, sl.FINDINGS.parent)).as_posix()  # the link from docs/findings.md
    out = [f"Checkpoint at {r['steps']} steps of the verification sweep; heads trained alone (the same drafter in "
           f"every row); [full report]({rel}.md), machine: {common.machine_line(r['machine'])}.", ""]
    k = r["rank"]
    if k:
        out += [f"Ranking on the evaluation seeds' policy-visited states ({len(k['episodes'])} episodes, "
                f"{k['chunks']} chunks, the same 8 drafts under every rule, labelled by the scripted expert; raw "
                "MSE, 95% CI over episodes; random draft "
                f"{k['mse']['random']:.3f}, mean of drafts {k['mse']['mean']:.3f}, oracle {k['mse']['oracle']:.3f}):", "",
                common.markdown_table(["rule", "chosen - random", "mean of drafts - chosen", "rank corr."], [
                    [n, ci(x["minus_random"], x["ci95_episodes"]), ci(x["mean_minus_chosen"], x["mean_minus_chosen_ci95"]),
                     f"{x['rank_corr_score_vs_minus_error']:+.2f}"] for n, x in k["rules"].items()]), ""]
    sim, cl = r["sim"], r.get("closed_loop")
    n = next(iter(sim["modes"].values()))["episodes"]
    out += [f"MetaWorld success, LeRobot's eval_policy ({n} paired (task, seed) episodes): " + ", ".join(
        f"{name} {m['successes']}/{m['episodes']}" for name, m in sim["modes"].items()) + "; " + ", ".join(
        f"{name} {pts(d)}" for name, d in sim["paired_differences"].items()
        if name.startswith(("head", "adv_coherent")) or name == "adv - diffusion") + " points.", ""]
    if cl:
        out += ["The same episodes in the labelling harness, by executed chunk: " + ", ".join(
            f"{name} {m['successes']}/{m['episodes']}" for name, m in cl["modes"].items()) + "; minus `first`: "
            + ", ".join(f"{name.split(' - ')[0]} {pts(d)}" for name, d in cl["paired_differences"].items()) + " points.",
            ""]
    return "\n".join(out)


def plot(r: dict, path: Path) -> None:
    """Success per variant (Wilson 95%) in LeRobot's eval_policy and in the labelling harness (with the oracle
    pick), and chosen - random on policy-visited states per rule (episode CI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def bars(ax, modes: dict, color: str, title: str) -> None:
        rates = [100 * m["success_rate"] for m in modes.values()]
        err = [[rt - 100 * m["ci95"][0] for rt, m in zip(rates, modes.values(), strict=True)],
               [100 * m["ci95"][1] - rt for rt, m in zip(rates, modes.values(), strict=True)]]
        ax.bar(list(modes), rates, yerr=err, capsize=4, color=color)
        ax.set(ylabel="success %", ylim=(0, 100), title=title)
        ax.tick_params(axis="x", rotation=30)

    panels = [p for p in ("sim", "closed_loop", "rank") if r.get(p)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.5), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        if panel == "sim":
            n = next(iter(r["sim"]["modes"].values()))["episodes"]
            bars(ax, r["sim"]["modes"], "tab:blue", f"eval_policy success, {n} paired episodes")
        elif panel == "closed_loop":
            n = next(iter(r["closed_loop"]["modes"].values()))["episodes"]
            bars(ax, r["closed_loop"]["modes"], "tab:green", f"labelling harness, {n} paired episodes")
        else:
            rules = r["rank"]["rules"]
            y = [x["minus_random"] for x in rules.values()]
            yerr = [[v - x["ci95_episodes"][0] for v, x in zip(y, rules.values(), strict=True)],
                    [x["ci95_episodes"][1] - v for v, x in zip(y, rules.values(), strict=True)]]
            ax.bar([n.replace("perplexity (paper)", "perplexity") for n in rules], y, yerr=yerr, capsize=4,
                   color="tab:orange")
            ax.axhline(0, color="k", lw=0.8)
            ax.set(ylabel="chosen - random MSE (raw; < 0: selection helps)", title="ranking on policy-visited states")
            ax.tick_params(axis="x", rotation=30)
    fig.suptitle(f"checkpoint at {r['steps']} steps: verification heads vs the paper's verifier")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ranking_run(work: Path) -> dict | None:
    """The ranking table's run: the one executing the last DAgger round's head (it scores with every head)."""
    for follow in ("dagger2", "dagger"):
        if (work / f"rank_{follow}.json").exists():
            return json.loads((work / f"rank_{follow}.json").read_text())
    return None


def closed_loop(work: Path) -> dict | None:
    """Success of every `rank --follow` rule in the labelling harness (recorder's env and renderer), paired by
    (task, seed) against the first draft; `oracle` executes the draft nearest the expert's label."""
    runs = {r["follow"]: r for r in (json.loads(p.read_text()) for p in sorted(work.glob("rank_*.json")))}
    if "first" not in runs:
        return None
    table = {f: {} for f in runs}
    for f, r in runs.items():
        for e in r["episodes"]:
            table[f].setdefault(e["task"], {})[e["seed"]] = bool(e["success"])
    order = [f for f in FOLLOW if f in runs]
    rows, diffs = paired_rows(table, order, baselines=("first",))
    for f in order:
        rows[f]["text"] = FOLLOW[f]
    return {"modes": rows, "paired_differences": diffs}


def _success_table(modes: dict, label: str, text=lambda name, m: name) -> str:
    return common.markdown_table([label, "success", "95% Wilson"], [
        [text(n, m), f"{m['successes']}/{m['episodes']}", f"[{100 * m['ci95'][0]:.0f}, {100 * m['ci95'][1]:.0f}] %"]
        for n, m in modes.items()])


def _paired_table(diffs: dict) -> str:
    return common.markdown_table(["paired difference", "points", "95% CI"], [
        [n, f"{d['points']:+.1f}", f"[{d['ci95_points'][0]:+.1f}, {d['ci95_points'][1]:+.1f}]"] for n, d in diffs.items()])


def render_markdown(r: dict) -> str:
    ci = lambda v, c: f"{v:+.4f} [{c[0]:+.4f}, {c[1]:+.4f}]"  # noqa: E731
    lines = [f"# A verification head trained on policy-visited states (checkpoint at {r['steps']} steps)", "",
             f"Command: `{r['command']}`", "", f"Machine: {common.machine_line(r['machine'])}.", ""]
    for i, c in enumerate(r["collect"], 1):
        lines += [f"DAgger round {i}: {c['samples']} states from {len(c['episodes'])} rollouts of `{c['checkpoint']}` "
                  f"on training seeds {c['seeds'][0]}-{c['seeds'][1]} ({c['successes']} solved), labelled every "
                  f"{c['label_every']} steps by the scripted expert.", ""]
    lines += ["Heads trained alone (drafter unchanged): " + "; ".join(
                  f"`{n}` {h['steps']} steps" + (f", pair accuracy {h['history'][-1]['head_pair_acc']:.3f}"
                                                  if h["history"] else " (untrained: its consensus prior alone)")
                  for n, h in r["head_training"].items()), ""]
    if r["rank"]:
        k = r["rank"]
        lines += [f"## Ranking on the evaluation seeds' policy-visited states ({len(k['episodes'])} episodes, "
                  f"{k['chunks']} chunks, executing the {k['follow']}'s pick; raw units, 95% CI over episodes)", "",
                  common.markdown_table(["rule", "MSE", "chosen - random", "mean of drafts - chosen", "rank corr."], [
                      [n, f"{x['mse']:.4f}", ci(x["minus_random"], x["ci95_episodes"]),
                       ci(x["mean_minus_chosen"], x["mean_minus_chosen_ci95"]),
                       f"{x['rank_corr_score_vs_minus_error']:+.3f}"] for n, x in k["rules"].items()]), "",
                  f"Random draft {k['mse']['random']:.4f}, mean of drafts {k['mse']['mean']:.4f}, oracle "
                  f"{k['mse']['oracle']:.4f}. " + "; ".join(f"{n}: {ci(d['mean'], d['ci95_episodes'])}"
                                                             for n, d in k["head_differences"].items()) + ".", ""]
    cl = r.get("closed_loop")
    if cl:
        n = next(iter(cl["modes"].values()))["episodes"]
        lines += [f"## Closed loop in the labelling harness ({n} paired episodes: the recorder's env and renderer, "
                  "every chunk labelled by the expert)", "",
                  _success_table(cl["modes"], "executing", lambda f, m: f"{f}: {m['text']}"), "",
                  _paired_table(cl["paired_differences"]), ""]
    s = r["sim"]
    lines += ["## MetaWorld success on the same (task, seed) episodes (LeRobot's eval_policy, the sweep's protocol)",
              "",
              _success_table(s["modes"], "variant"), "", _paired_table(s["paired_differences"]), ""]
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["collect", "train", "rank", "sim", "report"])
    p.add_argument("--out", type=Path, default=Path("outputs/verification_sweep"))
    p.add_argument("--pool", type=Path, nargs="*", default=[Path("outputs/sweep_seeds"), Path("outputs/sweep_coherent")],
                   help="report: other sweep folders whose sim/ holds this budget on more seeds or variants "
                        "(sweep_coherent: `verification_sweep.py sim --out outputs/sweep_coherent --sim-budgets 1200 "
                        "--sim-episodes 20 --variants 'adv_coherent=inference_mode:adv;selection:coherent'`, its "
                        "train/ a link to the sweep's)")
    p.add_argument("--steps", type=int, default=1200, help="the sweep checkpoint (training budget)")
    p.add_argument("--heads", nargs="+", choices=HEADS, default=list(HEADS))
    p.add_argument("--round", type=int, choices=sorted(COLLECT_FILES), default=1, help="collect: the DAgger round")
    p.add_argument("--collect-seed", type=int, default=None, help="default 2000 (round 1), 3000 (round 2)")
    p.add_argument("--collect-episodes", type=int, default=10, help="per task")
    p.add_argument("--label-every", type=int, default=2)
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=20, help="per task (the sweep's 5 + sweep_seeds' 15)")
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--image-size", type=int, default=128)
    sl.add_head_training_args(p)
    p.add_argument("--onpolicy-share", type=float, default=0.5)
    p.add_argument("--readme", type=lambda v: Path(v) if v else None, default=sl.FINDINGS,
                   help="the file (docs/findings.md) whose ONPOLICY-HEAD block `report` rewrites ('' to skip)")
    p.add_argument("--follow", choices=list(FOLLOW), default="dagger",
                   help="rank: which chunk is executed (its successes feed the report's closed-loop table)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    if args.collect_seed is None:
        args.collect_seed = 1000 + 1000 * args.round
    torch.set_num_threads(1)
    {"collect": stage_collect, "train": stage_train, "rank": stage_rank, "sim": stage_sim,
     "report": stage_report}[args.stage](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
