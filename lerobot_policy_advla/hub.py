"""Hub side of ADVLA: the model card that `lerobot-train --policy.push_to_hub=true` uploads.

How a push works in LeRobot 0.6.1 (`lerobot_train.py` at the end of training, `PreTrainedPolicy.push_model_to_hub`):

    HfApi().create_repo(repo_id, exist_ok=True)                     network
    save_pretrained(tmp)  -> config.json, model.safetensors          (adapter_* files with --peft.*)
    self.generate_model_card(...) -> README.md                      <- ADVLAPolicy delegates to this module
    cfg.save_pretrained(tmp) -> train_config.json
    HfApi().upload_folder(tmp, allow_patterns=[*.safetensors, *.json, *.yaml, *.md])   network, one commit
    preprocessor.push_to_hub(repo_id), postprocessor.push_to_hub(repo_id)              same two calls each:
        policy_preprocessor.json + policy_preprocessor_step_<i>_normalizer_processor.safetensors (the stats),
        policy_postprocessor.json + policy_postprocessor_step_<i>_unnormalizer_processor.safetensors

The repo then has the layout of a `checkpoints/<step>/pretrained_model/` folder, so `--policy.path=<user>/<name>`
loads it in every LeRobot CLI (with the plugin installed).

The card says how to install the plugin, names the base VLM (`base_model` metadata, only for a Hub id), the
draft/verify settings, and the exact train, eval and rollout commands. It renders offline: nothing here makes a
network call. (LeRobot's own `generate_model_card` ends with `ModelCard.validate()`, which POSTs the card to
huggingface.co/api/validate-yaml; the Hub validates the metadata on upload anyway, so it is skipped here.)

Heavy imports (huggingface_hub, draccus, lerobot configs) are local to the functions.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .configuration_advla import TINY_BACKBONE, ADVLAConfig

if TYPE_CHECKING:
    from huggingface_hub import ModelCard
    from lerobot.configs.train import TrainPipelineConfig

PLUGIN_DIST = "lerobot_policy_advla"
PAPER_URL = "https://arxiv.org/abs/2603.18091"
_HUB_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")

# Policy fields that never belong on a reproduction command line: filled by the scripts from the dataset/env
# (features), per-machine (device), or set by the push flags below.
_NOT_ON_CLI = {"type", "input_features", "output_features", "device", "pretrained_path", "pretrained_revision",
               "push_to_hub", "repo_id", "use_peft"}
# Draft/verify settings shown in the card, in this order (all are inference-time: overridable at eval).
DRAFT_VERIFY_FIELDS = ("inference_mode", "num_drafts", "num_steps", "selection", "selection_k", "verify_score",
                       "adaptive_drafts", "draft_agreement", "coherence_threshold", "action_codec", "fast_scale",
                       "codec_num_bins", "max_action_tokens", "ar_invalid_fallback", "verify_rounds", "verify_keep", "renoise_time",
                       "verify_head", "verify_head_weight", "verify_lm")


@dataclass(frozen=True)
class BaseVLM:
    """What the card says about the backbone. `hub_id`: the VLM's Hub id when its pretrained weights were loaded."""

    name: str
    hub_id: str | None
    description: str


def describe_base_vlm(config: ADVLAConfig) -> BaseVLM:
    """Classify `config.vlm_model_name` by its spelling only (no Hub lookup, no filesystem access beyond a stat).

    EXAMPLE =>> "HuggingFaceTB/SmolVLM2-500M-Video-Instruct" -> hub_id set (becomes `base_model` metadata);
                "tiny" -> built-in random-init backbone; "/data/my_vlm" or "./vlm" -> a local folder, hub_id None.
    """
    name = config.vlm_model_name
    if name == TINY_BACKBONE:
        return BaseVLM(name, None, "the built-in `tiny` backbone (a random-init SmolVLM-architecture model built "
                                   "in code, offline; for tests and demos, not a pretrained VLM)")
    if _is_hub_id(name):
        if config.load_vlm_weights:
            return BaseVLM(name, name, f"[{name}](https://huggingface.co/{name}), pretrained weights")
        return BaseVLM(name, None, f"[{name}](https://huggingface.co/{name}), architecture only (random init)")
    return BaseVLM(name, None, f"a local folder `{name}` (not on the Hub: pass a Hub id to reproduce)")


def _is_hub_id(name: str | Path | None) -> bool:
    return bool(name) and bool(_HUB_REPO_ID.match(str(name))) and not Path(str(name)).exists()


def base_model_id(config: ADVLAConfig) -> str | None:
    """The card's `base_model`: the ADVLA policy this run fine-tuned (`--policy.path` on the Hub), else the VLM
    whose pretrained weights it started from, else None (tiny, random init, local folders)."""
    if _is_hub_id(config.pretrained_path):
        return str(config.pretrained_path)
    return describe_base_vlm(config).hub_id


