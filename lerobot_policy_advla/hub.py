"""Hub side of ADVLA: the model card that `lerobot-train --policy.push_to_hub=true` uploads.

How a push works in LeRobot 0.7 (`lerobot_train.py` calls `common.train_utils.publish_trained_model` after
training; `_push_bundle` makes the commits, each `HfApi().create_repo(exist_ok=True)` + one `upload_folder`):

    policy.push_to_hub(repo_id)       -> config.json, model.safetensors          (skipped with --peft.*)
    preprocessor.push_to_hub(repo_id) -> policy_preprocessor.json + its normalizer stats (.safetensors)
    postprocessor.push_to_hub(repo_id)-> policy_postprocessor.json + its unnormalizer stats
    bundle                            -> README.md = train_utils.generate_model_card(model_cfg, cfg, dataset_meta),
                                         train_config.json (+ the PEFT adapter and config.json with --peft.*)

The repo then has the layout of a `checkpoints/<step>/pretrained_model/` folder, so `--policy.path=<user>/<name>`
loads it in every LeRobot CLI (with the plugin installed).

Why this module wraps a LeRobot function: in 0.7 the card is rendered by the free function
`lerobot.common.train_utils.generate_model_card`, which `_push_bundle` (and `lerobot-convert-dcp`) look up in that
module at call time; it has no per-policy hook (`PreTrainedPolicy` has no card method to override) and renders
only LeRobot's generic template. `install()` (run once at plugin import) therefore replaces that
module attribute by `generate_model_card` below, which:
  * for every config that is not an `ADVLAConfig` calls LeRobot's function unchanged (same arguments, same card);
  * for ADVLA configs calls LeRobot's function too and keeps its card (metadata, Model Details, Inputs & Outputs,
    Training Dataset, Training Configuration, How to Get Started, Citation), then adds ADVLA's own content: the
    plugin's install line and the method (before LeRobot's "Model Details"), and before its "How to Get Started"
    the base VLM, the training loss `L_AR + lambda * L_FM`, the drafter, the draft/verify settings and inference
    modes, and the exact train, eval and rollout commands. Metadata: LeRobot's, plus the tag
    `vision-language-action` and, where LeRobot names no `base_model` (it only names a `--policy.path` the Hub
    confirms), the VLM whose pretrained weights were loaded (`base_model_id`).
`install()` is idempotent: it wraps LeRobot's function once, however often the plugin is imported.

Network: LeRobot's function ends with `ModelCard.validate()`, a POST to huggingface.co/api/validate-yaml (and,
for a `--policy.path` that is no local folder, a `model_info` lookup unless offline); the extended ADVLA card is
validated the same way, so an ADVLA push makes two validation POSTs. Nothing else here touches the network.

`install()` imports `lerobot.common.train_utils` (lerobot-train has loaded it already); the other heavy imports
(huggingface_hub, draccus, jinja2, lerobot configs) are local to the functions.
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
    from lerobot.datasets import LeRobotDatasetMetadata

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


def _diff(obj: Any, default: Any, prefix: str = ""):
    """(dotted name, encoded value) of the dataclass fields of `obj` that differ from `default` (may be None)."""
    import dataclasses

    import draccus

    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        value = getattr(obj, f.name)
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
        if cfg.dataset is not None and cfg.dataset.episodes:
            args.append(f"--dataset.episodes={_cli_value(list(cfg.dataset.episodes))}")
        if cfg.rename_map:
            args.append(f"--rename_map={_cli_value(dict(cfg.rename_map))}")
        args += [f"--steps={cfg.steps}", f"--batch_size={cfg.batch_size}"]
        if cfg.seed is not None:
            args.append(f"--seed={cfg.seed}")
        args += training_cli_overrides(cfg)
        if cfg.env is not None:
            args += [f"--env.type={cfg.env.type}", *_env_task_args(cfg.env), f"--env_eval_freq={cfg.env_eval_freq}"]
    args += [f"--policy.device={config.device or 'cuda'}", "--output_dir=outputs/train/<run_name>"]
    if config.repo_id:
        args += ["--policy.push_to_hub=true", f"--policy.repo_id={config.repo_id}"]
    return _join(args)


def training_cli_overrides(cfg: TrainPipelineConfig) -> list[str]:
    """`--accelerator.*` flags that differ from LeRobot's defaults (bf16 mixed precision, gradient accumulation),
    `--ema.*` and `--peft.*` when the run used them."""
    import dataclasses

    from lerobot.configs.accelerator import AcceleratorConfig

    args = [f"--accelerator.{k}={_cli_value(v)}" for k, v in _diff(cfg.accelerator, AcceleratorConfig())]
    if cfg.ema is not None:
        args.append(f"--ema.type={cfg.ema.get_choice_name(type(cfg.ema))}")
        args += [f"--ema.{k}={_cli_value(v)}" for k, v in _diff(cfg.ema, type(cfg.ema)())]
    if cfg.peft is not None:
        args += [f"--peft.{k}={_cli_value(v)}" for k, v in dataclasses.asdict(cfg.peft).items() if v is not None]
    return args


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


def rollout_command(config: ADVLAConfig, robot_type: str | None, task: str | None) -> str:
    """`lerobot-rollout` of the pushed repo on a robot, with ADVLA's inference-mode flags spelled out."""
    args = ["lerobot-rollout", "--strategy.type=base", f"--robot.type={robot_type or '<your_robot_type>'}",
            "--robot.port=<your_robot_port>", f"--policy.path={config.repo_id or '<user>/<policy_repo>'}",
            f"--policy.inference_mode={config.inference_mode}", f"--policy.num_drafts={config.num_drafts}",
            f"--task={_cli_value(task or config.default_task or '<your task>')}", "--duration=60"]
    return _join(args)


