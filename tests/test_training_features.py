"""Training features LeRobot users expect, through the real CLIs: resume, DDP (2 CPU processes), bf16, LoRA,
and what LeRobot 0.7 adds: EMA, gradient accumulation, processors rebuilt from a checkpoint, tokenizer artifacts.

Resume. LeRobot restores the step, optimizer, scheduler, the python/numpy/torch RNG states and the sampler
position (`resume_before_prepare` / `resume_after_prepare`, `EpisodeAwareSampler` + `compute_sampler_state`).
Since 0.7 the DataLoader gets its own seeded `generator`, so building the resumed run's iterator no longer draws
from torch's global RNG (0.6.1 did: every later `torch.rand*` call - ADVLA's flow-matching noise and time - was
shifted by one draw and the FM loss differed). The resumed run must now match the uninterrupted one exactly:
every logged loss and the final weights, bit for bit. Both runs stay inside the first epoch.

DDP. `accelerate launch --multi_gpu --num_processes 2` with `--policy.device=cpu` gives 2 gloo processes
(DistributedType.MULTI_CPU). NOTE: `accelerate launch --cpu --num_processes 2` starts ONE process (`--cpu`
selects the simple launcher, which ignores num_processes without mpirun).

FSDP2 (`--parallelism.dp_shard=2`) cannot run on CPU: accelerate 1.16 turns the FSDP plugin on only for
accelerator devices (`AcceleratorState`: MULTI_GPU/XPU/NPU/...), so a 2-process CPU run stays MULTI_CPU and
`Accelerator.__init__` refuses LeRobot's ParallelismConfig ("ParallelismConfig is only compatible
DistributedType.FSDP (version 2) or DistributedType.Multi{Device} or DistributedType.DEEPSPEED, but got
DistributedType.MULTI_CPU."). `test_fsdp_on_cpu_is_refused_by_accelerate_as_documented` pins that message.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import TINY_OVERRIDES, cli, raw_batch, run_cli, tiny_config, write_dataset
from safetensors.torch import load_file

SMALL_POLICY = [
    "--policy.chunk_size=8", "--policy.n_action_steps=4", "--policy.num_drafts=4", "--policy.tiny_hidden_size=64",
    "--policy.tiny_num_layers=2", "--policy.tiny_image_size=32", "--policy.expert_hidden_size=64",
    "--policy.expert_num_layers=2", "--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=5",
]
RESUME_STEPS, RESUME_MID = 8, 4  # 24 frames / batch 2 = 12 steps per epoch: both halves in epoch 0
LOSS_KEYS = {"loss", "loss_ar", "loss_fm", "ar_token_acc", "action_text_len"}

# Records, per rank, the keys of every output dict that ADVLAPolicy.forward returns (a spy, the call is unchanged).
FORWARD_SPY_LAUNCHER = '''
import json, os, sys

from lerobot_policy_advla.modeling_advla import ADVLAPolicy

_forward = ADVLAPolicy.forward


def forward(self, batch, *args, **kwargs):
    loss, logs = _forward(self, batch, *args, **kwargs)
    with open(os.path.join(os.environ["ADVLA_SPY_DIR"], f"rank{os.environ.get('RANK', '0')}.jsonl"), "a") as f:
        f.write(json.dumps(sorted(logs)) + "\\n")
    return loss, logs


ADVLAPolicy.forward = forward

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''


def train_args(dataset: Path, out: Path, steps: int, save_freq: int, *extra: str) -> list[str]:
    return [
        "--policy.type=advla", "--policy.vlm_model_name=tiny", "--policy.device=cpu",
        "--dataset.repo_id=local/advla_tiny", f"--dataset.root={dataset}", f"--steps={steps}", "--batch_size=2",
        "--num_workers=0", f"--save_freq={save_freq}", "--log_freq=1", f"--output_dir={out}",
        "--trackio.enable=false", "--seed=1000", *SMALL_POLICY, *extra,
    ]


def step_logs(text: str) -> dict[int, dict[str, str]]:
    """{step: {metric: printed value}} from lerobot-train's `step:5 smpl:10 ... loss:7.1 ...` lines."""
    logs = {}
    for line in re.findall(r"step:\d+ smpl:.*", text):
        fields = dict(item.split(":", 1) for item in line.split())
        logs[int(fields["step"])] = fields
    return logs


def weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return load_file(str(ckpt / "pretrained_model" / "model.safetensors"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("features") / "ds", n_episodes=2, episode_len=12)


# ---- resume ------------------------------------------------------------------------------------------------


# Simulates LeRobot 0.6.1's resume bug (the mutation the exact-resume test must catch): building the resumed
# run's DataLoader iterator draws one number from torch's global RNG.
GLOBAL_DRAW_LAUNCHER = '''
import sys

import torch
import torch.utils.data.dataloader as dataloader

_init = dataloader._BaseDataLoaderIter.__init__


def _init_with_global_draw(self, loader):
    torch.empty((), dtype=torch.int64).random_()
    _init(self, loader)


dataloader._BaseDataLoaderIter.__init__ = _init_with_global_draw

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''


@pytest.fixture(scope="module")
def resumed(dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    full = run_cli([cli("lerobot-train"), *train_args(dataset, root / "full", RESUME_STEPS, RESUME_MID)], cwd=root)
    mid_config = root / "full" / "checkpoints" / f"{RESUME_MID:06d}" / "pretrained_model" / "train_config.json"
    plain = run_cli([cli("lerobot-train"), f"--config_path={mid_config}", "--resume=true",
                     f"--output_dir={root / 'plain'}"], cwd=root)
    last = f"{RESUME_STEPS:06d}"
    return {
        "root": root, "mid_config": mid_config,
        "full": step_logs(full.stdout + full.stderr), "plain": step_logs(plain.stdout + plain.stderr),
        "plain_log": plain.stdout + plain.stderr,
        "ckpt": {name: root / name / "checkpoints" / last for name in ("full", "plain")},
    }


def _same_as_uninterrupted(full: dict, resumed: dict, a: dict, b: dict) -> list[str]:
    """What differs between the second half of the uninterrupted run and the resumed run."""
    diffs = [f"step {step} {key}: {resumed[step][key]} != {full[step][key]}"
             for step in range(RESUME_MID + 1, RESUME_STEPS + 1) for key in ("loss", "loss_ar", "loss_fm", "grdn", "lr")
             if resumed[step][key] != full[step][key]]
    return diffs + [f"weights {k}" for k in a if not torch.equal(a[k], b[k])][:3]


@pytest.mark.slow  # heavy tier: two lerobot-train runs (and a third for the mutation below)
def test_resume_continues_at_the_saved_step_with_the_same_lr_schedule_and_data(resumed):
    full, plain = resumed["full"], resumed["plain"]
    second_half = list(range(RESUME_MID + 1, RESUME_STEPS + 1))
    assert sorted(full) == list(range(1, RESUME_STEPS + 1))
    assert sorted(plain) == second_half, f"resumed run logged steps {sorted(plain)}"
    assert f"Resuming data order at epoch 0, sample {RESUME_MID * 2}" in resumed["plain_log"]
    for step in second_half:
        for key in ("smpl", "lr", "action_text_len"):  # samples seen, LR schedule, same batches (text lengths)
            assert plain[step][key] == full[step][key], (step, key, plain[step], full[step])
    state = json.loads((resumed["ckpt"]["plain"] / "training_state" / "training_step.json").read_text())
    assert state["step"] == RESUME_STEPS


@pytest.mark.slow
def test_plain_cli_resume_matches_the_uninterrupted_run_exactly(resumed):
    """Losses (the FM loss draws noise and time from torch's global RNG) and final weights, bit for bit. In-test
    mutation: the resumed run with one extra global draw at iterator creation (0.6.1's behaviour) must differ."""
    a, b = weights(resumed["ckpt"]["full"]), weights(resumed["ckpt"]["plain"])
    assert a.keys() == b.keys()
    assert _same_as_uninterrupted(resumed["full"], resumed["plain"], a, b) == []
    root = resumed["root"]
    launcher = root / "train_global_draw.py"
    launcher.write_text(GLOBAL_DRAW_LAUNCHER)
    shifted = run_cli([sys.executable, str(launcher), f"--config_path={resumed['mid_config']}", "--resume=true",
                       f"--output_dir={root / 'shifted'}"], cwd=root)
    c = weights(root / "shifted" / "checkpoints" / f"{RESUME_STEPS:06d}")
    diffs = _same_as_uninterrupted(resumed["full"], step_logs(shifted.stdout + shifted.stderr), a, c)
    assert any("loss_fm" in d for d in diffs) and any(d.startswith("weights") for d in diffs), diffs


# ---- DDP ---------------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_accelerate_ddp_two_cpu_processes_train_and_save(dataset, tmp_path, monkeypatch):
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    spy_dir = tmp_path / "spy"
    spy_dir.mkdir()
    launcher = tmp_path / "train_spy.py"
    launcher.write_text(FORWARD_SPY_LAUNCHER)
    monkeypatch.setenv("ADVLA_SPY_DIR", str(spy_dir))
    steps = 4
    proc = run_cli([
        cli("accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--main_process_port", str(_free_port()), "--mixed_precision", "no", "--dynamo_backend", "no",
        str(launcher), *train_args(dataset, tmp_path / "out", steps, steps),
    ], cwd=tmp_path, timeout=420)
    log = proc.stdout + proc.stderr
    assert "Effective batch size: 2 x 2 dp workers x 1 grad accum = 4" in log
    logs = step_logs(log)
    assert [logs[s]["smpl"] for s in range(1, steps + 1)] == ["4", "8", "12", "16"]  # both ranks' samples
    per_rank = {p.stem: [set(json.loads(line)) for line in p.read_text().splitlines()] for p in spy_dir.iterdir()}
    assert sorted(per_rank) == ["rank0", "rank1"]
    assert all(keys == [LOSS_KEYS] * steps for keys in per_rank.values()), per_rank
    for rank in (0, 1):  # torch's reducer reports that find_unused_parameters=True found nothing unused
        assert re.search(rf"\[rank{rank}\].*find_unused_parameters=True was specified in DDP constructor, but did "
                         r"not find any unused parameters", log), f"rank {rank}: no unused-parameter report"
    ckpt = tmp_path / "out" / "checkpoints" / f"{steps:06d}"
    state = json.loads((ckpt / "training_state" / "training_step.json").read_text())
    assert (state["step"], state["dp_world_size"]) == (steps, 2)
    policy = ADVLAPolicy.from_pretrained(ckpt / "pretrained_model")  # unwrapped: no `module.` prefix
    assert set(weights(ckpt)) == set(policy.state_dict())


@pytest.mark.parametrize("overrides", [{}, {"train_vlm": False}, {"freeze_vision_encoder": True},
                                       {"fm_loss_weight": 0.0}, {"expert_context": "layers"},
                                       {"expert_context": "layers", "drafter": "both"}, {"state_context": True}],
                         ids=["default", "frozen_vlm", "frozen_vision", "no_fm", "layers", "layers_both", "state"])
def test_every_trainable_parameter_gets_a_gradient_and_loss_keys_are_fixed(overrides):
    """What DDP needs from forward: no trainable parameter outside the graph, the same loss keys every call."""
    from lerobot_policy_advla import make_advla_pre_post_processors
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = tiny_config(**overrides)
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    key_sets = []
    for seed in (0, 1):  # different batches: different action-text lengths
        policy.zero_grad(set_to_none=True)
        loss, logs = policy.forward(pre(raw_batch(2, cfg.chunk_size, seed=seed)))
        loss.backward()
        key_sets.append(set(logs))
        unused = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
        assert not unused, f"{overrides}: trainable parameters outside the graph: {unused[:5]}"
    expected = LOSS_KEYS | ({"loss_mdm", "mdm_token_acc"} if overrides.get("drafter", "flow") != "flow" else set())
    assert key_sets == [expected, expected]
    if overrides.get("train_vlm") is False:
        assert not any(p.requires_grad for p in policy.model.backbone.parameters())


# ---- bf16 --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def local_vlm(tmp_path_factory):
    """A SmolVLM folder (config, weights, tokenizer) loaded through AutoConfig/AutoModel/AutoTokenizer, as a Hub id."""
    from transformers import SmolVLMForConditionalGeneration

    from lerobot_policy_advla.backbone import tiny_vlm_config
    from lerobot_policy_advla.tiny_tokenizer import build_tiny_tokenizer

    folder = tmp_path_factory.mktemp("smolvlm")
    tok = build_tiny_tokenizer()
    vlm_cfg = tiny_vlm_config(tiny_config(), len(tok), {"pad_token_id": tok.pad_token_id,
                                                        "bos_token_id": tok.bos_token_id,
                                                        "eos_token_id": tok.eos_token_id})
    torch.manual_seed(0)
    SmolVLMForConditionalGeneration(vlm_cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder


def test_bfloat16_dtype_loads_the_vlm_in_bf16_and_trains_and_samples(local_vlm, tmp_path):
    """dtype=torch.bfloat16 (LeRobot's base field, `--policy.dtype=bfloat16`): VLM weights stored in bf16 (the
    expert stays fp32), with and without autocast (`--accelerator.mixed_precision=bf16` autocasts; lerobot-eval
    does not unless use_amp); the checkpoint keeps bf16."""
    from lerobot_policy_advla import make_advla_pre_post_processors
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = tiny_config(vlm_model_name=str(local_vlm), load_vlm_weights=True, dtype=torch.bfloat16, image_size=32)
    policy = ADVLAPolicy(cfg)
    assert {p.dtype for p in policy.model.backbone.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in policy.model.expert.parameters()} == {torch.float32}
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size))
    for autocast in (True, False):
        policy.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss, logs = policy.forward(batch)
        loss.backward()
        assert torch.isfinite(loss) and set(logs) == LOSS_KEYS
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in policy.parameters() if p.requires_grad)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            actions = policy.predict_action_chunk(batch)
        assert actions.shape == (2, cfg.chunk_size, 4) and actions.dtype == torch.float32
        assert torch.isfinite(actions).all()
    policy.save_pretrained(tmp_path / "ckpt")
    saved = load_file(str(tmp_path / "ckpt" / "model.safetensors"))
    assert saved["model.backbone.vlm.lm_head.weight"].dtype == torch.bfloat16
    reloaded = ADVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(reloaded.model.backbone.vlm.lm_head.weight, policy.model.backbone.vlm.lm_head.weight)


# Records, per forward, the dtype the VLM's lm_head produced (bf16 under the accelerator's autocast, float32 without).
LM_HEAD_DTYPE_SPY_LAUNCHER = '''
import os, sys

from lerobot_policy_advla.modeling_advla import ADVLAPolicy

_init = ADVLAPolicy.__init__


def __init__(self, *args, **kwargs):
    _init(self, *args, **kwargs)

    def record(module, inputs, output):
        with open(os.environ["ADVLA_SPY_FILE"], "a") as f:
            f.write(str(output.dtype) + "\\n")

    self.model.backbone.vlm.lm_head.register_forward_hook(record)


ADVLAPolicy.__init__ = __init__

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''


def without(args: list[str], *prefixes: str) -> list[str]:
    return [a for a in args if not a.startswith(prefixes)]


@pytest.fixture(scope="module")
def local_vlm_run(local_vlm, dataset, tmp_path_factory):
    """lerobot-train on a local SmolVLM folder (a copy, so the test may rename it), bf16 autocast through
    LeRobot 0.7's accelerator flag, lm_head output dtypes recorded by a spy (the call is unchanged)."""
    import shutil

    root = tmp_path_factory.mktemp("local_vlm_run")
    vlm = root / "my_vlm"
    shutil.copytree(local_vlm, vlm)
    launcher = root / "train_spy.py"
    launcher.write_text(LM_HEAD_DTYPE_SPY_LAUNCHER)
    spy = root / "lm_head_dtypes.txt"
    steps = 2
    args = without(train_args(dataset, root / "out", steps, steps), "--policy.vlm_model_name", "--policy.tiny_")
    proc = subprocess.run(
        [sys.executable, str(launcher), *args, f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=true",
         "--policy.image_size=32", "--accelerator.mixed_precision=bf16"],
        cwd=root, env={**os.environ, "HF_HUB_OFFLINE": "1", "ADVLA_SPY_FILE": str(spy)},
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-6000:]
    return {"root": root, "vlm": vlm, "log": proc.stdout + proc.stderr, "lm_head_dtypes": spy.read_text().split(),
            "ckpt": root / "out" / "checkpoints" / f"{steps:06d}" / "pretrained_model", "steps": steps}


@pytest.mark.slow
def test_accelerator_bf16_autocasts_advla_forward_and_keeps_float32_weights(local_vlm_run):
    """`--accelerator.mixed_precision=bf16` (what `--policy.dtype=bfloat16` meant for training before 0.7): the
    VLM runs in bf16 inside ADVLA's training forward, the weights stay float32 (master weights), losses finite."""
    logs = step_logs(local_vlm_run["log"])
    assert sorted(logs) == [1, 2] and all(float(logs[s]["loss"]) < 1e4 for s in logs), local_vlm_run["log"][-3000:]
    assert local_vlm_run["lm_head_dtypes"] == ["torch.bfloat16"] * local_vlm_run["steps"]
    train_cfg = json.loads((local_vlm_run["ckpt"] / "train_config.json").read_text())
    assert train_cfg["accelerator"]["mixed_precision"] == "bf16" and train_cfg["policy"]["dtype"] is None
    assert {t.dtype for t in load_file(str(local_vlm_run["ckpt"] / "model.safetensors")).values()} == {torch.float32}


@pytest.mark.slow
def test_checkpoint_ships_its_tokenizer_and_tokenizes_without_the_vlm_folder(local_vlm_run, tmp_path):
    """The tokenizer step saves the tokenizer in the checkpoint (`advla_tokenizer/`, LeRobot 0.7's processor
    artifacts): moved elsewhere, with the VLM folder it was trained from gone, the checkpoint's processors load
    and tokenize exactly as before."""
    import shutil

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
    from transformers import AutoTokenizer

    ckpt = local_vlm_run["ckpt"]
    steps = json.loads((ckpt / "policy_preprocessor.json").read_text())["steps"]
    entry = next(s for s in steps if s["registry_name"] == "advla_tokenizer_processor")
    assert entry["artifacts"] == {"tokenizer_dir": "advla_tokenizer"} and entry["config"]["tokenizer_dir"] == "advla_tokenizer"
    assert (ckpt / "advla_tokenizer" / "tokenizer.json").is_file()

    def tokens(path):
        pre, _ = make_pre_post_processors(PreTrainedConfig.from_pretrained(path), pretrained_path=str(path))
        out = pre({k: v for k, v in raw_batch(3, 8).items() if k != "action"})
        return out[OBS_LANGUAGE_TOKENS], out[OBS_LANGUAGE_ATTENTION_MASK]

    before = tokens(ckpt)
    moved = tmp_path / "elsewhere" / "pretrained_model"
    shutil.copytree(ckpt, moved)
    vlm = local_vlm_run["vlm"]
    vlm.rename(vlm.with_name("my_vlm_gone"))
    try:
        with pytest.raises(OSError):  # the folder the checkpoint names is gone
            AutoTokenizer.from_pretrained(str(vlm))
        after = tokens(moved)
    finally:
        vlm.with_name("my_vlm_gone").rename(vlm)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
    assert (before[1].sum(1) > 10).all()  # real prompts, not empty ones


def test_tokenizer_step_ships_no_artifact_for_the_code_built_tiny_tokenizer(tmp_path):
    from lerobot_policy_advla import make_advla_pre_post_processors

    pre, _ = make_advla_pre_post_processors(tiny_config(), dataset_stats=None)
    pre.save_pretrained(tmp_path)
    entry = next(s for s in json.loads((tmp_path / "policy_preprocessor.json").read_text())["steps"]
                 if s["registry_name"] == "advla_tokenizer_processor")
    assert "artifacts" not in entry and not (tmp_path / "advla_tokenizer").exists()
    assert entry["config"] == {"vlm_model_name": "tiny", "max_length": 160, "tokenizer_dir": None, "prepend_bos": False}


# ---- LoRA --------------------------------------------------------------------------------------------------

LORA_TARGET = re.compile(r"model\.backbone\.vlm\.model\.text_model\.layers\.(\d+)\.self_attn\.([qkvo])_proj\.")


@pytest.fixture(scope="module")
def lora_run(dataset, tmp_path_factory):
    pytest.importorskip("peft", reason="LoRA needs peft: pip install 'lerobot_policy_advla[peft]'")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    root = tmp_path_factory.mktemp("lora")
    meta = LeRobotDataset("local/advla_tiny", root=dataset).meta
    cfg = make_policy_config("advla", device="cpu", **TINY_OVERRIDES)
    torch.manual_seed(0)
    base = make_policy(cfg, ds_meta=meta)  # the checkpoint LoRA fine-tunes (features from the dataset)
    base.save_pretrained(root / "base")
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    pre.save_pretrained(root / "base")
    post.save_pretrained(root / "base")
    steps = 3
    proc = run_cli([
        cli("lerobot-train"), f"--policy.path={root / 'base'}", "--peft.method_type=LORA", "--peft.r=4",
        "--policy.optimizer_lr=1e-2", "--dataset.repo_id=local/advla_tiny", f"--dataset.root={dataset}",
        f"--steps={steps}", "--batch_size=2", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1",
        f"--output_dir={root / 'out'}", "--trackio.enable=false", "--seed=1000", "--policy.device=cpu",
    ], cwd=root)
    ckpt = root / "out" / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    return {"base": root / "base", "ckpt": ckpt, "log": proc.stdout + proc.stderr, "meta": meta, "cfg": cfg,
            "num_text_layers": cfg.tiny_num_layers}


def test_lora_checkpoint_holds_only_adapters_on_text_attention_and_the_full_expert(lora_run):
    ckpt = lora_run["ckpt"]
    assert (ckpt / "adapter_config.json").exists() and not (ckpt / "model.safetensors").exists()
    assert json.loads((ckpt / "config.json").read_text())["use_peft"] is True
    adapter = load_file(str(ckpt / "adapter_model.safetensors"))
    lora = {k for k in adapter if ".lora_" in k}
    expert = {k for k in adapter if ".model.expert." in k}
    assert lora | expert == set(adapter), sorted(set(adapter) - lora - expert)
    targets = {LORA_TARGET.search(k).groups() for k in lora}
    assert targets == {(str(i), p) for i in range(lora_run["num_text_layers"]) for p in "qkvo"}
    n_trainable = sum(t.numel() for t in adapter.values())
    assert f"num_learnable_params={n_trainable} " in lora_run["log"]


def test_lora_checkpoint_loads_back_and_only_lora_targets_and_expert_changed(lora_run):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from peft import PeftModel

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    ckpt = lora_run["ckpt"]
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt  # what lerobot-eval / lerobot-rollout set from --policy.path
    policy = make_policy(cfg, ds_meta=lora_run["meta"])
    assert isinstance(policy, PeftModel)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    obs = {k: v for k, v in raw_batch(1, cfg.chunk_size).items() if k.startswith("observation.") or k == "task"}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    merged = policy.merge_and_unload().state_dict()
    base = ADVLAPolicy.from_pretrained(lora_run["base"]).state_dict()
    assert merged.keys() == base.keys()
    changed = {k for k in base if not torch.equal(base[k], merged[k])}
    lora_weights = {k for k in base if LORA_TARGET.search(k + ".") and k.endswith("weight")}
    expert = {k for k in base if k.startswith("model.expert.")}
    assert changed <= lora_weights | expert, sorted(changed - lora_weights - expert)
    assert lora_weights <= changed, sorted(lora_weights - changed)  # every adapted projection moved
    assert len(changed & expert) > len(expert) // 2  # the expert trains fully


def test_peft_without_a_checkpoint_is_refused_with_the_fix():
    """LeRobot can only reload an adapter on top of a saved base policy, so LoRA needs --policy.path."""
    pytest.importorskip("peft")
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy = ADVLAPolicy(tiny_config())
    with pytest.raises(ValueError, match=r"--policy.path=<checkpoint>/pretrained_model"):
        policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": 4})  # what lerobot-train calls


# ---- EMA, gradient accumulation, FSDP (LeRobot 0.7) -------------------------------------------------------

EMA_DECAY = 0.5


@pytest.fixture(scope="module")
def ema_run(dataset, tmp_path_factory):
    """3 steps with `--ema.type=constant --ema.decay=0.5`, a checkpoint after every step."""
    root = tmp_path_factory.mktemp("ema")
    proc = run_cli([cli("lerobot-train"), *train_args(dataset, root / "out", 3, 1, "--ema.type=constant",
                                                      f"--ema.decay={EMA_DECAY}")], cwd=root)
    return {"log": proc.stdout + proc.stderr,
            "ckpt": {s: root / "out" / "checkpoints" / f"{s:06d}" for s in (1, 2, 3)}}


@pytest.mark.slow
def test_ema_checkpoint_holds_the_average_of_the_live_weights_and_reloads_and_predicts(ema_run):
    """`pretrained_model_ema` after 3 updates = 0.25 w1 + 0.25 w2 + 0.5 w3 (the first update copies, then
    decay 0.5) for every ADVLA parameter, which a no-op EMA (= w3) fails; it reloads with
    ADVLAPolicy.from_pretrained, its own processors drive it, and its chunks differ from the live weights'."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    live = {s: weights(c) for s, c in ema_run["ckpt"].items()}
    ema_dir = ema_run["ckpt"][3] / "pretrained_model_ema"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (ema_dir / name).is_file(), name
    assert (ema_run["ckpt"][3] / "training_state" / "ema_state.safetensors").is_file()  # what --resume restores
    ema = load_file(str(ema_dir / "model.safetensors"))
    assert ema.keys() == live[3].keys()
    expected = {k: 0.25 * live[1][k] + 0.25 * live[2][k] + 0.5 * live[3][k] for k in ema}
    worst = max((ema[k] - expected[k]).abs().max().item() for k in ema)
    assert worst < 1e-6, f"EMA weights are not the 0.5-decay average of the live ones: max |diff| {worst:.2e}"
    moved = [k for k in ema if not torch.equal(live[3][k], live[2][k])]
    assert len(moved) > len(ema) // 2 and all(not torch.equal(ema[k], live[3][k]) for k in moved)
    torch.testing.assert_close(load_file(str(ema_run["ckpt"][1] / "pretrained_model_ema" / "model.safetensors")),
                               live[1], rtol=0, atol=0)  # the first update is a copy

    policy = ADVLAPolicy.from_pretrained(ema_dir)
    pre, post = make_pre_post_processors(PreTrainedConfig.from_pretrained(ema_dir), pretrained_path=str(ema_dir))
    obs = {k: v for k, v in raw_batch(1, 8).items() if k != "action"}

    def chunk(p):
        torch.manual_seed(0)  # the same draft noise for both
        return post(p.predict_action_chunk(pre(obs)))

    ema_chunk = chunk(policy)
    assert ema_chunk.shape == (1, 8, 4) and torch.isfinite(ema_chunk).all()
    assert not torch.equal(ema_chunk, chunk(ADVLAPolicy.from_pretrained(ema_run["ckpt"][3] / "pretrained_model")))


# Saves, at every optimizer update, the gradients lerobot-train is about to clip (before clipping; a spy).
GRAD_SPY_LAUNCHER = '''
import os, sys

import torch
from accelerate import Accelerator

_clip = Accelerator.clip_grad_norm_
_grads = []


def clip_grad_norm_(self, parameters, *args, **kwargs):
    parameters = list(parameters)
    _grads.append([None if p.grad is None else p.grad.detach().clone() for p in parameters])
    torch.save(_grads, os.environ["ADVLA_GRAD_SPY"])
    return _clip(self, parameters, *args, **kwargs)


Accelerator.clip_grad_norm_ = clip_grad_norm_

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''


@pytest.fixture(scope="module")
def accumulated(dataset, tmp_path_factory):
    """The same 2 micro-batches of 2 at learning rate 0 (the weights never move, AdamW's step is lr * ...), once
    as one update with `--accelerator.gradient_accumulation.steps=2`, once as two plain updates."""
    root = tmp_path_factory.mktemp("accum")
    launcher = root / "train_grad_spy.py"
    launcher.write_text(GRAD_SPY_LAUNCHER)
    out = {}
    for name, extra in (("accum", ["--accelerator.gradient_accumulation.steps=2"]), ("plain", [])):
        args = without(train_args(dataset, root / name, 2, 2), "--policy.optimizer_lr", "--policy.scheduler_warmup")
        proc = subprocess.run(  # warmup scaled to 6 of 2 steps: no cosine phase (it divides by the peak lr)
            [sys.executable, str(launcher), *args, "--policy.optimizer_lr=0", "--policy.scheduler_warmup_steps=300",
             "--policy.scheduler_decay_steps=100", *extra], cwd=root, env={**os.environ, "HF_HUB_OFFLINE": "1", "ADVLA_GRAD_SPY": str(root / f"{name}.pt")},
            capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-6000:]
        out[name] = {"log": proc.stdout + proc.stderr, "grads": torch.load(root / f"{name}.pt")}
    return out


@pytest.mark.slow
def test_gradient_accumulation_update_is_the_mean_of_its_micro_batch_gradients(accumulated):
    """One accumulated update over micro-batches b1, b2 = (grad L(b1) + grad L(b2)) / 2, for every parameter: the
    same batches and the same flow-matching noise (torch's global RNG is drawn in the same order), so ADVLA
    keeps no state between micro-batches that would change a gradient. A policy that cleared or rescaled the
    gradients between forwards fails. (This is not the gradient of one batch of 4: L_AR is a mean over the
    batch's action tokens, so micro-batches with different token counts weigh tokens differently.)"""
    acc, plain = accumulated["accum"], accumulated["plain"]
    assert "Effective batch size: 2 x 1 dp workers x 2 grad accum = 4" in acc["log"]
    assert len(acc["grads"]) == 1 and len(plain["grads"]) == 2  # one optimizer update vs two
    (g,), (g1, g2) = acc["grads"], plain["grads"]
    assert len(g) == len(g1) == len(g2) and all(t is not None for t in g)
    for a, b1, b2 in zip(g, g1, g2, strict=True):
        torch.testing.assert_close(a, (b1 + b2) / 2, rtol=1e-5, atol=1e-7)
    assert any(not torch.allclose(b1, b2) for b1, b2 in zip(g1, g2, strict=True))  # two different micro-batches


@pytest.mark.slow
def test_fsdp_on_cpu_is_refused_by_accelerate_as_documented(dataset, tmp_path):
    """FSDP2 needs an accelerator device (docs/training.md gives the GPU command); this pins why a CPU run
    cannot test it. When accelerate starts sharding on CPU this fails: then test FSDP here."""
    proc = subprocess.run([
        cli("accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--main_process_port", str(_free_port()), "--mixed_precision", "no", "--dynamo_backend", "no",
        cli("lerobot-train"), *train_args(dataset, tmp_path / "out", 2, 2), "--parallelism.dp_shard=2",
        "--accelerator.init_process_group.backend=gloo",
        '--accelerator.fsdp.wrap_modules=["LlamaDecoderLayer","SmolVLMEncoderLayer","ExpertBlock"]',
    ], cwd=tmp_path, env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True, timeout=420)
    assert proc.returncode != 0
    assert ("ParallelismConfig is only compatible DistributedType.FSDP (version 2) or DistributedType.Multi{Device} "
            "or DistributedType.DEEPSPEED, but got DistributedType.MULTI_CPU") in proc.stdout + proc.stderr


# ---- expert learning rate -------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_expert_lr_scale_moves_the_expert_scale_times_as_far_as_the_vlm_in_one_adamw_step(scale):
    """Built as lerobot-train builds it (the policy's optimizer and scheduler presets over `get_optim_params`):
    AdamW's first step moves every parameter with a gradient by lr * grad / (|grad| + eps) ~ lr elementwise, so
    the expert's median step / the backbone's must be `expert_lr_scale`, through warmup (the scheduler scales
    both groups alike). In-test mutation: the expert group built without the scale must fail at scale 3."""
    from lerobot_policy_advla import make_advla_pre_post_processors
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = tiny_config(expert_lr_scale=scale, optimizer_lr=1e-3, scheduler_warmup_steps=10)
    torch.manual_seed(0)
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size))

    def step_ratio(policy) -> float:
        groups = policy.get_optim_params()
        flat = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
        assert len(flat) == len({id(p) for p in flat}) == sum(p.requires_grad for p in policy.parameters())
        opt = cfg.get_optimizer_preset().build(groups)
        sched = cfg.get_scheduler_preset().build(opt, num_training_steps=100)
        before = {n: p.detach().clone() for n, p in policy.named_parameters()}
        policy.forward(batch)[0].backward()
        opt.step()
        sched.step()
        moved = {n: (p.detach() - before[n]).abs() for n, p in policy.named_parameters()}
        med = lambda prefix: torch.cat([m[m > 0].flatten() for n, m in moved.items() if n.startswith(prefix)]).median()  # noqa: E731
        return float(med("model.expert.") / med("model.backbone."))

    policy = ADVLAPolicy(cfg)
    assert step_ratio(policy) == pytest.approx(scale, rel=0.05)
    if scale != 1.0:  # mutation: both groups at optimizer_lr
        torch.manual_seed(0)
        mutated = ADVLAPolicy(cfg)
        unscaled = [{"params": g["params"]} for g in mutated.get_optim_params()]
        mutated.get_optim_params = lambda: unscaled
        assert step_ratio(mutated) == pytest.approx(1.0, rel=0.05)
