"""Held-out accuracy of ADVLA against LeRobot's SmolVLA, both trained in the same run on the same data.

    python benchmarks/heldout_accuracy.py                                        # 3 datasets x 2 policies x 2 seeds
    python benchmarks/heldout_accuracy.py --datasets two_targets --steps 500 --seeds 1000
    python benchmarks/heldout_accuracy.py --arm-overrides "lr3x=--policy.expert_lr_scale=3"   # one more ADVLA arm

What a LeRobot user deciding between `--policy.type=advla` and `--policy.type=smolvla` on their own data wants to
know: which one predicts the held-out episodes' action chunks better at the same training budget.

Protocol, per dataset (`heldout_data.py`: the MetaWorld multi-task set of the verification sweep, and two
synthetic sets generated here, deterministic and small):
- episodes split into train and held-out (the held-out ones are never trained on); every arm (dataset x policy x
  seed) is one `lerobot-train` run on the train episodes: the same steps, batch, seed list, lr schedule, chunk
  length, image size and backbone architecture for both policies. SmolVLA is built on a local random-init SmolVLM
  folder of ADVLA's tiny backbone sizes (`common.write_smolvlm_folder`, SmolLM2's tokenizer; all its text layers,
  its VLM unfrozen like ADVLA's); ADVLA on its built-in tiny backbone (`--advla-backbone tiny`, the default: the
  same architecture and sizes, a byte-level 260-token vocabulary) or on that very folder (`folder`: also the same
  49k vocabulary, a 49k-way LM head in ADVLA's AR loss and verify pass);
- held-out frames: `--max-frames` spread evenly over the held-out episodes (`verifier.load_frames`'s rule);
  ground truth = the recorded chunk (padded steps past an episode's end excluded);
- per frame, chunk MSE in raw action units (each policy's own postprocessor) of ADVLA's `diffusion` (one draft),
  `adv` (the checkpoint's selection rule, default `argmin`), `draft_mean` (the mean of the same M drafts), SmolVLA's
  sample (10 flow steps), SmolVLA's sample from another noise (the comparison's noise floor), a no-motion chunk
  (`DatasetSpec.no_motion`: zero deltas or hold the current position, whichever the action space means) and the
  best constant action (the train episodes' mean action);
- each minus SmolVLA, paired per frame (each policy's per-frame MSE averaged over its seeds first), with a 95%
  bootstrap interval that resamples whole held-out episodes (frames of one episode are correlated); per seed pair
  too (ADVLA seed k - SmolVLA seed k);
- input sensitivity, both policies, the same noise with and without the swap: each input (the state, the cameras,
  the instruction) replaced by another held-out frame's (a frame of another episode; for the instruction, a frame
  with another instruction; on `two_targets`, the other target's name), how far the predicted chunk moves
  (RMS over frames, raw units) as a fraction of how far the two frames' ground truths differ (on `two_targets`'
  instruction: the expert's chunk towards the other target from the same state); beside it the sampler's own
  spread (the same input, another noise) as the same fraction. 0 = the input is ignored, about 1 = it moves the
  chunk as much as the truth moves;
- on `two_targets`: the instruction-following rate, the fraction of held-out frames (still away from both targets)
  whose first predicted step points at the named target (closer in angle than to the other one), with the true
  and with the swapped instruction (the ground truth: 100% and 100%).

Resumable: each arm's `lerobot-train` output (checkpoint) and `arm.json` (its per-frame results) live in
`<out>/arms/<dataset>/<arm>/seed<k>-<key>`, `<key>` a hash of everything that defines the arm (its command minus
the output folder, the held-out frames, the evaluation settings); a rerun reuses a finished arm's JSON and
retrains nothing; an arm with a checkpoint but no JSON is only evaluated. `--arm-overrides NAME=FLAGS` adds an
ADVLA arm `advla[NAME]` trained with the extra `--policy.*` FLAGS (space separated) and reported like `advla`.

Writes <results>.json (everything, per-frame values included, the machine, commit, clean-tree flag, LeRobot
version), <results>.md (the tables) and <results>.png (the paired differences and the sensitivities).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import heldout_data  # noqa: E402
import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla for checkpoints' config.json)

logger = logging.getLogger("heldout_accuracy")
INPUTS = ("state", "cameras", "instruction")
ADVLA_MODES = ("diffusion", "adv", "draft_mean", "adv_grammar_mean")
# adv_grammar_mean: the same M drafts (same noise) picked by verify_score=grammar_mean, the cheap score, paired
# per frame with `adv` (the checkpoint's own score) to decide which score new checkpoints default to
SENS_MODES = {"advla": ("adv", "diffusion"), "smolvla": ("sample",)}
SMOLVLA = "smolvla"
EVAL_VERSION = 1  # bump when the evaluation changes: finished arms' JSON are then re-evaluated (not retrained)


# ---- statistics ------------------------------------------------------------------------------------------------


def cluster_ci(values: np.ndarray, clusters: np.ndarray, n_boot: int = 2000, seed: int = 0) -> list[float]:
    """95% percentile-bootstrap interval of the mean of `values`, resampling whole clusters (episodes)."""
    values, clusters = np.asarray(values, float), np.asarray(clusters)
    ids = np.unique(clusters)
    if len(ids) < 2:
        return [float("nan"), float("nan")]
    sums = np.array([values[clusters == c].sum() for c in ids])
    counts = np.array([(clusters == c).sum() for c in ids])
    pick = np.random.default_rng(seed).integers(0, len(ids), (n_boot, len(ids)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def paired(rows: np.ndarray, base: np.ndarray, episodes: np.ndarray) -> dict:
    d = np.asarray(rows, float) - np.asarray(base, float)
    return {"mse": float(np.mean(rows)), "minus_smolvla": float(d.mean()), "ci95_episodes": cluster_ci(d, episodes),
            "per_frame": d.tolist()}


def chunk_sq(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-frame mean squared difference of chunks a, b (N, H, A) over the valid steps (N, H) bool: (N,)."""
    v = valid[..., None].astype(float)
    return (((a - b) ** 2) * v).sum((1, 2)) / (v.sum((1, 2)) * a.shape[-1]).clip(min=1)


# ---- datasets and held-out frames ------------------------------------------------------------------------------


