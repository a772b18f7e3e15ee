"""ADVLA served by LeRobot's own remote inference: `lerobot-policy-server` + `lerobot-rollout --inference.type=remote`.

1. The serving contract per mode (a table): `ADVLAPolicy.chunk_inference_spec()`, and LeRobot's own admission
   of it (`PolicyRunner`, which lerobot-policy-server builds; `validate_local_chunk_policy` and
   `supports_rtc_inference`, lerobot-rollout's RTC gates). A refused RTC mode raises ADVLA's error naming the
   field; a refused plain-chunk mode is logged with its reason before LeRobot refuses it.
2. `PolicyRunner.predict` (the server's call per request, the same `predict_chunk` lerobot-rollout's RTC engine
   runs) on a tiny policy per mode: whole-chunk postprocessing, the RTC continuation, and selection='coherent'
   choosing from `prev_chunk_left_over`.
3. End to end, nothing mocked, loopback only: `lerobot-policy-server` on tcp/127.0.0.1:<free port> serves the
   session checkpoint; the test waits until the server logs `Policy server ready` (logged after its Zenoh
   queryables are declared, i.e. when a client can be admitted; never a fixed sleep), then `lerobot-rollout
   --inference.type=remote` drives the simulated arm for 3 s and exits by itself; the server is stopped with
   SIGTERM (killed if it has not exited 30 s later). Every wait has a deadline.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import ACTION_DIM, CAMERAS, STATE_DIM, cli, run_cli, tiny_config
from lerobot.inference import (
    ExecutionMode,
    FeatureSpec,
    ObservationSnapshot,
    PolicyRunner,
    supports_rtc_inference,
    validate_local_chunk_policy,
)
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.modeling_advla import ADVLAPolicy
from lerobot_policy_advla.testing.sim_robot import joint_names

CHUNK, RTC = ExecutionMode.CHUNK, ExecutionMode.RTC_GUIDED
TASK = "pick up the red cube"
HORIZON = 4  # RTC execution horizon (chunk_size is 8)
MASKED = dict(mdm_num_bins=32, mdm_steps=2)

# (case, config overrides, declared modes, the field a refusal names)
SPEC_CASES = [
    ("adv", {}, (CHUNK, RTC), None),
    ("adv_adaptive", dict(adaptive_drafts=2), (CHUNK, RTC), None),
    ("adv_verified_mean", dict(selection="verified_mean"), (CHUNK, RTC), None),
    ("diffusion", dict(inference_mode="diffusion"), (CHUNK, RTC), None),
    ("ar", dict(inference_mode="ar"), (CHUNK,), "inference_mode"),
    ("coherent", dict(selection="coherent"), (RTC,), "selection"),
    ("coherent_adaptive", dict(selection="coherent", adaptive_drafts=1, coherence_threshold=0.1), (RTC,),
     "selection"),
    ("diffusion_coherent", dict(inference_mode="diffusion", selection="coherent"), (CHUNK, RTC), None),
    ("verify_rounds", dict(verify_rounds=1), (CHUNK,), "verify_rounds"),
    ("chunk_relative", dict(action_frame="chunk_relative"), (CHUNK,), "action_frame"),
    ("masked", dict(drafter="masked", **MASKED), (CHUNK, RTC), None),
    ("both_fused", dict(drafter="both", selection="fused", **MASKED), (CHUNK, RTC), None),
]


def features(cfg) -> tuple[tuple[FeatureSpec, ...], FeatureSpec]:
    """The canonical serving schema of a config's features (what the server is told on its command line)."""
    obs = []
    for name, ft in cfg.input_features.items():
        if name.startswith("observation.image"):
            c, h, w = ft.shape
            obs.append(FeatureSpec(name, (h, w, c), "uint8", kind="rgb", semantics="camera"))
        else:
            obs.append(FeatureSpec(name, tuple(ft.shape), "float32", semantics="state"))
    return tuple(obs), FeatureSpec("action", tuple(cfg.action_feature.shape), "float32", semantics="action")


def observation(cfg, seed: int = 0) -> ObservationSnapshot:
    rng = np.random.default_rng(seed)
    obs_specs, _ = features(cfg)
    values = {f.name: (rng.integers(0, 255, f.shape, dtype=np.uint8) if f.kind == "rgb"
                       else rng.uniform(-0.5, 0.5, f.shape).astype(np.float32)) for f in obs_specs}
    return ObservationSnapshot(values, time.monotonic(), TASK)


