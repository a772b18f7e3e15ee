"""Pre/post-processing pipelines of ADVLA (`make_advla_pre_post_processors`) and its registered steps.

Pre:  rename_observations_processor -> to_batch_processor -> advla_input_check_processor -> normalizer_processor
      (advla_chunk_relative_actions before the normalizer; a pass-through unless action_frame="chunk_relative")
      -> advla_prompt_processor ("Task: <task>, State: <256-bin ints>;\\nAction: ")
      -> advla_tokenizer_processor (left-padded prompt ids) -> device_processor
Post: unnormalizer_processor -> advla_chunk_absolute_actions -> device_processor (cpu)

The stock step names are kept so LeRobot's CLIs can override them by name. Action targets are rendered as
text inside the model (the training loss and the verifier share one code path).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

from .checkpoint_checks import SIGNATURE_KEY, processor_signature
from .configuration_advla import TINY_BACKBONE, ADVLAConfig
from .relative_actions import make_relative_action_steps
from .envs import FeatureMismatchError, rename_map_hint

PROMPT_KEY = "advla_prompt"


def state_to_bins(state: torch.Tensor, bins: int) -> torch.Tensor:
    """Normalized state (B, S) in [-1, 1] -> integers 0..bins-1 (B, S); values outside are clipped."""
    idx = torch.floor((state.float().clamp(-1.0, 1.0) + 1.0) / 2.0 * bins).long()
    return idx.clamp(0, bins - 1)


def format_prompt(task: str, state_bins: list[int] | None) -> str:
    """Convention: ``Task: <instruction>, State: <ints>;\\nAction: `` (pi0-FAST / pi0.5 style)."""
    text = " ".join(task.strip().replace("_", " ").split())
    if state_bins is None:
        return f"Task: {text};\nAction: "
    return f"Task: {text}, State: {' '.join(map(str, state_bins))};\nAction: "


def _check_finite(key: str, value: Any) -> None:
    if not isinstance(value, torch.Tensor) or not value.is_floating_point():
        return  # uint8 images, or not a tensor yet (the other checks and steps speak to those)
    bad = ~torch.isfinite(value)
    if bad.any():
        rows = torch.nonzero(bad.reshape(bad.shape[0], -1).any(1)).flatten().tolist() if bad.ndim > 1 else [0]
        sample = value.reshape(-1)[bad.reshape(-1)][:4].tolist()
        raise ValueError(
            f"`{key}` holds {int(bad.sum())} non-finite value(s) of {value.numel()} (e.g. {sample}) in batch "
            f"row(s) {rows[:8]}. Expected finite numbers: a NaN/inf {'state' if key == OBS_STATE else 'image'} "
            "would be turned into a plausible prompt or image and give plausible-looking actions. Fix the source "
            "(a sensor, driver or camera read that failed, an uninitialized buffer) or skip this frame."
        )


@ProcessorStepRegistry.register(name="advla_input_check_processor")
@dataclass
class ADVLAInputCheckProcessorStep(ProcessorStep):
    """Fails early, with the fix in the message, when a batch does not match the policy's features.

    Checks that every camera and the state are present with the expected width, that they hold only finite
    numbers (a NaN state would otherwise be binned into the prompt as a plausible state and give plausible
    actions), and that an `action` (when present, i.e. in training) has the width of the action feature (and of
    its normalization stats). `signature` (`checkpoint_checks.processor_signature` of the policy these steps
    were made for) travels with every batch, so the policy can refuse processors of another checkpoint.
    """

    image_keys: list[str] = field(default_factory=list)
    state_dim: int | None = None
    action_dim: int | None = None
    signature: str | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        obs = transition.get(TransitionKey.OBSERVATION) or {}
        missing = [k for k in self.image_keys if k not in obs]
        if missing:
            cams = sorted(k for k in obs if "image" in k)
            hint = rename_map_hint(missing, [k for k in cams if k not in self.image_keys])
            fix = (f"Map the observation's keys onto the policy's with {hint}." if hint else
                   "The observation has no other camera to map onto them (--rename_map): run the checkpoint where "
                   "all of its cameras exist, or train a policy on this env's cameras.")
            raise FeatureMismatchError(
                f"Missing camera(s) {missing}: the policy expects {self.image_keys}, the observation has {cams}. {fix}"
            )
        if self.state_dim is not None:
            state = obs.get(OBS_STATE)
            if state is None:
                raise KeyError(f"Missing `{OBS_STATE}` (expected width {self.state_dim}). Observation keys: {sorted(obs)}.")
            if state.shape[-1] != self.state_dim:
                raise ValueError(
                    f"`{OBS_STATE}` has width {state.shape[-1]}, but the policy (and its normalization stats) expect "
                    f"{self.state_dim}: the checkpoint was trained for another robot/env. Run it where the state is "
                    f"{self.state_dim}-D, or train a policy on data from this env."
                )
        for key in [*self.image_keys, *([OBS_STATE] if self.state_dim is not None else [])]:
            _check_finite(key, obs[key])
        action = transition.get(TransitionKey.ACTION)
        if self.action_dim is not None and isinstance(action, torch.Tensor) and action.shape[-1] != self.action_dim:
            raise ValueError(
                f"`action` has width {action.shape[-1]}, but the policy's action feature and normalization stats "
                f"have width {self.action_dim}. Train a new policy on this dataset, or select matching dims."
            )
        if self.signature is not None:
            transition = transition.copy()
            transition[TransitionKey.COMPLEMENTARY_DATA] = {
                **(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}), SIGNATURE_KEY: self.signature}
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"image_keys": list(self.image_keys), "state_dim": self.state_dim, "action_dim": self.action_dim,
                "signature": self.signature}

    def transform_features(self, features):
        return features


@ProcessorStepRegistry.register(name="advla_prompt_processor")
@dataclass
class ADVLAPromptProcessorStep(ProcessorStep):
    """Writes the prompt (task + normalized state as bins) into complementary data under `advla_prompt`.

    Must run after the normalizer (the state bins assume [-1, 1]). An empty task raises, unless
    `default_task` is set (for envs such as PushT that give no instruction).
    """

    task_key: str = "task"
    state_bins: int = 256
    use_state: bool = True
    default_task: str | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        comp = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        obs = transition.get(TransitionKey.OBSERVATION) or {}
        tasks = comp.get(self.task_key)
        state = obs.get(OBS_STATE) if self.use_state else None
        if self.use_state and state is None:
            raise KeyError(
                f"ADVLA's prompt needs `{OBS_STATE}` but the observation has {sorted(obs)}. Provide the state "
                "(or map it with --rename_map)."
            )
        batch = state.shape[0] if state is not None else (len(tasks) if isinstance(tasks, list) else 1)
        tasks = self._tasks(tasks, batch)
        bins = state_to_bins(state, self.state_bins).tolist() if state is not None else [None] * batch
        comp[PROMPT_KEY] = [format_prompt(t, s) for t, s in zip(tasks, bins, strict=True)]
        transition[TransitionKey.COMPLEMENTARY_DATA] = comp
        return transition

    def _tasks(self, tasks: Any, batch: int) -> list[str]:
        if tasks is None:
            tasks = [""] * batch
        if isinstance(tasks, str):
            tasks = [tasks] * batch
        tasks = [str(t) for t in tasks]
        if len(tasks) != batch:
            raise ValueError(f"Got {len(tasks)} task strings for a batch of {batch}.")
        out = []
        for t in tasks:
            if not t.strip():
                if not self.default_task:
                    raise ValueError(
                        "Empty task string: ADVLA is language-conditioned. Give every episode a task "
                        "(dataset `task`, `--task` for rollout) or set --policy.default_task=\"...\" for envs "
                        "that provide none (e.g. PushT). A saved checkpoint keeps the value it was created with "
                        "(lerobot-train --policy.default_task=...): this step's `default_task` in "
                        "policy_preprocessor.json."
                    )
                t = self.default_task
            out.append(t)
        return out

    def get_config(self) -> dict[str, Any]:
        return {"task_key": self.task_key, "state_bins": self.state_bins, "use_state": self.use_state,
                "default_task": self.default_task}

    def transform_features(self, features):
        return features


TOKENIZER_ARTIFACT = "advla_tokenizer"  # the tokenizer's folder inside a checkpoint (`save_artifacts`)


@ProcessorStepRegistry.register(name="advla_tokenizer_processor")
@dataclass
class ADVLATokenizerProcessorStep(ProcessorStep):
    """Tokenizes `advla_prompt` with the backbone's tokenizer into left-padded ids and a bool mask.

    Where the tokenizer comes from: `tokenizer_dir` when set (the `advla_tokenizer/` folder a saved pipeline
    ships, LeRobot's `save_artifacts`: `save_pretrained` writes the tokenizer there and the loader points this
    field at it), else `vlm_model_name` (``tiny`` is built in code and is not shipped; a Hub id or folder goes
    through AutoTokenizer). A checkpoint saved this way tokenizes without the original VLM folder or Hub id.
    The family's `backbone.PromptFraming` is applied here (Gemma / PaliGemma: BOS before the prompt) and saved
    with the step as `prepend_bos` (None, in pipelines saved before the field existed: read from the family of
    `vlm_model_name`); image start/end tokens are the backbone's (`embed_images`), since the images' embeddings
    go straight into the sequence.
    """

    vlm_model_name: str = "tiny"
    max_length: int = 160
    tokenizer_dir: str | None = None
    prepend_bos: bool | None = None
    _tokenizer: Any = field(default=None, init=False, repr=False)
    _framing: Any = field(default=None, init=False, repr=False)

    @property
    def tokenizer(self):
        if self._tokenizer is None:
            from .backbone import build_tokenizer

            self._tokenizer = build_tokenizer(self.tokenizer_dir or self.vlm_model_name)
        return self._tokenizer

    @property
    def framing(self):
        if self._framing is None:
            from .backbone import PromptFraming, prompt_framing

            self._framing = (prompt_framing(self.vlm_model_name) if self.prepend_bos is None
                             else PromptFraming(bos=self.prepend_bos))
        return self._framing

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        from .scoring import pad_sequences

        transition = transition.copy()
        comp = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        prompts = comp.get(PROMPT_KEY)
        if prompts is None:
            raise KeyError(f"No `{PROMPT_KEY}` in the transition: `advla_prompt_processor` must run before this step.")
        seqs = self.tokenizer(list(prompts), add_special_tokens=False)["input_ids"]
        if self.framing.bos:
            seqs = [[self.tokenizer.bos_token_id, *s] for s in seqs]
        longest = max(len(s) for s in seqs)
        if longest > self.max_length:
            raise ValueError(
                f"A prompt has {longest} tokens, more than tokenizer_max_length={self.max_length}: "
                f"{prompts[[len(s) for s in seqs].index(longest)]!r}. Raise --policy.tokenizer_max_length."
            )
        ids, mask = pad_sequences(seqs, self.tokenizer.pad_token_id, side="left", device="cpu")
        obs = dict(transition.get(TransitionKey.OBSERVATION) or {})
        obs[OBS_LANGUAGE_TOKENS] = ids
        obs[OBS_LANGUAGE_ATTENTION_MASK] = mask
        transition[TransitionKey.OBSERVATION] = obs
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"vlm_model_name": self.vlm_model_name, "max_length": self.max_length,
                "tokenizer_dir": self.tokenizer_dir, "prepend_bos": self.framing.bos}

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """Ship the tokenizer in the checkpoint (`advla_tokenizer/`), except the code-built ``tiny`` one."""
        if self.vlm_model_name == TINY_BACKBONE and self.tokenizer_dir is None:
            return {}
        from pathlib import Path

        self.tokenizer.save_pretrained(Path(save_directory) / TOKENIZER_ARTIFACT)
        return {"tokenizer_dir": TOKENIZER_ARTIFACT}

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        obs[OBS_LANGUAGE_TOKENS] = PolicyFeature(type=FeatureType.LANGUAGE, shape=(self.max_length,))
        obs[OBS_LANGUAGE_ATTENTION_MASK] = PolicyFeature(type=FeatureType.LANGUAGE, shape=(self.max_length,))
        return features


_QUANTILE_KEYS = {"QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}
logger = logging.getLogger(__name__)


def widen_degenerate_quantiles(stats: dict | None, config: ADVLAConfig) -> dict | None:
    """Stats whose quantile range collapsed to a point on a dimension that does vary get min/max there instead.

    LeRobot 0.6.1 aggregated a dataset's quantiles as the frame-weighted mean of per-episode quantiles (0.7
    aggregates them correctly, but stats.json files written by 0.6.1 keep the old values). A dimension that is
    constant within each episode but differs between episodes (a gripper held open in one task and closed in
    another) then gets q01 == q99 (e.g. both 0.22 for episodes at -1 and +1), and the quantile normalizer
    divides by its 1e-8 epsilon: the values become ~1e8, training losses ~1e15, silently. For such
    dimensions (quantile range <= 1e-6 while max - min > 1e-6) the range is taken from min/max, with one warning
    line; a dimension that is truly constant (min == max) is left as it is. Returns a new dict (or None).
    """
    if stats is None:
        return None
    features = {**config.input_features, **config.output_features}
    out = dict(stats)
    for key, feature in features.items():
        mode = config.normalization_mapping.get(getattr(feature.type, "value", str(feature.type)))
        keys = _QUANTILE_KEYS.get(getattr(mode, "value", str(mode)))
        s = stats.get(key)
        if keys is None or s is None or not all(k in s for k in (*keys, "min", "max")):
            continue
        lo, hi, mn, mx = (np.asarray(torch.as_tensor(s[k]).double()) for k in (*keys, "min", "max"))
        bad = (hi - lo <= 1e-6) & (mx - mn > 1e-6)
        if not bad.any():
            continue
        dims = np.flatnonzero(bad).tolist()
        logger.warning(
            "%s: %s..%s collapse to one value on dimension(s) %s although the data spans min..max there (stats "
            "written by LeRobot 0.6.1, which averaged per-episode quantiles: a dimension constant per episode "
            "does this); normalizing those dimension(s) by min/max instead.", key, keys[0], keys[1], dims,
        )
        fixed = dict(s)
        for k, replacement in zip(keys, (mn, mx), strict=True):
            like = torch.as_tensor(s[k])
            value = torch.as_tensor(np.where(bad, replacement, np.asarray(like.double())), dtype=like.dtype)
            fixed[k] = value.numpy() if isinstance(s[k], np.ndarray) else value
        out[key] = fixed
    return out


def make_advla_pre_post_processors(
    config: ADVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    """LeRobot's processor factory for `--policy.type=advla`."""
    steps = make_default_policy_processor_steps(config, widen_degenerate_quantiles(dataset_stats, config))
    # Always present (pass-through when disabled) so every checkpoint's pipeline has the same shape.
    to_relative, to_absolute = make_relative_action_steps(
        enabled=config.action_frame == "chunk_relative", n_action_steps=config.n_action_steps
    )
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        ADVLAInputCheckProcessorStep(
            image_keys=list(config.image_features),
            state_dim=config.robot_state_feature.shape[0] if config.robot_state_feature else None,
            action_dim=config.action_feature.shape[0] if config.action_feature else None,
            signature=processor_signature(config),
        ),
        to_relative,  # raw units, before the normalizer (its stats must be delta stats when enabled)
        steps.normalize,  # before the prompt: the state text is the normalized state in bins
        ADVLAPromptProcessorStep(
            state_bins=config.state_bins,
            use_state=config.robot_state_feature is not None,
            default_task=config.default_task,
        ),
        ADVLATokenizerProcessorStep(vlm_model_name=config.vlm_model_name, max_length=config.tokenizer_max_length),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, to_absolute, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


