"""Does verification pay, and from which training budget on? A multi-task budget sweep, offline, on the CPU.

    python experiments/verification_sweep.py all --out outputs/verification_sweep        # record, train, measure
    python experiments/verification_sweep.py heldout --out outputs/verification_sweep   # one stage again

One recipe (the demo's: `tiny` backbone, chunk 20, 10 executed steps, batch 8, lr 3e-4) trained once with
`lerobot-train` on four MetaWorld v3 tasks in one policy, with their language instructions:

- `faucet-open-v3` ("Rotate the faucet counter-clockwise") and `faucet-close-v3` ("Rotate the faucet clockwise"):
  the same scene, the same start; only the instruction says which way to turn (a drafter that ignores or
  confuses the language drafts the wrong direction);
- `coffee-button-v3` and `handle-press-v3`: two short tasks in other scenes.

Scripted experts succeed on 10/10 seeds of each (screened), `EPISODES` recorded per task; the last `HELD_OUT`
episodes of each task are never trained on. Checkpoints every `--save-freq` steps give the training budgets.

Stages (each writes into --out; `all` runs them in order, skipping what exists):
- `record`: the multi-task LeRobotDataset (`record_metaworld_multitask`);
- `train`: `lerobot-train`, checkpoints at every budget;
- `heldout`: per budget, on held-out frames, the same M drafts scored by every scoring/selection rule
  (`heldout_rules` below): paired chosen - random MSE with a 95% CI, oracle gap, rank correlation of each score
  with draft error, distinct texts, draft spread; what the score tracks instead (magnitude, text length,
  smoothness); per-dimension contributions; the AR decode as a reference;
- `sim`: per budget, MetaWorld success of every mode on the same paired seeds (LeRobot's `eval_policy`, see
  `sim_success.py`), Wilson CIs and paired differences;
- `latency`: per-chunk latency of `diffusion`, fixed M and adaptive M on held-out frames (interleaved);
- `smolvla`: LeRobot's SmolVLA trained on the same episodes/steps/schedule, held-out chunk error of it and of
  ADVLA's rules in raw action units;
- `report`: JSON + markdown + one PNG (success vs steps per variant; verifier gain vs steps), and the block
  between the VERIFICATION-SWEEP markers of docs/findings.md.

`all` took about 2.5 h on the 2-core CPU box (recording 24 min, ADVLA training 35, SmolVLA 9, held-out analysis
2-3 min per budget, simulation 15-25 min per budget, under load).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402  (also puts benchmarks/ on the path)
import common  # noqa: E402

logger = logging.getLogger("verification_sweep")


# ---- record and train ----------------------------------------------------------------------------------------


def stage_record(out: Path) -> None:
    from lerobot_policy_advla.demo.metaworld_data import record_metaworld_multitask

    root = out / "dataset"
    if root.exists():
        print(f"record: {root} exists, kept")
        return
    t0 = time.perf_counter()
    # PNG images, as in the recorded results (the recorder's default is now video: lossy frames, other numbers)
    summaries = record_metaworld_multitask(list(sl.TASKS), root, n_episodes=sl.EPISODES, repo_id=sl.REPO_ID, use_videos=False)
    print(f"record: {sum(s.frames for s in summaries)} frames in {time.perf_counter() - t0:.0f} s")


def smolvla_train_command(out: Path, steps: int = sl.STEPS, save_freq: int = sl.SAVE_FREQ) -> list[str]:
    """LeRobot's SmolVLA on the same data, episodes, steps, batch, seed, lr schedule, chunk and image size.

    Its backbone is a random-init SmolVLM with the tiny backbone's sizes (`write_smolvlm_folder`, SmolLM2's 49k
    tokenizer: SmolVLA needs a real tokenizer), all text layers, and the VLM trained like ADVLA's
    (`train_expert_only=false`, vision tower not frozen). SmolVLA's own normalization (mean/std) is kept, so its
    errors are compared in raw action units (`stage_smolvla_heldout`). Checkpoints every `save_freq` steps, as
    ADVLA's, so each budget has its SmolVLA twin (held-out error and simulation success per budget).
    """
    from lerobot_policy_advla import ADVLAConfig
    from lerobot_policy_advla.demo.cli import lerobot_bin

    train, _ = sl.episode_split()
    tiny = ADVLAConfig()
    return [
        lerobot_bin("lerobot-train"), "--policy.type=smolvla", f"--policy.vlm_model_name={out / 'smolvlm_tiny'}",
        "--policy.load_vlm_weights=false", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.chunk_size=20", "--policy.n_action_steps=10", f"--policy.num_vlm_layers={tiny.tiny_num_layers}",
        "--policy.train_expert_only=false", "--policy.freeze_vision_encoder=false",
        "--policy.resize_imgs_with_padding=[128,128]", "--policy.optimizer_lr=0.0003",
        "--policy.scheduler_warmup_steps=100", f"--policy.scheduler_decay_steps={steps}",
        f"--dataset.repo_id={sl.REPO_ID}", f"--dataset.root={out / 'dataset'}", f"--dataset.episodes={json.dumps(train)}",
        f"--steps={steps}", "--batch_size=8", "--num_workers=1", f"--save_freq={save_freq}", "--log_freq=300",
        "--seed=1000", "--trackio.enable=false", f"--output_dir={out / 'smolvla_train'}",
    ]


def smolvla_checkpoint_dir(out: Path, step: int) -> Path:
    return out / "smolvla_train" / "checkpoints" / f"{step:06d}" / "pretrained_model"


def stage_smolvla_train(out: Path, steps: int, save_freq: int) -> None:
    from lerobot_policy_advla import ADVLAConfig

    if smolvla_checkpoint_dir(out, steps).exists():
        print(f"smolvla: {smolvla_checkpoint_dir(out, steps)} exists, kept")
        return
    if not (out / "smolvlm_tiny" / "config.json").exists():
        common.write_smolvlm_folder(out / "smolvlm_tiny", "tiny", common.smolvlm_tokenizer(),
                                    ADVLAConfig(tiny_image_size=128))
    sl.run_lerobot_train(smolvla_train_command(out, steps, save_freq), out, "smolvla_train")


def stage_train(out: Path, steps: int, save_freq: int) -> None:
    if sl.checkpoint_dir(out, steps).exists():
        print(f"train: {sl.checkpoint_dir(out, steps)} exists, kept")
        return
    sl.run_lerobot_train(sl.train_command(out, steps, save_freq), out, "train")


# ---- held-out frames: the same drafts under every scoring rule ---------------------------------------------


def token_number_index(tokenizer, texts: list[str], T: int) -> np.ndarray:
    """For each token of each text, the index of the number (DCT coefficient k*A + d) its first character
    belongs to; separators belong to the number before them, the end marker is -1. (N, T), padding -1."""
    enc = tokenizer(texts, add_special_tokens=False, return_offsets_mapping=True)
    out = np.full((len(texts), T), -1, dtype=np.int64)
    for i, (text, offsets) in enumerate(zip(texts, enc["offset_mapping"], strict=True)):
        char_number = np.cumsum([c == " " for c in text]) - np.array([c == " " for c in text])
        for j, (start, _end) in enumerate(offsets[:T]):
            out[i, j] = -1 if text[start] == "|" else int(char_number[start])
    return out


@torch.no_grad()
def measure_checkpoint(checkpoint: Path, out: Path, args) -> dict[str, np.ndarray]:
    """Per frame: M drafts, their errors, per-token log-probs (full vocabulary and grammar-only), the AR decode."""
    from studylib import chunk_error, hold, load_policy

    policy, pre = load_policy(checkpoint, "cpu")
    model = policy.model
    cfg = policy.config
    batches = sl.load_heldout_batches(out, cfg.chunk_size, args.max_frames, args.batch_size)
    gen = torch.Generator().manual_seed(args.seed)
    M, H = args.num_drafts, cfg.chunk_size
    rec: dict[str, list] = {k: [] for k in ("drafts", "target", "is_pad", "errors", "lp_full", "lp_grammar", "tok_mask",
                                            "tok_number", "ar_actions", "ar_valid", "ar_error", "ar_lp_full",
                                            "task", "episode", "text_len")}
    tasks = sorted({t for b in batches for t in b["task"]})
    for raw, batch, prefix in sl.heldout_prefixes(policy, pre, batches):
        target, is_pad = batch["action"], batch["action_is_pad"]
        B, _, A = target.shape
        drafts = model.draft(prefix, M, noise=torch.randn(B, M, H, A, generator=gen))  # (B, M, H, A)
        texts = model.codec.encode(drafts.reshape(B * M, H, A).float())
        old_cap = model.config.max_action_tokens
        model.config.max_action_tokens = 4096  # score every draft, even a long one (counted in text_len)
        tok, tmask = model.tokenize_action_text(texts, target.device)
        model.config.max_action_tokens = old_cap
        lp_full = model.action_token_logprobs(prefix, tok, tmask)
        lp_gram = model.action_token_logprobs(prefix, tok, tmask, grammar_only=True)
        ar = model.decode_ar(prefix, noise=torch.randn(B, 1, H, A, generator=gen))
        ar_tok, ar_mask = model.tokenize_action_text([t if v else "|" for t, v in zip(ar.texts, ar.valid.tolist(),
                                                                                      strict=True)], target.device)
        ar_lp = sequence_scores_np(model.action_token_logprobs(prefix, ar_tok, ar_mask), ar_mask)
        T = tok.shape[1]
        pad_T = args.max_tokens
        rec["drafts"].append(drafts.numpy())
        rec["target"].append(hold(target, is_pad).numpy())
        rec["is_pad"].append(is_pad.numpy())
        rec["errors"].append(chunk_error(drafts, target, is_pad).numpy())
        for key, val in (("lp_full", lp_full), ("lp_grammar", lp_gram), ("tok_mask", tmask.float())):
            rec[key].append(_pad_T(val.reshape(B, M, T).numpy(), pad_T))
        rec["tok_number"].append(_pad_T(token_number_index(model.tokenizer, texts, T).reshape(B, M, T), pad_T, -1))
        rec["text_len"].append(tmask.sum(1).reshape(B, M).numpy())
        rec["ar_actions"].append(ar.actions.numpy())
        rec["ar_valid"].append(ar.valid.numpy())
        rec["ar_error"].append(chunk_error(ar.actions[:, None], target, is_pad)[:, 0].numpy())
        rec["ar_lp_full"].append(ar_lp)
        rec["task"].append(np.array([tasks.index(t) for t in raw["task"]]))
        rec["episode"].append(raw["episode_index"].numpy())
    arrays = {k: np.concatenate(v) for k, v in rec.items()}
    arrays["task_names"] = np.array(tasks)
    return arrays


def sequence_scores_np(lp: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    from lerobot_policy_advla.verifier import sequence_scores

    return sequence_scores(lp, mask).numpy()


def _pad_T(x: np.ndarray, T: int, fill: float = 0.0) -> np.ndarray:
    if x.shape[-1] > T:
        raise ValueError(f"an action text has {x.shape[-1]} tokens, more than --max-tokens={T}")
    return np.concatenate([x, np.full((*x.shape[:-1], T - x.shape[-1]), fill, dtype=x.dtype)], axis=-1)


def summarize_heldout(a: dict[str, np.ndarray]) -> dict:
    errors = a["errors"]  # (N, M)
    N, M = errors.shape
    expected_random = errors.mean(1)
    oracle = errors.min(1)
    rows = {}
    scores = sl.rule_scores(a)
    chosen_errors = {name: errors[np.arange(N), np.argmax(score, axis=1)] for name, score in scores.items()}
    # aggregates (not one of the drafts): the policy's selection="draft_mean" / "verified_mean"
    order = np.argsort(-scores["mean (paper)"], axis=1, kind="stable")
    half = np.take_along_axis(a["drafts"], order[:, : (M + 1) // 2, None, None], axis=1)
    chosen_errors["draft_mean (no VLM; not a draft)"] = sl.chunk_mse(a["drafts"].mean(1), a["target"], a["is_pad"])
    chosen_errors["verified_mean (not a draft)"] = sl.chunk_mse(half.mean(1), a["target"], a["is_pad"])
    for name, chosen in chosen_errors.items():
        score = scores.get(name, np.zeros_like(errors))
        d = chosen - expected_random
        lo, hi = common.bootstrap_ci(d)
        rows[name] = {
            "mse": float(chosen.mean()),
            "minus_random": float(d.mean()), "ci95_frames": [lo, hi], "ci95_episodes": sl.cluster_ci(d, a["episode"]),
            "beats_random_rate": float((d < 0).mean()),
            "share_of_oracle_gap": float(-d.mean() / max((expected_random - oracle).mean(), 1e-12)),
            # > 0: a higher score goes with a lower error (n/a for rules that only name the chosen draft)
            "rank_corr_with_error": float("nan") if np.isin(score, (0.0, 1.0)).all() else -sl.spearman_rows(score, errors),
        }
    mean_score = scores["mean (paper)"]
    flat = a["drafts"].reshape(N, M, -1)
    magnitude = np.abs(flat).mean(-1)
    smooth = (np.diff(a["drafts"], n=2, axis=2) ** 2).mean((2, 3))
    drivers = {f: {"score_mean": sl.spearman_rows(mean_score, v), "error": sl.spearman_rows(v, errors)}
               for f, v in (("magnitude", magnitude), ("text_length", a["text_len"].astype(float)),
                            ("roughness", smooth))}
    texts_distinct = distinct_texts(a["drafts"])
    half_spread = sl.spread(a["drafts"]) / 2  # mean pairwise squared distance / 2 ~ per-draft variance
    ar_valid = a["ar_valid"].astype(bool)
    return {
        "frames": N, "episodes": int(np.unique(a["episode"]).size), "num_drafts": M,
        "mse": {"expected_random (= diffusion, one draft)": float(expected_random.mean()),
                "oracle": float(oracle.mean()),
                "mean_of_drafts": float(sl.chunk_mse(a["drafts"].mean(1), a["target"], a["is_pad"]).mean()),
                "ar_decode (valid frames)": float(a["ar_error"][ar_valid].mean()) if ar_valid.any() else None,
                "ar_decode median": float(np.median(a["ar_error"][ar_valid])) if ar_valid.any() else None,
                "ar_valid_rate": float(ar_valid.mean())},
        "rules": rows,
        "score_drivers_rank_corr": drivers,
        "distinct_drafts_mean": float(np.mean(texts_distinct)),
        "draft_spread_mean": float(half_spread.mean()), "oracle_gap_mean": float((expected_random - oracle).mean()),
        "dimension_share_of_score_variance": dimension_shares(a),
        "per_task": per_task_mse(a, mean_score),
        "adaptive": adaptive_rows(a, mean_score),
    }


def adaptive_rows(a: dict[str, np.ndarray], score: np.ndarray, m0: int = 2) -> list[dict]:
    """Adaptive M replayed on the same drafts: stop after m0 when their spread <= tau (execute draft 0), else
    verify all M by `score` (N, M). Per tau: share stopped, drafts per chunk, MSE against fixed M with a paired CI."""
    errors = a["errors"]
    N, M = errors.shape
    first = sl.spread(a["drafts"][:, :m0])
    fixed = errors[np.arange(N), np.argmax(score, axis=1)]
    rows = []
    for q in (0.5, 0.67, 0.8, 0.9):
        tau = float(np.quantile(first, q))
        stop = first <= tau
        err = np.where(stop, errors[:, 0], fixed)
        d = err - fixed
        rows.append({"quantile": q, "tau": tau, "stopped": float(stop.mean()),
                     "drafts_per_chunk": float(m0 * stop.mean() + M * (1 - stop.mean())),
                     "mse": float(err.mean()), "mse_fixed_M": float(fixed.mean()), "minus_fixed": float(d.mean()),
                     "ci95_episodes": sl.cluster_ci(d, a["episode"])})
    return rows


def distinct_texts(drafts: np.ndarray, scale: float = 10.0) -> list[int]:
    """Distinct Textual FAST texts among each frame's drafts (the recipe's codec: `fast_scale` 10)."""
    from lerobot_policy_advla.textual_fast import make_codec

    N, M, H, A = drafts.shape
    texts = make_codec("textual_fast", H, A, scale=scale).encode(torch.from_numpy(drafts.reshape(N * M, H, A)).float())
    return [len(set(texts[i * M : (i + 1) * M])) for i in range(N)]


def dimension_shares(a: dict[str, np.ndarray]) -> list[float]:
    """Which action dimension's tokens make the drafts' (sum) scores differ: share of the across-draft variance
    of each dimension's log-prob total (numbers k*A + d belong to dimension d; separators to their number)."""
    A = a["drafts"].shape[-1]
    num = a["tok_number"]
    lp = a["lp_full"] * a["tok_mask"]
    per_dim = np.stack([(lp * ((num >= 0) & (num % A == d))).sum(-1) for d in range(A)], -1)  # (N, M, A)
    var = per_dim.var(1).mean(0)  # (A,)
    return [float(v / max(var.sum(), 1e-12)) for v in var]


