"""ADVLAConfig: CLI-facing defaults, validation messages, and draccus round trip."""

from __future__ import annotations

import pytest
import torch
from helpers import tiny_config
from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_advla import ADVLAConfig


def test_contract_defaults():
    cfg = ADVLAConfig()
    assert cfg.type == "advla"
    assert cfg.vlm_model_name == "tiny" and cfg.num_steps == 4 and cfg.inference_mode == "adv"
    assert cfg.selection == "argmin" and cfg.fm_loss_weight == 1.0 and cfg.fast_scale == 10.0
    assert cfg.push_to_hub is False  # lerobot-train must not demand a repo_id
    assert cfg.action_delta_indices == list(range(cfg.chunk_size)) and cfg.observation_delta_indices is None


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("inference_mode", "beam", "must be one of ['adv', 'diffusion', 'ar']"),
        ("selection", "best", "must be one of"),
        ("num_drafts", 0, "`num_drafts` must be > 0"),
        ("num_steps", -1, "`num_steps` must be > 0"),
        ("fm_loss_weight", -0.5, "`fm_loss_weight` must be >= 0"),
        ("fm_loss_weight", float("nan"), "`fm_loss_weight` must be >= 0"),
        ("expert_lr_scale", 0.0, "`expert_lr_scale` must be > 0"),
        ("expert_lr_scale", float("inf"), "`expert_lr_scale` must be > 0"),
        ("n_action_steps", 99, "`n_action_steps` must be <= `chunk_size`"),
        ("dtype", torch.float16, "`dtype` must be one of"),  # a torch.dtype the VLM does not take
        ("dtype", "bfloat16", "config.dtype must be a torch.dtype"),  # LeRobot's base check: Python takes no string
        ("action_codec", "fast_bpe", "`action_codec` must be one of"),
        ("vlm_model_name", "", "`vlm_model_name` must be"),
    ],
)
def test_bad_values_name_the_field_and_what_was_received(field, value, expected):
    with pytest.raises(ValueError) as err:
        ADVLAConfig(**{field: value})
    msg = str(err.value)
    assert expected in msg and (repr(value) in msg or str(value) in msg), msg


def test_kth_needs_enough_drafts():
    with pytest.raises(ValueError, match="selection_k"):
        ADVLAConfig(selection="kth", selection_k=5, num_drafts=4)


def test_missing_camera_is_rejected_at_validation():
    cfg = tiny_config()
    cfg.input_features = {k: v for k, v in cfg.input_features.items() if "image" not in k}
    with pytest.raises(ValueError, match="at least one camera"):
        cfg.validate_features()


def test_config_json_round_trip(tmp_path):
    cfg = tiny_config(num_drafts=6, selection="kth", selection_k=2, inference_mode="ar", default_task="push the T")
    cfg.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, ADVLAConfig)
    for name in ("num_drafts", "selection", "selection_k", "inference_mode", "default_task", "input_features",
                 "output_features", "normalization_mapping", "chunk_size"):
        assert getattr(loaded, name) == getattr(cfg, name), name
