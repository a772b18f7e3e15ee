"""`configs/*.json`: training configs that `lerobot-train --config_path=...` takes as they are.

Every config is parsed by LeRobot's own parser (`TrainPipelineConfig.from_pretrained(path, cli_args=...)`, what
`parser.wrap` calls for `--config_path`) and validated. The two tiny ones (`demo_metaworld_tiny`, `pusht_tiny`)
then run 2 steps of `lerobot-train --config_path=...` on a synthetic dataset with their keys; the Hub+GPU recipes
(`metaworld_mt_smolvlm2`, `libero_smolvlm2`, and LIBERO with Qwen2.5-VL-3B, InternVL3.5-2B, PaliGemma 2 3B) are checked for what they need (a Hub VLM with pretrained weights,
CUDA, bf16) and for the keys of their env matching their dataset's (see configs/README.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import cli, run_cli

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SMOLVLM2 = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
TINY = {  # config -> (image key, image side, state dim, action dim) of the dataset it trains on
    "demo_metaworld_tiny": ("observation.image", 128, 4, 4),
    "pusht_tiny": ("observation.image", 96, 2, 2),
}
LIBERO_KEYS = {"observation.images.image": None, "observation.images.image2": None, "observation.state": 8, "action": 7}
HUB_GPU = {  # config -> {key: width (None for a camera)} of its Hub dataset (HuggingFaceVLA/libero, lerobot/metaworld_mt50)
    "libero_smolvlm2": LIBERO_KEYS,
    "metaworld_mt_smolvlm2": {"observation.image": None, "observation.state": 4, "action": 4},
    "libero_qwen2_5_vl_3b": LIBERO_KEYS,
    "libero_internvl3_5_2b": LIBERO_KEYS,
    "libero_paligemma2_3b": LIBERO_KEYS,
}
HUB_VLM = {  # config -> the Hub backbone it fine-tunes (docs/backbones.md)
    "libero_smolvlm2": SMOLVLM2, "metaworld_mt_smolvlm2": SMOLVLM2,
    "libero_qwen2_5_vl_3b": "Qwen/Qwen2.5-VL-3B-Instruct", "libero_internvl3_5_2b": "OpenGVLab/InternVL3_5-2B-HF",
    "libero_paligemma2_3b": "google/paligemma2-3b-pt-224",
}
OURS = [*TINY, *HUB_GPU]


def parse(name: str, *cli_args: str):
    """The config as lerobot-train parses `--config_path=configs/<name>.json [cli_args]`."""
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_advla  # noqa: F401  (registers advla, as lerobot-train's main() does before parsing)

    return TrainPipelineConfig.from_pretrained(str(CONFIGS / f"{name}.json"), cli_args=list(cli_args))


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.json")), ids=lambda p: p.stem)
def test_every_config_parses_and_validates(path, tmp_path):
    cfg = parse(path.stem, f"--output_dir={tmp_path / 'out'}")
    assert cfg.policy.type == "advla"
    assert cfg.policy.push_to_hub is False  # pushing is opt-in: --policy.push_to_hub=true --policy.repo_id=...
    cfg.validate()  # what lerobot-train runs first (presets, output dir, hub flags)
    assert cfg.optimizer.lr == cfg.policy.optimizer_lr and cfg.scheduler.num_decay_steps == cfg.policy.scheduler_decay_steps


def test_our_configs_are_all_present():
    assert {p.stem for p in CONFIGS.glob("*.json")} >= set(OURS)


@pytest.mark.parametrize("name", sorted(HUB_GPU))
def test_hub_gpu_recipes_name_their_vlm_cuda_bf16_and_their_env_matches_the_dataset(name):
    cfg = parse(name)
    policy = cfg.policy
    # dtype: LeRobot's base field, the JSON string decoded to a torch.dtype (the VLM's parameter storage dtype)
    assert (policy.vlm_model_name, policy.load_vlm_weights, policy.dtype) == (HUB_VLM[name], True, torch.bfloat16)
    if "qwen" in name:  # Qwen2.5-VL takes sides that are multiples of 28 (224: 64 tokens per camera)
        assert policy.image_size is not None and policy.image_size % 28 == 0
    # The file asks for CUDA (the parsed config falls back to the CPU on a machine without one).
    assert json.loads((CONFIGS / f"{name}.json").read_text())["policy"]["device"] == "cuda"
    assert not cfg.dataset.repo_id.startswith("local/") and cfg.dataset.root is None  # comes from the Hub
    assert env_policy_features(cfg) == HUB_GPU[name], f"{name}: the env's keys differ from its dataset's"
    assert 0 < cfg.env_eval_freq <= cfg.steps and cfg.eval.n_episodes <= 2  # periodic, affordable eval
    readme = (CONFIGS / "README.md").read_text()
    assert f"`{name}.json`" in readme and "Hub" in readme and "GPU" in readme


def env_policy_features(cfg) -> dict[str, int | None]:
    """{key: width (None for a camera)} of what the policy receives from `cfg.env` in lerobot-eval.

    LeRobot 0.7 env configs declare no features: lerobot-eval reads them from the simulator's descriptor
    (`descriptor_features`), after the env's own preprocessor (LIBERO's integration already builds the 8-D
    `observation.state`: eef pos + axis-angle + gripper qpos). The sim is built once per env section.
    """
    from lerobot.configs import PipelineFeatureType
    from lerobot.envs.factory import make_env_pre_post_processors

    observed = _sim_features(cfg.env)
    env_pre, _ = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    action = observed.pop("action")
    observed = env_pre.transform_features({PipelineFeatureType.OBSERVATION: observed,
                                           PipelineFeatureType.ACTION: {}})[PipelineFeatureType.OBSERVATION]
    out = {k: None if f.type.value == "VISUAL" else f.shape[0] for k, f in observed.items()}
    return {**out, "action": action.shape[0]}


_SIM_FEATURES: dict[str, dict] = {}


def _sim_features(env_cfg) -> dict:
    """descriptor_features of the env's simulator, built once per distinct `sim_settings()`."""
    from lerobot.envs import descriptor_features, make_task_env

    from lerobot_policy_advla.envs import link_libero_assets_if_installed

    key = json.dumps(env_cfg.sim_settings(), sort_keys=True, default=str)
    if key not in _SIM_FEATURES:
        link_libero_assets_if_installed()
        env = make_task_env(env_cfg, n_envs=1)
        try:
            _SIM_FEATURES[key] = descriptor_features(env.descriptor)
        finally:
            env.close()
    return dict(_SIM_FEATURES[key])


