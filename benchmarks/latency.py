"""Per-chunk latency of ADVLA's inference modes against LeRobot's SmolVLA at a matched size.

    python benchmarks/latency.py                                   # CPU, built-in tiny backbone
    python benchmarks/latency.py --device cuda --size smolvlm2-500m # GPU, SmolVLM2-500M-sized random-init backbones

What is timed (batch 1, one chunk per call, warm-up rounds first, then `--reps` interleaved rounds):
- `adv` for M in --drafts (4 Euler steps by default), `diffusion` (one draft), `ar` (grammar-constrained greedy
  decoding), each through `ADVLAPolicy.predict_action_chunk` on a preprocessed batch (the user-facing call).
  `adv M=8 grammar_mean` scores the same 8 drafts under the log-softmax over the grammar's tokens only;
  `ar` is reported as two rows: `ar (with fallback)` over every timed call, and `ar (pure)` over the calls whose
  text was valid (an invalid text is replaced by a flow draft, `ar_invalid_fallback=diffusion`, and that call is
  no AR measurement), each with the fallback rate of the timed calls beside it (one fixed input: 0 or 100%);
- LeRobot's `SmolVLAPolicy.predict_action_chunk` built from a local SmolVLM folder with the same text/vision
  sizes, cameras, resolution and chunk length (10 flow steps, its default), with all text layers (matched) and,
  where it differs, with SmolVLA's default of the first 16 layers;
- the breakdown of `adv` into prefill / draft / render / verify / select, re-running the phases with the very
  methods `sample_actions` calls (`prefill`, `draft`, `codec.encode` + `tokenize_action_text`,
  `score_action_ids`, `select_drafts`); the script checks that this recipe returns exactly what
  `sample_actions` returns;
- the verify compute floor: a bare language-model forward over the same (M, T) action tokens on a prefix cache
  already expanded to M rows: `backbone.run_lm` then the LM head over the scored positions (`lm_forward_floor`;
  no cache expansion, no log-softmax, no gather). `verify_floor` is the body alone (no LM head), as a detail.
  The floor's head materializes the (M, T-1, V) logits of every position, padded ones included; the verify pass
  (`verify_score=mean`) applies the head to the real positions only, in blocks of a few MiB
  (`Scoring.full_vocab_logprobs`), so `verify / lm_forward_floor` may come out below 1.
- peak extra memory of every row (CPU: a separate probe process, `common.memory_probe`; CUDA: in-process): the
  `adv` rows' is that of the whole call, the chunked verify pass included.

Random-init caveat: an untrained expert returns its input noise and an untrained LM decodes arbitrary text. So
without --checkpoint the drafts are fed smooth random chunks (`smooth_noise`: what trained drafts look like, so
the action texts have a realistic length, reported as `action_tokens`), and `ar` is also timed teacher-forced
on the median draft text (`ar@T`: the same per-token work as decoding a text of that length). With --checkpoint
(a trained ADVLA checkpoint) everything is natural: Gaussian noise, free AR decoding.

Writes <out>.json and <out>.md. See benchmarks/README.md for the targets and the recorded results.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import lerobot_policy_advla  # noqa: E402, F401  (registers --policy.type=advla for checkpoints' config.json)

logger = logging.getLogger("latency")


# ---- inputs --------------------------------------------------------------------------------------------------


def smooth_noise(batch: int, drafts: int, horizon: int, action_dim: int, generator: torch.Generator) -> torch.Tensor:
    """(B, M, H, A) random quadratic trajectories in [-1, 1]: stand-ins for trained drafts (short action texts)."""
    t = torch.linspace(0, 1, horizon)[None, None, :, None]
    c = torch.randn(batch, drafts, 3, action_dim, generator=generator) * 0.4
    return (c[:, :, 0:1] + c[:, :, 1:2] * t + c[:, :, 2:3] * t**2).clamp(-1, 1)


def draft_noise(args, batch: int, drafts: int, horizon: int, action_dim: int, device) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + drafts)
    if args.checkpoint:
        return torch.randn(batch, drafts, horizon, action_dim, generator=g).to(device)
    return smooth_noise(batch, drafts, horizon, action_dim, g).to(device)


# ---- the adv recipe, phase by phase --------------------------------------------------------------------------


class PhaseClock:
    """Accumulates per-phase durations (device-synchronized) of repeated recipe runs."""

    def __init__(self, device: torch.device):
        self.device = device
        self.times: dict[str, list[float]] = {}
        self._t = 0.0

    def start(self) -> None:
        common.synchronize(self.device)
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        common.synchronize(self.device)
        now = time.perf_counter()
        self.times.setdefault(name, []).append(now - self._t)
        self._t = now


@torch.no_grad()
def adv_phases(model, images, ids, mask, noise: torch.Tensor, clock: PhaseClock | None, *, floor: bool = True):
    """`sample_actions` in `adv` mode, one phase at a time (same methods, same order). Returns (chosen, actions).

    With `floor`, also times the verify compute floor: `run_lm` over the same action-token embeddings on a cache
    already expanded to B*M rows (expansion and embedding lookup untimed).
    """
    from lerobot_policy_advla.modeling_advla import expand_cache
    from lerobot_policy_advla.verifier import select_drafts

    clock = clock or PhaseClock(images[0].device)
    B, M, H, A = noise.shape
    clock.start()
    prefix = model.prefill(images, ids, mask)
    clock.lap("prefill")
    drafts = model.draft(prefix, M, noise=noise)  # (B, M, H, A)
    clock.lap("draft")
    texts = model.codec.encode(drafts.reshape(B * M, H, A).float().cpu())
    act_ids, act_mask = model.tokenize_action_text(texts, drafts.device)  # (B*M, T)
    clock.lap("render")
    scores = model.score_action_ids(prefix, act_ids, act_mask).reshape(B, M)
    clock.lap("verify")
    sel = select_drafts(scores, model.config.selection, k=model.config.selection_k)
    chosen = drafts[torch.arange(B, device=drafts.device), sel.index]
    clock.lap("select")
    if floor:
        cache = expand_cache(prefix.cache, M)
        attn = torch.cat([prefix.pad_mask.repeat_interleave(M, 0), act_mask], dim=1).long()
        pos = model.backbone.continue_positions(prefix.next_position.repeat_interleave(M, 0), act_ids.shape[1])
        emb = model.backbone.embed_tokens(act_ids)
        clock.start()
        hidden, _ = model.backbone.run_lm(emb, attn, pos, past_key_values=cache, use_cache=True)
        clock.lap("verify_floor")
        model.backbone.lm_logits(hidden[:, :-1])  # the LM head over the same positions verify scores
        clock.lap("floor_head")
        clock.times.setdefault("lm_forward_floor", []).append(clock.times["verify_floor"][-1] + clock.times["floor_head"][-1])
    clock.times.setdefault("action_tokens", []).append(float(act_mask.sum(1).float().mean()))
    return sel.index, chosen


@torch.no_grad()
def ar_teacher_forced(model, images, ids, mask, target_ids: torch.Tensor, target_mask: torch.Tensor) -> None:
    """The work of AR decoding a text of T tokens: each step the constrained argmax over the grammar's tokens (its
    result unused) and one cached LM step on the *given* token. target_ids/mask (B, T). Mirrors `decode_ar`."""
    from lerobot_policy_advla.modeling_advla import expand_cache

    prefix = model.prefill(images, ids, mask)
    B, T = target_ids.shape
    cache = expand_cache(prefix.cache, 1)
    attn, pos = prefix.pad_mask.long(), prefix.next_position.clone()
    logits = prefix.last_logits[:, model.grammar_token_ids(attn.device)]  # (B, K)
    pieces = [[model.tokenizer.decode([int(t)]) for t in row[m]] for row, m in zip(target_ids, target_mask, strict=True)]
    texts = [""] * B
    for j in range(T):
        for b in range(B):
            if j < len(pieces[b]):
                model.constrained_argmax(logits[b], texts[b])
                texts[b] += pieces[b][j]
        attn = torch.cat([attn, torch.ones(B, 1, dtype=attn.dtype, device=attn.device)], dim=1)
        hidden, cache = model.backbone.run_lm(model.backbone.embed_tokens(target_ids[:, j : j + 1]), attn,
                                              model.backbone.continue_positions(pos, 1), past_key_values=cache,
                                              use_cache=True)
        pos = pos + 1
        logits = model.grammar_logits(hidden[:, -1])
    model.codec.decode(texts)


# ---- building the variants -----------------------------------------------------------------------------------


def load_advla(args, setup: common.PolicySetup):
    if not args.checkpoint:
        backbone = {}
        if args.advla_backbone == "folder" and setup.size == "tiny":  # the SmolVLA baseline's folder, 49k vocab
            backbone = {"vlm_model_name": str(setup.folder), "load_vlm_weights": False}
        return common.build_advla(setup, num_steps=args.num_steps, **backbone)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_advla.modeling_advla import ADVLAPolicy

    policy = ADVLAPolicy.from_pretrained(args.checkpoint).to(setup.device).eval()
    policy.config.num_steps = args.num_steps
    cfg = PreTrainedConfig.from_pretrained(args.checkpoint)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(args.checkpoint),
                                      preprocessor_overrides={"device_processor": {"device": str(setup.device)}})
    return policy, pre


@contextlib.contextmanager
def advla_settings(policy, **fields):
    old = {k: getattr(policy.config, k) for k in fields}
    for k, v in fields.items():
        setattr(policy.config, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(policy.config, k, v)


def advla_call(policy, batch, noise, **fields) -> Callable[[], object]:
    def call():
        with advla_settings(policy, **fields), torch.no_grad():
            return policy.predict_action_chunk(batch, noise=noise)

    return call


def check_recipe_matches(policy, inputs, noise) -> None:
    """The phase recipe must return what `sample_actions` returns (else the breakdown would time something else)."""
    out = policy.model.sample_actions(*inputs, mode="adv", num_drafts=noise.shape[1], noise=noise)
    index, chosen = adv_phases(policy.model, *inputs, noise, None, floor=False)
    if not (torch.equal(index, out.chosen) and torch.equal(chosen, out.actions)):
        raise AssertionError("benchmark phase recipe diverged from ADVLAModel.sample_actions: update adv_phases")


def recording_ar_fallback(policy, call, log: list[bool]) -> Callable[[], object]:
    """`call` (an `ar` predict_action_chunk), appending to `log` whether its chunk fell back to a flow draft."""

    def recorded():
        out = call()
        log.append(any(policy.last_diagnostics.get("ar_fallback", [])))
        return out

    return recorded


def build_variants(args, setup, device, policy, batch, inputs, clocks, smolvla, ar_log):
    """name -> zero-argument call; `clocks` receives the per-M phase clocks, `ar_log` the `ar` calls' fallbacks."""
    H, A = policy.config.chunk_size, policy.model.action_dim
    fns: dict[str, Callable[[], object]] = {}
    for M in args.drafts:
        noise = draft_noise(args, 1, M, H, A, device)
        fns[f"adv M={M}"] = advla_call(policy, batch, noise, inference_mode="adv", num_drafts=M)
        clocks[M] = PhaseClock(device)
        fns[f"adv M={M} phases"] = (lambda n=noise, c=clocks[M]: adv_phases(policy.model, *inputs, n, c))
    noise8 = draft_noise(args, 1, 8, H, A, device)
    fns["diffusion"] = advla_call(policy, batch, noise8[:, :1], inference_mode="diffusion")
    # the same drafts scored under the log-softmax over the codec grammar's tokens only (K rows of the LM head, not V)
    fns["adv M=8 grammar_mean"] = advla_call(policy, batch, noise8, inference_mode="adv", num_drafts=8,
                                             verify_score="grammar_mean")
    ar_cap = {"max_action_tokens": args.ar_max_tokens} if args.ar_max_tokens else {}
    ar_call = advla_call(policy, batch, noise8[:, :1], inference_mode="ar", **ar_cap)
    fns["ar"] = recording_ar_fallback(policy, ar_call, ar_log)  # split into pure / with fallback in `assemble`
    if not args.checkpoint:
        with torch.no_grad():
            drafts8 = policy.model.draft(policy.model.prefill(*inputs), 8, noise=noise8)  # (1, 8, H, A)
        texts = policy.model.codec.encode(drafts8[0].float().cpu())
        ids, mask = policy.model.tokenize_action_text(texts, device)
        m = int(mask.sum(1).float().median())  # the median draft text: T tokens
        row = int((mask.sum(1) == m).nonzero()[0]) if bool((mask.sum(1) == m).any()) else 0
        fns[f"ar@T={m}"] = lambda: ar_teacher_forced(policy.model, *inputs, ids[row : row + 1], mask[row : row + 1])
    for name, (sv_policy, sv_batch, _) in smolvla.items():
        fns[name] = (lambda p=sv_policy, b=sv_batch: _smolvla_call(p, b))
    return fns