def _env_task_args(env) -> list[str]:
    task = getattr(env, "task", None)
    return [f"--env.task={_cli_value(task)}"] if task else []


def _join(args: list[str]) -> str:
    """One argument per line, joined with shell continuations."""
    return " \\\n  ".join(args)


def _hub_dataset_id(cfg: TrainPipelineConfig | None, dataset_meta) -> str | None:
    if cfg is not None and cfg.dataset is not None:
        return cfg.dataset.repo_id
    return getattr(dataset_meta, "repo_id", None)


def card_context(config: ADVLAConfig, cfg: TrainPipelineConfig | None = None, dataset_meta=None) -> dict[str, Any]:
    """What ADVLA's sections render (LeRobot's own sections render from LeRobot's context, untouched)."""
    from . import __version__

    dataset_repo_id = _hub_dataset_id(cfg, dataset_meta)
    robot_type = getattr(dataset_meta, "robot_type", None)
    tasks = [str(t) for t in dataset_meta.tasks.index] if dataset_meta is not None else []
    return dict(
        plugin_dist=PLUGIN_DIST,
        plugin_version=__version__,
        paper_url=PAPER_URL,
        policy_repo_id=config.repo_id,
        base_vlm=describe_base_vlm(config),
        draft_verify=draft_verify_settings(config),
        chunk_size=config.chunk_size,
        n_action_steps=config.n_action_steps,
        fm_loss_weight=config.fm_loss_weight,
        drafter=describe_drafter(config),
        mdm_loss_weight=None if config.drafter == "flow" else config.mdm_loss_weight,
        head_loss_weight=None if getattr(config, "verify_head", "none") == "none" else config.verify_head_loss_weight,
        dtype=str(config.dtype).removeprefix("torch.") if config.dtype is not None else "float32",
        mixed_precision=cfg.accelerator.mixed_precision if cfg is not None else None,
        use_peft=bool(cfg is not None and cfg.peft is not None) or config.use_peft,
        train_command=train_command(config, cfg, dataset_repo_id),
        eval_command=eval_command(config, cfg),
        rollout_command=rollout_command(config, robot_type, tasks[0] if tasks else None),
        default_task=config.default_task,
    )


