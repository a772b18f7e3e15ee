"""`lerobot-train ... --policy.push_to_hub=true --policy.repo_id=<user>/<name>` with only the network replaced.

The real CLI runs as a subprocess; a launcher replaces the three `huggingface_hub` methods that talk to the Hub
during a LeRobot 0.7 push (`common.train_utils.publish_trained_model`), and nothing else:
  * `HfApi.create_repo` (network: creates the repo) -> returns the repo URL;
  * `HfApi.upload_folder` (network: one upload commit) -> copies the files it would upload, filtered by the
    same allow/ignore patterns as the real call (`huggingface_hub.utils.filter_repo_objects`), into a capture dir;
  * `ModelCard.validate` (network: POSTs the card to huggingface.co/api/validate-yaml) -> records the card text.
LeRobot pushes four folders to the repo (policy, preprocessor, postprocessor, then the model card + train config).
Merged, they form the repo as the Hub would hold it; that folder is then loaded back by `lerobot-eval
--policy.path` and `ADVLAPolicy.from_pretrained`. `HF_HUB_OFFLINE=1` stays set, so any other Hub call fails the run.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import cli, run_cli
from safetensors.torch import load_file

REPO_ID = "advla-tester/advla_pusht_tiny"
TASK = "Push the T-shaped block onto the T-shaped target."
STEPS = 2
SMALL = [
    "--policy.chunk_size=8", "--policy.n_action_steps=4", "--policy.num_drafts=2",
    "--policy.tiny_hidden_size=64", "--policy.tiny_num_layers=2", "--policy.tiny_image_size=32",
    "--policy.expert_hidden_size=64", "--policy.expert_num_layers=2",
]

CAPTURE_LAUNCHER = '''
"""lerobot-train with HfApi.create_repo / HfApi.upload_folder / ModelCard.validate (the network calls of a push)
captured to disk."""
import json, os, shutil, sys
from pathlib import Path

from huggingface_hub import HfApi, ModelCard
from huggingface_hub.hf_api import CommitInfo, RepoUrl
from huggingface_hub.utils import filter_repo_objects

CAPTURE = Path(os.environ["ADVLA_HUB_CAPTURE"])


def _log(entry):
    with open(CAPTURE / "calls.jsonl", "a") as f:
        f.write(json.dumps(entry) + "\\n")


def create_repo(self, repo_id, *, token=None, private=None, repo_type=None, exist_ok=False, **kwargs):
    _log({"call": "create_repo", "repo_id": repo_id, "private": private, "exist_ok": exist_ok})
    return RepoUrl(f"https://huggingface.co/{repo_id}")


def upload_folder(self, *, repo_id, folder_path, path_in_repo=None, commit_message=None, repo_type=None,
                  allow_patterns=None, ignore_patterns=None, **kwargs):
    folder = Path(folder_path)
    files = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    kept = list(filter_repo_objects(files, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns))
    index = sum(1 for _ in CAPTURE.glob("upload_*"))
    dest = CAPTURE / f"upload_{index}"
    for name in kept:
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(folder / name, dest / name)
    _log({"call": "upload_folder", "repo_id": repo_id, "repo_type": repo_type, "dir": dest.name, "files": kept,
          "path_in_repo": path_in_repo, "commit_message": commit_message})
    return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/{index:040d}",
                      commit_message=commit_message or "", commit_description="", oid=f"{index:040d}")


def validate(self, repo_type=None):
    index = sum(1 for _ in CAPTURE.glob("validated_*.md"))
    (CAPTURE / f"validated_{index}.md").write_text(str(self))
    _log({"call": "validate", "file": f"validated_{index}.md"})


HfApi.create_repo = create_repo
HfApi.upload_folder = upload_folder
ModelCard.validate = validate

from lerobot.scripts.lerobot_train import main

sys.exit(main())
'''


def write_pusht_dataset(root: Path, *, n_episodes: int = 2, episode_len: int = 10) -> Path:
    """A dataset with PushT's keys: `observation.image` 96x96, `observation.state` (2), `action` (2) in [0, 512]."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {"dtype": "image", "shape": (96, 96, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/pusht_tiny", fps=10, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(n_episodes):
        state = rng.uniform(100, 400, 2).astype(np.float32)
        for _ in range(episode_len):
            action = (state + rng.uniform(-20, 20, 2)).clip(0, 512).astype(np.float32)
            ds.add_frame({"observation.image": rng.integers(0, 255, (96, 96, 3), dtype=np.uint8),
                          "observation.state": state.copy(), "action": action, "task": TASK})
            state = action
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    dataset = write_pusht_dataset(root / "ds")
    capture = root / "capture"
    capture.mkdir()
    launcher = root / "train_with_captured_hub.py"
    launcher.write_text(CAPTURE_LAUNCHER)
    args = [
        sys.executable, str(launcher), "--policy.type=advla", "--policy.vlm_model_name=tiny", "--policy.device=cpu",
        f"--policy.default_task={TASK}", "--policy.push_to_hub=true", f"--policy.repo_id={REPO_ID}",
        "--dataset.repo_id=local/pusht_tiny", f"--dataset.root={dataset}", f"--steps={STEPS}", "--batch_size=2",
        "--num_workers=0", f"--save_freq={STEPS}", "--log_freq=1", f"--output_dir={root / 'out'}",
        "--trackio.enable=false", "--seed=1000", *SMALL,
    ]
    os.environ["ADVLA_HUB_CAPTURE"] = str(capture)  # inherited by run_cli's subprocess
    try:
        run_cli(args, cwd=root)
    finally:
        os.environ.pop("ADVLA_HUB_CAPTURE", None)
    calls = [json.loads(line) for line in (capture / "calls.jsonl").read_text().splitlines()]
    repo = root / "repo"  # the Hub repo after the four commits
    for call in calls:
        if call["call"] == "upload_folder":
            shutil.copytree(capture / call["dir"], repo, dirs_exist_ok=True)
    ckpt = root / "out" / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    return {"root": root, "dataset": dataset, "calls": calls, "repo": repo, "ckpt": ckpt}


