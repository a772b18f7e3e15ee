"""Garbage in, clear errors out: non-finite observations, broken or foreign checkpoints, mixed-up processors.

Each test was seen failing before its fix: an all-NaN state was binned into the prompt and gave finite actions;
a truncated model.safetensors raised safetensors' "incomplete metadata, file not fully covered"; an ACT
checkpoint raised AttributeError "'ACTConfig' object has no attribute 'vlm_model_name'"; another checkpoint's
processors drove the policy silently.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from helpers import ACTION_DIM, CAMERAS, STATE_DIM, tiny_config
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_advla.modeling_advla import ADVLAPolicy


def stats(state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM) -> dict:
    out = {}
    for key, dim in ((OBS_STATE, state_dim), (ACTION, action_dim)):
        lo, hi = -torch.ones(dim), torch.ones(dim)
        out[key] = {"min": lo, "max": hi, "q01": lo, "q99": hi, "mean": 0 * lo, "std": hi}
    return out


def save_checkpoint(path, **overrides):
    """An untrained tiny ADVLA checkpoint with its processors, in lerobot-train's pretrained_model layout."""
    cfg = tiny_config(**overrides)
    torch.manual_seed(0)
    ADVLAPolicy(cfg).save_pretrained(path)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats())
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


def observation(**replace) -> dict:
    g = torch.Generator().manual_seed(0)
    obs = {k: torch.rand(1, *s, generator=g) for k, s in CAMERAS.items()}
    obs[OBS_STATE] = torch.rand(1, STATE_DIM, generator=g) * 2 - 1
    obs["task"] = ["pick up the red cube"]
    return {**obs, **replace}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return save_checkpoint(tmp_path_factory.mktemp("garbage") / "advla")


@pytest.fixture(scope="module")
def loaded(checkpoint):
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    return ADVLAPolicy.from_pretrained(checkpoint), pre, post


def test_clean_observation_gives_an_action(loaded):
    policy, pre, post = loaded
    policy.reset()
    assert torch.isfinite(post(policy.select_action(pre(observation())))).all()


@pytest.mark.parametrize("fill", [float("nan"), float("inf")])
def test_non_finite_state_is_refused_not_binned_into_the_prompt(loaded, fill):
    policy, pre, _ = loaded
    obs = observation(**{OBS_STATE: torch.full((1, STATE_DIM), fill)})
    with pytest.raises(ValueError, match=r"`observation\.state` holds 4 non-finite value\(s\).*Expected finite.*Fix the source"):
        pre(obs)


def test_non_finite_pixels_are_refused(loaded):
    policy, pre, _ = loaded
    key = next(iter(CAMERAS))
    img = observation()[key].clone()
    img[0, 0, :2, :3] = float("nan")
    with pytest.raises(ValueError, match=rf"`{key}` holds 6 non-finite value\(s\).*batch row\(s\) \[0\]"):
        pre(observation(**{key: img}))


def test_truncated_weights_say_the_file_is_truncated_and_how_to_fix_it(checkpoint, tmp_path):
    broken = tmp_path / "truncated"
    shutil.copytree(checkpoint, broken)
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"model\.safetensors cannot be read.*truncated or corrupt.*Copy it again"):
        ADVLAPolicy.from_pretrained(broken)


def test_checkpoint_of_another_policy_type_is_named_as_such(tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    cfg = tiny_config()
    act = ACTConfig(device="cpu", input_features=cfg.input_features, output_features=cfg.output_features,
                    dim_model=32, n_heads=2, dim_feedforward=32, n_encoder_layers=1, n_decoder_layers=1,
                    pretrained_backbone_weights=None)
    ACTPolicy(act).save_pretrained(tmp_path / "act")
    assert json.loads((tmp_path / "act" / "config.json").read_text())["type"] == "act"
    with pytest.raises(ValueError, match=r"holds a 'act' policy checkpoint, not an ADVLA one.*get_policy_class\('act'\)"):
        ADVLAPolicy.from_pretrained(tmp_path / "act")


def test_processors_of_another_checkpoint_are_refused_by_the_policy(loaded, tmp_path):
    """Same cameras and widths, another prompt (state_bins): the batch looks fine but means something else."""
    policy, _, _ = loaded
    other = save_checkpoint(tmp_path / "other", state_bins=64)
    other_pre, _ = make_pre_post_processors(PreTrainedConfig.from_pretrained(other), pretrained_path=str(other))
    policy.reset()
    with pytest.raises(ValueError, match=r"prepared by the processors of another checkpoint.*state_bins=256.*"
                                         r"state_bins=64.*pretrained_path="):
        policy.select_action(other_pre(observation()))