def preprocessor_variants(args, setup, advla_pre, smolvla_pres: dict) -> dict:
    """The per-call processor cost (normalization, prompt text, tokenization) each policy adds to a chunk."""
    raw = setup.features.raw_batch(1, seed=0, task=args.task)
    fns = {"advla preprocessor": lambda: advla_pre(dict(raw))}
    if smolvla_pres:  # the SmolVLA variants share one processor recipe
        smolvla_pre = next(iter(smolvla_pres.values()))
        fns["smolvla preprocessor"] = lambda: smolvla_pre(dict(raw))
    return fns


@torch.no_grad()
def _smolvla_call(policy, batch):
    return policy.predict_action_chunk(batch)


def build_smolvla_variants(args, setup: common.PolicySetup, device) -> dict:
    if args.skip_smolvla:
        return {}
    out = {}
    layer_options = [None] + ([16] if common.text_layers(setup) > 16 else [])
    for layers in layer_options:
        policy, pre = common.build_smolvla(setup, num_vlm_layers=layers, num_steps=args.smolvla_steps)
        batch = pre(setup.features.raw_batch(1, seed=0, task=args.task))
        name = f"smolvla {args.smolvla_steps} steps" + (f" ({layers} VLM layers, its default)" if layers else "")
        out[name] = (policy, batch, pre)
    return out