def test_push_uploads_policy_both_processors_then_card_and_train_config(pushed):
    """LeRobot 0.7's publish_trained_model: four commits to one repo, the card last (in the bundle commit)."""
    calls = [c for c in pushed["calls"] if c["call"] != "validate"]
    assert [c["call"] for c in calls] == ["create_repo", "upload_folder"] * 4, calls
    assert {c["repo_id"] for c in calls} == {REPO_ID}
    policy, pre, post, bundle = (c for c in calls if c["call"] == "upload_folder")
    assert {"config.json", "model.safetensors"} <= set(policy["files"]) and "README.md" not in policy["files"]
    assert sorted(pre["files"]) == ["policy_preprocessor.json", state_file(pre["files"], "normalizer")]
    assert sorted(post["files"]) == ["policy_postprocessor.json", state_file(post["files"], "unnormalizer")]
    assert sorted(bundle["files"]) == ["README.md", "train_config.json"]


def test_uploaded_files_equal_the_final_checkpoint_and_carry_the_dataset_stats(pushed):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo, ckpt = pushed["repo"], pushed["ckpt"]
    up, local = load_file(str(repo / "model.safetensors")), load_file(str(ckpt / "model.safetensors"))
    assert up.keys() == local.keys() and all(torch.equal(up[k], local[k]) for k in up)
    config = json.loads((repo / "config.json").read_text())
    assert config["type"] == "advla" and config["repo_id"] == REPO_ID and config["default_task"] == TASK
    assert json.loads((repo / "train_config.json").read_text())["steps"] == STEPS
    stats = LeRobotDataset("local/pusht_tiny", root=pushed["dataset"]).meta.stats
    files = [p.name for p in repo.iterdir()]
    normalizer, unnormalizer = state_file(files, "normalizer"), state_file(files, "unnormalizer")
    for name in (normalizer, unnormalizer):
        saved = load_file(str(repo / name))
        for key in ("action.q01", "action.q99", "action.min", "action.max"):
            feature, stat = key.split(".")
            np.testing.assert_allclose(saved[key].numpy(), np.asarray(stats[feature][stat]), rtol=1e-6)
    steps = json.loads((repo / "policy_preprocessor.json").read_text())["steps"]
    assert {"normalizer_processor", "advla_prompt_processor", "advla_tokenizer_processor"} <= {
        s["registry_name"] for s in steps}
    assert [s.get("state_file") for s in steps if s["registry_name"] == "normalizer_processor"] == [normalizer]
    np.testing.assert_allclose(load_file(str(repo / normalizer))["observation.state.q99"].numpy(),
                               np.asarray(stats["observation.state"]["q99"]))