# Prompt settings of the active config that a saved pipeline is rebuilt with (step registry name -> config
# field per step field). Only what changes the text or its cap, never what the weights were trained against
# (state_bins, the cameras, the backbone: the input check's signature refuses those).
PROMPT_OVERRIDES = {
    "advla_prompt_processor": {"default_task": "default_task"},
    "advla_tokenizer_processor": {"max_length": "tokenizer_max_length"},
}
# Runtime settings of the active config that a saved postprocessor is rebuilt with: the absolute-action step
# counts `n_action_steps` per-step actions per chunk anchor, which must be the count the policy's queue runs
# with now (`--policy.n_action_steps=2` on a checkpoint saved with 4), not the one saved in the JSON.
RUNTIME_POST_OVERRIDES = {
    "advla_chunk_absolute_actions": {"n_action_steps": "n_action_steps"},
}


def make_advla_pre_post_processors_from_pretrained(
    config: ADVLAConfig,
    pretrained_path,
    *,
    dataset_stats: dict | None = None,
    dataset_meta=None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    **load_options: Any,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    """LeRobot's hook for loading a checkpoint's processors (`make_pre_post_processors(..., pretrained_path=)`).

    The saved pipelines are loaded with the active config's prompt settings over the saved ones
    (`PROMPT_OVERRIDES`: `--policy.default_task`, `--policy.tokenizer_max_length` on a checkpoint reach the
    prompt), with its `n_action_steps` in the absolute-action post step (`RUNTIME_POST_OVERRIDES`, set on the
    loaded step: the chunk anchor is kept for as many per-step actions as the policy's queue holds now), and
    with stats handed in as normalizer overrides (fine-tuning on a new dataset: `lerobot-train --policy.path=`)
    passed through `widen_degenerate_quantiles` as a fresh pipeline's are. Explicit overrides win over the
    config's values. `dataset_stats` / `dataset_meta` are not used: a saved
    pipeline takes new stats only as normalizer overrides, as LeRobot's own loader does.
    """
    from copy import deepcopy

    from lerobot.processor.factory import load_pretrained_policy_processors

    pre = deepcopy(preprocessor_overrides or {})
    post = deepcopy(postprocessor_overrides or {})
    for step, fields in PROMPT_OVERRIDES.items():
        pre[step] = {name: getattr(config, attr) for name, attr in fields.items()} | pre.get(step, {})
    for overrides, step in ((pre, "normalizer_processor"), (post, "unnormalizer_processor")):
        if overrides.get(step, {}).get("stats") is not None:
            overrides[step] = {**overrides[step], "stats": widen_degenerate_quantiles(overrides[step]["stats"], config)}
    load_options.setdefault("trust_remote_code", getattr(config, "trust_remote_code", False))
    explicit = {step: set(fields) for step, fields in post.items()}  # the caller's own post overrides win
    preprocessor, postprocessor = load_pretrained_policy_processors(
        pretrained_path, preprocessor_overrides=pre, postprocessor_overrides=post, **load_options)
    # Set on the loaded steps rather than passed as overrides: a pipeline saved without the step still loads.
    for step in postprocessor.steps:
        name = getattr(type(step), "_registry_name", None)
        for field_name, attr in RUNTIME_POST_OVERRIDES.get(name, {}).items():
            if field_name not in explicit.get(name, set()):
                setattr(step, field_name, getattr(config, attr))
    return preprocessor, postprocessor