def per_task_mse(a: dict[str, np.ndarray], paper: np.ndarray) -> dict:
    out = {}
    for i, name in enumerate(a["task_names"].tolist()):
        sel = a["task"] == i
        e = a["errors"][sel]
        out[name] = {"frames": int(sel.sum()), "random": float(e.mean()),
                     "mean (paper)": float(e[np.arange(e.shape[0]), paper[sel].argmax(1)].mean()),
                     "oracle": float(e.min(1).mean())}
    return out


def stage_heldout(out: Path, args) -> dict:
    """Held-out statistics per budget; raw per-frame arrays in <out>/heldout/<step>.npz (re-summarize freely)."""
    results = {}
    (out / "heldout").mkdir(exist_ok=True)
    for step in args.budgets:
        path = out / "heldout" / f"{step:06d}.npz"
        if not path.exists():
            t0 = time.perf_counter()
            arrays = measure_checkpoint(sl.checkpoint_dir(out, step), out, args)
            np.savez_compressed(path, **arrays)
            print(f"heldout {step}: {arrays['errors'].shape[0]} frames in {time.perf_counter() - t0:.0f} s", flush=True)
        arrays = dict(np.load(path))
        results[step] = summarize_heldout(arrays)
    return results


# ---- simulation ----------------------------------------------------------------------------------------------