# LeRobot 0.7's own card sections (lerobot/templates/lerobot_modelcard_template.md), in its order.
LEROBOT_SECTIONS = ("# Model Card for advla", "## Model Details", "## Inputs & Outputs", "## Training Dataset",
                    "## Training Configuration", "## How to Get Started with the Model", "## Citation")


def test_uploaded_card_is_lerobots_card_with_advlas_sections(pushed):
    """Bug (LeRobot 0.7): the card is rendered by `train_utils.generate_model_card`, which no longer calls the
    policy's hook, so the plugin's install line, base VLM, loss, modes and commands were dropped from the push."""
    text = (pushed["repo"] / "README.md").read_text()
    at = {heading: text.find(f"\n{heading}\n") for heading in LEROBOT_SECTIONS[1:]}
    assert text.split("---\n", 2)[2].lstrip().startswith(LEROBOT_SECTIONS[0])
    assert all(i >= 0 for i in at.values()) and list(at.values()) == sorted(at.values()), at  # LeRobot's, in order
    assert "| Training steps | 2 |" in text and "**Repository:** [local/pusht_tiny]" in text  # LeRobot's context
    advla = {h: text.find(f"\n{h}\n") for h in ("## ADVLA (Action Draft and Verify)", "### Install the plugin",
                                                 "## ADVLA details", "### Draft and verify settings", "## Train",
                                                 "## Evaluate", "## Run on a robot")}
    assert all(i >= 0 for i in advla.values()), advla
    # the plugin's install line before any command; ADVLA's commands before LeRobot's generic "Get Started" ones
    assert advla["### Install the plugin"] < at["## Model Details"]
    assert at["## Training Configuration"] < advla["## ADVLA details"] < at["## How to Get Started with the Model"]
    assert "pip install lerobot_policy_advla" in text
    assert "**Training loss:** L = L_AR + 1.0 * L_FM (one VLM forward)" in text
    assert "built-in `tiny` backbone" in text


def test_model_card_says_install_base_vlm_settings_and_commands(pushed):
    from huggingface_hub import ModelCard

    text = (pushed["repo"] / "README.md").read_text()
    card = ModelCard(text)  # parses the YAML header locally
    meta = card.data.to_dict()
    assert meta["library_name"] == "lerobot" and meta["pipeline_tag"] == "robotics" and meta["model_name"] == "advla"
    assert meta["datasets"] == "local/pusht_tiny"
    assert {"advla", "lerobot", "robotics", "vision-language-action"} <= set(meta["tags"])
    assert "base_model" not in meta  # `tiny` is not a Hub model
    for row in ("| `inference_mode` | `adv` |", "| `num_drafts` | `2` |", "| `num_steps` | `4` |",
                "| `selection` | `argmin` |", "| `action_codec` | `textual_fast` |"):
        assert row in text, row
    train = _code_block_after(text, "## Train")
    assert train.startswith("lerobot-train \\\n  --policy.type=advla")
    for arg in (*SMALL, f"--steps={STEPS}", "--batch_size=2", "--seed=1000", "--dataset.repo_id=local/pusht_tiny",
                f"--policy.repo_id={REPO_ID}", "--policy.push_to_hub=true", "--policy.default_task='Push the T-shaped"):
        assert arg in train, arg
    evaluate = _code_block_after(text, "## Evaluate")
    assert f"--policy.path={REPO_ID}" in evaluate and evaluate.startswith("lerobot-eval")
    rollout = _code_block_after(text, "## Run on a robot")
    assert rollout.startswith("lerobot-rollout") and f"--policy.path={REPO_ID}" in rollout
    assert "--policy.inference_mode=adv" in rollout and f"--task='{TASK}'" in rollout