def test_pusht_config_sets_the_task_its_dataset_was_recorded_with():
    """`default_task` is the prompt when a task string is empty; it is the instruction LeRobot's PushT env gives
    in lerobot-eval (the reference dataset's), so training and evaluation prompts are the same."""
    from lerobot.envs.configs import _REFERENCE_INSTRUCTIONS

    cfg = parse("pusht_tiny")
    assert cfg.env.type == "pusht" and cfg.policy.default_task == _REFERENCE_INSTRUCTIONS[cfg.env.task]


def write_dataset(root: Path, repo_id: str, image_key: str, side: int, state_dim: int, action_dim: int,
                  *, n_episodes: int = 2, episode_len: int = 8) -> Path:
    """A synthetic LeRobot dataset with one camera (side x side), a state, an action and a task string."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        image_key: {"dtype": "image", "shape": (side, side, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(n_episodes):
        for _ in range(episode_len):
            ds.add_frame({image_key: rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
                          "observation.state": rng.uniform(-1, 1, state_dim).astype(np.float32),
                          "action": rng.uniform(-1, 1, action_dim).astype(np.float32), "task": "press the button"})
        ds.save_episode()
    ds.finalize()
    return root


@pytest.mark.slow  # heavy tier: 55-74 s per config under load; lerobot-train itself is in test_train_cli.py
@pytest.mark.parametrize("name", sorted(TINY))
def test_tiny_config_trains_two_steps_through_lerobot_train(name, tmp_path):
    image_key, side, state_dim, action_dim = TINY[name]
    repo_id = json.loads((CONFIGS / f"{name}.json").read_text())["dataset"]["repo_id"]
    dataset = write_dataset(tmp_path / "ds", repo_id, image_key, side, state_dim, action_dim)
    out = tmp_path / "out"
    run_cli([cli("lerobot-train"), f"--config_path={CONFIGS / f'{name}.json'}", f"--dataset.root={dataset}",
             "--steps=2", "--save_freq=2", "--batch_size=2", "--num_workers=0", "--log_freq=1",
             f"--output_dir={out}"], cwd=tmp_path)
    saved = json.loads((out / "checkpoints" / "000002" / "pretrained_model" / "train_config.json").read_text())
    wanted = json.loads((CONFIGS / f"{name}.json").read_text())["policy"]
    assert {k: saved["policy"][k] for k in wanted} == wanted  # the config's policy, taken as it is
    assert saved["policy"]["input_features"][image_key]["shape"] == [3, side, side]
    assert saved["policy"]["output_features"]["action"]["shape"] == [action_dim]
