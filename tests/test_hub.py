"""`lerobot-train ... --policy.push_to_hub=true --policy.repo_id=<user>/<name>` with only the network replaced.

The real CLI runs as a subprocess; a launcher replaces the two `huggingface_hub.HfApi` methods that talk to the
Hub during a push, and nothing else:
  * `HfApi.create_repo` (network: creates the repo) -> returns the repo URL;
  * `HfApi.upload_folder` (network: the one upload commit) -> copies the files it would upload, filtered by the
    same allow/ignore patterns as the real call (`huggingface_hub.utils.filter_repo_objects`), into a capture dir.
LeRobot pushes three folders to the repo (policy + card + train config, preprocessor, postprocessor). Merged,
they form the repo as the Hub would hold it; that folder is then loaded back by `lerobot-eval --policy.path`.
`HF_HUB_OFFLINE=1` stays set, so any other Hub call fails the run.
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
"""lerobot-train with HfApi.create_repo / HfApi.upload_folder (the network calls of a push) captured to disk."""
import json, os, shutil, sys
from pathlib import Path

from huggingface_hub import HfApi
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


HfApi.create_repo = create_repo
HfApi.upload_folder = upload_folder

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
    repo = root / "repo"  # the Hub repo after the three commits
    for call in calls:
        if call["call"] == "upload_folder":
            shutil.copytree(capture / call["dir"], repo, dirs_exist_ok=True)
    ckpt = root / "out" / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    return {"root": root, "dataset": dataset, "calls": calls, "repo": repo, "ckpt": ckpt}


def test_push_uploads_policy_card_train_config_and_both_processors(pushed):
    calls = pushed["calls"]
    assert [c["call"] for c in calls] == ["create_repo", "upload_folder"] * 3, calls
    assert {c["repo_id"] for c in calls} == {REPO_ID}
    policy, pre, post = (c for c in calls if c["call"] == "upload_folder")
    assert policy["repo_type"] == "model"
    assert sorted(policy["files"]) == ["README.md", "config.json", "model.safetensors", "train_config.json"]
    assert sorted(pre["files"]) == ["policy_preprocessor.json", state_file(pre["files"], "normalizer")]
    assert sorted(post["files"]) == ["policy_postprocessor.json", state_file(post["files"], "unnormalizer")]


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


def test_model_card_says_install_base_vlm_settings_and_commands(pushed):
    from huggingface_hub import ModelCard

    text = (pushed["repo"] / "README.md").read_text()
    card = ModelCard(text)  # parses the YAML header locally
    meta = card.data.to_dict()
    assert meta["library_name"] == "lerobot" and meta["pipeline_tag"] == "robotics"
    assert meta["datasets"] == "local/pusht_tiny"
    assert "advla" in meta["tags"] and "base_model" not in meta  # `tiny` is not a Hub model
    assert "pip install lerobot_policy_advla" in text
    assert "built-in `tiny` backbone" in text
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
    assert f"--policy.path={REPO_ID}" in _code_block_after(text, "## Run on a robot")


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
    ignore = {"input_features", "output_features", "pretrained_path", "type"}  # features: from the dataset
    assert parsed.policy.type == "advla"
    got = draccus.encode(parsed.policy)
    assert {k: v for k, v in got.items() if k not in ignore} == {
        k: v for k, v in trained["policy"].items() if k not in ignore}
    assert (parsed.steps, parsed.batch_size, parsed.seed) == (trained["steps"], trained["batch_size"], trained["seed"])


def test_card_renders_offline_with_a_hub_backbone_and_names_it_base_model(monkeypatch):
    """No Hub lookup at all: every socket connection fails while the card is built."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_advla import ADVLAConfig
    from lerobot_policy_advla.hub import generate_model_card

    def no_network(*args, **kwargs):
        raise AssertionError(f"network access while rendering the model card: {args}")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    config = ADVLAConfig(
        device="cpu", vlm_model_name="HuggingFaceTB/SmolVLM2-500M-Video-Instruct", load_vlm_weights=True,
        dtype="bfloat16", num_drafts=16, selection="kth", selection_k=3, repo_id="someone/advla_libero",
        input_features={"observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    card = generate_model_card(config, "HuggingFaceVLA/libero", tags=["libero"])
    text = str(card)
    assert card.data.base_model == "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
    assert set(card.data.tags) >= {"libero", "advla", "lerobot", "robotics"}
    assert "[HuggingFaceTB/SmolVLM2-500M-Video-Instruct](https://huggingface.co/HuggingFaceTB/SmolVLM2-500M-Video" \
           "-Instruct), pretrained weights" in text
    assert "| `num_drafts` | `16` |" in text and "| `selection_k` | `3` |" in text
    assert "| `verify_score` | `mean` |" in text and "| `adaptive_drafts` | `0` |" in text
    train = _code_block_after(text, "## Train")
    assert "--policy.vlm_model_name=HuggingFaceTB/SmolVLM2-500M-Video-Instruct" in train
    assert "--policy.dtype=bfloat16" in train and "--policy.tiny_" not in train  # tiny sizes are irrelevant here
    assert "--policy.path=someone/advla_libero" in _code_block_after(text, "## Evaluate")


def test_pushed_folder_loads_back_with_policy_path_in_lerobot_eval(pushed, tmp_path):
    """The repo layout (merged uploads) is what `--policy.path=<user>/<name>` resolves to; run it on PushT."""
    out = tmp_path / "eval"
    run_cli([cli("lerobot-eval"), f"--policy.path={pushed['repo']}", "--env.type=pusht", "--env.episode_length=8",
             "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}"],
            cwd=tmp_path)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert np.isfinite(info["overall"]["avg_sum_reward"])


def state_file(files: list[str], step: str) -> str:
    """The one `policy_{pre,post}processor_step_<i>_<step>_processor.safetensors` among `files` (any index i)."""
    found = [f for f in files if f.endswith(f"_{step}_processor.safetensors") and "_step_" in f]
    assert len(found) == 1, f"expected one {step} state file, got {found}"
    return found[0]


def _code_block_after(text: str, heading: str) -> str:
    """The first ```bash block after `heading` (without the fences)."""
    start = text.index("```bash\n", text.index(heading + "\n")) + len("```bash\n")
    return text[start: text.index("\n```", start)]