# ---- the run -------------------------------------------------------------------------------------------------


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    device = common.resolve_device(args.device)
    cpu_memory = None
    if device.type == "cpu" and not args.skip_memory and not args.memory_probe:  # first: no models held meanwhile
        cpu_memory = common.memory_probe(Path(__file__), args.argv)
    load = common.wait_for_quiet(args.max_load, args.wait_quiet) if not args.memory_probe else common.load_average()
    info = common.machine_info(str(device))
    info["load_avg_1min_before_timing"] = load
    with tempfile.TemporaryDirectory(prefix="advla_latency_") as tmp:
        setup = common.PolicySetup(size=args.size, chunk_size=args.chunk_size, device=str(device), dtype=args.dtype)
        if args.checkpoint:
            from lerobot.configs.policies import PreTrainedConfig

            ckpt_cfg = PreTrainedConfig.from_pretrained(args.checkpoint)
            setup.features = common.Features.from_config(ckpt_cfg)
            setup.chunk_size = ckpt_cfg.chunk_size
        else:
            setup.features = common.Features.with_cameras(args.cameras, image_size=common.NATIVE_IMAGE_SIZE[args.size],
                                                          state_dim=args.state_dim, action_dim=args.action_dim)
            ckpt_cfg = None
        if args.size != "tiny" or not args.skip_smolvla or args.advla_backbone == "folder":
            common.prepare_folder(setup, Path(tmp), ckpt_cfg if ckpt_cfg is not None and ckpt_cfg.is_tiny_backbone else None)
        t0 = time.perf_counter()
        policy, pre = load_advla(args, setup)
        batch = pre(setup.features.raw_batch(1, seed=0, task=args.task))
        smolvla = build_smolvla_variants(args, setup, device)
        build_s = time.perf_counter() - t0
        inputs = tuple(policy.prepare_inputs(batch))
        check_recipe_matches(policy, inputs, draft_noise(args, 1, 8, setup.chunk_size, policy.model.action_dim, device))
        clocks: dict[int, PhaseClock] = {}
        ar_log: list[bool] = []
        fns = build_variants(args, setup, device, policy, batch, inputs, clocks, smolvla, ar_log)
        fns.update(preprocessor_variants(args, setup, pre, {n: v[2] for n, v in smolvla.items()}))
        untimed = {name: fn for name, fn in fns.items() if not name.endswith("phases")}
        if args.memory_probe:
            common.probe_variants(untimed, device, args.memory_probe)
            return {}
        info["load_avg_1min_before_timing"] = common.load_average()
        t0 = time.perf_counter()
        timings = common.interleaved_timings(fns, reps=args.reps, warmup=args.warmup, device=device)
        timing_s = time.perf_counter() - t0
        ar_fallbacks = ar_log[args.warmup : args.warmup + args.reps]  # the timed calls, in order
        assert len(ar_log) == args.warmup + args.reps, "the ar variant was called outside the timed rounds"
        memory = cpu_memory if cpu_memory is not None else measure_memory(args, untimed, device)
        ar_info = ar_diagnostics(policy, batch, device, args.ar_max_tokens)
        sizes = model_sizes(policy, smolvla)
    common.finish_machine_info(info)
    return assemble(args, setup, info, timings, clocks, memory, ar_info, sizes, build_s, timing_s, ar_fallbacks)