VARIANTS = {  # name -> policy config overrides; every variant runs on the same weights and (task, seed) episodes
    "adv": {"inference_mode": "adv"},
    "diffusion": {"inference_mode": "diffusion"},
    "ar": {"inference_mode": "ar"},
}


def parse_variant(text: str) -> tuple[str, dict]:
    """`name=field:value;field:value` (values parsed as JSON when they parse, else strings) or a VARIANTS name."""
    if "=" not in text:
        if text not in VARIANTS:
            raise SystemExit(f"unknown variant {text!r}: one of {sorted(VARIANTS)} or name=field:value;...")
        return text, VARIANTS[text]
    name, spec = text.split("=", 1)
    overrides = {}
    for item in filter(None, spec.split(";")):
        key, value = item.split(":", 1)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return name, overrides


def stage_sim(out: Path, args, *, smolvla: bool = False) -> dict:
    """Success of every variant per budget on the same (task, seed) episodes; one JSON per budget.

    smolvla=True: instead, LeRobot's SmolVLA checkpoint of each budget (`stage_smolvla_train`) as one more mode,
    `smolvla`, on the same episodes, added to that budget's JSON (paired with `adv` and `diffusion` there).
    """
    variants = {"smolvla": {}} if smolvla else dict(parse_variant(v) for v in args.variants)
    results = {}
    (out / "sim").mkdir(exist_ok=True)
    for step in args.sim_budgets:
        path = out / "sim" / f"{step:06d}.json"
        done = json.loads(path.read_text()) if path.exists() else None
        todo = {k: v for k, v in variants.items() if done is None or k not in done["modes"]}
        if todo:
            t0 = time.perf_counter()
            ckpt = smolvla_checkpoint_dir(out, step) if smolvla else sl.checkpoint_dir(out, step)
            res = sl.evaluate_variants(ckpt, todo, args)
            if smolvla:
                res["smolvla_checkpoint"] = res.pop("checkpoint")
            if done is not None:  # add new variants to an earlier run's (same episodes)
                res = _merge_sim(done, res)
            common.write_json(path, res)
            print(f"sim {step}: {time.perf_counter() - t0:.0f} s "
                  + ", ".join(f"{m} {r['successes']}/{r['episodes']}" for m, r in res["modes"].items()), flush=True)
        results[step] = json.loads(path.read_text())
    return results


