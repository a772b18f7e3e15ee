"""Per-chunk latency of ADVLA served by `lerobot-policy-server` (Zenoh over loopback) against in process.

    python benchmarks/served_latency.py                       # a tiny random-init checkpoint, CPU, ~1-3 min
    python benchmarks/served_latency.py --checkpoint <pretrained_model> --reps 50

Both sides run LeRobot's own code on the same checkpoint and the same deployment config (the simulated arm's
schema: cameras 48x64 and 32x32, 4 joints, 10 Hz):
- `in_process`: `PolicyRunner.predict` of `load_deployment(cfg)` in this process: preprocessor, ADVLA's
  `predict_action_chunk`, postprocessor over the whole chunk. That is the per-chunk work of `lerobot-rollout`
  with a local policy (`predict_chunk`, which its RTC engine calls in a thread; the sync engine runs the same
  three stages every `n_action_steps` ticks through `select_action`).
- `served`: `RemoteClient.infer` (what `lerobot-rollout --inference.type=remote` waits for per chunk) against
  `lerobot-policy-server` in a subprocess started with the same config: encoding, Zenoh on tcp/127.0.0.1,
  the server's `PolicyRunner.predict`, the reply. `server_side` is the server's own preprocessing + policy +
  postprocessing time from its reply (the same three stages as `in_process`); `overhead` = served -
  server_side, per call (transport, serialization, the server's IO loop and worker queue; the reply's `queue`
  and `worker` times are recorded too, under `server_reported`).
Two modes, one client session each: `chunk` (a plain chunk, cut to n_action_steps) and `rtc_guided` (every
call carries the previous chunk's unexecuted steps as the continuation, delay 1: the drafts are guided).
Interleaved rounds (`common.interleaved_timings`): every round calls both variants once, in random order, so a
load spike on a shared machine hits both; medians are reported. The server is a second process on the same
cores: on a 2-core machine the two compete, which is part of what serving on one box costs.

Writes <out>.json and <out>.md (default benchmarks/results/served_latency_cpu_tiny).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from uuid import uuid4

import numpy as np
import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla)

logger = logging.getLogger("served_latency")

DEPLOYMENT = "advla_bench"
SEMANTICS = "advla_sim_arm/joint_positions"
CAMERAS = {"observation.images.front": (48, 64), "observation.images.wrist": (32, 32)}
JOINTS = [f"joint_{i}.pos" for i in range(4)]
TINY = dict(chunk_size=8, n_action_steps=4, num_drafts=4, tiny_hidden_size=64, tiny_num_layers=2, tiny_num_heads=2,
            tiny_vision_hidden_size=32, tiny_vision_layers=1, tiny_image_size=32, expert_hidden_size=64,
            expert_num_layers=2, expert_num_heads=2)
TASK = "follow the sine"
STAGES = ("preprocessing", "policy", "postprocessing")  # PolicyRunner.predict's server_durations


def write_tiny_checkpoint(folder: Path) -> Path:
    """A random-init tiny ADVLA checkpoint (the tests' sizes) with processors and unit quantile stats."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_advla import ADVLAConfig, make_advla_pre_post_processors
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = ADVLAConfig(
        device="cpu",
        input_features={**{k: PolicyFeature(FeatureType.VISUAL, (3, h, w)) for k, (h, w) in CAMERAS.items()},
                        "observation.state": PolicyFeature(FeatureType.STATE, (4,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))}, **TINY)
    stats = {k: {s: torch.full((4,), v) for s, v in dict(min=-1.0, max=1.0, mean=0.0, std=0.5, q01=-1.0, q99=1.0).items()}
             for k in ("observation.state", "action")}
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg)
    pre, post = make_advla_pre_post_processors(cfg, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder


def server_config(ckpt: Path, port: int, horizon: int) -> dict:
    cams = [{"name": k, "shape": [h, w, 3], "dtype": "uint8", "kind": "rgb", "semantics": "camera"}
            for k, (h, w) in CAMERAS.items()]
    return {
        "deployment": DEPLOYMENT, "semantics": SEMANTICS, "robot_type": "advla_sim_arm",
        "model": {"repo_or_path": str(ckpt), "device": "cpu"},
        "execution": {"supported_modes": ["chunk", "rtc_guided"], "action_fps": 10.0,
                      "rtc": {"execution_horizon": horizon}},
        "zenoh": {"listen_endpoints": [f"tcp/127.0.0.1:{port}"]},
        "features": [*cams, {"name": "observation.state", "shape": [4], "dtype": "float32", "names": JOINTS,
                             "semantics": "joint_positions"}],
        "action_feature": {"name": "action", "shape": [4], "dtype": "float32", "names": JOINTS,
                           "semantics": "joint_position_targets"},
    }


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(config_path: Path, log_path: Path) -> subprocess.Popen:
    """`lerobot-policy-server --config_path` in a subprocess (its output in `log_path`)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1",
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"), "TOKENIZERS_PARALLELISM": "false"}
    out = open(log_path, "w")  # noqa: SIM115 (the child owns it; closed when this process exits)
    proc = subprocess.Popen([str(Path(sys.executable).parent / "lerobot-policy-server"), f"--config_path={config_path}"],
                            env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    return proc


def wait_ready(proc: subprocess.Popen, log_path: Path, timeout_s: float) -> None:
    """Poll the server's log for its readiness line (logged once its Zenoh queryables are declared)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if "Policy server ready:" in log_path.read_text():
            return
        if proc.poll() is not None:
            raise SystemExit(f"lerobot-policy-server exited with {proc.returncode}:\n{log_path.read_text()[-4000:]}")
        time.sleep(0.2)
    stop_server(proc)
    raise SystemExit(f"lerobot-policy-server not ready after {timeout_s} s:\n{log_path.read_text()[-4000:]}")


def stop_server(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def observation(rng: np.random.Generator):
    from lerobot.inference import ObservationSnapshot

    feats = {k: rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for k, (h, w) in CAMERAS.items()}
    feats["observation.state"] = rng.uniform(-0.5, 0.5, 4).astype(np.float32)
    return ObservationSnapshot(feats, time.monotonic(), TASK, observation_id=uuid4().hex)


def time_mode(mode_name: str, runner, port: int, args, horizon: int) -> dict:
    """Interleaved in-process / served calls in one client session of `mode_name`."""
    from lerobot.inference import ChunkRequest, ExecutionMode, RemoteInferenceConfig
    from lerobot.policies.rtc.action_queue import QueueSnapshot
    from lerobot.remote_inference import RemoteClient

    mode = ExecutionMode(mode_name)
    client = RemoteClient.connect(RemoteInferenceConfig(
        endpoint=f"tcp/127.0.0.1:{port}", deployment=DEPLOYMENT, semantics=SEMANTICS, mode=mode_name,
        chunk_merge="append", action_timeout_s=60.0, handshake_timeout_s=30.0))
    caps = client.capabilities
    client.admit(features=caps.features, action_feature=caps.action_feature, semantics=SEMANTICS,
                 action_interval=caps.action_interval, mode=mode_name)
    rng = np.random.default_rng(0)
    state = {"local": None, "served": None}  # the previous chunk of each side (its continuation in rtc mode)
    server_side: list[float] = []  # the server's preprocessing + policy + postprocessing, per served call
    server_parts: dict[str, list[float]] = {}  # every duration the server reports (also its queue and worker time)

    def continuation(prev):
        if mode is ExecutionMode.CHUNK or prev is None:
            return None, None, 0
        executed = 2  # two actions of the previous chunk ran before this observation
        return prev.model_actions[executed:], prev.canonical_actions[executed:], 1

    def in_process():
        model, canonical, delay = continuation(state["local"])
        state["local"] = runner.predict(observation(rng), mode=mode, inference_delay=delay,
                                        model_continuation=model, canonical_continuation=canonical)

    def served():
        model, canonical, delay = continuation(state["served"])
        snapshot = QueueSnapshot(client.generation, 0, 0, model, canonical, ())
        request = ChunkRequest(observation(rng), snapshot, uuid4().hex, client.generation, mode, delay,
                               time.monotonic())
        chunk = client.infer(request)
        durations = chunk.server_durations
        server_side.append(sum(durations[k] for k in STAGES))
        for k, v in durations.items():
            server_parts.setdefault(k, []).append(v)
        state["served"] = chunk

    try:
        timings = common.interleaved_timings({"in_process": in_process, "served": served}, reps=args.reps,
                                             warmup=args.warmup, device=torch.device("cpu"), seed=args.seed)
    finally:
        client.close()
    server_side = server_side[args.warmup:]
    server_parts = {k: common.summarize(v[args.warmup:]) for k, v in server_parts.items()}
    overhead = [s - t for s, t in zip(timings["served"], server_side, strict=True)]
    return {
        "in_process": common.summarize(timings["in_process"]),
        "served": common.summarize(timings["served"]),
        "server_side": common.summarize(server_side),
        "overhead": common.summarize(overhead),
        "server_reported": server_parts,
        "served_over_in_process": common.median(timings["served"]) / common.median(timings["in_process"]),
        "raw_s": timings,
    }


def run(args) -> dict:
    from lerobot.configs import parser  # noqa: F401  (draccus decoders for the config types)
    from lerobot.remote_inference import ServerConfig, load_deployment

    import draccus

    torch.set_num_threads(1)
    info = common.machine_info("cpu")
    tmp = Path(tempfile.mkdtemp(prefix="served_latency_"))
    ckpt = Path(args.checkpoint) if args.checkpoint else write_tiny_checkpoint(tmp / "ckpt")
    port = free_port()
    cfg_dict = server_config(ckpt, port, args.horizon)
    config_path = tmp / "server.yaml"
    config_path.write_text(yaml.safe_dump(cfg_dict))
    started = time.monotonic()
    proc = start_server(config_path, tmp / "server.log")
    try:
        # the very deployment the server loads, in this process (its warm-up calls included), while it starts
        runner, identity = load_deployment(draccus.parse(config_class=ServerConfig, config_path=config_path, args=[]))
        wait_ready(proc, tmp / "server.log", args.server_timeout)
        server_start_s = time.monotonic() - started
        results = {mode: time_mode(mode, runner, port, args, args.horizon) for mode in ("chunk", "rtc_guided")}
    finally:
        stop_server(proc)
    return {
        "benchmark": "served_latency",
        "argv": args.argv,
        "machine": common.finish_machine_info(info),
        "setup": {"checkpoint": str(args.checkpoint) if args.checkpoint else "tiny random-init (write_tiny_checkpoint)",
                  "policy": {k: v for k, v in TINY.items() if k in ("chunk_size", "n_action_steps", "num_drafts")},
                  "reps": args.reps, "warmup": args.warmup, "rtc_execution_horizon": args.horizon,
                  "transport": "Zenoh, tcp/127.0.0.1 (peer, no scouting)", "artifact_identity": identity,
                  "server_start_to_ready_s": round(server_start_s, 1),
                  "server_env": {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}},
        "modes": results,
    }


def render_markdown(result: dict) -> str:
    rows = []
    for mode, r in result["modes"].items():
        rows.append([mode, r["in_process"]["median_ms"], r["served"]["median_ms"], r["server_side"]["median_ms"],
                     r["overhead"]["median_ms"], r["served"]["p90_ms"], round(r["served_over_in_process"], 2),
                     r["served"]["n"]])
    s = result["setup"]
    return "\n".join([
        "# ADVLA served by lerobot-policy-server vs in process (per chunk)",
        "",
        common.machine_line(result["machine"]),
        "",
        f"Checkpoint: {s['checkpoint']}; {s['policy']}; {s['reps']} interleaved rounds after {s['warmup']} warm-up "
        f"rounds per mode; transport {s['transport']}; server ready {s['server_start_to_ready_s']} s after start.",
        "",
        common.markdown_table(["mode", "in process median ms", "served median ms", "server side median ms",
                               "overhead median ms", "served p90 ms", "served / in process", "n"], rows),
        "",
        "in process: LeRobot's PolicyRunner.predict (preprocess, predict_action_chunk, postprocess) in the client's "
        "process; served: RemoteClient.infer round trip to lerobot-policy-server; server side: the server's own "
        "three stages; overhead: served - server side, per call.",
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="an ADVLA pretrained_model folder with the sim arm's features (default: tiny)")
    p.add_argument("--reps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--horizon", type=int, default=4, help="RTC execution horizon (<= chunk_size)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--server-timeout", type=float, default=300.0, help="seconds to wait for the server's readiness")
    p.add_argument("--out", type=Path, default=common.RESULTS_DIR / "served_latency_cpu_tiny")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    args.argv = argv
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    common.write_outputs(args.out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