def measure_memory(args, fns: dict, device: torch.device) -> dict:
    """Peak extra memory per variant on CUDA (exact, in-process). CPU memory comes from `common.memory_probe`."""
    if args.skip_memory or device.type != "cuda":
        return {}
    return {name: common.peak_memory_mb(fn, device) for name, fn in fns.items()}


def ar_diagnostics(policy, batch, device, ar_max_tokens: int | None) -> dict:
    cap = {"max_action_tokens": ar_max_tokens} if ar_max_tokens else {}
    with advla_settings(policy, inference_mode="ar", **cap), torch.no_grad():
        policy.predict_action_chunk(batch)
    texts = policy.last_diagnostics["ar_texts"]
    _, mask = policy.model.tokenize_action_text(texts, device)
    return {"tokens": mask.sum(1).tolist(), "valid": policy.last_diagnostics["ar_valid"], "text": texts[0][:200]}


def model_sizes(policy, smolvla) -> dict:
    out = {"advla": {"params": common.count_params(policy), "param_mb": common.param_mb(policy),
                     "expert_params": common.count_params(policy.model.expert),
                     "vocab": policy.model.backbone.vocab_size}}
    for name, (p, _, _) in smolvla.items():
        out[name] = {"params": common.count_params(p), "param_mb": common.param_mb(p),
                     "expert_params": common.count_params(p.model.vlm_with_expert.lm_expert),
                     "vocab": int(p.model.vlm_with_expert.vlm.config.text_config.vocab_size)}
    return out