def _merge_sim(done: dict, new: dict) -> dict:
    """An earlier run's JSON with new variants added (same episodes); paired differences over all of them."""
    merged = {**done, **{k: v for k, v in new.items() if k not in ("modes", "per_task", "paired_differences")}}
    merged["modes"] = {**done["modes"], **new["modes"]}
    merged["per_task"] = {t: {**done["per_task"][t], **new["per_task"][t]} for t in sl.TASKS}
    merged["paired_differences"] = sl.all_paired(merged)
    return merged


def pool_sim(base: dict, extra: dict) -> dict:
    """One budget's sim results on more seeds: `base` and `extra` (the `sim` stage run with another --out and
    --sim-start-seed) pooled per task for the variants both ran, paired differences over all their episodes.
    Refuses overlapping seeds (an episode counted twice)."""
    names = [n for n in base["modes"] if n in extra["modes"]]
    per_task = {}
    for t in sl.TASKS:
        per_task[t] = {}
        for n in names:
            a, b = base["per_task"][t][n], extra["per_task"][t][n]
            if set(a["seeds"]) & set(b["seeds"]):
                raise ValueError(f"{t} / {n}: seeds {sorted(set(a['seeds']) & set(b['seeds']))} are in both runs; "
                                 "run the extra seeds with a --sim-start-seed past the first run's")
            per_task[t][n] = {"successes": a["successes"] + b["successes"], "seeds": a["seeds"] + b["seeds"],
                              "wall_s": a["wall_s"] + b["wall_s"]}

    modes = {n: sl.mode_row([x for t in sl.TASKS for x in per_task[t][n]["successes"]],
                                     sum(per_task[t][n]["wall_s"] for t in sl.TASKS)) for n in names}
    res = {"modes": modes, "per_task": per_task,
           "seeds": sorted({x for t in sl.TASKS for n in names for x in per_task[t][n]["seeds"]})}
    res["paired_differences"] = sl.all_paired(res)
    return res


# ---- SmolVLA on the same data: held-out chunk error in raw action units ------------------------------------


def stage_smolvla_heldout(out: Path, args) -> dict:
    """`smolvla_heldout_budget` at every budget that has both checkpoints: {"budgets": {step: result}}."""
    steps = [s for s in args.budgets if sl.checkpoint_dir(out, s).exists() and smolvla_checkpoint_dir(out, s).exists()]
    if not steps:
        raise SystemExit(f"no budget of {args.budgets} has both an ADVLA and a SmolVLA checkpoint under {out}; "
                         "run the `train` and `smolvla` stages first.")
    budgets = {}
    for step in steps:
        budgets[str(step)] = smolvla_heldout_budget(out, args, step)
        print(f"smolvla held-out {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in budgets[str(step)]["mse"].items()),
              flush=True)
    return {"budgets": budgets}