def generate_model_card(
    model_cfg, cfg: TrainPipelineConfig | None = None, dataset_meta: LeRobotDatasetMetadata | None = None
) -> ModelCard:
    """Drop-in for `lerobot.common.train_utils.generate_model_card` (installed there by `install()`), same arguments:
    LeRobot's rendered and validated card, unchanged for any config but an `ADVLAConfig`, which gets ADVLA's sections
    and metadata added; the extended card is validated again (`ModelCard.validate`, a Hub POST)."""
    from huggingface_hub import ModelCard

    lerobot_generate = _LEROBOT_GENERATE_MODEL_CARD or _train_utils().generate_model_card
    lerobot_card = lerobot_generate(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
    if not isinstance(model_cfg, ADVLAConfig):
        return lerobot_card
    data = lerobot_card.data
    data.tags = sorted(set(data.tags or []) | {"advla", "vision-language-action"})
    if not data.base_model:
        data.base_model = base_model_id(model_cfg)
    context = card_context(model_cfg, cfg, dataset_meta)
    text = _insert_before(lerobot_card.text, HEAD_ANCHORS, _render(ADVLA_HEAD_TEMPLATE, context))
    text = _insert_before(text, BODY_ANCHORS, _render(ADVLA_BODY_TEMPLATE, context))
    card = ModelCard(f"---\n{data.to_yaml()}\n---\n{text}")
    card.validate()
    return card


def _render(template: str, context: dict[str, Any]) -> str:
    import jinja2

    return jinja2.Template(template, keep_trailing_newline=True).render(**context)


def _insert_before(text: str, anchors: tuple[str, ...], block: str) -> str:
    """`block` before the first of `anchors` found in `text` (LeRobot's section markers), else at the end."""
    for anchor in anchors:
        at = text.find(anchor)
        if at >= 0:
            return f"{text[:at]}\n{block}{text[at:]}"
    return f"{text.rstrip()}\n\n{block}"


# LeRobot 0.7's template: "---" rules separate its intro, "## Model Details" ... and "## How to Get Started ...".
HEAD_ANCHORS = ("\n---\n\n## Model Details", "\n## Model Details")
BODY_ANCHORS = ("\n---\n\n## How to Get Started", "\n## How to Get Started", "\n---\n\n## Evaluation")

_LEROBOT_GENERATE_MODEL_CARD = None  # LeRobot's function, kept by install()


def _train_utils():
    import lerobot.common.train_utils as train_utils

    return train_utils


def install() -> None:
    """Make `lerobot.common.train_utils.generate_model_card` render ADVLA's card for ADVLA configs (idempotent)."""
    global _LEROBOT_GENERATE_MODEL_CARD
    train_utils = _train_utils()
    if getattr(train_utils.generate_model_card, "_advla_wraps", None) is not None:
        _LEROBOT_GENERATE_MODEL_CARD = train_utils.generate_model_card._advla_wraps
        return
    _LEROBOT_GENERATE_MODEL_CARD = train_utils.generate_model_card
    generate_model_card._advla_wraps = _LEROBOT_GENERATE_MODEL_CARD
    train_utils.generate_model_card = generate_model_card


ADVLA_HEAD_TEMPLATE = """\
## ADVLA (Action Draft and Verify)

[ADVLA]({{ paper_url }}) is a vision-language-action policy built on one VLM. A flow-matching action expert,
conditioned on the VLM's final hidden states, **drafts** M candidate action chunks in a few Euler steps; each
draft is written as *Textual FAST* text (quantized DCT coefficients as numbers) and the **same VLM verifies**
all drafts in one batched pass over the cached prompt. The draft with the lowest perplexity is executed.

### Install the plugin

ADVLA is a LeRobot policy plugin (`{{ plugin_dist }}` {{ plugin_version }}): install it wherever this policy is
loaded (`--policy.type=advla` and `--policy.path=...` only resolve when it is installed).

```bash
pip install {{ plugin_dist }}            # pin this checkpoint's version: pip install {{ plugin_dist }}=={{ plugin_version }}
```
{% if use_peft %}
This checkpoint is a PEFT (LoRA) adapter: also `pip install "{{ plugin_dist }}[peft]"`. LeRobot loads it on top of
the base policy named in `adapter_config.json` (`base_model_name_or_path`), which must be reachable where it is
loaded (a Hub repo id, or the same local path).
{% endif %}
"""

ADVLA_BODY_TEMPLATE = """\
## ADVLA details

- **Base VLM:** {{ base_vlm.description }}
- **Action chunk:** {{ chunk_size }} steps predicted, {{ n_action_steps }} executed per query
- **Training loss:** L = L_AR + {{ fm_loss_weight }} * L_FM{% if mdm_loss_weight is not none %} + {{ mdm_loss_weight }} * L_MDM{% endif %}{% if head_loss_weight is not none %} + {{ head_loss_weight }} * L_head (learned verification head){% endif %} (one VLM forward)
- **Drafter:** {{ drafter }}
- **VLM parameter dtype:** `{{ dtype }}`{% if mixed_precision and mixed_precision != "no" %}, trained with `--accelerator.mixed_precision={{ mixed_precision }}`{% endif %}
{% if default_task %}- **Default task** (used when the env gives none): "{{ default_task }}"
{% endif %}
### Draft and verify settings

These are inference-time settings: override any of them at evaluation, e.g. `--policy.num_drafts=16` or
`--policy.inference_mode=diffusion` (one unverified draft) or `--policy.inference_mode=ar` (decode the action text).

| Setting | Value |
| --- | --- |
{% for name, value in draft_verify.items() %}| `{{ name }}` | `{{ value }}` |
{% endfor %}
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
{{ rollout_command }}
```

After each chunk, `policy.last_diagnostics` holds the per-draft perplexities, the chosen draft and the margin.
If you use this policy, cite ADVLA (Zhao et al., 2026, [arXiv:2603.18091]({{ paper_url }})) and LeRobot (below).

"""