def draft_verify_settings(config: ADVLAConfig) -> dict[str, Any]:
    """The inference-time knobs of the checkpoint, {field: value} in `DRAFT_VERIFY_FIELDS` order, then the drafter's."""
    return {**{name: getattr(config, name) for name in DRAFT_VERIFY_FIELDS}, **drafter_settings(config)}


# The masked-diffusion drafter's inference-time knobs, shown in the card when the checkpoint has that drafter.
MASKED_DRAFTER_FIELDS = ("mdm_steps", "mdm_num_bins", "mdm_temperature", "mdm_remask", "fusion_weight")


def drafter_settings(config: ADVLAConfig) -> dict[str, Any]:
    """`drafter` always; the masked drafter's settings only for a checkpoint that has its head (masked/both)."""
    drafter = getattr(config, "drafter", "flow")
    extra = {} if drafter == "flow" else {name: getattr(config, name) for name in MASKED_DRAFTER_FIELDS}
    return {"drafter": drafter, **extra}


def describe_drafter(config: ADVLAConfig) -> str:
    """The card's one-line description of who drafts (and what an eval run may switch to)."""
    return {
        "flow": "`flow`: the flow-matching expert (no masked-diffusion head: `--policy.drafter=flow` only)",
        "masked": "`masked`: masked discrete diffusion over action-bin tokens in the VLM (the checkpoint also has "
                  "the flow expert: `--policy.drafter=flow|masked|both` at eval)",
        "both": "`both`: flow-matching and masked-diffusion drafts pooled into one verification "
                "(`--policy.drafter=flow|masked|both` at eval)",
    }[getattr(config, "drafter", "flow")]


def policy_cli_overrides(config: ADVLAConfig) -> list[str]:
    """`--policy.<field>=<value>` for every field that differs from a default ADVLAConfig.

    Values are draccus-encoded, as the CLI parses them. Nested dataclass fields (e.g. `rtc_config`) become dotted
    flags, dicts and lists JSON. Features, device and hub fields are left out (the scripts or the flags set them).
    EXAMPLE =>> chunk_size=8 -> "--policy.chunk_size=8"; optimizer_betas=(0.9, 0.9) -> "--policy.optimizer_betas='[0.9, 0.9]'".
    """
    import dataclasses

    skip = set(_NOT_ON_CLI)
    if not config.is_tiny_backbone:
        skip |= {f.name for f in dataclasses.fields(config) if f.name.startswith("tiny_")}  # unused by a real VLM
    return [f"--policy.{k}={_cli_value(v)}" for k, v in _diff(config, ADVLAConfig()) if k.split(".")[0] not in skip]


def _diff(ours: Any, default: Any, prefix: str = ""):
    """(dotted name, encoded value) of the dataclass fields of `ours` that differ from `default` (may be None)."""
    import dataclasses

    import draccus

    for f in dataclasses.fields(ours):
        if not f.init:
            continue
        value = getattr(ours, f.name)
        base = getattr(default, f.name) if default is not None else _MISSING
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from _diff(value, base if dataclasses.is_dataclass(base) else None, f"{prefix}{f.name}.")
        elif base is _MISSING or draccus.encode(value) != draccus.encode(base):
            yield f"{prefix}{f.name}", draccus.encode(value)


_MISSING = object()


def _cli_value(value: Any) -> str:
    """A draccus-encoded value as the shell-quoted text of a CLI argument."""
    import json
    import shlex

    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (dict, list)):
        return shlex.quote(json.dumps(value))
    text = str(value)
    return text if re.fullmatch(r"[\w.+/:@%-]+", text) else shlex.quote(text)


def train_command(config: ADVLAConfig, cfg: TrainPipelineConfig | None, dataset_repo_id: str | None) -> str:
    """The `lerobot-train` command that reproduces this run (local paths replaced by placeholders)."""
    args = ["lerobot-train", "--policy.type=advla", *policy_cli_overrides(config)]
    args.append(f"--dataset.repo_id={dataset_repo_id or '<user>/<dataset>'}")
    if cfg is not None:
        if cfg.dataset.episodes:
            args.append(f"--dataset.episodes={_cli_value(list(cfg.dataset.episodes))}")
        if cfg.rename_map:
            args.append(f"--rename_map={_cli_value(dict(cfg.rename_map))}")
        args += [f"--steps={cfg.steps}", f"--batch_size={cfg.batch_size}"]
        if cfg.seed is not None:
            args.append(f"--seed={cfg.seed}")
        if cfg.peft is not None:
            import dataclasses

            args += [f"--peft.{k}={_cli_value(v)}" for k, v in dataclasses.asdict(cfg.peft).items() if v is not None]
        if cfg.env is not None:
            args += [f"--env.type={cfg.env.type}", *_env_task_args(cfg.env), f"--env_eval_freq={cfg.env_eval_freq}"]
    args += [f"--policy.device={config.device or 'cuda'}", "--output_dir=outputs/train/<run_name>"]
    if config.repo_id:
        args += ["--policy.push_to_hub=true", f"--policy.repo_id={config.repo_id}"]
    return _join(args)