@torch.no_grad()
def smolvla_heldout_budget(out: Path, args, step: int) -> dict:
    """Held-out chunk MSE in raw action units (each policy's own postprocessor) of SmolVLA and of ADVLA's
    modes/selections at the same steps, on the same frames; raw target chunks from the dataset."""
    from lerobot.policies.factory import make_pre_post_processors
    from studylib import load_policy

    advla, advla_pre = load_policy(sl.checkpoint_dir(out, step), "cpu")
    _, advla_post = make_pre_post_processors(advla.config, pretrained_path=str(sl.checkpoint_dir(out, step)))
    smolvla, s_pre, s_post = sl.load_smolvla(smolvla_checkpoint_dir(out, step))
    batches = sl.load_heldout_batches(out, advla.config.chunk_size, args.max_frames, args.batch_size)
    errs: dict[str, list] = {}
    gen = torch.Generator().manual_seed(args.seed)
    for raw in batches:
        target, is_pad = raw["action"], raw["action_is_pad"]  # raw units (B, H, A)

        def mse(chunk):
            return sl.raw_chunk_mse(chunk, target, is_pad)

        b = s_pre(dict(raw))
        errs.setdefault("smolvla", []).append(mse(s_post(smolvla.predict_action_chunk(b))))
        b = advla_pre(dict(raw))
        images, ids, mask = advla.prepare_inputs(b)
        noise = torch.randn(target.shape[0], args.num_drafts, *target.shape[1:], generator=gen)
        for name, mode, selection in (("advla adv (paper argmin)", "adv", "argmin"), ("advla diffusion", "diffusion",
                                      "argmin"), ("advla draft_mean", "adv", "draft_mean"),
                                      ("advla verified_consensus", "adv", "verified_consensus")):
            advla.config.selection = selection
            res = advla.model.sample_actions(images, ids, mask, mode=mode, num_drafts=args.num_drafts,
                                             noise=noise[:, :1] if mode == "diffusion" else noise)
            errs.setdefault(name, []).append(mse(advla_post(res.actions)))
        advla.config.selection = "argmin"
    rows = {k: torch.cat(v).numpy() for k, v in errs.items()}
    episodes = np.concatenate([b["episode_index"].numpy() for b in batches])
    base = rows["smolvla"]
    return {"steps": step, "frames": int(base.size), "units": "raw action units",
            "mse": {k: float(v.mean()) for k, v in rows.items()},
            "minus_smolvla": {k: {"mean": float((v - base).mean()), "ci95_episodes": sl.cluster_ci(v - base, episodes)}
                              for k, v in rows.items() if k != "smolvla"}}


# ---- latency of adaptive M -----------------------------------------------------------------------------------


@torch.no_grad()
def stage_latency(out: Path, args) -> dict:
    """Per-chunk latency on held-out frames (batch 1): `diffusion`, `adv` fixed M and `adv` adaptive M.

    Every frame runs every variant once per round, in a rotated order (interleaved), on the final checkpoint;
    adaptive M stops on some frames and not on others, so the mean over frames is the number that matters.
    """
    from studylib import load_policy

    step = args.latency_budget
    policy, pre = load_policy(sl.checkpoint_dir(out, step), "cpu")
    batches = sl.load_heldout_batches(out, policy.config.chunk_size, args.latency_frames, 1)
    variants = {"diffusion": {"inference_mode": "diffusion", "adaptive_drafts": 0},
                f"adv M={args.num_drafts}": {"inference_mode": "adv", "adaptive_drafts": 0},
                f"adv adaptive (2 first, tau={args.agreement:g})": {"inference_mode": "adv", "adaptive_drafts": 2,
                                                                    "draft_agreement": args.agreement}}
    rows = sl.time_variants(policy, pre, batches, variants, args.latency_rounds, args.num_drafts)
    base = rows["diffusion"]["mean_ms"]
    for r in rows.values():
        r["mean_vs_diffusion"] = r["mean_ms"] / base
    return {"checkpoint_step": step, "frames": len(batches), "rounds": args.latency_rounds, "variants": rows}


# ---- report --------------------------------------------------------------------------------------------------