def runner(policy: ADVLAPolicy, modes: tuple[ExecutionMode, ...]) -> PolicyRunner:
    """LeRobot's PolicyRunner around `policy`, as `lerobot-policy-server` builds it (remote_inference/deployment.py)."""
    pre, post = make_advla_pre_post_processors(policy.config, dataset_stats=None)
    obs_specs, action = features(policy.config)
    return PolicyRunner(policy, pre, post, action_interval=0.1, features=obs_specs, action_feature=action, modes=modes)


def build(overrides: dict, *, rtc: bool = False, **cfg_kwargs) -> ADVLAPolicy:
    torch.manual_seed(0)
    cfg = tiny_config(**overrides, **cfg_kwargs)
    if rtc:  # lerobot-policy-server sets the deployment's RTC config before the policy is built
        cfg.rtc_config = RTCConfig(execution_horizon=HORIZON)
    return ADVLAPolicy(cfg).eval()


# ---- 1. the contract, per mode ------------------------------------------------------------------------------


@pytest.mark.parametrize(("case", "overrides", "modes", "refused_field"), SPEC_CASES, ids=[c[0] for c in SPEC_CASES])
def test_chunk_inference_spec_declares_each_mode_truthfully(case, overrides, modes, refused_field, caplog):
    policy = build(overrides)
    with caplog.at_level(logging.INFO, logger="lerobot_policy_advla.modeling_advla"):
        spec = policy.chunk_inference_spec()
    assert spec.modes == modes
    assert (spec.prediction_steps, spec.execution_steps) == (8, 4)  # chunk_size, n_action_steps
    assert spec.current_observation_only and spec.training_max_delay == 0
    assert spec.retains_session_state is False  # coherent reads the plan from the leftover, not from the policy
    # LeRobot's gates agree with the declaration
    assert supports_rtc_inference(policy) == (RTC in modes)
    assert validate_local_chunk_policy(policy) == spec
    for mode in (CHUNK, RTC):
        if mode in modes:
            assert runner(build(overrides, rtc=mode is RTC), (mode,)).capabilities.modes == (mode,)
            continue
        # refused: the reason (naming the field, with a fix) was logged, and LeRobot's server refuses the mode
        logged = [r.getMessage() for r in caplog.records if f"declares no {mode.value!r}" in r.getMessage()]
        assert logged and refused_field in logged[0] and "--" in logged[0], caplog.text
        if mode is RTC:  # a deployment with RTC on: ADVLA's own error while the server builds the policy
            with pytest.raises(ValueError, match=rf"cannot run RTC mode 'guided'.*{refused_field}"):
                build(overrides, rtc=True)
        else:
            with pytest.raises(ValueError, match="Unsupported execution mode"):
                runner(build(overrides), (mode,))
    with pytest.raises(ValueError, match=r"not trained with RTC prefix conditioning.*rtc\.mode=guided"):
        policy.config.rtc_config = RTCConfig(mode="trained")
        policy.init_rtc_processor()


# ---- 2. the server's per-request call, per mode ---------------------------------------------------------------

RUN_CASES = [
    ("adv", {}, CHUNK),
    ("adv", {}, RTC),
    ("diffusion", dict(inference_mode="diffusion"), RTC),
    ("ar", dict(inference_mode="ar", max_action_tokens=64), CHUNK),
    ("masked", dict(drafter="masked", **MASKED), RTC),
    ("both_fused", dict(drafter="both", selection="fused", **MASKED), RTC),
    ("coherent", dict(selection="coherent"), RTC),
]


@pytest.mark.parametrize(("case", "overrides", "mode"), RUN_CASES, ids=[f"{c[0]}-{c[2].value}" for c in RUN_CASES])
def test_policy_runner_serves_each_declared_mode(case, overrides, mode):
    """Two requests as a client sends them: the second, in RTC mode, with the first chunk's unexecuted steps."""
    policy = build(overrides, rtc=mode is RTC)
    run = runner(policy, (mode,))
    obs = observation(policy.config)
    first = run.predict(obs, mode=mode)
    steps = 4 if mode is CHUNK else 8  # a plain chunk is cut to n_action_steps; RTC keeps the whole chunk
    assert first.canonical_actions.shape == (steps, ACTION_DIM) and torch.isfinite(first.canonical_actions).all()
    if mode is CHUNK:
        assert first.model_actions is None
        run.predict(observation(policy.config, seed=1), mode=mode)
        assert "rtc_guided" not in policy.last_diagnostics or not policy.last_diagnostics["rtc_guided"]
        return
    executed = 2  # the client executed two actions before the next observation
    second = run.predict(observation(policy.config, seed=1), mode=mode, inference_delay=1,
                         model_continuation=first.model_actions[executed:],
                         canonical_continuation=first.canonical_actions[executed:])
    assert second.canonical_actions.shape == (8, ACTION_DIM) and torch.isfinite(second.canonical_actions).all()
    assert policy.last_diagnostics["rtc_guided"] is True
    if case == "coherent":  # chosen by coherence with the leftover, no verify pass
        assert policy.last_diagnostics["selected_by"] == "coherence"
        assert policy.last_diagnostics["coherence_tail"] == "prev_chunk_left_over"
        assert "perplexity" not in policy.last_diagnostics
        assert_served_coherent_follows_the_leftover(policy, run)