def test_the_uploaded_card_is_the_one_validated(pushed):
    """Both validation POSTs ran (LeRobot's card, then the extended one) and the second is the README uploaded."""
    validated = [c["file"] for c in pushed["calls"] if c["call"] == "validate"]
    assert len(validated) == 2, pushed["calls"]
    card = (pushed["root"] / "capture" / validated[-1]).read_text()
    assert card == (pushed["repo"] / "README.md").read_text()
    assert "## ADVLA details" not in (pushed["root"] / "capture" / validated[0]).read_text()  # LeRobot's own


def test_card_train_command_parses_back_to_the_trained_config(pushed, tmp_path):
    """The card's command is exact: parsed by LeRobot's parser it gives the trained policy config, field by field."""
    import shlex

    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_advla  # noqa: F401  (registers --policy.type=advla, as lerobot-train's main() does)

    command = _code_block_after((pushed["repo"] / "README.md").read_text(), "## Train")
    args = shlex.split(command.replace("\\\n", " "))[1:]
    (tmp_path / "empty.json").write_text("{}")
    parsed = TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"), cli_args=args)
    trained = json.loads((pushed["repo"] / "train_config.json").read_text())
    # features: from the dataset; trust_remote_code: a per-load flag LeRobot does not save
    ignore = {"input_features", "output_features", "pretrained_path", "type", "trust_remote_code"}
    assert parsed.policy.type == "advla"
    got = draccus.encode(parsed.policy)
    assert {k: v for k, v in got.items() if k not in ignore} == {
        k: v for k, v in trained["policy"].items() if k not in ignore}
    assert (parsed.steps, parsed.batch_size, parsed.seed) == (trained["steps"], trained["batch_size"], trained["seed"])


def _record_validate(monkeypatch) -> list[str]:
    """ModelCard.validate (the Hub POST) replaced by a recorder; every other socket connection fails."""
    from huggingface_hub import ModelCard

    validated: list[str] = []

    def no_network(*args, **kwargs):
        raise AssertionError(f"network access while rendering the model card: {args}")

    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: validated.append(str(self)))
    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    return validated


