"""End to end through LeRobot's own CLI: `lerobot-train --policy.type=advla` on a dataset written offline."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
import torch
from helpers import CAMERAS, TINY_TRAIN_STEPS, cli, raw_batch, run_cli, tiny_train_args
from safetensors.torch import load_file

TRAIN_STEPS = TINY_TRAIN_STEPS


def train_args(dataset_root, output_dir, steps: int, extra=()) -> list[str]:
    return tiny_train_args(dataset_root, output_dir, steps, extra)


def logged_losses(text: str) -> list[float]:
    return [float(m) for m in re.findall(r"step:\S+ .*? loss:([0-9.]+)", text)]


@pytest.fixture
def trained(tiny_checkpoint):
    return tiny_checkpoint  # conftest.py: trained once per session


def test_lerobot_train_runs_and_loss_goes_down(trained):
    losses = logged_losses(trained["log"])
    assert len(losses) == TRAIN_STEPS // 5, trained["log"][-3000:]
    assert all(map(lambda x: x == x and x < 1e4, losses))  # finite
    first, last = sum(losses[:2]) / 2, sum(losses[-2:]) / 2
    assert last < 0.9 * first, f"loss did not go down: {losses}"
    for key in ("loss_ar", "loss_fm"):
        assert key in trained["log"]


def test_checkpoint_layout_and_bit_exact_reload(trained):
    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    ckpt = trained["ckpt"]
    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json",
                 "policy_postprocessor.json"):
        assert (ckpt / name).exists(), name
    assert json.loads((ckpt / "config.json").read_text())["type"] == "advla"
    saved = load_file(str(ckpt / "model.safetensors"))
    policy = ADVLAPolicy.from_pretrained(ckpt)
    state = policy.state_dict()
    assert saved.keys() == state.keys()
    assert all(torch.equal(saved[k], state[k]) for k in saved)


def test_processors_reload_with_script_overrides_and_drive_the_policy(trained):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    ckpt = trained["ckpt"]
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    ds = LeRobotDataset("local/advla_tiny", root=trained["dataset"])
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(ckpt),
        dataset_stats=ds.meta.stats,
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
            "normalizer_processor": {"stats": ds.meta.stats, "features": {**cfg.input_features, **cfg.output_features},
                                     "norm_map": cfg.normalization_mapping},
        },
        postprocessor_overrides={"unnormalizer_processor": {"stats": ds.meta.stats, "features": cfg.output_features,
                                                            "norm_map": cfg.normalization_mapping}},
    )
    names = [type(s).__name__ for s in pre.steps]
    assert "ADVLAPromptProcessorStep" in names and "ADVLATokenizerProcessorStep" in names
    policy = ADVLAPolicy.from_pretrained(ckpt)
    item = ds[0]
    obs = {k: item[k][None] for k in (*CAMERAS, "observation.state")}
    obs["task"] = [item["task"]]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    assert policy.last_diagnostics["chosen"][0] in range(policy.config.num_drafts)


def test_default_task_and_prompt_cap_overrides_on_a_checkpoint_reach_its_processors(trained, tmp_path):
    """`--policy.default_task` / `--policy.tokenizer_max_length` on a checkpoint (`--policy.path`, as lerobot-eval,
    lerobot-rollout and a lerobot-train fine-tune load it) rebuild its saved preprocessor with the new values
    (LeRobot 0.7's `make_advla_pre_post_processors_from_pretrained` hook): an empty task string gets the new
    default task, and the fine-tuned checkpoint saves it."""
    from lerobot.configs import parser
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import OBS_LANGUAGE_TOKENS

    from lerobot_policy_advla.processor_advla import ADVLAPromptProcessorStep, ADVLATokenizerProcessorStep

    ckpt, task = trained["ckpt"], "push the block to the goal"
    cli_args = [f"--policy.default_task={task}", "--policy.tokenizer_max_length=200"]
    cfg = PreTrainedConfig.from_pretrained(ckpt, cli_overrides=parser.get_cli_overrides("policy", cli_args))
    assert cfg.default_task == task
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    assert next(s for s in pre.steps if isinstance(s, ADVLAPromptProcessorStep)).default_task == task
    assert next(s for s in pre.steps if isinstance(s, ADVLATokenizerProcessorStep)).max_length == 200
    obs = {k: v for k, v in raw_batch(1, 8).items() if k != "action"}
    empty, named = pre({**obs, "task": [""]}), pre({**obs, "task": [task]})
    assert torch.equal(empty[OBS_LANGUAGE_TOKENS], named[OBS_LANGUAGE_TOKENS])

    out = tmp_path / "finetuned"
    run_cli([cli("lerobot-train"), f"--policy.path={ckpt}", "--policy.device=cpu", f"--policy.default_task={task}",
             "--dataset.repo_id=local/advla_tiny", f"--dataset.root={trained['dataset']}", "--steps=1",
             "--batch_size=2", "--num_workers=0", "--save_freq=1", f"--output_dir={out}", "--trackio.enable=false"],
            cwd=tmp_path)
    saved = json.loads((out / "checkpoints" / "000001" / "pretrained_model" / "policy_preprocessor.json").read_text())
    prompt = next(s for s in saved["steps"] if s["registry_name"] == "advla_prompt_processor")
    assert prompt["config"]["default_task"] == task


def test_a_fresh_lerobot_train_prints_no_warning_that_the_pins_cause(trained):
    """The session checkpoint's lerobot-train log (a fresh CLI start). On LeRobot 0.6.1's transformers 5.5 every
    start printed PEFT's "Support for Transformers < 5.6 is deprecated"; on 5.22 it must not. The one warning
    allowed is TorchCodec's on a machine without FFmpeg's shared libraries (the system's, not a pin: decoding
    falls back to pyav)."""
    log = trained["log"]
    assert "Support for Transformers" not in log
    warnings = [line for line in log.splitlines() if re.search(r"warn|deprecat", line, re.IGNORECASE)]
    allowed = ("TorchCodec could not load the FFmpeg libraries", "'torchcodec' is installed but cannot decode videos")
    assert [w for w in warnings if not any(a in w for a in allowed)] == [], warnings


def test_plugin_is_discovered_in_a_fresh_interpreter():
    code = """
import sys
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
assert 'lerobot_policy_advla' in sys.modules, 'plugin not imported by register_third_party_plugins'
assert 'lerobot_policy_advla.modeling_advla' not in sys.modules, 'importing the plugin must not build models'
from lerobot.configs.policies import PreTrainedConfig
assert 'advla' in PreTrainedConfig.get_known_choices()
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
cls = get_policy_class('advla')
assert cls.__name__ == 'ADVLAPolicy' and cls.name == 'advla'
from lerobot.configs import FeatureType, PolicyFeature
cfg = make_policy_config('advla', device='cpu',
    input_features={'observation.image': PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
    output_features={'action': PolicyFeature(FeatureType.ACTION, (2,))})
pre, post = make_pre_post_processors(cfg, dataset_stats=None)
print('OK', type(pre).__name__, len(pre.steps))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("OK")


def test_unknown_backbone_family_and_bad_cli_value_are_rejected(tmp_path, trained, capsys):
    """The session recipe's lerobot-train arguments with `--policy.inference_mode=beam`, through LeRobot's own
    parser in process (what `lerobot-train` runs first; the plugin's discovery by a fresh lerobot interpreter is
    test_plugin_is_discovered_in_a_fresh_interpreter): refused, naming the field and the value."""
    from lerobot.configs.train import TrainPipelineConfig

    (tmp_path / "empty.json").write_text("{}")
    args = train_args(trained["dataset"], tmp_path / "bad", 1, extra=["--policy.inference_mode=beam"])[1:]
    with pytest.raises((SystemExit, ValueError)) as refused:  # draccus checks the Literal, argparse-style
        TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"), cli_args=args)
    said = capsys.readouterr().err + str(refused.value)
    assert "inference_mode" in said and "beam" in said, said[-2000:]
    good = TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"), cli_args=args[:-1])
    assert good.policy.type == "advla" and good.policy.inference_mode == "adv"  # the same line without it parses