def eval_command(config: ADVLAConfig, cfg: TrainPipelineConfig | None) -> str:
    """`lerobot-eval` on the pushed repo; the training env when the run had one, else a placeholder env."""
    args = ["lerobot-eval", f"--policy.path={config.repo_id or '<user>/<policy_repo>'}"]
    env = cfg.env if cfg is not None else None
    if env is not None:
        args += [f"--env.type={env.type}", *_env_task_args(env)]
    else:
        args += ["--env.type=<env_type>", "--env.task=<task>"]
    args += ["--eval.n_episodes=50", "--eval.batch_size=1", f"--policy.device={config.device or 'cuda'}",
             f"--policy.inference_mode={config.inference_mode}", f"--policy.num_drafts={config.num_drafts}"]
    return _join(args)


def _env_task_args(env) -> list[str]:
    task = getattr(env, "task", None)
    return [f"--env.task={_cli_value(task)}"] if task else []


def _join(args: list[str]) -> str:
    """One argument per line, joined with shell continuations."""
    return " \\\n  ".join(args)


def card_context(
    config: ADVLAConfig,
    dataset_repo_id: str | None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta=None,
) -> dict[str, Any]:
    """Everything the template renders: LeRobot's `_build_card_context` plus the ADVLA sections."""
    from lerobot.policies.pretrained import _build_card_context

    from . import __version__

    context = _build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    vlm = describe_base_vlm(config)
    context.update(
        plugin_dist=PLUGIN_DIST,
        plugin_version=__version__,
        paper_url=PAPER_URL,
        policy_repo_id=config.repo_id,
        dataset_repo_id=dataset_repo_id,
        base_vlm=vlm,
        draft_verify=draft_verify_settings(config),
        chunk_size=config.chunk_size,
        n_action_steps=config.n_action_steps,
        fm_loss_weight=config.fm_loss_weight,
        drafter=describe_drafter(config),
        mdm_loss_weight=None if config.drafter == "flow" else config.mdm_loss_weight,
        head_loss_weight=None if getattr(config, "verify_head", "none") == "none" else config.verify_head_loss_weight,
        dtype=config.dtype,
        use_peft=bool(cfg is not None and cfg.peft is not None) or config.use_peft,
        train_command=train_command(config, cfg, dataset_repo_id),
        eval_command=eval_command(config, cfg),
        default_task=config.default_task,
    )
    return context


def generate_model_card(
    config: ADVLAConfig,
    dataset_repo_id: str | None,
    *,
    license: str | None = None,
    tags: list[str] | None = None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta=None,
) -> ModelCard:
    """The ADVLA model card (metadata + markdown), rendered offline from the config alone (no model needed).

    Metadata: license (apache-2.0 by default), library_name=lerobot, pipeline_tag=robotics, tags (+ robotics,
    lerobot, advla, vision-language-action), datasets, and base_model (`base_model_id`).
    """
    from huggingface_hub import ModelCard, ModelCardData

    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "advla", "vision-language-action"}),
        model_name="advla",
        datasets=dataset_repo_id,
        base_model=base_model_id(config),
    )
    context = card_context(config, dataset_repo_id, cfg=cfg, dataset_meta=dataset_meta)
    return ModelCard.from_template(card_data, template_str=MODEL_CARD_TEMPLATE, **context)


