"""`advla-policy-server` (LeRobot's own async gRPC server, plugin registered and allowed) driven over localhost by
LeRobot's own `robot_client` on the simulated arm; bounded and self-stopping (both processes are stopped as soon
as the arm has executed enough actions, or at a deadline).

Before the entry point, LeRobot's server refused the type: "Policy type advla not supported".
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time

import pytest
from helpers import cli

pytest.importorskip("grpc", reason="needs the async extra: pip install 'lerobot_policy_advla[async]'")

# LeRobot's stock client; the sim arm's module is imported first so that `--robot.type=advla_sim_arm` parses
# (the client's draccus parser has no --robot.discover_packages_path).
CLIENT = ("import lerobot_policy_advla.testing\n"
          "from lerobot.async_inference.robot_client import async_client\n"
          "async_client()\n")
WANTED_ACTIONS = 8  # two chunks of actions_per_chunk=4
DEADLINE_S = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=20)
    return proc.stdout.read() if proc.stdout else ""


def test_lerobot_robot_client_drives_the_sim_arm_through_advla_policy_server(tiny_checkpoint, tmp_path):
    port, log = _free_port(), tmp_path / "actions.jsonl"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_LEROBOT_HOME": str(tmp_path / "home")}
    server = subprocess.Popen([cli("advla-policy-server"), "--host=127.0.0.1", f"--port={port}", "--fps=10"],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = None
    try:
        time.sleep(1)
        client = subprocess.Popen([
            sys.executable, "-c", CLIENT, "--policy_type=advla",
            f"--pretrained_name_or_path={tiny_checkpoint['ckpt']}", "--policy_device=cpu", "--client_device=cpu",
            "--robot.type=advla_sim_arm", f"--robot.action_log={log}", "--actions_per_chunk=4", "--fps=10",
            f"--server_address=127.0.0.1:{port}", "--task=pick up the red cube",
        ], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        start = time.monotonic()
        while time.monotonic() - start < DEADLINE_S:
            if log.exists() and len(log.read_text().splitlines()) >= WANTED_ACTIONS:
                break
            if client.poll() is not None or server.poll() is not None:
                break
            time.sleep(0.5)
    finally:
        client_out = _stop(client) if client else ""
        server_out = _stop(server)
    executed = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    assert len(executed) >= WANTED_ACTIONS, (
        f"the arm executed {len(executed)} actions\n--- server ---\n{server_out[-4000:]}\n--- client ---\n"
        f"{client_out[-4000:]}")
    assert all(len(e["action"]) == 4 and all(math.isfinite(v) for v in e["action"]) for e in executed)
    assert "not supported" not in server_out and "advla" in server_out, server_out[-3000:]
    served_ms = [float(m) for m in re.findall(r"Action chunk #\d+ generated \| Total time: ([0-9.]+)ms", server_out)]
    assert served_ms, server_out[-3000:]  # LeRobot's server timed every chunk it served
    local_ms = in_process_chunk_ms(tiny_checkpoint["ckpt"])
    print(f"served chunks: {len(served_ms)}, server-side time per chunk (preprocess + ADVLA + postprocess): "
          f"median {statistics.median(served_ms):.1f} ms, max {max(served_ms):.1f} ms; the same in process "
          f"(as lerobot-rollout runs it): median {statistics.median(local_ms):.1f} ms")


def in_process_chunk_ms(ckpt, reps: int = 5) -> list[float]:
    """preprocessor -> predict_action_chunk -> postprocessor on the same checkpoint, in this process."""
    import torch
    from helpers import CAMERAS, STATE_DIM
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy = ADVLAPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(PreTrainedConfig.from_pretrained(ckpt), pretrained_path=str(ckpt))
    obs = {k: torch.rand(1, *shape) for k, shape in CAMERAS.items()}
    obs.update({"observation.state": torch.zeros(1, STATE_DIM), "task": ["pick up the red cube"]})
    times = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        post(policy.predict_action_chunk(pre(dict(obs))))
        times.append(1000 * (time.perf_counter() - t0))
    return times[1:]  # the first call warms up
