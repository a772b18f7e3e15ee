"""Shared builders for the test suite: tiny configs, batches and LeRobot datasets written offline."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_policy_advla import ADVLAConfig

CAMERAS = {"observation.images.front": (3, 48, 64), "observation.images.wrist": (3, 32, 32)}
STATE_DIM = 4
ACTION_DIM = 4
TASKS = ("pick up the red cube", "press the blue button")

# Small enough for fast CPU tests, same code paths as the defaults.
TINY_OVERRIDES = dict(
    chunk_size=8,
    n_action_steps=4,
    num_drafts=4,
    tiny_hidden_size=64,
    tiny_num_layers=2,
    tiny_num_heads=2,
    tiny_vision_hidden_size=32,
    tiny_vision_layers=1,
    tiny_image_size=32,
    expert_hidden_size=64,
    expert_num_layers=2,
    expert_num_heads=2,
)


def tiny_config(**overrides) -> ADVLAConfig:
    kwargs = {**TINY_OVERRIDES, **overrides}
    return ADVLAConfig(
        device="cpu",
        input_features={
            **{k: PolicyFeature(FeatureType.VISUAL, s) for k, s in CAMERAS.items()},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **kwargs,
    )


def raw_batch(batch_size: int, horizon: int, seed: int = 0) -> dict:
    """An un-normalized, unbatched-processor-ready training batch (what the dataloader yields)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, horizon)
    phase = torch.rand(batch_size, 1, ACTION_DIM, generator=g) * 3.0
    actions = 0.8 * torch.sin(2.0 * t[None, :, None] + phase)  # smooth chunks in [-1, 1]
    batch = {k: torch.rand(batch_size, *s, generator=g) for k, s in CAMERAS.items()}
    batch.update(
        {
            "observation.state": torch.rand(batch_size, STATE_DIM, generator=g) * 2 - 1,
            "action": actions,
            "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool),
            "task": [TASKS[i % len(TASKS)] for i in range(batch_size)],
        }
    )
    return batch


def write_dataset(root: Path, *, n_episodes: int = 4, episode_len: int = 24, fps: int = 10, seed: int = 0,
                  repo_id: str = "local/advla_tiny", constant_action_dim: int | None = None) -> Path:
    """A LeRobot v3 dataset on disk: two cameras of different sizes, state, action and task strings.

    The action is a smooth, learnable function of the state (a point moving towards a per-task goal), so a
    short training run has something to fit. `constant_action_dim`: that action dimension is +1 or -1 for a
    whole episode (alternating), like a gripper held open or closed: LeRobot's aggregated q01 == q99 there.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        **{k: {"dtype": "image", "shape": (s[1], s[2], s[0]), "names": ["height", "width", "channels"]}
           for k, s in CAMERAS.items()},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(seed)
    for ep in range(n_episodes):
        task = TASKS[ep % len(TASKS)]
        goal = np.full(STATE_DIM, 0.5 if ep % 2 == 0 else -0.5, dtype=np.float32)
        state = rng.uniform(-1, 1, STATE_DIM).astype(np.float32)
        for _ in range(episode_len):
            action = (state + 0.3 * (goal - state)).astype(np.float32)
            if constant_action_dim is not None:
                action[constant_action_dim] = 1.0 if ep % 2 == 0 else -1.0
            frame = {k: rng.integers(0, 255, (s[1], s[2], s[0]), dtype=np.uint8) for k, s in CAMERAS.items()}
            frame.update({"observation.state": state.copy(), "action": action, "task": task})
            ds.add_frame(frame)
            state = action
        ds.save_episode()
    ds.finalize()
    return root


# The tiny lerobot-train recipe of the session checkpoint (conftest.py `tiny_checkpoint`) and test_train_cli.py.
TINY_TRAIN_STEPS = 30
TINY_TRAIN_EPISODES = [0, 1, 2]  # of write_dataset's 4: episode 3 is held out (tests/test_benchmarks.py reads it)
TINY_TRAIN_POLICY = [
    "--policy.chunk_size=8",
    "--policy.n_action_steps=4",
    "--policy.num_drafts=4",
    "--policy.tiny_hidden_size=64",
    "--policy.tiny_num_layers=2",
    "--policy.tiny_image_size=32",
    "--policy.expert_hidden_size=64",
    "--policy.expert_num_layers=2",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=5",
]


def tiny_train_args(dataset_root, output_dir, steps: int, extra=()) -> list[str]:
    import json

    return [
        cli("lerobot-train"),
        "--policy.type=advla",
        "--policy.vlm_model_name=tiny",
        "--policy.device=cpu",
        "--dataset.repo_id=local/advla_tiny",
        f"--dataset.root={dataset_root}",
        f"--dataset.episodes={json.dumps(TINY_TRAIN_EPISODES)}",
        f"--steps={steps}",
        "--batch_size=4",
        "--num_workers=0",
        f"--save_freq={steps}",
        "--log_freq=5",
        f"--output_dir={output_dir}",
        "--trackio.enable=false",
        "--seed=1000",
        *TINY_TRAIN_POLICY,
        *extra,
    ]


def cli(name: str) -> str:
    """Path of a console script installed next to this interpreter (lerobot-train, lerobot-eval, ...)."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        raise FileNotFoundError(f"{name} not found next to {sys.executable}; is lerobot installed in this env?")
    return str(path)


def run_cli(args: list[str], *, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "TOKENIZERS_PARALLELISM": "false"}
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(args[:2])} failed with exit code {proc.returncode}\n--- stdout ---\n{proc.stdout[-4000:]}"
            f"\n--- stderr ---\n{proc.stderr[-6000:]}"
        )
    return proc


def randomize_expert(expert, std=0.2, seed=0):
    """Give the adaLN-Zero gates, final_ada and out_proj (zero at init) random weights: a non-trivial velocity."""
    import torch

    g = torch.Generator().manual_seed(seed)
    zero_init = [blk.ada for blk in expert.blocks] + [expert.final_ada, expert.out_proj]
    with torch.no_grad():
        for layer in zero_init:
            for p in (layer.weight, layer.bias):
                p.copy_(torch.randn(p.shape, generator=g) * std)


def peak_cpu_alloc_mib(fn):
    """(fn(), the peak of CPU tensor memory fn() held above what was allocated when it started, in MiB).

    Exact for torch's CPU allocator: torch.profiler (`profile_memory=True`) records every allocation and free with
    its size and time; their running sum in time order peaks at the answer. Memory outside that allocator (BLAS
    scratch, Python objects) is not counted. tracemalloc sees none of torch's CPU tensors.
    """
    from torch._C._profiler import _EventType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        out = fn()
    sizes, stack = [], list(prof.profiler.kineto_results.experimental_event_tree())
    while stack:
        event = stack.pop()
        stack.extend(event.children)
        if event.tag == _EventType.Allocation and event.extra_fields.device.type == "cpu":
            sizes.append((event.start_time_ns, event.extra_fields.alloc_size))
    live = peak = 0
    for _, size in sorted(sizes, key=lambda e: e[0]):  # time order
        live += size
        peak = max(peak, live)
    return out, peak / 2**20