def assert_served_coherent_follows_the_leftover(policy: ADVLAPolicy, run: PolicyRunner) -> None:
    """Alignment through the server's call: a leftover equal to draft k's first 2 steps (shorter than the
    execution horizon, so LeRobot pads it with its last step) runs draft k. Both requests start from one seed,
    so they draw the same noises; the untrained expert's velocity is 0, so an unguided draft is its noise, and
    guidance leaves draft k's first 2 steps as they are (they already equal the leftover): its distance is 0."""
    seen = []
    sample_actions = policy.model.sample_actions

    def observed(*args, **kwargs):  # the call's ADVLAOutput (its drafts), as predict_action_chunk's returns it
        seen.append(sample_actions(*args, **kwargs))
        return seen[-1]

    policy.model.sample_actions = observed
    try:
        obs = observation(policy.config, seed=2)
        torch.manual_seed(11)
        first = run.predict(obs, mode=RTC)  # no leftover: an episode's first chunk, verified
        drafts, verified = seen[-1].drafts, int(seen[-1].chosen[0])
        k = (verified + 1) % drafts.shape[1]  # not the verifier's pick
        leftover = drafts[0, k, :2].detach().clone()  # (2, A), normalized model actions as the client sends them
        torch.manual_seed(11)
        run.predict(obs, mode=RTC, inference_delay=1, model_continuation=leftover,
                    canonical_continuation=first.canonical_actions[:2])
    finally:
        policy.model.sample_actions = sample_actions
    diag = policy.last_diagnostics
    assert diag["selected_by"] == "coherence" and diag["rtc_guided"] is True
    assert diag["chosen"] == [k], f"a leftover equal to draft {k}'s first steps ran draft {diag['chosen']}"
    torch.testing.assert_close(seen[-1].drafts[0, k, :2], leftover)
    assert diag["coherence_distance"] == [0.0]


def test_chunk_relative_policy_runner_postprocesses_whole_chunks():
    """action_frame='chunk_relative' in plain chunks: the (1, H, A) deltas become absolute targets against the
    state of the request that predicted them (the whole-chunk path of ADVLA's postprocessor; 7-D end-effector
    layout). The same deltas (one draft, same noise) from a state moved by +1 land +1 further in x, y, z."""
    from lerobot.configs import FeatureType, PolicyFeature

    cfg = tiny_config(action_frame="chunk_relative", inference_mode="diffusion")
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (7,))
    cfg.output_features["action"] = PolicyFeature(FeatureType.ACTION, (7,))
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg).eval()
    run = runner(policy, (CHUNK,))
    obs = observation(cfg)
    state = np.asarray(obs.features["observation.state"])
    moved = ObservationSnapshot({**obs.features, "observation.state": state + 1.0}, time.monotonic(), TASK)
    # an untrained expert's velocity is 0 (adaLN-Zero), so its draft is its noise: same seed, same deltas
    torch.manual_seed(1)
    out = run.predict(obs, mode=CHUNK).canonical_actions  # (4, 7)
    torch.manual_seed(1)
    again = run.predict(moved, mode=CHUNK).canonical_actions
    assert out.shape == again.shape == (4, 7) and torch.isfinite(out).all()
    torch.testing.assert_close(again[:, :3] - out[:, :3], torch.ones(4, 3), atol=1e-4, rtol=0)