def ar_rows(secs: list[float], fallbacks: list[bool], extra: dict) -> dict:
    """The timed `ar` calls as `ar (with fallback)` (all) and `ar (pure)` (valid text only), fallback rate in both."""
    n_fb = sum(fallbacks)
    rate = {"ar_fallback_rate": n_fb / max(len(fallbacks), 1), "ar_fallback_calls": n_fb, "ar_calls": len(fallbacks)}
    pure = [s for s, fb in zip(secs, fallbacks, strict=True) if not fb]
    nan = float("nan")
    pure_total = common.summarize(pure) if pure else {"median_ms": nan, "p90_ms": nan, "mean_ms": nan,
                                                      "min_ms": nan, "n": 0}
    return {"ar (with fallback)": {"total": common.summarize(secs), **rate, **extra},
            "ar (pure)": {"total": pure_total, **rate, **extra}}


def assemble(args, setup, info, timings, clocks, memory, ar_info, sizes, build_s, timing_s, ar_fallbacks) -> dict:
    rows = {}
    for name, secs in timings.items():
        if name.endswith("phases"):
            continue
        extra = {"memory": memory[name]} if name in memory else {}
        if name == "ar":
            rows.update(ar_rows(secs, ar_fallbacks, {**extra, "action_tokens": common.median(ar_info["tokens"])}))
            continue
        rows[name] = {"total": common.summarize(secs), **extra}
    for M, clock in clocks.items():
        phases = {k: common.summarize(v) for k, v in clock.times.items() if k != "action_tokens"}
        rows[f"adv M={M}"]["phases"] = phases
        rows[f"adv M={M}"]["action_tokens"] = common.median(clock.times["action_tokens"])
        rows[f"adv M={M}"]["verify_over_floor"] = phases["verify"]["median_ms"] / phases["verify_floor"]["median_ms"]
        rows[f"adv M={M}"]["verify_over_lm_forward"] = (phases["verify"]["median_ms"]
                                                         / phases["lm_forward_floor"]["median_ms"])
    result = {
        "benchmark": "latency",
        "command": " ".join(["python", *sys.argv]),
        "machine": info,
        "setup": {"size": setup.size, "advla_backbone": args.advla_backbone if setup.size == "tiny" else "folder",
                  "device": setup.device, "dtype": setup.dtype, "chunk_size": setup.chunk_size,
                  "cameras": list(setup.features.camera_keys), "image_size": setup.features.image_size,
                  "state_dim": setup.features.state_dim, "action_dim": setup.features.action_dim,
                  "num_steps": args.num_steps, "smolvla_steps": args.smolvla_steps, "batch_size": 1,
                  "reps": args.reps, "warmup": args.warmup, "checkpoint": args.checkpoint,
                  "ar_max_tokens": args.ar_max_tokens or "config",
                  "draft_inputs": "gaussian noise" if args.checkpoint else "smooth_noise (random-init stand-in)"},
        "model_sizes": sizes,
        "ar_decoding": ar_info,
        "rows": rows,
        "build_s": build_s,
        "timing_s": timing_s,
    }
    result["targets"] = targets(result, args)
    return result