def prepare_dataset(spec: heldout_data.DatasetSpec, args) -> Path:
    """The dataset's folder under <out>/datasets (built once; `--metaworld-root` names a recorded one instead)."""
    if spec.name == "metaworld" and args.metaworld_root:
        return Path(args.metaworld_root).resolve()
    root = (args.out / "datasets" / f"{spec.name}-e{spec.episodes}-s{args.data_seed}").resolve()
    if not (root / "meta" / "info.json").is_file():
        shutil.rmtree(root, ignore_errors=True)  # a half-written one
        t0 = time.perf_counter()
        print(f"[{spec.name}] generating {spec.episodes} episodes into {root}", flush=True)
        spec.build(root, spec.episodes, args.data_seed)
        print(f"[{spec.name}] done in {time.perf_counter() - t0:.0f} s", flush=True)
    return root


def dataset_facts(spec: heldout_data.DatasetSpec, root: Path) -> dict:
    info = json.loads((root / "meta" / "info.json").read_text())
    total = int(info["total_episodes"])
    train, held = spec.split(total)
    feats = {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in info["features"].items()
             if k.startswith("observation.") or k == "action"}
    return {"root": str(root), "repo_id": spec.repo_id, "total_episodes": total, "total_frames": int(info["total_frames"]),
            "train_episodes": train, "heldout_episodes": held, "features": feats, "fps": info["fps"],
            "cameras": [k for k, v in feats.items() if v["dtype"] in ("image", "video")],
            "no_motion": spec.no_motion_label}


def train_mean_action(root: Path, train: list[int]) -> np.ndarray:
    """The train episodes' mean action (raw units): the best constant action under MSE."""
    import pandas as pd

    frames = pd.concat([pd.read_parquet(p, columns=["episode_index", "action"])
                        for p in sorted((root / "data").glob("*/*.parquet"))])
    frames = frames[frames["episode_index"].isin(train)]
    return np.stack(frames["action"].to_numpy()).astype(np.float64).mean(0)