def test_coherent_reads_the_plan_from_prev_chunk_left_over():
    """selection='coherent' under RTC: the draft nearest `prev_chunk_left_over` runs, exactly as when the same plan
    is passed as `coherence_tail`; without a leftover the chunk is verified (an episode's first)."""
    policy = build(dict(selection="coherent"))  # no RTC processor: the drafts are not guided, only selected
    pre, _ = make_advla_pre_post_processors(policy.config, dataset_stats=None)
    from helpers import raw_batch

    batch = pre(raw_batch(1, 8, seed=2))
    noise = torch.randn(1, 4, 8, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    drafts = policy.model.sample_actions(*policy.prepare_inputs(batch), noise=noise).drafts  # (1, 4, 8, A), first chunk
    verified = policy.predict_action_chunk(batch, noise=noise)
    chosen = policy.last_diagnostics["chosen"][0]
    target = (chosen + 1) % 4  # a plan that one other draft continues exactly
    leftover = drafts[0, target, :5]  # (T, A), 2-D as LeRobot's engines hand it over
    out = policy.predict_action_chunk(batch, noise=noise, inference_delay=1, prev_chunk_left_over=leftover)
    assert policy.last_diagnostics["chosen"] == [target] and policy.last_diagnostics["selected_by"] == "coherence"
    torch.testing.assert_close(out, drafts[:, target])
    torch.testing.assert_close(out, policy.predict_action_chunk(batch, noise=noise, coherence_tail=leftover[None]))
    assert not torch.equal(out, verified)
    # a leftover longer than the chunk (LeRobot pads to the execution horizon) is cut to the chunk
    long = torch.cat([drafts[0, target], drafts[0, target, -1:].expand(4, -1)])  # (12, A)
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise, prev_chunk_left_over=long),
                               drafts[:, target])


def test_drop_queued_actions_forgets_the_coherent_plan():
    """A new instruction drops the queue (LeRobot's sync engine: `drop_queued_actions`): the plan of the dropped
    chunk must not pick the next one, which is chosen as an episode's first."""
    policy = build(dict(selection="coherent"))
    policy._coherence_tail = torch.zeros(1, 4, ACTION_DIM)
    policy._action_queue.extend(torch.zeros(2, 1, ACTION_DIM))
    policy.drop_queued_actions()
    assert policy.count_queued_actions() == 0 and policy._coherence_tail is None


# ---- 3. end to end over loopback ------------------------------------------------------------------------------

SEMANTICS = "advla_sim_arm/joint_positions"
DEPLOYMENT = "advla_tiny"
FPS = 10
DURATION_S = 3
READY_TIMEOUT_S = 420  # a loaded 2-core machine imports LeRobot slowly; the server exits long before if it fails
SIM_ARM = ["--robot.discover_packages_path=lerobot_policy_advla.testing", "--robot.type=advla_sim_arm"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_config(ckpt: Path, port: int, modes: list[str]) -> dict:
    """`lerobot-policy-server --config_path` for the simulated arm (`advla_sim_arm`: 4 joints, two cameras)."""
    joints = joint_names(STATE_DIM)
    cams = [{"name": k, "shape": [s[1], s[2], s[0]], "dtype": "uint8", "kind": "rgb", "semantics": "camera"}
            for k, s in CAMERAS.items()]
    return {
        "deployment": DEPLOYMENT, "semantics": SEMANTICS, "robot_type": "advla_sim_arm",
        "model": {"repo_or_path": str(ckpt), "device": "cpu"},
        "execution": {"supported_modes": modes, "action_fps": FPS, "rtc": {"execution_horizon": HORIZON}},
        "zenoh": {"listen_endpoints": [f"tcp/127.0.0.1:{port}"]},
        "features": [*cams, {"name": "observation.state", "shape": [STATE_DIM], "dtype": "float32",
                             "names": joints, "semantics": "joint_positions"}],
        "action_feature": {"name": "action", "shape": [ACTION_DIM], "dtype": "float32", "names": joints,
                           "semantics": "joint_position_targets"},
    }


def subprocess_env() -> dict:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1",
            "TOKENIZERS_PARALLELISM": "false"}