def _median(rows, name):
    return rows[name]["total"]["median_ms"] if name in rows else None


def _fallback_note(row: dict) -> str:
    """'ar fallback 5% of 20 calls' for an `ar` row, '' for any other."""
    if "ar_fallback_rate" not in row:
        return ""
    return f"ar fallback {100 * row['ar_fallback_rate']:.0f}% of {row['ar_calls']} calls"


def targets(result: dict, args) -> dict:
    """The issue's latency targets as measured ratios, each with its threshold and whether it is met."""
    rows, cuda = result["rows"], result["setup"]["device"].startswith("cuda")
    out = {}
    adv8 = _median(rows, "adv M=8")
    if "adv M=8" in rows:
        r = rows["adv M=8"]["verify_over_lm_forward"]
        out["verify_over_lm_forward_M8"] = {"value": r, "target": "<= 1.2", "met": r <= 1.2}
        r = rows["adv M=8"]["verify_over_floor"]
        out["verify_over_lm_body_M8"] = {"value": r, "target": "detail: body only, no LM head", "met": None}
    ar_names = [n for n in rows if n.startswith("ar")]
    for name in ar_names:
        if adv8 and rows[name]["total"]["n"]:
            r = _median(rows, name) / adv8
            need = 5.0 if cuda else 3.0
            note = _fallback_note(rows[name]) or "teacher-forced: no fallback"
            out[f"{name}_over_adv_M8"] = {"value": r, "target": f">= {need} ({note})", "met": r >= need}
    if adv8:
        r = adv8 / _median(rows, "diffusion")
        out["adv_M8_over_diffusion"] = {"value": r, "target": "<= 1.3 (GPU, smolvlm2-500m)", "met": r <= 1.3}
        sizes = result["model_sizes"]
        for name in [n for n in rows if n.startswith("smolvla") and "preprocessor" not in n]:
            r = adv8 / _median(rows, name)
            va, vs = sizes["advla"]["vocab"], sizes[name].get("vocab")
            matched = "vocabulary matched" if va == vs else f"vocabulary NOT matched: {va} vs {vs}, a detail only"
            out[f"adv_M8_over_{name}"] = {"value": r, "target": f"<= 1.0 (GPU, smolvlm2-500m; {matched})",
                                          "met": r <= 1.0, "vocab_matched": va == vs}
    ms = [m for m in args.drafts if f"adv M={m}" in rows]
    if len(ms) >= 2:
        ys = [_median(rows, f"adv M={m}") for m in ms]
        out["latency_vs_M"] = {"ms_per_extra_draft": common.linear_slope(ms, ys),
                               "loglog_exponent": common.loglog_slope(ms, ys),
                               f"ratio_M{ms[-1]}_over_M{ms[0]}": ys[-1] / ys[0],
                               "target": "sub-linear (exponent < 1)", "met": common.loglog_slope(ms, ys) < 1.0}
    return out


