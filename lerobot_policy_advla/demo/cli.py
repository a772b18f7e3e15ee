"""`advla-demo`: the whole method, offline, on a CPU, through LeRobot's own tools.

1. record scripted MetaWorld demonstrations into a local LeRobotDataset (lerobot-eval's image/state conventions);
2. train ADVLA with the built-in `tiny` backbone with `lerobot-train` (all episodes but the held-out ones);
3. evaluate the checkpoint with `lerobot-eval` in the simulator in `adv` mode and in `diffusion` mode on the
   same weights;
4. analyze the verifier on the held-out episodes (chosen - random draft error, oracle gap, rank correlation) and
   the policy's held-out chunk error against the best constant action (demo/heldout.py);
5. write `report.md`, `report.json` and `report.png`, with the exact commands to reproduce every step.

The default run (docs/demo_report/report.md, whose Time section has the stage times) succeeds in 4 of 5
evaluation episodes in both modes and separates them on held-out data: adv - diffusion chunk error -0.0016,
95% CI over 6 held-out episodes [-0.0025, -0.0008]. `advla-demo --quick` is the smoke run CI does: it shows the pipeline
runs end to end and how far 150 training steps get on held-out chunks, but it is too short to solve the task
(0% success is its expected result).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


# How long a user should expect to wait, for `--help`: the committed report's total (docs/demo_report/report.json,
# `total_s`; tests/test_demo_summary.py checks the two agree).
RUN_TIME_HELP = (
    "Run time: the default run takes about 11 minutes on an idle 2-core CPU (measured 11.3 min: recording 4.2,\n"
    "training 4.5, both evaluations side by side 2.6). `--quick` takes 5 min on an idle 2-core CPU, 13 under load.\n"
)


@dataclass(frozen=True)
class DemoPlan:
    task: str = "button-press-topdown-v3"
    episodes: int = 24  # recorded expert episodes (the last `held_out` are not trained on)
    held_out: int = 6  # enough held-out episodes for the adv - diffusion interval over episodes
    steps: int = 800
    batch_size: int = 8
    num_workers: int = 0  # on 2 cores a loader process takes more of the update's CPU than it hides
    eval_episodes: int = 5
    eval_episode_length: int = 150  # lerobot-eval's `--eval.max_episode_steps` (MetaWorld's own limit: 500; the
    # expert succeeds in 58-75 steps)
    chunk_size: int = 20
    n_action_steps: int = 10
    num_drafts: int = 8
    lr: float = 3e-4
    image_size: int = 128
    seed: int = 1000
    record_workers: int = 2  # processes that render the recording (rendering is most of its cost)
    analysis_frames: int = 128  # held-out frames of the verifier analysis, evenly spread over the held-out episodes

    @property
    def train_episodes(self) -> list[int]:
        return list(range(self.episodes - self.held_out))

    @property
    def analysis_episodes(self) -> list[int]:
        return list(range(self.episodes - self.held_out, self.episodes))


QUICK = DemoPlan(episodes=6, held_out=1, steps=150, eval_episodes=1, eval_episode_length=100, num_drafts=4,
                 num_workers=0, analysis_frames=64)


def lerobot_bin(name: str) -> str:
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def _child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of the demo's LeRobot subprocesses: ours, quiet tokenizers, plus `extra`."""
    return {**os.environ, "TOKENIZERS_PARALLELISM": "false", **(extra or {})}


def run_logged(cmd: list[str], log_path: Path, *, quiet: bool) -> str:
    """Run a command, stream its output to the console (unless quiet) and to `log_path`; return the output."""
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_child_env(), bufsize=0) as proc, \
            open(log_path, "wb") as log:
        chunks = []
        while data := proc.stdout.read(4096):
            chunks.append(data)
            log.write(data)
            if not quiet:
                sys.stdout.buffer.write(data)
                sys.stdout.flush()
        code = proc.wait()
    text = b"".join(chunks).decode(errors="replace")
    if code != 0:
        raise RuntimeError(f"{Path(cmd[0]).name} failed (exit {code}); see {log_path}:\n{text[-3000:]}")
    return text