def load_heldout(spec: heldout_data.DatasetSpec, facts: dict, chunk: int, max_frames: int) -> dict:
    """All held-out frames as one batch dict (tensors stacked, `task` a list), evenly spread over the held-out
    episodes, with their action chunk and padding mask, plus the partners of the sensitivity diagnostic:
    `partner` (a frame of another episode: its state / cameras are swapped in) and `task_partner` (a frame with
    another instruction, or -1 where every frame has the same one)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, held = Path(facts["root"]), facts["heldout_episodes"]
    fps = facts["fps"]
    ds = LeRobotDataset(spec.repo_id, root=root, episodes=held,
                        delta_timestamps={"action": [i / fps for i in range(chunk)]})
    idx = np.unique(np.linspace(0, len(ds) - 1, min(max_frames, len(ds))).round().astype(int)).tolist()
    items = [ds[i] for i in tqdm(idx, desc=f"[{spec.name}] held-out frames", leave=False)]
    frames = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
    frames["task"] = [it["task"] for it in items]
    n = len(items)
    ep = frames["episode_index"].numpy()
    frames["partner"] = torch.tensor(_partners(n, lambda i, j: ep[i] != ep[j]))
    tasks = frames["task"]
    frames["task_partner"] = torch.tensor(_partners(n, lambda i, j: tasks[i] != tasks[j]))
    return frames


def _partners(n: int, ok) -> list[int]:
    """For each frame i: the first frame j = i + n//2, i + n//2 + 1, ... (cyclic) with ok(i, j), else -1."""
    out = []
    for i in range(n):
        j = next(((i + n // 2 + k) % n for k in range(n) if ok(i, (i + n // 2 + k) % n)), -1)
        out.append(j)
    return out


def take(frames: dict, idx) -> dict:
    idx = list(map(int, idx))
    return {k: (v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx]) for k, v in frames.items()
            if k not in ("partner", "task_partner")}


def swapped(frames: dict, idx: list[int], what: str, cameras: list[str], spec, chunk: int) -> dict | None:
    """The raw batch of frames `idx` with one input replaced (see `load_heldout`); None where no partner exists."""
    batch = take(frames, idx)
    if what == "instruction":
        if spec.counterfactual is not None:
            batch["task"] = spec.counterfactual(batch, chunk)[0]
            return batch
        part = frames["task_partner"][idx]
        if (part < 0).any():
            return None
        batch["task"] = [frames["task"][int(j)] for j in part]
        return batch
    part = frames["partner"][idx]
    if (part < 0).any():
        return None
    keys = ["observation.state"] if what == "state" else cameras
    for k in keys:
        batch[k] = frames[k][part]
    return batch


def ground_truth_distances(frames: dict, spec, chunk: int) -> dict[str, np.ndarray | None]:
    """Per frame, how far the ground truth moves under each swap: (N,) mean squared difference (raw units)."""
    gt = frames["action"].numpy().astype(float)
    valid = ~frames["action_is_pad"].numpy()
    part = frames["partner"].numpy()
    out = {}
    both = part >= 0
    d = np.full(len(gt), np.nan)
    d[both] = chunk_sq(gt[part[both]], gt[both], valid[both] & valid[part[both]])
    out["state"] = out["cameras"] = d if both.all() else None
    if spec.counterfactual is not None:
        cf = spec.counterfactual(take(frames, range(len(gt))), chunk)[1].astype(float)
        out["instruction"] = chunk_sq(cf, gt, valid)
    else:
        tp = frames["task_partner"].numpy()
        if (tp >= 0).all():
            out["instruction"] = chunk_sq(gt[tp], gt, valid & valid[tp])
        else:
            out["instruction"] = None
    return out


# ---- the arms: commands, training, resumption -------------------------------------------------------------------


def parse_kv(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def parse_arm_overrides(items: list[str]) -> dict[str, list[str]]:
    """--arm-overrides NAME=FLAGS: {NAME: [flag, ...]}; every flag must be a --policy.* flag."""
    arms = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--arm-overrides expects NAME=FLAGS (e.g. lr3x=--policy.expert_lr_scale=3), got {item!r}")
        name, flags = item.split("=", 1)
        flags = shlex.split(flags)
        bad = [f for f in flags if not f.startswith("--policy.")]
        if not name or bad or not flags:
            raise SystemExit(f"--arm-overrides {item!r}: expected a name and --policy.* flags; received {bad or flags}. "
                             "Example: --arm-overrides 'lr3x=--policy.expert_lr_scale=3 --policy.num_steps=1'")
        arms[name] = flags
    return arms


def backbone_sizes(args, image_size: int):
    """ADVLAConfig with the tiny backbone's sizes of this run (the ADVLA defaults, then `--backbone` overrides)."""
    from lerobot_policy_advla import ADVLAConfig

    sizes = {k: int(v) for k, v in parse_kv(args.backbone).items()}
    bad = [k for k in sizes if not k.startswith("tiny_")]
    if bad:
        raise SystemExit(f"--backbone takes tiny_* sizes (e.g. tiny_hidden_size=64); received {bad}")
    return ADVLAConfig(**{**sizes, "tiny_image_size": image_size}), sizes


def smolvlm_folder(args, image_size: int) -> Path:
    """The shared local SmolVLM folder (config + SmolLM2 tokenizer + processor, no weights), one per size."""
    cfg, sizes = backbone_sizes(args, image_size)
    key = hashlib.sha1(json.dumps({**sizes, "image": image_size}, sort_keys=True).encode()).hexdigest()[:8]
    folder = (args.out / "backbones" / f"smolvlm_tiny_{image_size}px_{key}").resolve()
    if not (folder / "config.json").is_file() or not (folder / "tokenizer.json").is_file():
        common.write_smolvlm_folder(folder, "tiny", common.smolvlm_tokenizer(), cfg)
    return folder


def lerobot_train_bin() -> str:
    path = Path(sys.executable).parent / "lerobot-train"
    return str(path) if path.exists() else "lerobot-train"


def arm_command(policy: str, extra: list[str], spec, facts: dict, seed: int, image_size: int, chunk: int,
                args) -> list[str]:
    """The arm's lerobot-train command (without --output_dir). policy: "advla" or "smolvla"."""
    cfg, sizes = backbone_sizes(args, image_size)
    folder = smolvlm_folder(args, image_size)
    warmup = min(args.warmup, max(1, args.steps // 10))
    common_flags = [
        "--policy.device=cpu", "--policy.push_to_hub=false", f"--policy.chunk_size={chunk}",
        f"--policy.n_action_steps={chunk}", f"--policy.optimizer_lr={args.lr}",
        f"--policy.scheduler_warmup_steps={warmup}", f"--policy.scheduler_decay_steps={args.steps}",
        f"--dataset.repo_id={spec.repo_id}", f"--dataset.root={facts['root']}",
        f"--dataset.episodes={json.dumps(facts['train_episodes'])}", f"--steps={args.steps}",
        f"--batch_size={args.batch_size}", f"--num_workers={args.num_workers}", f"--save_freq={args.steps}",
        f"--log_freq={max(1, min(args.log_freq, args.steps))}", f"--seed={seed}", "--trackio.enable=false",
    ]
    if policy == SMOLVLA:
        flags = ["--policy.type=smolvla", f"--policy.vlm_model_name={folder}", "--policy.load_vlm_weights=false",
                 f"--policy.num_vlm_layers={cfg.tiny_num_layers}", "--policy.train_expert_only=false",
                 "--policy.freeze_vision_encoder=false", f"--policy.resize_imgs_with_padding=[{image_size},{image_size}]"]
    else:
        if args.advla_backbone == "folder":
            backbone = [f"--policy.vlm_model_name={folder}", "--policy.load_vlm_weights=false"]
        else:
            backbone = ["--policy.vlm_model_name=tiny", f"--policy.tiny_image_size={image_size}",
                        *(f"--policy.{k}={v}" for k, v in sizes.items())]
        flags = ["--policy.type=advla", *backbone, f"--policy.num_drafts={args.num_drafts}",
                 f"--policy.image_size={image_size}"]
    return [lerobot_train_bin(), *flags, *common_flags, *extra]


def arm_key(cmd: list[str], eval_settings: dict, out: Path) -> str:
    """What defines an arm (its command without the binary, paths under `out` relative, the evaluation): 10 hex."""
    cmd = [c.replace(str(Path(out).resolve()), "<out>") for c in cmd[1:]]
    text = json.dumps({"cmd": cmd, "eval": eval_settings}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:10]


_STEP = re.compile(r"step:(\d+(?:\.\d+)?)([KMB]?)\b")


def _step_of(line: str) -> int | None:
    m = _STEP.search(line)
    if not m or "smpl:" not in line:
        return None
    return int(float(m.group(1)) * {"": 1, "K": 1e3, "M": 1e6, "B": 1e9}[m.group(2)])


class StepClock:
    """Follows lerobot-train's log lines (`step:N smpl:... updt_s:... data_s:...`): a progress bar, and the wall
    time between the first and the last logged step (the per-step cost without the start-up)."""

    def __init__(self, total: int, desc: str):
        self.bar = tqdm(total=total, desc=desc, unit="step", leave=False)
        self.t0 = time.perf_counter()
        self.first: tuple[int, float] | None = None
        self.last: tuple[int, float] | None = None
        self.means: dict[str, list[float]] = {"updt_s": [], "data_s": [], "step_s": []}

    def line(self, text: str) -> None:
        step = _step_of(text)
        if step is None:
            return
        now = time.perf_counter()
        self.first = self.first or (step, now)
        self.last = (step, now)
        self.bar.update(step - self.bar.n)
        for name, acc in self.means.items():
            m = re.search(rf"\b{name}:([\d.]+)", text)
            if m:
                acc.append(float(m.group(1)))

    def summary(self) -> dict:
        self.bar.close()
        out = {"wall_s": time.perf_counter() - self.t0}
        if self.first and self.last and self.last[0] > self.first[0]:
            out["s_per_step"] = (self.last[1] - self.first[1]) / (self.last[0] - self.first[0])
            out["startup_s"] = self.first[1] - self.t0 - self.first[0] * out["s_per_step"]
        out |= {f"{k}_mean": float(np.mean(v)) for k, v in self.means.items() if v}  # LeRobot's own averages
        return out


class _LogTap(logging.Handler):
    def __init__(self, clock: StepClock, log):
        super().__init__()
        self.clock, self.log = clock, log

    def emit(self, record):
        text = record.getMessage()
        self.log.write(text + "\n")
        self.clock.line(text)


def run_lerobot_train(cmd: list[str], log_path: Path, steps: int, desc: str, in_process: bool) -> dict:
    """Run `cmd` (a lerobot-train command); its log to `log_path`; returns the StepClock summary.

    in_process: LeRobot's `lerobot_train.main()` in this process on the same arguments (the CLI's own entry point,
    without a fresh interpreter's start-up), else a subprocess with one torch thread (OMP_NUM_THREADS=1)."""
    clock = StepClock(steps, desc)
    with open(log_path, "w") as log:
        log.write(shlex.join(cmd) + "\n")
        if in_process:
            from lerobot.scripts import lerobot_train

            tap = _LogTap(clock, log)
            tap.setLevel(logging.INFO)
            root = logging.getLogger()
            handlers, level, argv = list(root.handlers), root.level, sys.argv
            init_logging = lerobot_train.init_logging

            def init_logging_to_tap(*a, **kw):  # LeRobot's logging set-up, its console output sent to the log file
                init_logging(*a, **kw)
                for h in list(root.handlers):
                    if type(h) is logging.StreamHandler:
                        root.removeHandler(h)
                root.addHandler(tap)

            sys.argv = ["lerobot-train", *cmd[1:]]
            lerobot_train.init_logging = init_logging_to_tap
            try:
                lerobot_train.main()
            finally:
                lerobot_train.init_logging = init_logging
                sys.argv = argv
                root.handlers[:] = handlers  # init_logging cleared them
                root.setLevel(level)
        else:
            env = {**os.environ, "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": str(max(1, torch.get_num_threads())),
                   "HF_HUB_OFFLINE": "1"}
            with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
                                  bufsize=1) as proc:
                for text in proc.stdout:
                    log.write(text)
                    clock.line(text)
                code = proc.wait()
            if code != 0:
                clock.summary()
                raise RuntimeError(f"lerobot-train failed (exit {code}); see {log_path}:\n"
                                   + "".join(Path(log_path).read_text().splitlines(True)[-40:]))
    return clock.summary()


def checkpoint_of(arm_dir: Path, steps: int) -> Path:
    return arm_dir / "train" / "checkpoints" / f"{steps:06d}" / "pretrained_model"


# ---- evaluation --------------------------------------------------------------------------------------------------


def load_checkpoint(path: Path):
    """(policy in eval mode on the CPU, its preprocessor, its postprocessor) from a pretrained_model folder."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(cfg.type).from_pretrained(path).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path),
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


class Predictor:
    """Raw-unit chunks (B, H, A) of a trained policy for a raw batch and its noise, per mode, from one call.

    ADVLA: one `ADVLAModel.sample_actions` in `adv` mode (the checkpoint's selection rule) on the M noises of each
    frame gives `adv` (its pick), `diffusion` (its first draft: what `inference_mode=diffusion` draws from the first
    noise, drafts being independent given their noise) and `draft_mean` (the mean of its M drafts: exactly
    `selection=draft_mean`); with adaptive M (fewer drafts than M) the two are drawn by their own calls instead.
    SmolVLA: `predict_action_chunk(noise=...)`, mode `sample`."""

    def __init__(self, checkpoint: Path):
        self.policy, self.pre, self.post = load_checkpoint(checkpoint)
        self.kind = self.policy.config.type
        cfg = self.policy.config
        self.chunk = cfg.chunk_size
        if self.kind == "advla":
            self.M = cfg.num_drafts
            self.selection = cfg.selection
            self.noise_shape = (self.M, cfg.chunk_size, cfg.action_feature.shape[0])
        else:
            self.noise_shape = (cfg.chunk_size, cfg.max_action_dim)

    @property
    def modes(self) -> tuple[str, ...]:
        return ADVLA_MODES if self.kind == "advla" else ("sample",)

    def _raw(self, chunk: torch.Tensor) -> np.ndarray:
        return self.post(chunk).float().cpu().numpy()

    def _grammar_pick(self, inputs, noise: torch.Tensor, state, out) -> np.ndarray:
        """The chunk `verify_score=grammar_mean` picks from the same drafts (the same noise gives the same drafts;
        only the score differs); the checkpoint's own pick when it already scores so."""
        cfg = self.policy.config
        if cfg.verify_score == "grammar_mean":
            return self._raw(out.actions)
        score = cfg.verify_score
        try:
            cfg.verify_score = "grammar_mean"
            return self._raw(self.policy.model.sample_actions(*inputs, mode="adv", noise=noise, state=state).actions)
        finally:
            cfg.verify_score = score

    @torch.no_grad()
    def __call__(self, raw: dict, noise: torch.Tensor) -> dict[str, np.ndarray]:
        batch = self.pre(dict(raw))
        if self.kind != "advla":
            if hasattr(self.policy, "reset"):
                self.policy.reset()
            return {"sample": self._raw(self.policy.predict_action_chunk(batch, noise=noise))}
        model, inputs = self.policy.model, self.policy.prepare_inputs(batch)
        state = self.policy.prepare_state(batch)  # the expert's state token (state_context; None without)
        out = model.sample_actions(*inputs, mode="adv", noise=noise, state=state)
        res = {"adv": self._raw(out.actions), "adv_grammar_mean": self._grammar_pick(inputs, noise, state, out)}
        if out.drafts is not None and out.drafts.shape[1] == self.M:
            res["diffusion"] = self._raw(out.drafts[:, 0])
            res["draft_mean"] = self._raw(out.drafts.mean(1))
            return res
        res["diffusion"] = self._raw(model.sample_actions(*inputs, mode="diffusion", noise=noise[:, :1],
                                                          state=state).actions)
        cfg = self.policy.config
        try:
            cfg.selection = "draft_mean"
            res["draft_mean"] = self._raw(model.sample_actions(*inputs, mode="adv", noise=noise, state=state).actions)
        finally:
            cfg.selection = self.selection
        return res


def evaluate_arm(predict, frames: dict, spec, facts: dict, chunk: int, args, desc: str) -> dict:
    """Per-frame results of one trained arm on the held-out frames (lists, JSON-ready):

    mse[mode] (N,) (and mse["<mode> (another noise)"] for the modes below, under noise B);
    sensitivity[mode][input] (N,) mean squared move of the chunk under the swap (same noise),
    sensitivity[mode]["spread"] (N,) the move under another noise; follow[mode] {"true", "swapped"} (N,) bool
    (datasets with `first_motion_target`). Noise: one generator (`--noise-seed`) draws noise A and B for all
    frames, in frame order, so every arm of a policy type sees the same noises."""
    n = len(frames["task"])
    gen = torch.Generator().manual_seed(args.noise_seed)
    noise_a = torch.randn(n, *predict.noise_shape, generator=gen)
    noise_b = torch.randn(n, *predict.noise_shape, generator=gen)
    gt = frames["action"].numpy().astype(float)
    valid = ~frames["action_is_pad"].numpy()
    cams = facts["cameras"]
    sens_modes = SENS_MODES["advla" if predict.kind == "advla" else "smolvla"]
    preds = {m: np.zeros_like(gt) for m in predict.modes}
    preds_b = {m: np.zeros_like(gt) for m in sens_modes}  # the same input, noise B
    moved = {m: {k: np.full(n, np.nan) for k in (*INPUTS, "spread")} for m in sens_modes}
    swap_pred = {m: np.zeros_like(gt) for m in sens_modes}  # under the swapped instruction (follow rate)
    starts = range(0, n, args.eval_batch_size)
    for s in tqdm(starts, desc=desc, leave=False):
        idx = list(range(s, min(n, s + args.eval_batch_size)))
        raw = take(frames, idx)
        na, nb = noise_a[idx], noise_b[idx]
        first = predict(raw, na)
        second = predict(raw, nb)
        for m in predict.modes:
            preds[m][idx] = first[m]
        for m in sens_modes:
            preds_b[m][idx] = second[m]
            moved[m]["spread"][idx] = chunk_sq(second[m], first[m], valid[idx])
        for what in INPUTS:
            sw = swapped(frames, idx, what, cams, spec, chunk)
            if sw is None:
                continue
            moved_pred = predict(sw, na)  # the same noise: only the input differs
            for m in sens_modes:
                moved[m][what][idx] = chunk_sq(moved_pred[m], first[m], valid[idx])
                if what == "instruction":
                    swap_pred[m][idx] = moved_pred[m]
    mse = {m: chunk_sq(p, gt, valid).tolist() for m, p in preds.items()}
    mse |= {f"{m} (another noise)": chunk_sq(p, gt, valid).tolist() for m, p in preds_b.items()}
    out = {"mse": mse,
           "sensitivity": {m: {k: (None if np.isnan(v).all() else v.tolist()) for k, v in d.items()}
                           for m, d in moved.items()}}
    if spec.first_motion_target is not None and spec.counterfactual is not None:
        tasks = frames["task"]
        cf_tasks = spec.counterfactual(take(frames, range(n)), chunk)[0]
        out["follow"] = {m: {"true": spec.first_motion_target(frames, preds[m], tasks)["named"].tolist(),
                             "swapped": spec.first_motion_target(frames, swap_pred[m], cf_tasks)["named"].tolist()}
                         for m in sens_modes}
    return out


def run_arm(arm: dict, frames: dict, spec, facts: dict, chunk: int, args) -> dict:
    """Train (unless its checkpoint exists) and evaluate (unless its arm.json exists) one arm; returns arm.json."""
    arm_dir: Path = arm["dir"]
    result_path = arm_dir / "arm.json"
    if result_path.is_file():
        res = json.loads(result_path.read_text())
        res["reused"] = True
        return res
    arm_dir.mkdir(parents=True, exist_ok=True)
    ckpt = checkpoint_of(arm_dir, args.steps)
    train = None
    if not ckpt.is_dir():
        shutil.rmtree(arm_dir / "train", ignore_errors=True)  # an interrupted run: lerobot-train wants a new folder
        cmd = [*arm["command"], f"--output_dir={arm_dir / 'train'}"]
        (arm_dir / "train_command.txt").write_text(shlex.join(cmd) + "\n")
        load0 = common.load_average()
        train = run_lerobot_train(cmd, arm_dir / "train.log", args.steps, f"train {arm['id']}", args.in_process)
        train |= {"command": shlex.join(cmd), "load_avg_1min_start": load0, "load_avg_1min_end": common.load_average(),
                  "in_process": args.in_process}
        common.write_json(arm_dir / "train.json", train)
    elif (arm_dir / "train.json").is_file():
        train = json.loads((arm_dir / "train.json").read_text())
    t0 = time.perf_counter()
    torch.manual_seed(0)
    predict = Predictor(ckpt)
    res = evaluate_arm(predict, frames, spec, facts, chunk, args, f"eval {arm['id']}")
    res = {"arm": arm["id"], "dataset": spec.name, "policy": arm["policy"], "name": arm["name"], "seed": arm["seed"],
           "overrides": arm["overrides"], "key": arm["key"], "checkpoint": str(ckpt), "train": train,
           "eval_s": time.perf_counter() - t0, "frames": frames["index"].tolist(),
           "selection": getattr(predict, "selection", None),
           "verify_score": getattr(predict.policy.config, "verify_score", None), **res}
    common.write_json(result_path, res)
    res["reused"] = False
    return res


# ---- summary -----------------------------------------------------------------------------------------------------


def _seed_mean(arms: list[dict], mode: str) -> np.ndarray:
    return np.mean([np.asarray(a["mse"][mode], float) for a in arms], axis=0)


def _rms_fraction(moved: list[np.ndarray], gt: np.ndarray | None) -> float | None:
    if gt is None or not moved or any(m is None for m in moved):
        return None
    num = float(np.mean([np.mean(np.asarray(m, float)) for m in moved]))
    den = float(np.mean(gt))
    return float(np.sqrt(num / den)) if den > 0 else None


def summarize_dataset(name: str, spec, facts: dict, frames: dict, arms: dict[str, list[dict]], chunk: int,
                      mean_action: np.ndarray) -> dict:
    """Per dataset: rows (MSE and paired minus SmolVLA, over seeds and per seed), sensitivity, follow rates."""
    episodes = frames["episode_index"].numpy()
    gt = frames["action"].numpy().astype(float)
    valid = ~frames["action_is_pad"].numpy()
    base_arms = arms[SMOLVLA]
    for a in (x for group in arms.values() for x in group):  # every arm evaluated the same frames
        if a["frames"] != frames["index"].tolist():
            raise RuntimeError(f"arm {a['arm']} was evaluated on other frames; delete its arm.json to re-evaluate")
    base = _seed_mean(base_arms, "sample")
    rows, per_seed = {}, {}
    for group, group_arms in arms.items():
        modes = ("sample",) if group == SMOLVLA else ADVLA_MODES
        for m in modes:
            label = f"{group} {m}" if group != SMOLVLA else "smolvla sample"
            if group != SMOLVLA and m == "adv":
                label = f"{group} adv ({group_arms[0]['selection']})"
            rows[label] = paired(_seed_mean(group_arms, m), base, episodes)
            rows[label]["seeds"] = [a["seed"] for a in group_arms]
            rows[label]["mse_per_seed"] = [float(np.mean(a["mse"][m])) for a in group_arms]
            by_seed = {a["seed"]: a for a in base_arms}
            per_seed[label] = {str(a["seed"]): {k: v for k, v in paired(a["mse"][m], by_seed[a["seed"]]["mse"]["sample"],
                                                                          episodes).items() if k != "per_frame"}
                               for a in group_arms if a["seed"] in by_seed}
    other = _seed_mean(base_arms, "sample (another noise)")
    rows["smolvla sample (another noise)"] = paired(other, base, episodes)
    state = frames["observation.state"].numpy().astype(float)
    no_motion = spec.no_motion(state, chunk).astype(float)
    rows[f"no motion: {spec.no_motion_label}"] = paired(chunk_sq(no_motion, gt, valid), base, episodes)
    const = np.broadcast_to(mean_action, gt.shape)
    rows["best constant (train mean action)"] = paired(chunk_sq(const, gt, valid), base, episodes)
    gtd = ground_truth_distances(frames, spec, chunk)
    sens = {}
    for group, group_arms in arms.items():
        for m in SENS_MODES["smolvla" if group == SMOLVLA else "advla"]:
            label = f"{group} {m}" if group != SMOLVLA else "smolvla sample"
            entry = {}
            for what in INPUTS:
                entry[what] = _rms_fraction([a["sensitivity"][m][what] for a in group_arms], gtd[what])
            entry["spread"] = _rms_fraction([a["sensitivity"][m]["spread"] for a in group_arms], gtd["state"])
            sens[label] = entry
    score_choice = {}  # the cheap score against the checkpoint's own, on the same drafts, per ADVLA arm group
    for group, group_arms in arms.items():
        if group != SMOLVLA and all("adv_grammar_mean" in a["mse"] for a in group_arms):
            own = _seed_mean(group_arms, "adv")
            d = paired(_seed_mean(group_arms, "adv_grammar_mean"), own, episodes)
            picks_differ = float(np.mean([np.mean(np.asarray(a["mse"]["adv_grammar_mean"]) != np.asarray(a["mse"]["adv"]))
                                          for a in group_arms]))
            score_choice[group] = {"grammar_mean_minus_own": d["minus_smolvla"], "ci95_episodes": d["ci95_episodes"],
                                   "mse_own": float(own.mean()), "mse_grammar_mean": d["mse"],
                                   "frames_with_another_pick": picks_differ,
                                   "own_score": group_arms[0].get("verify_score", "mean")}
    out = {"facts": facts, "frames": int(len(gt)), "heldout_episodes_evaluated": sorted(set(episodes.tolist())),
           "chunk_size": chunk, "smolvla_mse": float(base.mean()), "rows": rows, "per_seed": per_seed,
           "sensitivity": sens, "score_choice": score_choice,
           "gt_move": {k: (None if v is None else float(np.sqrt(np.mean(v)))) for k, v in gtd.items()},
           "train_mean_action": mean_action.tolist(), "episode_of_frame": episodes.tolist()}
    if spec.first_motion_target is not None and spec.counterfactual is not None:
        cf_tasks, cf_gt = spec.counterfactual(take(frames, range(len(gt))), chunk)
        eligible = spec.first_motion_target(frames, gt, frames["task"])["eligible"]
        follow = {"ground truth": {"true": _rate(spec.first_motion_target(frames, gt, frames["task"])["named"], eligible),
                                   "swapped": _rate(spec.first_motion_target(frames, cf_gt, cf_tasks)["named"], eligible)}}
        for group, group_arms in arms.items():
            for m in SENS_MODES["smolvla" if group == SMOLVLA else "advla"]:
                label = f"{group} {m}" if group != SMOLVLA else "smolvla sample"
                follow[label] = {w: _rate(np.mean([np.asarray(a["follow"][m][w], float) for a in group_arms], 0),
                                          eligible) for w in ("true", "swapped")}
        out["follow"] = {"eligible_frames": int(eligible.sum()), "rates": follow}
    return out


def _rate(flags, eligible: np.ndarray) -> float | None:
    flags = np.asarray(flags, float)[eligible]
    return float(flags.mean()) if flags.size else None


# ---- outputs -----------------------------------------------------------------------------------------------------


def _ci(ci) -> str:
    return "" if ci is None or any(not np.isfinite(c) for c in ci) else f"[{ci[0]:+.4g}, {ci[1]:+.4g}]"


def _num(v, fmt=".3g") -> str:
    return "n/a" if v is None else format(v, fmt)


def render_markdown(result: dict) -> str:
    s = result["setup"]
    m = result["machine"]
    lines = [
        "# Held-out accuracy: ADVLA against SmolVLA trained in the same run", "",
        f"Command: `{result['command']}`", "",
        f"Machine: {common.machine_line(m)}; clean tree: {'yes' if result['clean_tree'] else 'no'}.", "",
        f"Both policies: `lerobot-train`, {s['steps']} steps, batch {s['batch_size']}, seeds {s['seeds']}, lr "
        f"{s['lr']} (warm-up then cosine decay), {s['image_size_note']}; backbone: the tiny SmolVLM architecture "
        f"{s['backbone']} (SmolVLA: all its text layers, VLM unfrozen; ADVLA: `{s['advla_backbone']}`), ADVLA "
        f"M = {s['num_drafts']} drafts. MSE in raw action units on held-out episodes; `minus SmolVLA`: paired per "
        "frame (each policy's per-frame MSE averaged over its seeds), 95% bootstrap interval over held-out episodes.",
        "",
    ]
    if s["arm_overrides"]:
        lines += ["Extra ADVLA arms: " + ", ".join(f"`advla[{k}]`: `{' '.join(v)}`" for k, v in s["arm_overrides"].items()), ""]
    for name, d in result["datasets"].items():
        f = d["facts"]
        lines += [f"## {name}", "",
                  f"{f['total_episodes']} episodes ({len(f['train_episodes'])} train, {len(f['heldout_episodes'])} "
                  f"held out), {f['total_frames']} frames; {d['frames']} held-out frames evaluated, chunk "
                  f"{d['chunk_size']}; features: " + ", ".join(f"`{k}` {v['shape']}" for k, v in f["features"].items())
                  + ".", "",
                  common.markdown_table(
                      ["predictor", "MSE", "minus SmolVLA", "95% CI (episodes)", "MSE per seed"],
                      [[k, f"{r['mse']:.4g}", f"{r['minus_smolvla']:+.4g}", _ci(r["ci95_episodes"]),
                        " / ".join(f"{x:.4g}" for x in r.get("mse_per_seed", []))] for k, r in d["rows"].items()]),
                  ""]
        if d["per_seed"]:
            lines += ["Per seed pair (ADVLA seed k minus SmolVLA seed k):", "",
                      common.markdown_table(["predictor", *(f"seed {k}" for k in s["seeds"])],
                                            [[k, *(f"{v[str(sd)]['minus_smolvla']:+.4g} {_ci(v[str(sd)]['ci95_episodes'])}"
                                                   if str(sd) in v else "" for sd in s["seeds"])]
                                             for k, v in d["per_seed"].items() if not k.startswith("smolvla")]), ""]
        if d.get("score_choice"):
            lines += ["Verify score, paired per frame on the same drafts (the same noise): `grammar_mean` (the "
                      "softmax over the codec grammar's tokens, the cheap score) minus the checkpoint's own score's "
                      "pick, 95% interval over held-out episodes (< 0: the cheap score picks better chunks).", "",
                      common.markdown_table(
                          ["arm", "own score", "MSE own", "MSE grammar_mean", "grammar_mean - own", "95% CI (episodes)",
                           "frames picked differently"],
                          [[k, v["own_score"], f"{v['mse_own']:.4g}", f"{v['mse_grammar_mean']:.4g}",
                            f"{v['grammar_mean_minus_own']:+.4g}", _ci(v["ci95_episodes"]),
                            f"{v['frames_with_another_pick']:.0%}"] for k, v in d["score_choice"].items()]), ""]
        g = d["gt_move"]
        lines += ["Input sensitivity: the predicted chunk's RMS move when one input is swapped for another held-out "
                  "frame's (same noise), as a fraction of the ground truth's RMS move under the same swap "
                  f"(state / cameras: {_num(g['state'])}, instruction: {_num(g['instruction'])} raw units); spread: "
                  "the same input under another noise, as a fraction of the state swap's ground-truth move.", "",
                  common.markdown_table(["predictor", *INPUTS, "sampler spread"],
                                        [[k, *(_num(v[w]) for w in (*INPUTS, "spread"))]
                                         for k, v in d["sensitivity"].items()]), ""]
        if "follow" in d:
            fo = d["follow"]
            lines += [f"Instruction following ({fo['eligible_frames']} held-out frames away from both targets): the "
                      "fraction whose first predicted step points at the named target.", "",
                      common.markdown_table(["predictor", "true instruction", "swapped instruction"],
                                            [[k, _num(v["true"], ".0%"), _num(v["swapped"], ".0%")]
                                             for k, v in fo["rates"].items()]), ""]
    c = result["cost"]
    if c:
        lines += ["## Training cost per arm", "",
                  "s / step: wall time between the first and the last logged step; LeRobot's `updt_s` / `data_s`: its "
                  "own averages of the update and the data loading per step; eval s: this script's held-out pass.", "",
                  common.markdown_table(["arm", "s / step", "updt_s", "data_s", "start-up s", "train wall s", "eval s",
                                         "reused"],
                                        [[k, _num(v.get("s_per_step")), _num(v.get("updt_s_mean")),
                                          _num(v.get("data_s_mean")), _num(v.get("startup_s")), _num(v.get("wall_s")),
                                          _num(v.get("eval_s")), "yes" if v["reused"] else "no"]
                                         for k, v in c.items()]), ""]
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["datasets"])
    fig, axes = plt.subplots(len(names), 2, figsize=(13, 3.6 * len(names)), squeeze=False)
    for row, name in zip(axes, names, strict=True):
        d = result["datasets"][name]
        labels = list(d["rows"])
        vals = np.array([d["rows"][k]["minus_smolvla"] for k in labels])
        ci = np.array([d["rows"][k]["ci95_episodes"] for k in labels], float)
        err = np.abs(np.stack([vals - ci[:, 0], ci[:, 1] - vals]))
        err = np.where(np.isfinite(err), err, 0)
        ax = row[0]
        ax.barh(range(len(labels)), vals, xerr=err, color=["C0" if k.startswith("advla") else "C7" for k in labels])
        ax.axvline(0, color="k", lw=0.8)
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_title(f"{name}: held-out MSE minus SmolVLA (95% CI, episodes)", fontsize=9)
        ax = row[1]
        sens = d["sensitivity"]
        keys = (*INPUTS, "spread")
        width = 0.8 / max(1, len(sens))
        for i, (label, v) in enumerate(sens.items()):
            ax.bar(np.arange(len(keys)) + i * width, [np.nan if v[k] is None else v[k] for k in keys], width,
                   label=label)
        ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, [*INPUTS, "sampler spread"])
        ax.axhline(1, color="k", lw=0.6, ls="--")
        ax.set_title(f"{name}: chunk move under a swapped input / ground truth's move", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def clean_tree() -> bool | None:
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=common.REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
        return out.returncode == 0 and not out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


# ---- main --------------------------------------------------------------------------------------------------------


def plan_arms(spec, facts: dict, frames: dict, image_size: int, chunk: int, args) -> list[dict]:
    groups = {"advla": args.advla_flags, SMOLVLA: args.smolvla_flags}
    groups |= {f"advla[{k}]": [*args.advla_flags, *v] for k, v in args.arm_overrides.items()}
    eval_settings = {"frames": frames["index"].tolist(), "noise_seed": args.noise_seed, "version": EVAL_VERSION}
    arms = []
    for name, extra in groups.items():
        policy = SMOLVLA if name == SMOLVLA else "advla"
        for seed in args.seeds:
            cmd = arm_command(policy, list(extra), spec, facts, seed, image_size, chunk, args)
            key = arm_key(cmd, eval_settings, args.out)
            arms.append({"id": f"{spec.name}/{name}/seed{seed}", "name": name, "policy": policy, "seed": seed,
                         "overrides": list(extra), "command": cmd, "key": key,
                         "dir": (args.out / "arms" / spec.name / name / f"seed{seed}-{key}").resolve()})
    return arms


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    info = common.machine_info("cpu")
    clean_at_start = clean_tree()  # read before the arms run: files edited during a long run do not count
    all_specs = heldout_data.specs(episodes={k: int(v) for k, v in parse_kv(args.episodes).items()},
                                   held_out={k: int(v) for k, v in parse_kv(args.held_out).items()})
    unknown = [d for d in args.datasets if d not in all_specs]
    if unknown:
        raise SystemExit(f"--datasets: unknown {unknown}; expected some of {list(all_specs)}")
    datasets, cost, arm_records = {}, {}, {}
    planned = []
    for name in args.datasets:
        spec = all_specs[name]
        root = prepare_dataset(spec, args)
        facts = dataset_facts(spec, root)
        chunk = args.chunk_size or spec.chunk_size
        image_size = args.image_size or spec.image_size
        frames = load_heldout(spec, facts, chunk, args.max_frames)
        arms = plan_arms(spec, facts, frames, image_size, chunk, args)
        planned.append((name, spec, facts, chunk, frames, arms))
    total = sum(len(p[-1]) for p in planned)
    bar = tqdm(total=total, desc="arms", unit="arm")
    for name, spec, facts, chunk, frames, arms in planned:
        results: dict[str, list[dict]] = {}
        for arm in arms:
            bar.set_postfix_str(arm["id"])
            res = run_arm(arm, frames, spec, facts, chunk, args)
            results.setdefault(arm["name"], []).append(res)
            t = res.get("train") or {}
            cost[arm["id"]] = {**{k: t.get(k) for k in ("s_per_step", "startup_s", "wall_s", "step_s_mean",
                                                        "updt_s_mean", "data_s_mean")},
                               "eval_s": res.get("eval_s"), "reused": res["reused"]}
            arm_records[arm["id"]] = {"dir": str(arm["dir"]), "key": arm["key"], "reused": res["reused"],
                                      "command": shlex.join(arm["command"])}
            bar.update(1)
        mean_action = train_mean_action(Path(facts["root"]), facts["train_episodes"])
        datasets[name] = summarize_dataset(name, spec, facts, frames, results, chunk, mean_action)
    bar.close()
    sizes = {k: int(v) for k, v in parse_kv(args.backbone).items()}
    return {
        "benchmark": "heldout_accuracy",
        "command": " ".join(["python", "benchmarks/heldout_accuracy.py", *args.argv]),
        "machine": common.finish_machine_info(info),
        "commit": info["git_commit"], "clean_tree": clean_at_start,
        "setup": {"steps": args.steps, "batch_size": args.batch_size, "seeds": args.seeds, "lr": args.lr,
                  "datasets": args.datasets, "num_drafts": args.num_drafts, "advla_backbone": args.advla_backbone,
                  "backbone": sizes or "ADVLAConfig defaults", "max_frames": args.max_frames,
                  "noise_seed": args.noise_seed, "advla_flags": args.advla_flags, "smolvla_flags": args.smolvla_flags,
                  "arm_overrides": args.arm_overrides, "in_process": args.in_process,
                  "image_size_note": "cameras padded-resized to " + ", ".join(
                      f"{n} {args.image_size or all_specs[n].image_size} px" for n in args.datasets)},
        "datasets": datasets, "arms": arm_records, "cost": cost,
    }


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", type=lambda s: [x for x in s.split(",") if x],
                   default=["metaworld", "two_targets", "two_cameras"])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[1000, 1001])
    p.add_argument("--lr", type=float, default=3e-4, help="both policies' optimizer_lr")
    p.add_argument("--warmup", type=int, default=100, help="lr warm-up steps (at most a tenth of --steps)")
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--log-freq", type=int, default=50)
    p.add_argument("--num-drafts", type=int, default=8, help="ADVLA's M")
    p.add_argument("--chunk-size", type=int, default=0, help="0: each dataset's own (MetaWorld 20, synthetic 10)")
    p.add_argument("--image-size", type=int, default=0, help="0: each dataset's own (MetaWorld 128, synthetic 64)")
    p.add_argument("--advla-backbone", choices=["tiny", "folder"], default="tiny",
                   help="tiny: ADVLA's built-in backbone, SmolVLA's folder's architecture and sizes with a byte-level "
                        "vocabulary (260 tokens); folder: SmolVLA's folder itself (SmolLM2's 49k vocabulary: the same "
                        "embedding table, a 49k-way LM head in ADVLA's AR loss and verify pass, several times slower)")
    p.add_argument("--backbone", action="append", default=[], metavar="tiny_KEY=N",
                   help="a size of the shared tiny backbone, e.g. tiny_hidden_size=64 (repeat)")
    p.add_argument("--advla-flags", type=shlex.split, default=[], help="extra lerobot-train flags of every ADVLA arm")
    p.add_argument("--smolvla-flags", type=shlex.split, default=[], help="extra lerobot-train flags of the SmolVLA arm")
    p.add_argument("--arm-overrides", action="append", default=[], metavar="NAME=FLAGS",
                   help="one more ADVLA arm, advla[NAME], with these extra --policy.* flags (repeat for more)")
    p.add_argument("--episodes", action="append", default=[], metavar="DATASET=N",
                   help="episodes of a dataset (per task for metaworld; default 18, two_targets 48, two_cameras 48)")
    p.add_argument("--held-out", action="append", default=[], metavar="DATASET=N",
                   help="held-out episodes (per task for metaworld; default 2, 8, 8)")
    p.add_argument("--metaworld-root", type=Path, help="an already recorded multi-task MetaWorld dataset "
                   "(verification_sweep's <out>/dataset) instead of recording one")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=256)
    p.add_argument("--eval-batch-size", type=int, default=16)
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (evaluation; lerobot-train's OMP_NUM_THREADS)")
    p.add_argument("--in-process", action="store_true",
                   help="run lerobot-train's main() in this process (same code and arguments, no interpreter start-up)")
    p.add_argument("--out", type=Path, default=Path("outputs/heldout_accuracy"), help="datasets, arms, checkpoints")
    p.add_argument("--results", type=Path, default=common.RESULTS_DIR / "heldout_accuracy",
                   help="stem of the .json / .md / .png")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    args.argv = argv
    args.arm_overrides = parse_arm_overrides(args.arm_overrides)
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    common.write_outputs(args.results, result, render_markdown(result))
    plot(result, args.results.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