def test_card_with_a_hub_backbone_names_it_base_model_and_bf16_settings(monkeypatch):
    """Through LeRobot's own entry point (`train_utils.generate_model_card`), with the network intercepted."""
    import lerobot.common.train_utils as train_utils
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_policy_advla import ADVLAConfig

    validated = _record_validate(monkeypatch)
    config = ADVLAConfig(
        device="cpu", vlm_model_name="HuggingFaceTB/SmolVLM2-500M-Video-Instruct", load_vlm_weights=True,
        dtype=torch.bfloat16, num_drafts=16, selection="kth", selection_k=3, repo_id="someone/advla_libero",
        tags=["libero"],
        input_features={"observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="HuggingFaceVLA/libero"), policy=config, steps=30000)
    cfg.accelerator.mixed_precision = "bf16"
    card = train_utils.generate_model_card(config, cfg=cfg)
    text = str(card)
    assert validated == [validated[0], text] and "## ADVLA details" not in validated[0]
    assert card.data.base_model == "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
    assert card.data.datasets == "HuggingFaceVLA/libero"
    assert set(card.data.tags) >= {"libero", "advla", "lerobot", "robotics"}
    assert "[HuggingFaceTB/SmolVLM2-500M-Video-Instruct](https://huggingface.co/HuggingFaceTB/SmolVLM2-500M-Video" \
           "-Instruct), pretrained weights" in text
    assert "- **VLM parameter dtype:** `bfloat16`, trained with `--accelerator.mixed_precision=bf16`" in text
    assert "| `num_drafts` | `16` |" in text and "| `selection_k` | `3` |" in text
    assert "| `verify_score` | `mean` |" in text and "| `adaptive_drafts` | `0` |" in text
    train = _code_block_after(text, "## Train")
    assert "--policy.vlm_model_name=HuggingFaceTB/SmolVLM2-500M-Video-Instruct" in train
    assert "--policy.dtype=bfloat16" in train and "--accelerator.mixed_precision=bf16" in train
    assert "--steps=30000" in train and "--policy.tiny_" not in train  # tiny sizes are irrelevant here
    assert "--policy.path=someone/advla_libero" in _code_block_after(text, "## Evaluate")


def test_other_policies_get_lerobots_card_unchanged(monkeypatch):
    """The hook is narrow: a non-ADVLA config gets exactly LeRobot's card, and installing twice wraps once."""
    import lerobot.common.train_utils as train_utils
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_policy_advla import hub

    _record_validate(monkeypatch)
    hub.install()
    hub.install()
    original = train_utils.generate_model_card._advla_wraps
    assert not hasattr(original, "_advla_wraps")  # one layer of wrapping, LeRobot's function below it
    config = ACTConfig(device="cpu", repo_id="someone/act_x")
    assert str(train_utils.generate_model_card(config)) == str(original(config))
    assert "ADVLA" not in str(original(config))


@pytest.mark.slow  # heavy tier (~21 s): the pushed folder loads fast below; lerobot-eval is fast in test_eval_cli.py
def test_pushed_folder_loads_back_with_policy_path_in_lerobot_eval(pushed, tmp_path):
    """The repo layout (merged uploads) is what `--policy.path=<user>/<name>` resolves to; run it on PushT."""
    out = tmp_path / "eval"
    run_cli([cli("lerobot-eval"), f"--policy.path={pushed['repo']}", "--env.type=pusht", "--env.episode_length=8",
             "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}"],
            cwd=tmp_path)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert np.isfinite(info["overall"]["avg_sum_reward"])


def test_pushed_folder_loads_with_from_pretrained_and_its_processors(pushed):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla import ADVLAPolicy

    policy = ADVLAPolicy.from_pretrained(str(pushed["repo"]))
    local = load_file(str(pushed["ckpt"] / "model.safetensors"))
    state = policy.state_dict()
    assert all(torch.equal(state[k].cpu(), v) for k, v in local.items())
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(pushed["repo"]))
    assert "NormalizerProcessorStep" in [type(s).__name__ for s in pre.steps]
    assert "UnnormalizerProcessorStep" in [type(s).__name__ for s in post.steps]
    assert policy.config.repo_id == REPO_ID and policy.config.default_task == TASK


def state_file(files: list[str], step: str) -> str:
    """The one `policy_{pre,post}processor_step_<i>_<step>_processor.safetensors` among `files` (any index i)."""
    found = [f for f in files if f.endswith(f"_{step}_processor.safetensors") and "_step_" in f]
    assert len(found) == 1, f"expected one {step} state file, got {found}"
    return found[0]


def _code_block_after(text: str, heading: str) -> str:
    """The first ```bash block after `heading` (without the fences)."""
    start = text.index("```bash\n", text.index(heading + "\n")) + len("```bash\n")
    return text[start: text.index("\n```", start)]