def render_markdown(result: dict) -> str:
    lines = [
        "# Verification sweep: does draft-and-verify pay, and from which budget on?",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}.",
        "",
        f"Recipe: `{result['train_command']}`",
        "",
        f"Tasks: {', '.join(sl.TASKS)}; {sl.EPISODES} expert episodes each, the last {sl.HELD_OUT} of each held out.",
        "",
        "## Held-out frames: the same M drafts under every rule",
        "",
        "MSE to the recorded chunk in normalized action units. `minus random` = chosen - expected error of a "
        "uniformly random draft (the mean over the M drafts; a one-draft `diffusion` chunk has the same "
        "expectation), per frame, with 95% bootstrap intervals over frames and over whole episodes. `rank corr` = "
        "mean per-frame Spearman correlation between the rule's score and -error (> 0: the score tracks accuracy).",
        "",
    ]
    for step, h in result["heldout"].items():
        m = h["mse"]
        lines += [f"### {step} steps ({h['frames']} frames of {h['episodes']} episodes, M = {h['num_drafts']})", "",
                  f"random {m['expected_random (= diffusion, one draft)']:.5f}, oracle {m['oracle']:.5f}, mean of "
                  f"drafts {m['mean_of_drafts']:.5f}, AR decode {_fmt(m['ar_decode (valid frames)'])} "
                  f"(median {_fmt(m.get('ar_decode median'))}; valid {100 * m['ar_valid_rate']:.0f}% of frames); distinct "
                  f"Textual FAST texts {h['distinct_drafts_mean']:.1f}"
                  f"/{h['num_drafts']}; spread {h['draft_spread_mean']:.5f}, oracle gap {h['oracle_gap_mean']:.5f}.",
                  "",
                  common.markdown_table(
                      ["rule", "MSE", "minus random", "95% CI frames", "95% CI episodes", "beats random",
                       "share of oracle gap", "rank corr"],
                      [[name, f"{r['mse']:.5f}", f"{r['minus_random']:+.5f}", _ci(r["ci95_frames"]),
                        _ci(r["ci95_episodes"]), f"{100 * r['beats_random_rate']:.0f}%",
                        f"{100 * r['share_of_oracle_gap']:.0f}%", f"{r['rank_corr_with_error']:+.2f}"]
                       for name, r in h["rules"].items()]),
                  "",
                  "What the paper's score tracks (rank correlation with the score / with the error): " + "; ".join(
                      f"{k} {v['score_mean']:+.2f} / {v['error']:+.2f}" for k, v in h["score_drivers_rank_corr"].items())
                  + ". Share of the across-draft score variance per action dimension: "
                  + ", ".join(f"{100 * x:.0f}%" for x in h["dimension_share_of_score_variance"]) + ".", "",
                  "Adaptive M replayed on these drafts (2 first; stop when their mean pairwise squared distance <= "
                  "tau, tau at a quantile of this checkpoint's spreads):", "",
                  common.markdown_table(["tau (quantile)", "stopped", "drafts/chunk", "MSE", "fixed M", "minus fixed",
                                         "95% CI episodes"],
                                        [[f"{r['tau']:.2e} ({r['quantile']:.2f})", f"{100 * r['stopped']:.0f}%",
                                          f"{r['drafts_per_chunk']:.1f}", f"{r['mse']:.5f}", f"{r['mse_fixed_M']:.5f}",
                                          f"{r['minus_fixed']:+.5f}", _ci(r["ci95_episodes"])]
                                         for r in h["adaptive"]]), ""]
    if result.get("sim"):
        lines += ["## Simulation, same weights, same (task, seed) episodes", ""]
        rows = []
        for step, s in result["sim"].items():
            for mode, r in s["modes"].items():
                fb = ("" if r.get("ar_chunks") is None else
                      f"{100 * r['ar_fallback_rate']:.0f}% of {r['ar_chunks']} chunks fell back to a flow draft; "
                      f"episodes without fallback: {r['pure_successes']}/{r['pure_episodes']}")
                rows.append([step, mode, f"{100 * r['success_rate']:.0f}%", _ci([100 * x for x in r["ci95"]], 0),
                             f"{r['successes']}/{r['episodes']}", fb])
        lines += [common.markdown_table(["steps", "variant", "success", "95% CI (Wilson)", "successes",
                                         "ar fallback"], rows), ""]
        lines += [_paired_table(result["sim"]), ""]
    if result.get("sim_pooled"):
        lines += ["## Simulation on more seeds (pooled: the episodes above plus a second run on later seeds)", ""]
        rows = [[step, mode, f"{100 * r['success_rate']:.0f}%", _ci([100 * x for x in r["ci95"]], 0),
                 f"{r['successes']}/{r['episodes']}"] for step, s in result["sim_pooled"].items()
                for mode, r in s["modes"].items()]
        lines += [common.markdown_table(["steps", "variant", "success", "95% CI (Wilson)", "successes"], rows), ""]
        lines += [_paired_table(result["sim_pooled"]), ""]
    if result.get("smolvla"):
        lines += ["## SmolVLA baseline on the same data", "", f"Command: `{result['smolvla']['train_command']}`", "",
                  *smolvla_lines(result["smolvla"]), ""]
    if result.get("latency"):
        lat = result["latency"]
        lines += [f"## Latency per chunk, held-out frames, batch 1 ({lat['frames']} frames x {lat['rounds']} "
                  f"interleaved rounds, checkpoint {lat['checkpoint_step']} steps)", "",
                  f"Machine: {common.machine_line(lat['machine'])}.", "",
                  common.markdown_table(["variant", "mean ms", "median ms", "drafts per chunk", "mean / diffusion"],
                                        [[k, f"{r['mean_ms']:.1f}", f"{r['median_ms']:.1f}",
                                          f"{r['drafts_per_chunk']:.2f}", f"{r['mean_vs_diffusion']:.2f}"]
                                         for k, r in lat["variants"].items()]), ""]
    return "\n".join(lines)


def _paired_table(sims: dict) -> str:
    """Every paired difference of every budget's sim results, one row each."""
    return common.markdown_table(["steps", "paired difference", "points", "95% CI", "episodes"],
                                 [[step, k, f"{d['points']:+.1f}", _ci(d["ci95_points"], 1), d["n"]]
                                  for step, s in sims.items() for k, d in s["paired_differences"].items()])


README_BEGIN, README_END = "<!-- VERIFICATION-SWEEP:BEGIN (experiments/verification_sweep.py report) -->", \
    "<!-- VERIFICATION-SWEEP:END -->"
SUMMARY_RULES = ("mean (paper)", "sum", "consensus (no VLM)", "verified_consensus (mean)",
                 "draft_mean (no VLM; not a draft)")


