"""Clear errors for checkpoints that cannot be what the caller thinks they are.

- a checkpoint of another policy type (`config.json` says `act`, `smolvla`, ...) handed to `ADVLAPolicy`;
- a `model.safetensors` that cannot be read (truncated by an interrupted copy or download, or not safetensors);
- processors of one checkpoint driving the policy of another: the input-check step of the preprocessor records
  the signature of the policy it was saved with (`processor_signature`) and passes it along with every batch;
  the policy compares it with its own before it runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SIGNATURE_KEY = "advla_processor_signature"  # complementary data written by advla_input_check_processor


def processor_signature(config: Any) -> str:
    """What the preprocessor's steps and the policy's weights must agree on, as one short string."""
    state = config.robot_state_feature.shape[0] if config.robot_state_feature else None
    action = config.action_feature.shape[0] if config.action_feature else None
    return (f"cameras={sorted(config.image_features)} state={state} action={action} "
            f"vlm={config.vlm_model_name} state_bins={config.state_bins} action_frame={config.action_frame}")


def check_processor_signature(batch: dict, config: Any) -> None:
    """Raise when the batch was prepared by the processors of a policy with another signature."""
    seen = batch.get(SIGNATURE_KEY)
    if isinstance(seen, (list, tuple)):  # collated
        seen = seen[0] if seen else None
    if seen is None:  # processors saved before signatures existed, or a hand-built batch: nothing to compare
        return
    own = processor_signature(config)
    if seen != own:
        raise ValueError(
            "This batch was prepared by the processors of another checkpoint. Expected processors saved with this "
            f"policy ({own}); received a batch from processors saved with ({seen}). Load both from the same folder: "
            "make_pre_post_processors(policy.config, pretrained_path=<the policy's pretrained_model folder>). (A "
            "--policy.* override of one of these fields at evaluation time gives the same mismatch: the saved "
            "processors keep the training value, so set it at training time.)"
        )


def check_is_advla_checkpoint(path: str | Path, **hub_kwargs) -> None:
    """Raise when `config.json` names another policy type (before LeRobot builds ADVLA from a foreign config)."""
    local = Path(path) / "config.json"
    if local.is_file():
        ptype = json.loads(local.read_text()).get("type")
    else:
        from lerobot.configs.policies import PreTrainedConfig

        ptype = PreTrainedConfig.from_pretrained(path, **hub_kwargs).type
    if ptype != "advla":
        raise ValueError(
            f"{path} holds a {ptype!r} policy checkpoint, not an ADVLA one (expected config.json type 'advla', "
            f"received {ptype!r}). Load it with its own class (lerobot.policies.factory.get_policy_class({ptype!r})"
            ".from_pretrained(...), or `--policy.path` without `--policy.type=advla`), or point at a checkpoint trained "
            "with --policy.type=advla (<output_dir>/checkpoints/<step>/pretrained_model)."
        )


def unreadable_weights_error(path: str | Path, err: Exception) -> ValueError:
    weights = Path(path) / "model.safetensors"
    size = f"{weights.stat().st_size} bytes" if weights.is_file() else "not a local file"
    return ValueError(
        f"{weights} cannot be read as safetensors ({err}; {size}). Expected the complete file lerobot-train saved; "
        "received a truncated or corrupt one (an interrupted copy or download?). Copy it again from the training "
        "run's checkpoints/<step>/pretrained_model, or re-download it (force_download=True for a Hub repo)."
    )