# ---- output --------------------------------------------------------------------------------------------------


def render_markdown(result: dict) -> str:
    s, rows = result["setup"], result["rows"]
    phase_names = ["prefill", "draft", "render", "verify", "select", "verify_floor", "lm_forward_floor"]
    header = ["variant", "median ms", "p90 ms", *[f"{p} ms" for p in phase_names], "action tokens", "peak extra MiB",
              "ar fallback"]
    table = []
    for name, row in rows.items():
        ph = row.get("phases", {})
        table.append([name, row["total"]["median_ms"], row["total"]["p90_ms"],
                      *[ph[p]["median_ms"] if p in ph else "" for p in phase_names],
                      row.get("action_tokens", ""),
                      row["memory"]["peak_extra_mb"] if "memory" in row else "", _fallback_note(row)])
    trows = []
    for name, t in result["targets"].items():
        if "value" in t:
            trows.append([name, t["value"], t["target"], "" if t["met"] is None else ("yes" if t["met"] else "no")])
        elif "speedup" in t:
            trows.append([name, t["speedup"], f"{t['before_ms']:.3g} ms -> {t['after_ms']:.3g} ms", ""])
        else:
            trows.append([name, t["loglog_exponent"], f"{t['target']}; {t['ms_per_extra_draft']:.3g} ms per extra draft",
                          "yes" if t["met"] else "no"])
    return "\n".join([
        f"# Latency per chunk: size `{s['size']}` (ADVLA backbone: {s['advla_backbone']}), device `{s['device']}`, "
        f"{s['dtype']}",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Machine: {common.machine_line(result['machine'])}; load before timing "
        f"{result['machine']['load_avg_1min_before_timing']}.",
        "",
        f"Batch 1, chunk {s['chunk_size']}, cameras {s['cameras']} at {s['image_size']} px, state {s['state_dim']}, "
        f"action {s['action_dim']}; {s['num_steps']} Euler steps (ADVLA), {s['smolvla_steps']} (SmolVLA); "
        f"{s['reps']} timed rounds after {s['warmup']} warm-up rounds, interleaved; draft inputs: {s['draft_inputs']}.",
        f"AR decoding (free): {result['ar_decoding']['tokens']} tokens, valid {result['ar_decoding']['valid']}.",
        "",
        common.markdown_table(header, table),
        "",
        common.markdown_table(["target / ratio", "value", "threshold / detail", "met"], trows),
        "",
        "Model sizes: " + "; ".join(f"{k}: {v['params'] / 1e6:.2f} M params, vocabulary {v.get('vocab', '?')}"
                                    for k, v in result["model_sizes"].items()),
        "",
    ])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_setup_args(p, reps=20, warmup=3)
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--advla-backbone", choices=["tiny", "folder"], default="tiny",
                   help="size tiny: ADVLA's built-in backbone (byte tokenizer, 260 tokens) or the SmolVLA baseline's "
                        "local SmolVLM folder of the same sizes (SmolLM2 tokenizer, 49k tokens)")
    p.add_argument("--drafts", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 4, 8, 16])
    p.add_argument("--num-steps", type=int, default=4, help="ADVLA Euler steps")
    p.add_argument("--smolvla-steps", type=int, default=10)
    p.add_argument("--task", default="pick up the red cube and place it in the bowl")
    p.add_argument("--checkpoint", help="a trained ADVLA pretrained_model folder (natural drafts and AR lengths)")
    p.add_argument("--ar-max-tokens", type=int, default=None,
                   help="cap free AR decoding (default: the config's max_action_tokens); for quick smoke runs")
    p.add_argument("--skip-smolvla", action="store_true")
    # the stored results' commands pass it; the pre-optimization code it skipped is no longer timed
    p.add_argument("--skip-before", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help="output stem (default benchmarks/results/latency_<device>_<size>)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    args.argv = argv
    if 8 not in args.drafts:
        p.error("--drafts must include 8 (the targets are stated at M=8)")
    return args


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    args = parse_args(argv)
    result = run(args)
    if args.memory_probe:
        return 0
    out = args.out or common.RESULTS_DIR / f"latency_{torch.device(args.device).type}_{args.size}"
    common.write_outputs(out, result, render_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
