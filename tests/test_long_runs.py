"""Long deployments stay flat: memory over many select_action calls (benchmarks/memory_growth.py measures it).

Seen before the fix: resident memory grew ~22 KB per `adv` chunk (12 MB over 3,000 select_action calls, no
plateau in sight) because the tiny tokenizer's BPE word cache kept every distinct draft text; the test below
grew 27 MB over 8,000 texts then.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import random
import sys
from pathlib import Path

import pytest

from lerobot_policy_advla.tiny_tokenizer import build_tiny_tokenizer


def _rss_mb() -> float:
    import os

    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm, calls glibc malloc_trim")
def test_tiny_tokenizer_does_not_keep_every_action_text_it_has_seen():
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    tok = build_tiny_tokenizer()
    rnd = random.Random(0)

    def drafts():  # four new action texts per chunk, as the verifier renders them
        return [" ".join(str(rnd.randint(-40, 40)) for _ in range(60)) + " |" for _ in range(4)]

    for _ in range(200):
        tok(drafts(), add_special_tokens=False)
    libc.malloc_trim(0)
    before = _rss_mb()
    for _ in range(2000):
        tok(drafts(), add_special_tokens=False)
    libc.malloc_trim(0)
    grown = _rss_mb() - before
    assert grown < 5.0, f"resident memory grew {grown:.1f} MB over 8,000 action texts (a cache keeps them)"
    assert tok("12 -3 |", add_special_tokens=False)["input_ids"] == [53, 54, 36, 49, 55, 36, 128]  # unchanged


def test_memory_growth_benchmark_smoke(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import json

    import memory_growth

    stem = tmp_path / "mem"
    assert memory_growth.main(["--calls", "40", "--every", "20", "--chunk-size", "4", "--n-action-steps", "4",
                               "--out", str(stem)]) == 0
    res = json.loads(stem.with_suffix(".json").read_text())
    assert [s["call"] for s in res["samples"]] == [20, 40] and res["chunks"] == 10
    assert res["machine"]["git_commit"] and "rss_growth_bytes_per_call_second_half" in res