MODES = ("adv", "diffusion")
# The two evaluations and the analysis run side by side on a small CPU, so each gets one thread (torch's intra-op
# pool and llvmpipe's renderer): two jobs that each take every core slow each other far more than they gain.
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
_EVAL_PROGRESS = re.compile(rb"Stepping through eval batches:\s+\d+%\|[^|]*\|\s*(\d+)/(\d+)")


def start_logged(cmd: list[str], log_path: Path, *, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start a command with its output going to `log_path` (`wait_logged` waits for it)."""
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    log = open(log_path, "wb")  # noqa: SIM115 (closed by wait_logged)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_child_env(env))
    proc.log_file, proc.log_path, proc.started = log, log_path, time.perf_counter()
    return proc


def _episodes_done(log_path: Path) -> int:
    """The episodes lerobot-eval's own progress bar says are done (its last "Stepping through eval batches")."""
    hits = _EVAL_PROGRESS.findall(log_path.read_bytes())
    return int(hits[-1][0]) if hits else 0


def wait_logged(procs: dict[str, subprocess.Popen], *, total: int, quiet: bool) -> dict[str, float]:
    """Wait for lerobot-eval processes started by `start_logged`, with one progress bar over all their episodes
    (read from their logs); raise with a log's tail if one fails. Returns each process's wall seconds."""
    from tqdm.auto import tqdm

    walls: dict[str, float] = {}
    with tqdm(total=total * len(procs), desc="eval " + " + ".join(procs), unit="ep", disable=quiet) as bar:
        while len(walls) < len(procs):
            for mode, proc in procs.items():
                if mode not in walls and proc.poll() is not None:
                    walls[mode] = time.perf_counter() - proc.started
                    proc.log_file.close()
                    if proc.returncode != 0:
                        for other in procs.values():
                            other.kill()
                        text = proc.log_path.read_bytes().decode(errors="replace")
                        raise RuntimeError(f"lerobot-eval ({mode}) failed (exit {proc.returncode}); see "
                                           f"{proc.log_path}:\n{text[-3000:]}")
            bar.n = sum(total if m in walls else _episodes_done(p.log_path) for m, p in procs.items())
            bar.refresh()
            time.sleep(0.5)
    return walls


def train_command(plan: DemoPlan, dataset_root: Path, repo_id: str, out: Path, *, episodes: list[int] | None = None,
                  save_freq: int | None = None) -> list[str]:
    """The demo's `lerobot-train` command (episodes: default `plan.train_episodes`; save_freq: default the end)."""
    return [
        lerobot_bin("lerobot-train"),
        "--policy.type=advla",
        "--policy.vlm_model_name=tiny",
        "--policy.device=cpu",
        f"--policy.chunk_size={plan.chunk_size}",
        f"--policy.n_action_steps={plan.n_action_steps}",
        f"--policy.num_drafts={plan.num_drafts}",
        f"--policy.tiny_image_size={plan.image_size}",
        f"--policy.optimizer_lr={plan.lr}",
        "--policy.scheduler_warmup_steps=100",
        f"--policy.scheduler_decay_steps={plan.steps}",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--dataset.episodes={json.dumps(plan.train_episodes if episodes is None else episodes)}",
        f"--steps={plan.steps}",
        f"--batch_size={plan.batch_size}",
        f"--num_workers={plan.num_workers}",
        f"--save_freq={save_freq or plan.steps}",
        f"--log_freq={log_freq(plan)}",
        f"--seed={plan.seed}",
        "--trackio.enable=false",
        f"--output_dir={out}",
    ]


def eval_command(plan: DemoPlan, checkpoint: Path, mode: str, out: Path) -> list[str]:
    return [
        lerobot_bin("lerobot-eval"),
        f"--policy.path={checkpoint}",
        f"--policy.inference_mode={mode}",
        "--policy.device=cpu",
        "--env.type=metaworld",
        f"--env.task={plan.task}",
        f"--eval.max_episode_steps={plan.eval_episode_length}",  # episodes end at success or after this many steps
        f"--eval.n_episodes={plan.eval_episodes}",
        "--eval.batch_size=1",
        f"--seed={plan.seed}",
        f"--output_dir={out}",
    ]


def parse_losses(log: str, log_freq: int) -> list[dict[str, float]]:
    """The loss lines of a lerobot-train log. LeRobot prints steps rounded (`1K`, `2K`), so a row's step is its
    position times `log_freq` (lerobot-train logs every `log_freq` steps, starting at step `log_freq`)."""
    rows = []
    for line in log.splitlines():
        m = re.search(r"step:(\S+) .*? loss:([0-9.]+)", line)
        if not m:
            continue
        row = {"step": (len(rows) + 1) * log_freq, "loss": float(m.group(2))}
        for key in ("loss_ar", "loss_fm", "ar_token_acc"):
            k = re.search(rf"{key}:([0-9.]+)", line)
            if k:
                row[key] = float(k.group(1))
        rows.append(row)
    return rows


def log_freq(plan: DemoPlan) -> int:
    return max(1, plan.steps // 20)


def read_eval(out: Path) -> dict:
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    per_episode = info["per_task"][0]["metrics"] if info.get("per_task") else {}
    return {
        "pc_success": float(overall["pc_success"]),
        "n_episodes": int(overall["n_episodes"]),
        "eval_s": float(overall.get("eval_s", 0.0)),
        "successes": per_episode.get("successes"),
    }


def parse_args(argv: list[str] | None) -> tuple[DemoPlan, Path, bool, Path | None]:
    p = argparse.ArgumentParser(prog="advla-demo", description=f"{__doc__}\n{RUN_TIME_HELP}", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="smoke run, 5-13 min on 2 cores: the pipeline end to end, too short to solve the task")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/advla_demo"))
    p.add_argument("--task", help="MetaWorld v3 task (default button-press-topdown-v3)")
    p.add_argument("--episodes", type=int)
    p.add_argument("--steps", type=int)
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--eval-episode-length", type=int,
                   help="steps per evaluation episode, 1..500 (500 = LeRobot's MetaWorld as it is)")
    p.add_argument("--quiet", action="store_true", help="do not stream lerobot's output")
    p.add_argument("--dataset", type=Path, help="reuse a recording made by an earlier advla-demo (skips step 1)")
    a = p.parse_args(argv)
    plan = QUICK if a.quick else DemoPlan()
    changes = {k: v for k, v in {"task": a.task, "episodes": a.episodes, "steps": a.steps,
                                 "eval_episodes": a.eval_episodes,
                                 "eval_episode_length": a.eval_episode_length}.items() if v is not None}
    plan = replace(plan, **changes)
    if plan.episodes <= plan.held_out:
        p.error(f"--episodes must exceed the {plan.held_out} held-out episode(s); got {plan.episodes}")
    return plan, a.output_dir, a.quiet, a.dataset


def _reused_recording(root: Path, plan: DemoPlan) -> dict:
    from .metaworld_data import SUMMARY_FILE

    path = root / SUMMARY_FILE
    if not path.is_file():
        raise SystemExit(f"--dataset {root}: no {SUMMARY_FILE}; pass a folder recorded by advla-demo.")
    rec = json.loads(path.read_text())
    if rec["task"] != plan.task or rec["episodes"] != plan.episodes or rec["image_size"] != plan.image_size:
        raise SystemExit(
            f"--dataset {root} holds {rec['episodes']} episodes of {rec['task']} at {rec['image_size']} px; this "
            f"plan wants {plan.episodes} of {plan.task} at {plan.image_size} px (pass --episodes/--task to match)."
        )
    return rec


def paired_success(evals: dict) -> dict | None:
    """adv and diffusion on the same eval seeds, episode by episode: counts of both / only adv / only diffusion /
    neither succeeding (None when lerobot-eval gave no per-episode successes)."""
    a, d = evals.get("adv", {}).get("successes"), evals.get("diffusion", {}).get("successes")
    if not a or not d or len(a) != len(d):
        return None
    pairs = list(zip(map(bool, a), map(bool, d), strict=True))
    return {"both": sum(x and y for x, y in pairs), "only_adv": sum(x and not y for x, y in pairs),
            "only_diffusion": sum(y and not x for x, y in pairs), "neither": sum(not (x or y) for x, y in pairs)}


def paired_line(result: dict) -> str:
    """adv vs diffusion in one line: the held-out chunk error difference with its CI over episodes, beside the
    paired success counts (which cannot separate the modes when both succeed everywhere)."""
    s = result.get("verifier", {}).get("summary", {})  # absent in results of the old format
    parts = []
    if "adv_minus_diffusion" in s:
        d = s["adv_minus_diffusion"]
        lo, hi = d["ci95"]
        verdict = ("adv better" if hi < 0 else "diffusion better" if lo > 0 else "no difference resolved")
        if d["episodes"] < 3:  # resampling one or two episodes gives no interval worth the name
            verdict = f"only {d['episodes']} held-out episode(s): no interval"
        parts.append(f"adv - diffusion held-out chunk MSE {d['mean']:+.4f}, 95% CI over {d['episodes']} episodes "
                     f"[{lo:+.4f}, {hi:+.4f}] ({verdict})")
    p = result.get("paired_success")
    if p:
        parts.append(f"eval episodes, same seeds: both succeed {p['both']}, only adv {p['only_adv']}, only diffusion "
                     f"{p['only_diffusion']}, neither {p['neither']}")
    return "; ".join(parts)


def what_this_run_shows(result: dict, quick: bool) -> list[str]:
    """The report's opening lines: what the numbers below do and do not show (a quick run's 0% is expected)."""
    from .heldout import describe

    plan, ev = result["plan"], result["eval"]
    rates = ", ".join(f"{m} {e['pc_success']:.0f}%" for m, e in ev.items())
    n, cap = plan["eval_episodes"], plan["eval_episode_length"]
    lines = ["## What this run shows", ""]
    if quick:
        lines += [
            f"This is `advla-demo --quick`: {plan['steps']} training steps, {n} evaluation episode(s) of at most "
            f"{cap} steps per mode. It shows that the whole pipeline runs end to end through LeRobot's tools "
            "(recording, `lerobot-train`, `lerobot-eval` in both inference modes on the same weights, the "
            "verifier analysis). It cannot show task success: the policy is far too short-trained to solve the "
            f"task, so its success rates (here {rates}) are expected to be 0% and say nothing about adv vs "
            f"diffusion. The default run (`advla-demo`, {DemoPlan().steps} steps, 11 min on an idle 2-core CPU) is "
            "the one that measures success (4/5 in both modes in docs/demo_report/report.md) and separates the "
            "two modes on held-out data.",
            "",
            f"What {plan['steps']} steps do learn: {describe(result['heldout'])}.",
        ]
    else:
        held = describe(result["heldout"])
        lines += [f"Success over {n} episode(s) per mode (<= {cap} steps): {rates}.", "", f"{held[0].upper()}{held[1:]}."]
        if paired := paired_line(result):
            lines += ["", f"adv against diffusion: {paired}."]
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    import torch

    from .heldout import heldout_chunk_error
    from .metaworld_data import record_metaworld_dataset
    from .report import write_report
    from .verifier_analysis import analyze_verifier

    plan, out, quiet, reuse = parse_args(argv)
    quick = plan.steps <= QUICK.steps  # --quick, or a plan cut as short
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"{out} exists and is not empty; pass a new --output-dir (nothing was overwritten).")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    commands: dict[str, str] = {}
    repo_id = f"local/metaworld_{plan.task}"
    dataset_root = (reuse or out / "dataset").resolve()

    t_start = t0 = time.perf_counter()
    if reuse:
        rec = _reused_recording(dataset_root, plan)
        print(f"[1/4] reusing the recording at {dataset_root} ({rec['episodes']} episodes)", flush=True)
    else:
        print(f"[1/4] recording {plan.episodes} scripted {plan.task} episodes -> {dataset_root}", flush=True)
        rec = record_metaworld_dataset(plan.task, dataset_root, n_episodes=plan.episodes,
                                       image_size=plan.image_size, repo_id=repo_id,
                                       workers=plan.record_workers).to_dict()
    timings["record_s"] = time.perf_counter() - t0
    commands["record"] = (f"advla-demo's recorder: lerobot_policy_advla.demo.metaworld_data.record_metaworld_dataset("
                          f"{plan.task!r}, {str(dataset_root)!r}, n_episodes={plan.episodes}, image_size={plan.image_size}, "
                          f"workers={plan.record_workers})")

    t0 = time.perf_counter()
    print(f"[2/4] training ADVLA (tiny backbone) for {plan.steps} steps with lerobot-train", flush=True)
    train_out = (out / "train").resolve()
    cmd = train_command(plan, dataset_root, repo_id, train_out)
    commands["train"] = shlex.join(cmd)
    train_log = run_logged(cmd, out / "train.log", quiet=quiet)
    timings["train_s"] = time.perf_counter() - t0
    checkpoint = train_out / "checkpoints" / "last" / "pretrained_model"

    evals, eval_outs, procs = {}, {}, {}
    print(f"[3/4] lerobot-eval on {plan.task}, {plan.eval_episodes} episode(s) of at most {plan.eval_episode_length} "
          "steps, inference_mode=adv and =diffusion side by side (one thread each)", flush=True)
    for mode in MODES:
        eval_outs[mode] = (out / f"eval_{mode}").resolve()
        cmd = eval_command(plan, checkpoint, mode, eval_outs[mode])
        commands[f"eval_{mode}"] = shlex.join(cmd)
        procs[mode] = start_logged(cmd, out / f"eval_{mode}.log", env=ONE_THREAD)
    t0 = time.perf_counter()
    print(f"[4/4] verifier analysis on held-out episodes {plan.analysis_episodes}, beside the evaluations", flush=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        stats = analyze_verifier(checkpoint, dataset_root, repo_id, plan.analysis_episodes,
                                 num_drafts=plan.num_drafts, max_frames=plan.analysis_frames)
        heldout = heldout_chunk_error(checkpoint, dataset_root, repo_id, plan.analysis_episodes,
                                      max_frames=plan.analysis_frames)
    finally:
        torch.set_num_threads(threads)
    timings["analysis_s"] = time.perf_counter() - t0
    walls = wait_logged(procs, total=plan.eval_episodes, quiet=quiet)
    for mode in MODES:  # adv first, whichever finished first
        timings[f"eval_{mode}_s"] = walls[mode]
        evals[mode] = read_eval(eval_outs[mode])

    result = {
        "plan": asdict(plan),
        "recording": rec,
        "losses": parse_losses(train_log, log_freq(plan)),
        "eval": evals,
        "paired_success": paired_success(evals),
        "verifier": stats.to_dict(),
        "heldout": heldout,
        "timings_s": timings,
        "side_by_side": ["eval_adv_s", "eval_diffusion_s", "analysis_s"],  # overlapping stages (one thread each)
        "total_s": time.perf_counter() - t_start,  # the wall clock (the side-by-side stages overlap)
        "commands": commands,
        "checkpoint": str(checkpoint),
    }
    result["summary_lines"] = what_this_run_shows(result, quick)
    paths = write_report(result, out)
    print(f"\nReport: {paths['markdown']}  (plot {paths['plot']}, data {paths['json']})")
    for mode, ev in evals.items():
        print(f"  {mode:9s} success {ev['pc_success']:.0f}% over {ev['n_episodes']} episode(s)")
    print(f"  {paired_line(result)}")
    print(f"  total {result['total_s'] / 60:.1f} min\n")
    print("\n".join(line for line in result["summary_lines"][2:] if line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