MODEL_CARD_TEMPLATE = """---
{{ card_data }}
---

# ADVLA (Action Draft and Verify){% if policy_repo_id %}: `{{ policy_repo_id }}`{% endif %}

[ADVLA]({{ paper_url }}) is a vision-language-action policy built on one VLM. A flow-matching action expert,
conditioned on the VLM's final hidden states, **drafts** M candidate action chunks in a few Euler steps; each
draft is written as *Textual FAST* text (quantized DCT coefficients as numbers) and the **same VLM verifies**
all drafts in one batched pass over the cached prompt. The draft with the lowest perplexity is executed.

This checkpoint was trained with [LeRobot](https://github.com/huggingface/lerobot) and the `{{ plugin_dist }}`
plugin (version {{ plugin_version }}).

## Install

ADVLA is a LeRobot policy plugin: install it wherever this policy is loaded (`--policy.type=advla` and
`--policy.path=...` only resolve when it is installed).

```bash
pip install {{ plugin_dist }}            # pin this checkpoint's version: pip install {{ plugin_dist }}=={{ plugin_version }}
```
{% if use_peft %}
This checkpoint is a PEFT (LoRA) adapter: also `pip install "{{ plugin_dist }}[peft]"`. LeRobot loads it on top of
the base policy named in `adapter_config.json` (`base_model_name_or_path`), which must be reachable where it is
loaded (a Hub repo id, or the same local path).
{% endif %}
## Model details

- **Base VLM:** {{ base_vlm.description }}
- **Action chunk:** {{ chunk_size }} steps predicted, {{ n_action_steps }} executed per query
- **Training loss:** L = L_AR + {{ fm_loss_weight }} * L_FM{% if mdm_loss_weight is not none %} + {{ mdm_loss_weight }} * L_MDM{% endif %}{% if head_loss_weight is not none %} + {{ head_loss_weight }} * L_head (learned verification head){% endif %} (one VLM forward)
- **Drafter:** {{ drafter }}
- **Precision:** `{{ dtype }}`
{% if robot_type %}- **Robot type:** `{{ robot_type }}`
{% endif %}{% if cameras %}- **Cameras:** {% for camera in cameras %}`{{ camera }}`{% if not loop.last %}, {% endif %}{% endfor %}
{% endif %}{% if default_task %}- **Default task** (used when the env gives none): "{{ default_task }}"
{% endif %}
## Draft and verify settings

These are inference-time settings: override any of them at evaluation, e.g. `--policy.num_drafts=16` or
`--policy.inference_mode=diffusion` (one unverified draft) or `--policy.inference_mode=ar` (decode the action text).

| Setting | Value |
| --- | --- |
{% for name, value in draft_verify.items() %}| `{{ name }}` | `{{ value }}` |
{% endfor %}
{% if input_features or output_features %}
## Inputs & outputs
{% if input_features %}
| Input | Type | Shape |
| --- | --- | --- |
{% for name, feature in input_features.items() %}| `{{ name }}` | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% endif %}{% if output_features %}
| Output | Type | Shape |
| --- | --- | --- |
{% for name, feature in output_features.items() %}| `{{ name }}` | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% endif %}{% endif %}
{% if dataset %}
## Training data

- **Dataset:** [{{ dataset.repo_id }}](https://huggingface.co/datasets/{{ dataset.repo_id }}), {{ dataset.episodes }} episodes, {{ dataset.frames }} frames at {{ dataset.fps }} FPS
{% if dataset.tasks %}- **Tasks:** {% for task in dataset.tasks %}"{{ task }}"{% if not loop.last %}, {% endif %}{% endfor %}
{% endif %}{% endif %}
{% if training %}
## Training configuration

| Setting | Value |
| --- | --- |
| Steps | {{ training.steps }} |
| Batch size (per process) | {{ training.batch_size }} |
{% if training.optimizer %}| Optimizer | {{ training.optimizer }} |
{% endif %}{% if training.lr %}| Learning rate | {{ training.lr }} |
{% endif %}{% if training.seed is not none %}| Seed | {{ training.seed }} |
{% endif %}| LeRobot version | {{ training.lerobot_version }} |
| Plugin version | {{ plugin_version }} |
{% endif %}
## Train

The command that produced this checkpoint (the full config is `train_config.json` in this repo):

```bash
{{ train_command }}
```

## Evaluate

```bash
{{ eval_command }}
```

## Run on a robot

```bash
lerobot-rollout \\
  --strategy.type=base \\
  --robot.type={{ robot_type | default("<your_robot_type>", true) }} \\
  --policy.path={{ policy_repo_id | default("<user>/<policy_repo>", true) }} \\
  --task="{% if dataset and dataset.tasks %}{{ dataset.tasks[0] }}{% else %}<your task>{% endif %}" \\
  --duration=60
```

After each chunk, `policy.last_diagnostics` holds the per-draft perplexities, the chosen draft and the margin.

## Citation

If you use this policy, cite ADVLA (Zhao et al., 2026, [arXiv:2603.18091]({{ paper_url }})) and LeRobot:

```bibtex
@misc{cadene2024lerobot,
    author = {Cadene, Remi and Alibert, Simon and Soare, Alexander and Gallouedec, Quentin and Zouitine, Adil and Palma, Steven and Kooijmans, Pepijn and Aractingi, Michel and Shukor, Mustafa and Aubakirova, Dana and Russi, Martino and Capuano, Francesco and Pascal, Caroline and Choghari, Jade and Moss, Jess and Wolf, Thomas},
    title = {LeRobot: State-of-the-art Machine Learning for Real-World Robotics in Pytorch},
    howpublished = "\\url{https://github.com/huggingface/lerobot}",
    year = {2024}
}
```
"""
