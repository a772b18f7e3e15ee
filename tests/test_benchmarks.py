"""Smoke variants of the scripts in `benchmarks/`: each runs end to end at a tiny size and writes its outputs.

They check that the scripts run and that what they write is internally consistent (phases add up to the total,
rates are rates, intervals contain their estimate, the held-out episodes are the untrained ones), not the
numbers themselves: those are measurements, recorded under benchmarks/results/ by full runs.

The verifier ablations run on a checkpoint trained here by `lerobot-train` (a few steps, the last dataset episode
held out) and on its `--policy.action_codec=bins` sibling for the codec ablation (trained in-process on the same
episodes). The simulation benchmark runs an untrained checkpoint with MetaWorld's features for a few steps.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch
from helpers import TINY_OVERRIDES, TINY_TRAIN_EPISODES

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCH))

TRAIN_STEPS = 3  # of the in-process bins sibling
EPISODES = 4  # conftest.py's session checkpoint: lerobot-train on episodes 0-2, the last one held out
assert TINY_TRAIN_EPISODES == list(range(EPISODES - 1))


@pytest.fixture(scope="module")
def smolvlm_tokenizer_json(smollm2_tokenizer, tmp_path_factory):
    """Points the benchmarks' SmolLM2 tokenizer (also in their subprocesses) at the session fixture's, converted once
    per machine, instead of a second GGUF conversion into ~/.cache/advla_benchmarks."""
    path = tmp_path_factory.mktemp("smollm2") / "tokenizer.json"
    smollm2_tokenizer.backend_tokenizer.save(str(path))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ADVLA_SMOLLM2_TOKENIZER_JSON", str(path))
        yield path


def _bins_sibling(ckpt: Path, dataset: Path, out: Path) -> Path:
    """The same recipe with `action_codec=bins`, trained in-process for a few steps on the same training episodes
    (a second lerobot-train run would double this file's time); processors and train_config are the sibling's
    (same features and stats, same episode split)."""
    import shutil

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.action_codec, cfg.codec_num_bins = "bins", 32
    torch.manual_seed(0)
    policy = ADVLAPolicy(cfg)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/advla_tiny", root=dataset, episodes=list(range(EPISODES - 1)),
                        delta_timestamps={"action": [i / 10 for i in range(cfg.chunk_size)]})
    items = [ds[i] for i in range(0, len(ds), len(ds) // 4)][:4]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
    batch = pre({**batch, "task": [it["task"] for it in items]})
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(TRAIN_STEPS):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.save_pretrained(out)
    for f in ckpt.iterdir():
        if f.name.startswith("policy_") or f.name == "train_config.json":
            shutil.copy(f, out / f.name)
    return out


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_ckpt")
    dataset, fast = tiny_checkpoint["dataset"], tiny_checkpoint["ckpt"]  # the session's lerobot-train checkpoint
    return {"dataset": dataset, "fast": fast, "bins": _bins_sibling(fast, dataset, root / "bins")}


def _read(stem: Path) -> dict:
    assert stem.with_suffix(".md").is_file(), f"{stem}.md was not written"
    return json.loads(stem.with_suffix(".json").read_text())


def _check_machine(info: dict) -> None:
    assert info["torch_threads"] >= 1 and info["load_avg_1min_start"] >= 0 and "load_avg_1min_end" in info


# ---- latency -------------------------------------------------------------------------------------------------


def test_latency_smoke(smolvlm_tokenizer_json, tmp_path):
    import latency

    stem = tmp_path / "lat"
    latency.main(["--reps", "2", "--warmup", "0", "--drafts", "1,8", "--chunk-size", "4", "--action-dim", "3",
                  "--state-dim", "3", "--ar-max-tokens", "24", "--skip-memory", "--out", str(stem)])
    res = _read(stem)
    _check_machine(res["machine"])
    rows = res["rows"]
    assert {"adv M=1", "adv M=8", "diffusion", "ar (with fallback)", "ar (pure)", "smolvla 10 steps"} <= set(rows)
    assert "ar" not in rows  # never an `ar` latency without its fallback rate
    assert any(name.startswith("ar@T=") for name in rows)
    fb, pure = rows["ar (with fallback)"], rows["ar (pure)"]
    assert fb["ar_calls"] == 2 and fb["total"]["n"] == 2 and fb["ar_fallback_rate"] == pure["ar_fallback_rate"]
    assert pure["total"]["n"] == 2 - fb["ar_fallback_calls"]  # pure = the timed calls without fallback
    for M in (1, 8):
        row = rows[f"adv M={M}"]
        phases = sum(row["phases"][p]["median_ms"] for p in ("prefill", "draft", "render", "verify", "select"))
        assert 0.3 * row["total"]["median_ms"] < phases < 3 * row["total"]["median_ms"], (row, phases)
        assert row["action_tokens"] > 1 and math.isfinite(row["verify_over_floor"]) and row["verify_over_floor"] > 0
        # the LM-forward floor is the body plus the head: never below the body alone
        assert row["verify_over_lm_forward"] <= row["verify_over_floor"]
    t = res["targets"]
    assert {"verify_over_lm_forward_M8", "ar (with fallback)_over_adv_M8", "adv_M8_over_diffusion",
            "latency_vs_M"} <= set(t)
    assert "ar fallback" in t["ar (with fallback)_over_adv_M8"]["target"]
    assert t["verify_over_lm_forward_M8"]["met"] == (t["verify_over_lm_forward_M8"]["value"] <= 1.2)
    assert res["model_sizes"]["advla"]["params"] > 0 and res["model_sizes"]["smolvla 10 steps"]["params"] > 0
    assert "| adv M=8 |" in stem.with_suffix(".md").read_text()


@pytest.mark.slow  # ~16 s: a fresh interpreter; the benchmarks' memory machinery, not a product path
def test_cpu_memory_probe_sees_a_calls_transient_tensors():
    """In a probe process (glibc mmap threshold fixed at 4 KiB) the sampled resident set sees the ~1 MB a call
    holds at its peak (three 320 KB activations alive at a time, 200 times over), even after warm-up calls."""
    import subprocess

    import common

    code = f"""
import json, sys, torch
sys.path.insert(0, {str(BENCH)!r})
import common
lin = torch.nn.Linear(256, 1024)
def fn():
    x, acc = torch.randn(80, 256), 0.0
    for _ in range(200):
        y = lin(x); z = y * 2; acc += float(z[0, 0])
    return acc
for _ in range(5): fn()
print(json.dumps(common.peak_memory_mb(fn, torch.device("cpu"))))
"""
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **common.MEMORY_PROBE_ENV},
                         capture_output=True, text=True, timeout=120, check=True)
    mb = json.loads(out.stdout.strip().splitlines()[-1])["peak_extra_mb"]
    assert 0.6 < mb < 4, mb


def test_latency_phase_recipe_is_sample_actions():
    """The breakdown re-runs the phases with the model's own methods: it must return what sample_actions does."""
    import common
    import latency

    setup = common.PolicySetup(features=common.Features(image_size=32, state_dim=4, action_dim=4), chunk_size=8)
    policy, pre = common.build_advla(setup, **{k: v for k, v in TINY_OVERRIDES.items() if k != "chunk_size"})
    batch = pre(setup.features.raw_batch(2, seed=3))
    inputs = policy.prepare_inputs(batch)
    noise = latency.smooth_noise(2, 4, 8, 4, torch.Generator().manual_seed(0))
    clock = latency.PhaseClock(torch.device("cpu"))
    index, chosen = latency.adv_phases(policy.model, *inputs, noise, clock)
    out = policy.model.sample_actions(*inputs, mode="adv", num_drafts=4, noise=noise)
    assert torch.equal(index, out.chosen) and torch.equal(chosen, out.actions)
    assert set(clock.times) >= {"prefill", "draft", "render", "verify", "select", "verify_floor", "lm_forward_floor"}


def test_smolvlm2_500m_size_has_the_real_parameter_count(smolvlm_tokenizer_json):
    """The GPU size is SmolVLM2-500M's architecture (about 507M parameters), built on the meta device here; its
    tokenizer names SmolVLM's image tokens, as LeRobot's SmolVLA requires."""
    import common
    from transformers import SmolVLMForConditionalGeneration

    tok = common.smolvlm_tokenizer()
    assert tok.fake_image_token_id == 49152 and tok.global_image_token_id == 49154
    cfg = common.smolvlm_config("smolvlm2-500m", tok)
    with torch.device("meta"):
        model = SmolVLMForConditionalGeneration(cfg)
    n = sum(p.numel() for p in model.parameters())
    assert 480e6 < n < 530e6, n
    assert cfg.text_config.num_hidden_layers == 32 and cfg.vision_config.image_size == 512


# ---- training throughput -------------------------------------------------------------------------------------


def test_train_throughput_smoke(smolvlm_tokenizer_json, tmp_path):
    import train_throughput

    stem = tmp_path / "tp"
    train_throughput.main(["--reps", "1", "--warmup", "1", "--batch-size", "2", "--skip-memory", "--out", str(stem)])
    res = _read(stem)
    _check_machine(res["machine"])
    for name in ("advla", "smolvla"):
        row = res["rows"][name]
        assert row["samples_per_s"] == pytest.approx(2 / (row["step"]["median_ms"] / 1e3))
        assert 0 < row["trainable_params"] <= row["params"]
    t = res["targets"]["advla_over_smolvla_throughput"]
    assert t["value"] == pytest.approx(res["rows"]["advla"]["samples_per_s"] / res["rows"]["smolvla"]["samples_per_s"])
    assert "smolvla_fused_adamw" in res["rows"]  # the optimizer-matched reference row
    for name in ("advla", "smolvla"):  # the breakdown's cells add up to the profiled step (outside ops the rest)
        b = res["rows"][name]["breakdown"]
        cells = sum(sum(v.values()) for v in b["cells_ms"].values())
        assert cells > 0 and cells + b["outside_ops_ms"] == pytest.approx(b["profiled_step_ms"])
        assert b["cells_ms"]["AdamW"]["optimizer"] > 0 and b["cells_ms"]["AdamW"]["forward"] == 0
    assert res["rows"]["advla"]["breakdown"]["cells_ms"]["LM head over the vocabulary"]["forward"] > 0


def test_train_throughput_grammar_loss_on_the_matched_folder(smolvlm_tokenizer_json, tmp_path):
    """--advla-backbone folder --ar-loss-vocab grammar: ADVLA on SmolVLA's 49k tokenizer, L_AR over the grammar
    (the head's vocabulary-wide matmuls vanish from the breakdown)."""
    import train_throughput

    stem = tmp_path / "tp"
    train_throughput.main(["--reps", "1", "--warmup", "1", "--batch-size", "2", "--skip-memory", "--advla-backbone",
                           "folder", "--ar-loss-vocab", "grammar", "--no-smolvla-fused-reference",
                           "--breakdown-steps", "1", "--out", str(stem)])
    res = _read(stem)
    assert res["setup"]["advla_backbone"] == "folder" and res["setup"]["ar_loss_vocab"] == "grammar"
    assert set(res["rows"]) == {"advla", "smolvla"}
    cells = res["rows"]["advla"]["breakdown"]["cells_ms"]
    assert sum(cells["LM head over the vocabulary"].values()) == 0
    assert "same 49k tokenizer" in (stem.with_suffix(".md")).read_text()


# ---- data loading --------------------------------------------------------------------------------------------


def _image_dataset(root: Path, episodes: int = 2, length: int = 10) -> Path:
    """One 64 px camera stored as PNG images (the smallest size the default AV1 video encoder takes), 4-D state
    and action."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"observation.image": {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
                "action": {"dtype": "float32", "shape": (4,), "names": None}}
    ds = LeRobotDataset.create(repo_id="local/dl", fps=10, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for _ in range(length):
            ds.add_frame({"observation.image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                          "observation.state": rng.uniform(-1, 1, 4).astype(np.float32),
                          "action": rng.uniform(-1, 1, 4).astype(np.float32), "task": "press the button"})
        ds.save_episode()
    ds.finalize()
    return root


def test_data_loading_smoke(tmp_path):
    import data_loading

    root = _image_dataset(tmp_path / "ds")
    stem = tmp_path / "dl"
    data_loading.main(["--root", str(root), "--reps", "1", "--warmup", "0", "--batches", "1", "--batch-size", "2",
                       "--chunk-size", "4", "--out", str(stem)])
    res = _read(stem)
    _check_machine(res["machine"])
    rows, checks = res["rows"], res["checks"]
    assert set(rows) == set(data_loading.VARIANTS) and res["training"] is None
    assert checks["same_keys"] and checks["equal_to_reference_decode"] == {"image": True}, checks
    # LeRobot 0.7: the current frame only (0.6.1 also decoded the 4 action rows' images); video: no PNG
    assert [rows[v]["png_decodes_per_sample"] for v in data_loading.VARIANTS] == [1, 0]
    for name, ratio in res["ratios"].items():
        assert ratio == pytest.approx(rows[name.split(" / ")[0]]["samples_per_s"] / rows["image"]["samples_per_s"])


# ---- verifier ablations --------------------------------------------------------------------------------------


def test_verifier_ablations_smoke(checkpoints, tmp_path):
    import verifier

    stem = tmp_path / "ver"
    verifier.main(["--checkpoint", str(checkpoints["fast"]), "--dataset-root", str(checkpoints["dataset"]),
                   "--repo-id", "local/advla_tiny", "--compare-checkpoint", str(checkpoints["bins"]),
                   "--max-frames", "4", "--batch-size", "4", "--sigmas", "0,0.5,2", "--out", str(stem)])
    res = _read(stem)
    assert stem.with_suffix(".png").stat().st_size > 10_000
    assert res["setup"]["episodes"] == [EPISODES - 1]  # the one episode lerobot-train did not see
    main = res["main"]
    M = main["num_drafts"]
    assert M == 4 and main["frames"] == 4
    for source in ("ground_truth", "draft"):
        for row in main["noise_robustness"][source]:
            assert 0 <= row["ci95"][0] <= row["pick_rate"] <= row["ci95"][1] <= 1 and row["n"] == 4
    kth = [k["mean"] for k in main["kth_best"]["mse"]]
    sel = main["selection"]
    assert len(kth) == M and kth[0] == pytest.approx(sel["argmin"]["mean"])
    assert sel["oracle"]["mean"] <= min(kth) + 1e-9 and sel["oracle"]["mean"] <= sel["random"]["mean"]
    assert sel["random"]["mean"] == pytest.approx(sum(kth) / M)  # random = mean over the M drafts
    assert not {"random_draft", "expected_random"} & set(sel)  # one "random" baseline
    # every number printed beside an interval is the interval's own estimate (a Spearman value once sat beside the
    # interval of an MSE difference): a paired mean lies inside its percentile-bootstrap interval
    for name, v in res["targets"].items():
        if "ci95" in v:
            assert v["ci95"][0] <= v["value"] <= v["ci95"][1], (name, v)
    for key in ("argmin_minus_random", "argmin_minus_oracle"):
        assert sel[key]["ci95"][0] <= sel[key]["mean_diff"] <= sel[key]["ci95"][1], key
    rho = sel["spearman_ppl_vs_error"]
    assert rho["ci95"][0] <= rho["mean"] <= rho["ci95"][1] or rho["n"] == 0
    verifier.main(["--rerender", str(stem.with_suffix(".json"))])  # from per_frame alone: the same statistics
    again = _read(stem)
    assert again["main"]["selection"] == main["selection"] and again["targets"] == res["targets"]
    assert 0 <= main["language"]["chosen_changed_rate"] <= 1 and main["language"]["swap_instruction"]
    assert [c["action_codec"] for c in res["codec_ablation"]] == ["textual_fast", "bins"]
    assert set(res["targets"]) == {"clean_pick_rate_sigma0.5", "argmin_below_random", "error_rises_with_K"}


def test_held_out_episodes_come_from_train_config(checkpoints):
    import verifier

    assert verifier.held_out_episodes(checkpoints["fast"], EPISODES) == [EPISODES - 1]


# ---- simulation ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def metaworld_checkpoint(tmp_path_factory):
    pytest.importorskip("metaworld")
    import sim_success
    from lerobot.configs import FeatureType
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.policies.factory import make_policy_config, make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    out = tmp_path_factory.mktemp("mw_ckpt")
    env_cfg, vec_env = sim_success.make_vec_env("button-press-topdown-v3", 1, "default")  # features from the sim
    vec_env.close()
    features = env_to_policy_features(env_cfg)
    cfg = make_policy_config(
        "advla", device="cpu",
        input_features={k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
        output_features={k: v for k, v in features.items() if v.type is FeatureType.ACTION},
        **{**TINY_OVERRIDES, "tiny_image_size": 32},
    )
    torch.manual_seed(0)
    ADVLAPolicy(cfg).save_pretrained(out)
    box = {"min": -torch.ones(4), "max": torch.ones(4), "q01": -torch.ones(4), "q99": torch.ones(4),
           "mean": torch.zeros(4), "std": torch.ones(4)}
    pre, post = make_pre_post_processors(cfg, dataset_stats={"observation.state": box, "action": box})
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def test_sim_success_smoke(metaworld_checkpoint, tmp_path):
    import sim_success

    stem = tmp_path / "sim"
    sim_success.main(["--checkpoint", str(metaworld_checkpoint), "--episodes", "1", "--max-steps", "4",
                      "--out", str(stem)])
    res = _read(stem)
    assert set(res["modes"]) == {"adv", "diffusion", "ar (with fallback)", "ar (pure)"}
    for mode in ("adv", "diffusion", "ar"):
        assert res["per_task"]["button-press-topdown-v3"][mode]["seeds"] == [1000]  # same seed for every mode
    for mode, row in res["modes"].items():
        if row["episodes"]:
            assert row["episodes"] == 1 and 0 <= row["ci95"][0] <= row["success_rate"] <= row["ci95"][1] <= 1, mode
    ar_run = res["per_task"]["button-press-topdown-v3"]["ar"]
    assert ar_run["ar_chunks"][0] >= 1 and 0 <= ar_run["ar_fallbacks"][0] <= ar_run["ar_chunks"][0]
    fb, pure = res["modes"]["ar (with fallback)"], res["modes"]["ar (pure)"]
    assert fb["ar_fallback_rate"] == pytest.approx(ar_run["ar_fallbacks"][0] / ar_run["ar_chunks"][0])
    assert pure["episodes"] == int(ar_run["ar_fallbacks"][0] == 0) == fb["pure_episodes"]
    assert set(res["paired_differences"]) == {"adv_minus_diffusion", "adv_minus_ar", "adv_minus_ar_pure"}
    assert "| ar (pure) |" in stem.with_suffix(".md").read_text()
    check = res["renderer_check"][0]
    assert check["renderer"] == "fast" and check["mean_abs_diff_255"] < 5  # fast frames ~ default frames


# ---- held-out accuracy ---------------------------------------------------------------------------------------

HELDOUT_SMOKE = [
    "--datasets", "two_targets", "--episodes", "two_targets=4", "--held-out", "two_targets=2", "--steps", "4",
    "--log-freq", "1", "--batch-size", "2", "--seeds", "1000", "--max-frames", "8", "--eval-batch-size", "8",
    "--num-drafts", "2", "--image-size", "32", "--chunk-size", "4", "--backbone", "tiny_hidden_size=32",
    "--backbone", "tiny_num_layers=1", "--backbone", "tiny_num_heads=2", "--backbone", "tiny_vision_hidden_size=32",
    "--backbone", "tiny_vision_layers=1",
    "--advla-flags", "--policy.expert_hidden_size=32 --policy.expert_num_layers=1 --policy.expert_num_heads=2",
]


def _heldout(tmp_path: Path, *extra: str) -> dict:
    import heldout_accuracy

    heldout_accuracy.main([*HELDOUT_SMOKE, "--out", str(tmp_path / "work"), "--results", str(tmp_path / "res"),
                           *extra])
    return _read(tmp_path / "res")


def test_heldout_accuracy_smoke(smolvlm_tokenizer_json, tmp_path, monkeypatch):
    """Both policies trained by LeRobot's lerobot-train (its main(), in process: the same code and arguments as the
    CLI) on 2 train episodes of the two-target set, evaluated on its 2 held-out ones. Checks the JSON's structure,
    that every paired difference is ADVLA minus SmolVLA frame by frame (from the arms' own per-frame JSON), that a
    rerun retrains nothing, and that the sensitivity diagnostic reads 0 for an input the policy provably ignores
    (the state zeroed before every prediction, the arms re-evaluated from their checkpoints)."""
    import numpy as np

    import heldout_accuracy

    res = _heldout(tmp_path, "--in-process")
    assert (tmp_path / "res.png").stat().st_size > 10_000
    _check_machine(res["machine"])
    assert res["machine"]["lerobot"] and res["machine"]["cpu"] and isinstance(res["clean_tree"], bool)
    assert res["commit"] == res["machine"]["git_commit"]
    d = res["datasets"]["two_targets"]
    facts = d["facts"]
    assert facts["train_episodes"] == [0, 1] and facts["heldout_episodes"] == [2, 3]
    assert d["heldout_episodes_evaluated"] == [2, 3] and d["frames"] == 8
    arms = {a["policy"]: a for a in (json.loads((Path(r["dir"]) / "arm.json").read_text())
                                     for r in res["arms"].values())}
    assert set(arms) == {"advla", "smolvla"} and not any(r["reused"] for r in res["arms"].values())
    for a in arms.values():
        assert f"--seed=1000" in a["train"]["command"] and "--steps=4" in a["train"]["command"]
        assert a["frames"] == arms["smolvla"]["frames"] and len(a["frames"]) == 8
    selection = arms["advla"]["selection"]
    expected_rows = {"advla diffusion", f"advla adv ({selection})", "advla draft_mean", "advla adv_grammar_mean",
                     "smolvla sample",
                     "smolvla sample (another noise)", "no motion: zero displacement",
                     "best constant (train mean action)"}
    assert set(d["rows"]) == expected_rows
    base = np.asarray(arms["smolvla"]["mse"]["sample"])
    for label, mode in (("advla diffusion", "diffusion"), (f"advla adv ({selection})", "adv"),
                        ("advla draft_mean", "draft_mean")):
        row = d["rows"][label]
        diff = np.asarray(arms["advla"]["mse"][mode]) - base
        np.testing.assert_allclose(row["per_frame"], diff, rtol=0, atol=1e-12)
        assert row["minus_smolvla"] == pytest.approx(diff.mean()) and row["mse"] == pytest.approx(row["mse_per_seed"][0])
        lo, hi = row["ci95_episodes"]
        assert lo <= row["minus_smolvla"] <= hi
        assert d["per_seed"][label]["1000"]["minus_smolvla"] == pytest.approx(diff.mean())
    assert d["rows"]["smolvla sample"]["minus_smolvla"] == 0
    sc = d["score_choice"]["advla"]  # the cheap score's pick paired with the checkpoint's own, same drafts
    own, cheap = np.asarray(arms["advla"]["mse"]["adv"]), np.asarray(arms["advla"]["mse"]["adv_grammar_mean"])
    assert sc["own_score"] == arms["advla"]["verify_score"] == "mean"
    assert sc["grammar_mean_minus_own"] == pytest.approx((cheap - own).mean())
    assert sc["ci95_episodes"][0] <= sc["grammar_mean_minus_own"] <= sc["ci95_episodes"][1]
    assert sc["frames_with_another_pick"] == pytest.approx(float(np.mean(cheap != own)))
    for name, row in d["rows"].items():
        assert row["mse"] >= 0 and len(row["per_frame"]) == 8, name
    sens = d["sensitivity"]
    assert set(sens) == {"advla adv", "advla diffusion", "smolvla sample"}
    for label, v in sens.items():
        assert set(v) == {"state", "cameras", "instruction", "spread"}
        assert v["spread"] > 0 and v["state"] > 0, (label, v)  # noise and the state move every policy's chunk
    follow = d["follow"]["rates"]
    assert follow["ground truth"] == {"true": 1.0, "swapped": 1.0}
    assert all(0 <= r <= 1 for v in follow.values() for r in v.values())
    assert set(res["cost"]) == {"two_targets/advla/seed1000", "two_targets/smolvla/seed1000"}
    assert all(c["s_per_step"] > 0 for c in res["cost"].values())
    md = (tmp_path / "res.md").read_text()
    assert "| advla draft_mean |" in md and "Instruction following" in md and "Verify score, paired" in md

    def no_training(*a, **kw):
        raise AssertionError("a finished arm was retrained")

    monkeypatch.setattr(heldout_accuracy, "run_lerobot_train", no_training)
    again = _heldout(tmp_path, "--in-process")  # every arm reused from its arm.json
    assert all(r["reused"] for r in again["arms"].values()) and again["arms"].keys() == res["arms"].keys()
    assert again["datasets"]["two_targets"]["rows"] == d["rows"]

    for r in res["arms"].values():  # re-evaluate from the checkpoints, the state ignored by construction
        (Path(r["dir"]) / "arm.json").unlink()
    predict = heldout_accuracy.Predictor.__call__

    def state_blind(self, raw, noise):
        return predict(self, {**raw, "observation.state": torch.zeros_like(raw["observation.state"])}, noise)

    monkeypatch.setattr(heldout_accuracy.Predictor, "__call__", state_blind)
    blind = _heldout(tmp_path, "--in-process")["datasets"]["two_targets"]["sensitivity"]
    for label, v in blind.items():
        assert v["state"] < 1e-6 * v["spread"], (label, v)  # ~0: the same noise, a state the policy never reads
        assert v["spread"] > 0


@pytest.mark.slow  # ~1-2 min: two lerobot-train subprocesses (each a fresh interpreter)
def test_heldout_accuracy_lerobot_train_subprocess(smolvlm_tokenizer_json, tmp_path):
    """The default path: each arm is a `lerobot-train` subprocess (its checkpoint and log are the CLI's); ADVLA on
    SmolVLA's own SmolVLM folder (`--advla-backbone folder`, the 49k vocabulary) here."""
    import heldout_accuracy

    res = _heldout(tmp_path, "--advla-backbone", "folder")
    assert res["setup"]["advla_backbone"] == "folder"
    assert set(res["cost"]) == {"two_targets/advla/seed1000", "two_targets/smolvla/seed1000"}
    for arm_id, r in res["arms"].items():
        arm = json.loads((Path(r["dir"]) / "arm.json").read_text())
        assert arm["train"]["in_process"] is False and arm["train"]["s_per_step"] > 0, arm_id
        assert r["command"].split()[0].endswith("lerobot-train")
        if "/advla/" in arm_id:
            assert "--policy.vlm_model_name=" + str(tmp_path / "work" / "backbones") in r["command"]
        assert (Path(arm["checkpoint"]) / "model.safetensors").is_file()
        assert "step:4 " in (Path(r["dir"]) / "train.log").read_text()
    assert heldout_accuracy.EVAL_VERSION >= 1 and res["setup"]["in_process"] is False


# ---- README results ------------------------------------------------------------------------------------------


def test_report_copies_the_scripts_outputs_into_the_readme(tmp_path):
    import report

    results = tmp_path / "results"
    results.mkdir()
    (results / "sim_success.md").write_text("# MetaWorld success: x\n\n| mode | success |\n|---|---|\n| adv | 50% |\n")
    (results / "latency_cpu_tiny.md").write_text("# Latency per chunk\n\n| variant | median ms |\n|---|---|\n| adv M=8 | 1 |\n")
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n\n## Results\n\n{report.BEGIN}\nold\n{report.END}\n\nafter\n")
    text = report.update(readme, results)
    body = text.split(report.BEGIN)[1].split(report.END)[0]
    assert "old" not in body and "| adv M=8 | 1 |" in body and "| adv | 50% |" in body
    assert body.index("Latency per chunk") < body.index("MetaWorld success")  # fixed order: latency first
    assert text.startswith("intro") and text.rstrip().endswith("after")
    assert report.update(readme, results) == text  # idempotent


# ---- the GPU rows --------------------------------------------------------------------------------------------


def _gpu_rows_median(res: dict, name: str) -> float:
    """The median (ms) of a row, or of a phase of `adv M=8`'s recipe ('adv M=8 phases: verify')."""
    if " phases: " in name:
        row, phase = name.split(" phases: ")
        return res["rows"][row]["phases"][phase]["median_ms"]
    return res["rows"][name]["total"]["median_ms"]


def test_gpu_rows_smoke(smolvlm_tokenizer_json, tmp_path):
    """The one-script GPU run at tiny size on the CPU: every row timed in every round, each target's value is the
    ratio of the medians it names, the training ratio that of the samples/s, and the machine and commit recorded."""
    import gpu_rows

    stem = tmp_path / "gpu"
    gpu_rows.main(["--device", "cpu", "--backbone", "tiny", "--dtype", "float32", "--rounds", "2", "--warmup", "1",
                   "--train-rounds", "1", "--train-warmup", "0", "--train-batch-size", "2", "--chunk-size", "4",
                   "--action-dim", "3", "--state-dim", "3", "--skip-memory", "--out", str(stem)])
    res = _read(stem)
    info = res["machine"]
    _check_machine(info)
    assert {"torch", "torch_cuda", "transformers", "lerobot", "python", "git_commit_full", "git_tree_clean"} <= set(info)
    assert res["benchmark"] == "gpu_rows" and res["setup"]["rounds_done"] == 2 and res["setup"]["dtype"] == "float32"
    rows = res["rows"]
    ar_rows = [n for n in rows if n.startswith("ar@T=")]
    assert {"adv M=8", "diffusion", "smolvla 10 steps"} <= set(rows) and len(ar_rows) == 1 and "ar" not in rows
    assert all(row["total"]["n"] == 2 for row in rows.values()), {n: r["total"]["n"] for n, r in rows.items()}
    assert res["model_sizes"]["advla"]["vocab"] == res["model_sizes"]["smolvla 10 steps"]["vocab"]  # same folder
    t = res["targets"]
    assert {"adv_M8_over_diffusion", "adv_M8_over_smolvla 10 steps", f"{ar_rows[0]}_over_adv_M8",
            "verify_over_lm_forward_M8", "adv_M8_ms"} <= set(t)
    assert t["adv_M8_over_diffusion"]["baseline"] == "diffusion"
    assert t["adv_M8_over_smolvla 10 steps"]["baseline"] == "smolvla 10 steps"
    for name, target in t.items():
        assert target["applies"] is False, name  # CPU, tiny: not the run the targets are stated for
        if target["baseline"] is None:
            assert target["value"] == _gpu_rows_median(res, target["numerator"]), name
            continue
        ratio = _gpu_rows_median(res, target["numerator"]) / _gpu_rows_median(res, target["baseline"])
        assert target["value"] == pytest.approx(ratio, rel=1e-9), name
    train = res["training"]
    assert train["rounds"] == 1 and train["autocast"] == "none"
    for row in train["rows"].values():
        assert row["samples_per_s"] == pytest.approx(2 / (row["step"]["median_ms"] / 1e3))
    tp = train["targets"]["advla_over_smolvla_throughput"]
    assert tp["value"] == pytest.approx(train["rows"]["smolvla"]["step"]["median_ms"]
                                        / train["rows"]["advla"]["step"]["median_ms"])
    md = stem.with_suffix(".md").read_text()
    assert "| adv M=8 |" in md and "| advla |" in md and info["git_commit_full"] in md


def test_gpu_rows_rounds_stop_at_the_deadline():
    """Interleaved rounds: every variant once per round; past the deadline only the first timed round runs."""
    import time

    import gpu_rows

    calls: list[str] = []
    fns = {name: (lambda n=name: calls.append(n)) for name in ("a", "b", "c")}
    out = gpu_rows.timed_rounds(fns, rounds=4, warmup=1, device=torch.device("cpu"), deadline=time.monotonic() + 60)
    assert [len(v) for v in out.values()] == [4, 4, 4] and len(calls) == 15
    assert all(sorted(calls[i : i + 3]) == ["a", "b", "c"] for i in range(0, 15, 3))  # each round calls each once
    out = gpu_rows.timed_rounds(fns, rounds=4, warmup=0, device=torch.device("cpu"), deadline=time.monotonic() - 1)
    assert [len(v) for v in out.values()] == [1, 1, 1]