def readme_summary(result: dict) -> str:
    """The headline tables of docs/findings.md (written between its VERIFICATION-SWEEP markers)."""
    rows = []
    for step, h in result["heldout"].items():
        r = h["rules"]
        rows.append([step, f"{h['mse']['expected_random (= diffusion, one draft)']:.3f}"]
                    + [f"{r[k]['minus_random']:+.3f} {_ci(r[k]['ci95_episodes'], 3)}" for k in SUMMARY_RULES]
                    + [f"{h['mse']['oracle'] - h['mse']['expected_random (= diffusion, one draft)']:+.3f}",
                       f"{r['mean (paper)']['rank_corr_with_error']:+.2f}"])
    lines = [f"Held-out chunk error (MSE, normalized units; {next(iter(result['heldout'].values()))['frames']} frames "
             "of the 8 held-out episodes, M = 8 drafts, the same drafts under every rule): chosen - random with its "
             "95% CI over episodes (< 0: the rule picks better than a random draft, i.e. better than `diffusion`).",
             "",
             common.markdown_table(["steps", "random MSE", "paper (mean log-lik.)", "`sum`", "consensus (no VLM)",
                                    "`verified_consensus`", "`draft_mean` (no VLM)", "oracle - random", "rank corr (paper)"],
                                   rows), ""]
    if result.get("sim"):
        names = list(dict.fromkeys(n for s in result["sim"].values() for n in s["modes"]))
        srows = []
        for step, s in sorted(result["sim"].items(), key=lambda kv: int(kv[0])):
            cells = []
            for n in names:
                r = s["modes"].get(n)
                if r is None:
                    cells.append("-")
                    continue
                cell = f"{r['successes']}/{r['episodes']}"
                if r.get("ar_chunks") is not None:
                    cell += f" ({100 * r['ar_fallback_rate']:.0f}% chunks fell back; pure {r['pure_successes']}/{r['pure_episodes']})"
                cells.append(cell)
            d = s["paired_differences"].get("adv - diffusion")
            srows.append([step, *cells, "-" if d is None else f"{d['points']:+.0f} {_ci(d['ci95_points'], 0)}"])
        lines += ["MetaWorld success, the same 20 (task, seed) episodes per variant (5 seeds x 4 tasks, <= "
                  f"{result.get('sim_max_steps', 150)} steps, fast renderer):", "",
                  common.markdown_table(["steps", *names, "adv - diffusion, points (95% CI)"], srows), ""]
    for step, s in sorted(result.get("sim_pooled", {}).items(), key=lambda kv: int(kv[0])):
        n = next(iter(s["modes"].values()))["episodes"]
        lines += [f"On {n} episodes at {step} steps (the 20 above plus {n - 20} on later seeds, pooled): "
                  + ", ".join(f"{k} {r['successes']}/{r['episodes']}" for k, r in s["modes"].items()) + "; "
                  + ", ".join(f"{k} {d['points']:+.1f} points {_ci(d['ci95_points'], 1)}"
                              for k, d in s["paired_differences"].items()) + ".", ""]
    if result.get("smolvla"):
        lines += [*smolvla_lines(result["smolvla"]), ""]
    if result.get("latency"):
        lat = result["latency"]
        lines += [f"Latency per chunk on held-out frames (batch 1, {lat['frames']} frames x {lat['rounds']} rounds, "
                  f"{lat['checkpoint_step']}-step checkpoint, same machine): " + "; ".join(
                      f"{k} {r['mean_ms']:.0f} ms mean ({r['drafts_per_chunk']:.1f} drafts/chunk, "
                      f"{r['mean_vs_diffusion']:.2f}x diffusion)" for k, r in lat["variants"].items()) + ".", ""]
    return "\n".join(lines)


def smolvla_lines(sv: dict) -> list[str]:
    """The SmolVLA comparison: one sentence on what is matched, a table of held-out chunk MSE per budget."""
    budgets = sorted(sv["budgets"].items(), key=lambda kv: int(kv[0]))
    names = list(budgets[-1][1]["minus_smolvla"])
    rows = [[step, f"{b['mse']['smolvla']:.4f}",
             *(f"{b['mse'][k]:.4f} ({b['minus_smolvla'][k]['mean']:+.4f} {_ci(b['minus_smolvla'][k]['ci95_episodes'], 4)})"
               for k in names)] for step, b in budgets]
    frames = budgets[-1][1]["frames"]
    return [
        f"Against LeRobot's SmolVLA trained on the same episodes, steps, batch, seed, lr schedule, chunk and image size "
        f"(random-init SmolVLM with the tiny sizes, VLM trained as ADVLA's; not matched: SmolVLA's tokenizer is "
        f"SmolLM2's 49k one, ADVLA's the 260-token byte one, and each keeps its own normalization; SmolVLA "
        f"integrates 10 Euler steps, ADVLA its configured `num_steps`), trained {sv.get('steps', sl.STEPS)} steps in "
        f"{sv.get('train_s', float('nan')):.0f} s vs ADVLA's {sv.get('advla_train_s', float('nan')):.0f} s (separate runs "
        f"on a shared box, so not a speed comparison: `benchmarks/train_throughput.py` interleaves the two). Held-out "
        f"chunk MSE in raw action units on the same {frames} frames, each checkpoint against SmolVLA's at the same "
        f"budget (minus SmolVLA, 95% CI over episodes; < 0: ADVLA better):", "",
        common.markdown_table(["steps", "SmolVLA", *names], rows)]


def update_readme(readme: Path, summary: str) -> None:
    sl.write_block(readme, README_BEGIN, README_END, summary)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.5f}"


