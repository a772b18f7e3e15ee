"""Rewrite the studies' generated blocks in docs/findings.md from their stored results (no study is rerun).

    python experiments/findings.py            # rewrite every block from experiments/results/*.json
    python experiments/findings.py --check    # exit 1 (and name the blocks) when a block differs

Each block is the text its study's `report` stage writes (`readme_summary`), computed here from the JSON that
the same `report` stored; `report` itself rewrites its block after a rerun. This is a report tool, not a study:
it imports the five studies that write a block, and no study imports it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import studylib as sl  # noqa: E402


def blocks() -> list[tuple[str, str, str]]:
    """(begin marker, end marker, body) of every study's block, from experiments/results/."""
    import multimodal_faucet as mf
    import onpolicy_head as oh
    import verification_sweep as vs
    import verify_extensions as ve
    import verify_mean as vm

    def stored(name: str) -> dict:
        return json.loads((sl.RESULTS_DIR / f"{name}.json").read_text())

    head = sl.RESULTS_DIR / "onpolicy_head_001200"  # the block reports the 1200-step run
    return [(vs.README_BEGIN, vs.README_END, vs.readme_summary(stored("verification_sweep"))),
            (vm.README_BEGIN, vm.README_END, vm.readme_summary(stored("verify_mean"))),
            (ve.README_BEGIN, ve.README_END, ve.readme_summary(stored("verify_extensions"))),
            (oh.README_BEGIN, oh.README_END, oh.readme_summary(stored(head.name), head)),
            (mf.README_BEGIN, mf.README_END, mf.readme_summary(stored("multimodal_faucet")))]


def stale(path: Path) -> list[str]:
    """The tags of the blocks in `path` that differ from what their writers produce now (the file untouched)."""
    text, out = path.read_text(), []
    for begin, end, body in blocks():
        tag = begin.split(" (", 1)[0]
        if f"{begin}\n{body}\n{end}" not in text:
            out.append(tag)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--file", type=Path, default=sl.FINDINGS, help="the file holding the blocks")
    p.add_argument("--check", action="store_true", help="only compare; exit 1 naming the blocks that differ")
    args = p.parse_args(argv)
    if args.check:
        bad = stale(args.file)
        if bad:
            print(f"{args.file}: {', '.join(bad)} differ from their writers' output; run "
                  f"`python experiments/findings.py` to rewrite them.", file=sys.stderr)
        return int(bool(bad))
    written = blocks()
    for begin, end, body in written:
        sl.write_block(args.file, begin, end, body)
    print(f"rewrote {len(written)} blocks in {args.file}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
