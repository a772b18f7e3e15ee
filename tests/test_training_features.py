"""Training features LeRobot users expect, through the real CLIs: resume, DDP (2 CPU processes), bf16, LoRA.

Resume. LeRobot 0.6.1 restores the step, optimizer, scheduler, the python/numpy/torch RNG states and the
sampler position (`load_training_state`, `EpisodeAwareSampler` + `compute_sampler_state`). One thing it does not
line up: the RNG is restored *before* the DataLoader iterator is created, and creating an iterator draws one
number from torch's global RNG (`_BaseDataLoaderIter.__init__`: `_base_seed = torch.empty((), int64).random_()`
since lerobot-train passes no `generator`). The uninterrupted run drew that number at its start, the resumed run
draws it right after the restore, so every later `torch.rand*` call - ADVLA's flow-matching noise and time - is
shifted by one draw. Data order, step, LR schedule and the AR loss of the first resumed step match exactly; the
FM loss does not. The exact-match check therefore resumes once more with that single draw neutralized (a
launcher wraps the iterator's construction in `torch.random.fork_rng`; nothing else changes) and requires
bit-identical losses and final weights. Both runs stay inside the first epoch, where no other iterator is built.

DDP. `accelerate launch --multi_gpu --num_processes 2` with `--policy.device=cpu` gives 2 gloo processes
(DistributedType.MULTI_CPU). NOTE: `accelerate launch --cpu --num_processes 2` (the line in
offline-feasibility.md section 6) starts ONE process in accelerate 1.14 (`--cpu` selects the simple launcher,
which ignores num_processes without mpirun): its logs show "Effective batch size: 2 x 1".
"""

from __future__ import annotations

import json
import re
import socket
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

NEUTRAL_ITER_LAUNCHER = '''
"""lerobot-train, except that building a DataLoader iterator does not consume torch's global RNG (diagnostic)."""
import sys

import torch
import torch.utils.data.dataloader as dataloader

_init = dataloader._BaseDataLoaderIter.__init__


def _init_without_global_draw(self, loader):
    with torch.random.fork_rng(devices=[]):
        _init(self, loader)


dataloader._BaseDataLoaderIter.__init__ = _init_without_global_draw

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''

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


@pytest.fixture(scope="module")
def resumed(dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    full = run_cli([cli("lerobot-train"), *train_args(dataset, root / "full", RESUME_STEPS, RESUME_MID)], cwd=root)
    mid_config = root / "full" / "checkpoints" / f"{RESUME_MID:06d}" / "pretrained_model" / "train_config.json"
    resume = [f"--config_path={mid_config}", "--resume=true"]
    plain = run_cli([cli("lerobot-train"), *resume, f"--output_dir={root / 'plain'}"], cwd=root)
    launcher = root / "train_neutral_iter.py"
    launcher.write_text(NEUTRAL_ITER_LAUNCHER)
    exact = run_cli([sys.executable, str(launcher), *resume, f"--output_dir={root / 'exact'}"], cwd=root)
    last = f"{RESUME_STEPS:06d}"
    return {
        "full": step_logs(full.stdout + full.stderr), "plain": step_logs(plain.stdout + plain.stderr),
        "exact": step_logs(exact.stdout + exact.stderr), "plain_log": plain.stdout + plain.stderr,
        "ckpt": {name: root / name / "checkpoints" / last for name in ("full", "plain", "exact")},
    }


@pytest.mark.slow  # heavy tier: three lerobot-train runs (74 s under load)
def test_resume_continues_at_the_saved_step_with_the_same_lr_schedule_and_data(resumed):
    full, plain = resumed["full"], resumed["plain"]
    second_half = list(range(RESUME_MID + 1, RESUME_STEPS + 1))
    assert sorted(full) == list(range(1, RESUME_STEPS + 1))
    assert sorted(plain) == second_half, f"resumed run logged steps {sorted(plain)}"
    assert f"Resuming data order at epoch 0, sample {RESUME_MID * 2}" in resumed["plain_log"]
    for step in second_half:
        for key in ("smpl", "lr", "action_text_len"):  # samples seen, LR schedule, same batches (text lengths)
            assert plain[step][key] == full[step][key], (step, key, plain[step], full[step])
    # The first resumed step runs the restored weights on the same batch: the AR loss (no noise involved) matches.
    assert plain[RESUME_MID + 1]["loss_ar"] == full[RESUME_MID + 1]["loss_ar"]
    state = json.loads((resumed["ckpt"]["plain"] / "training_state" / "training_step.json").read_text())
    assert state["step"] == RESUME_STEPS


@pytest.mark.slow
def test_resume_matches_the_uninterrupted_run_exactly_once_the_iterator_draw_is_neutralized(resumed):
    full, exact = resumed["full"], resumed["exact"]
    for step in range(RESUME_MID + 1, RESUME_STEPS + 1):
        for key in ("loss", "loss_ar", "loss_fm", "grdn", "lr"):
            assert exact[step][key] == full[step][key], (step, key, exact[step], full[step])
    a, b = weights(resumed["ckpt"]["full"]), weights(resumed["ckpt"]["exact"])
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "final weights differ from the uninterrupted run"
    plain = weights(resumed["ckpt"]["plain"])
    gap = max((a[k] - plain[k]).abs().max().item() for k in a)
    print(f"plain CLI resume vs uninterrupted: max |weight diff| after {RESUME_STEPS - RESUME_MID} steps = {gap:.2e}; "
          f"loss_fm at step {RESUME_MID + 1}: {resumed['plain'][RESUME_MID + 1]['loss_fm']} vs "
          f"{full[RESUME_MID + 1]['loss_fm']}")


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
    assert "Effective batch size: 2 x 2 = 4" in log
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
    assert (state["step"], state["num_processes"]) == (steps, 2)
    policy = ADVLAPolicy.from_pretrained(ckpt / "pretrained_model")  # unwrapped: no `module.` prefix
    assert set(weights(ckpt)) == set(policy.state_dict())


@pytest.mark.parametrize("overrides", [{}, {"train_vlm": False}, {"freeze_vision_encoder": True},
                                       {"fm_loss_weight": 0.0}, {"expert_context": "layers"},
                                       {"expert_context": "layers", "drafter": "both"}],
                         ids=["default", "frozen_vlm", "frozen_vision", "no_fm", "layers", "layers_both"])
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
    """dtype=bfloat16: VLM weights in bf16 (the expert stays fp32), with and without autocast (lerobot-train's
    Accelerator(mixed_precision='bf16') autocasts; lerobot-eval does not unless use_amp); the checkpoint keeps bf16."""
    from lerobot_policy_advla import make_advla_pre_post_processors
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = tiny_config(vlm_model_name=str(local_vlm), load_vlm_weights=True, dtype="bfloat16", image_size=32)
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