def _ci(ci, digits: int = 5) -> str:
    return f"[{ci[0]:+.{digits}f}, {ci[1]:+.{digits}f}]"


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    if result.get("sim"):
        steps = sorted(result["sim"], key=int)
        names = list(dict.fromkeys(n for st in steps for n in result["sim"][st]["modes"]))
        for i, mode in enumerate(names):
            have = [st for st in steps if mode in result["sim"][st]["modes"]]
            rates = [100 * result["sim"][st]["modes"][mode]["success_rate"] for st in have]
            lo = [100 * result["sim"][st]["modes"][mode]["ci95"][0] for st in have]
            hi = [100 * result["sim"][st]["modes"][mode]["ci95"][1] for st in have]
            x = [int(st) + 40 * (i - len(names) / 2) for st in have]  # side by side: equal rates stay visible
            axes[0].errorbar(x, rates, yerr=[np.subtract(rates, lo), np.subtract(hi, rates)], marker="os^Dvx"[i % 6],
                             capsize=2, label=mode, linestyle="-" if len(have) > 1 else "none")
        axes[0].set(xlabel="training steps", ylabel="success %",
                    title="MetaWorld success, 20 paired episodes (Wilson 95% CI)")
        axes[0].legend()
    steps = sorted(result["heldout"], key=int)
    x = [int(s) for s in steps]
    for name in [*SUMMARY_RULES, "nearest AR decode (reference)"]:
        y = [result["heldout"][s]["rules"][name]["minus_random"] for s in steps]
        lo = [result["heldout"][s]["rules"][name]["ci95_episodes"][0] for s in steps]
        hi = [result["heldout"][s]["rules"][name]["ci95_episodes"][1] for s in steps]
        axes[1].errorbar(x, y, yerr=[np.subtract(y, lo), np.subtract(hi, y)], marker="o", capsize=2, label=name)
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].set(xscale="log", xlabel="training steps", ylabel="chosen - random MSE (< 0: selection helps)",
                title="verifier gain on held-out frames (episode CI)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["record", "train", "heldout", "sim", "latency", "smolvla", "smolvla_sim",
                                      "report", "all"])
    p.add_argument("--out", type=Path, default=Path("outputs/verification_sweep"))
    p.add_argument("--steps", type=int, default=sl.STEPS)
    p.add_argument("--save-freq", type=int, default=sl.SAVE_FREQ)
    p.add_argument("--budgets", type=lambda s: [int(x) for x in s.split(",")], default=list(sl.DEFAULT_BUDGETS))
    p.add_argument("--num-drafts", type=int, default=8)
    p.add_argument("--max-frames", type=int, default=256)
    p.add_argument("--max-tokens", type=int, default=512, help="per-token arrays are padded to this length")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-budgets", type=lambda s: [int(x) for x in s.split(",")], default=[600, 1200, 3000])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS),
                   help="VARIANTS names or name=field:value;field:value (policy config overrides)")
    p.add_argument("--sim-episodes", type=int, default=5, help="seeds per task (paired across modes)")
    p.add_argument("--sim-start-seed", type=int, default=1000)
    p.add_argument("--sim-max-steps", type=int, default=150)
    p.add_argument("--sim-pool", type=Path, default=None,
                   help="report: another sweep folder whose sim/ holds the same budgets on later seeds (pooled)")
    p.add_argument("--readme", type=lambda v: Path(v) if v else None, default=sl.FINDINGS,
                   help="the file (docs/findings.md) whose VERIFICATION-SWEEP block `report` rewrites ('' to skip)")
    p.add_argument("--latency-budget", type=int, default=sl.STEPS)
    p.add_argument("--latency-frames", type=int, default=64)
    p.add_argument("--latency-rounds", type=int, default=3)
    p.add_argument("--agreement", type=float, default=1e-3, help="draft_agreement of the adaptive-M variants")
    p.add_argument("--results", type=Path, default=sl.RESULTS_DIR / "verification_sweep")
    return p.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.stage in ("record", "all"):
        stage_record(out)
    if args.stage in ("train", "all"):
        stage_train(out, args.steps, args.save_freq)
    if args.stage in ("smolvla", "all"):
        stage_smolvla_train(out, args.steps, args.save_freq)
        common.write_json(out / "smolvla_heldout.json", stage_smolvla_heldout(out, args))
    if args.stage == "sim":  # simulation only (its own JSON per budget); `report` assembles everything
        stage_sim(out, args)
    if args.stage in ("smolvla_sim", "all"):  # SmolVLA's checkpoints as one more mode of each budget's JSON
        stage_sim(out, args, smolvla=True)
    if args.stage in ("latency", "all"):
        info = common.machine_info("cpu")
        lat = stage_latency(out, args)
        common.finish_machine_info(info)
        common.write_json(out / "latency.json", {"machine": info, **lat})
    if args.stage in ("heldout", "report", "all"):
        info = common.machine_info("cpu")
        result = {"benchmark": "verification_sweep", "command": " ".join(["python", *sys.argv]), "machine": info,
                  "train_command": (out / "train_command.txt").read_text().strip()
                  if (out / "train_command.txt").exists() else " ".join(sl.train_command(out)),
                  "heldout": stage_heldout(out, args)}
        if args.stage == "all":
            stage_sim(out, args)
        if args.stage in ("report", "all"):
            result["sim_max_steps"] = args.sim_max_steps
            result["sim"] = {int(f.stem): json.loads(f.read_text()) for f in sorted((out / "sim").glob("*.json"))}
            if args.sim_pool:  # the same budgets on more seeds (another --out): pooled per budget
                result["sim_pooled"] = {int(f.stem): pool_sim(result["sim"][int(f.stem)], json.loads(f.read_text()))
                                        for f in sorted((args.sim_pool / "sim").glob("*.json"))
                                        if int(f.stem) in result["sim"]}
            if (out / "latency.json").exists():
                result["latency"] = json.loads((out / "latency.json").read_text())
            if (out / "smolvla_heldout.json").exists():
                result["smolvla"] = json.loads((out / "smolvla_heldout.json").read_text())
                result["smolvla"]["train_command"] = (out / "smolvla_train_command.txt").read_text().strip()
                result["smolvla"]["train_s"] = sl.train_seconds(out / "smolvla_train.log")
                result["smolvla"]["steps"] = args.steps
                result["smolvla"]["advla_train_s"] = sl.train_seconds(out / "train.log")
        common.finish_machine_info(info)
        result = json.loads(json.dumps(result, default=str))
        common.write_outputs(args.results, result, render_markdown(result))
        plot(result, args.results.with_suffix(".png"))
        if args.stage == "report" and args.readme:
            update_readme(args.readme, readme_summary(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