class Server:
    """`lerobot-policy-server` in a subprocess, its output in a file; `ready()` polls for its readiness line."""

    def __init__(self, ckpt: Path, tmp: Path, modes: list[str]):
        self.port = free_port()
        self.log = tmp / f"server_{self.port}.log"
        config = tmp / f"server_{self.port}.yaml"
        config.write_text(yaml.safe_dump(server_config(ckpt, self.port, modes)))
        self._out = open(self.log, "w")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen([cli("lerobot-policy-server"), f"--config_path={config}"], cwd=tmp,
                                     env=subprocess_env(), stdout=self._out, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def text(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "Policy server ready:" in self.text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"lerobot-policy-server exited with {self.proc.returncode}:\n{self.text()[-6000:]}")
            time.sleep(0.2)
        raise AssertionError(f"lerobot-policy-server not ready after {timeout_s} s:\n{self.text()[-6000:]}")

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # the server's handler: stop serving, close the transport
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        self._out.close()
        return self.text()


def remote_rollout(port: int, tmp: Path, mode: str) -> tuple[list[dict], str]:
    """`lerobot-rollout --inference.type=remote` on the simulated arm; the actions it executed and its log."""
    log = tmp / f"actions_{mode}.jsonl"
    proc = run_cli([
        cli("lerobot-rollout"), *SIM_ARM, f"--robot.action_log={log}", "--inference.type=remote",
        f"--inference.endpoint=tcp/127.0.0.1:{port}", f"--inference.deployment={DEPLOYMENT}",
        f"--inference.semantics={SEMANTICS}", f"--inference.mode={mode}", f"--fps={FPS}",
        f"--duration={DURATION_S}", f"--task={TASK}", "--play_sounds=false", "--return_to_initial_position=false",
    ], cwd=tmp, timeout=600)
    out = proc.stdout + proc.stderr
    assert "Rollout finished" in out, out[-4000:]
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else [], out


@pytest.fixture(scope="module")
def served(tiny_checkpoint, tmp_path_factory):
    """One server for the module: the session checkpoint (adv, the default) in chunk and rtc_guided modes."""
    tmp = tmp_path_factory.mktemp("served")
    server = Server(tiny_checkpoint["ckpt"], tmp, ["chunk", "rtc_guided"])
    try:
        server.ready()
        yield {"server": server, "tmp": tmp}
    finally:
        server.stop()


def after_admission(server_log: str) -> str:
    """The server's log from the latest session admission on (warm-up lines come before)."""
    return server_log[server_log.rfind("Session admitted"):]


def check_policy_actions(actions: list[dict]) -> None:
    # the arm logs policy actions and the hold commands re-sent while motion is withheld (sim_robot.SimArm)
    assert 10 <= len(actions) <= FPS * DURATION_S + 2, f"the arm executed {len(actions)} commands"
    a = np.array([e["action"] for e in actions])
    assert a.shape[1] == ACTION_DIM and np.isfinite(a).all()
    assert np.ptp(a, axis=0).max() > 1e-3, "the served actions never change"


def test_lerobot_policy_server_serves_advla_chunks_to_a_remote_rollout(served):
    actions, log = remote_rollout(served["server"].port, served["tmp"], "chunk")
    assert "Remote session ready" in log and "mode=chunk" in log, log[-3000:]
    server_log = served["server"].text()
    assert "modes=chunk,rtc_guided" in server_log  # what ADVLA declared, as the server advertises it
    assert "Session released" in after_admission(server_log), server_log[-3000:]
    assert "ADVLA RTC guidance" not in after_admission(server_log)  # plain chunks: no leftover reaches ADVLA
    check_policy_actions(actions)


@pytest.mark.slow  # heavy tier (a second remote rollout, ~24 s): rtc_guided serving is fast in process above
# (test_policy_runner_serves_each_declared_mode), and RTC guidance through lerobot-rollout in test_rollout_cli.py
def test_lerobot_policy_server_guides_advla_drafts_in_rtc_mode(served):
    actions, log = remote_rollout(served["server"].port, served["tmp"], "rtc_guided")
    assert "mode=rtc_guided" in log, log[-3000:]
    session = after_admission(served["server"].text())
    # the client's continuation reached the drafts: guided on the server, during this session
    assert re.search(r"ADVLA RTC guidance active: 4 draft\(s\) guided .*execution_horizon=4\), then verified",
                     session), session[-3000:]
    check_policy_actions(actions)


@pytest.mark.slow  # heavy tier: a second server (a coherent copy of the checkpoint), ~2-4 min on a loaded box
def test_coherent_checkpoint_is_served_in_rtc_mode_only(tiny_checkpoint, tmp_path):
    """A checkpoint with selection='coherent': served in rtc_guided (the chunk nearest the client's leftover
    runs); a chunk-only deployment of it is refused at start-up with ADVLA's reason."""
    ckpt = tmp_path / "coherent"
    shutil.copytree(tiny_checkpoint["ckpt"], ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps({**cfg, "selection": "coherent"}))
    refused = Server(ckpt, tmp_path, ["chunk"])
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while refused.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        out = refused.stop()
    assert refused.proc.returncode != 0 and "Policy server ready" not in out
    assert "ADVLA declares no 'chunk' execution mode: selection='coherent'" in out, out[-3000:]
    assert "Unsupported execution mode" in out
    server = Server(ckpt, tmp_path, ["rtc_guided"])
    try:
        server.ready()
        actions, _ = remote_rollout(server.port, tmp_path, "rtc_guided")
    finally:
        server_log = server.stop()
    assert re.search(r"ADVLA RTC guidance active: .*then the draft nearest the leftover runs \(selection='coherent'",
                     after_admission(server_log)), server_log[-3000:]
    check_policy_actions(actions)
    assert math.isfinite(sum(e["action"][0] for e in actions))
