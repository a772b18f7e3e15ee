"""Copy the benchmarks' own markdown outputs (benchmarks/results/*.md) into the Results section of benchmarks/README.md.

    python benchmarks/report.py            # rewrites the text between the RESULTS markers, nothing else

It also copies `results/backbone_latency.md` (real-size backbones: parameters, image tokens, prefix and verify
lengths, bf16 CPU latency of one `adv` chunk) between the BACKBONES markers of docs/benchmarks.md.
The research studies' results (experiments/results/) are not copied: experiments/README.md links each one.

The tables in the README are then exactly what the scripts printed (each file carries its command and machine).
Order: latency, training throughput, data loading, verifier ablations, simulation; within a kind, by file name.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- RESULTS:BEGIN (written by benchmarks/report.py) -->", "<!-- RESULTS:END -->"
BACKBONES_BEGIN = "<!-- BACKBONES:BEGIN (written by benchmarks/report.py from results/backbone_latency.md) -->"
BACKBONES_END = "<!-- BACKBONES:END -->"
ORDER = ("latency", "train_throughput", "data_loading", "verifier", "sim_success")


def collect(results: Path) -> list[Path]:
    files = sorted(results.glob("*.md"))
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(files, key=lambda p: (next((rank[k] for k in ORDER if p.stem.startswith(k)), len(ORDER)), p.name))


def lerobot_version(result: object, depth: int = 0) -> str | None:
    """The LeRobot version a results JSON was measured on (its machine record's `lerobot`), searched a few levels
    deep (some scripts nest one machine record per stage); None when the file records none."""
    if isinstance(result, dict):
        if isinstance(result.get("lerobot"), str):
            return result["lerobot"]
        children = result.values()
    elif isinstance(result, list):
        children = result[:1]
    else:
        return None
    for child in children if depth < 4 else ():
        found = lerobot_version(child, depth + 1)
        if found:
            return found
    return None


def _relative(path: Path, doc_dir: Path) -> str:
    """`path` as a link from a document in `doc_dir` (`results/x.md` from benchmarks/, `../benchmarks/...` from docs/)."""
    return Path(os.path.relpath(Path(path).resolve(), Path(doc_dir).resolve())).as_posix()


def provenance(md: Path, readme_dir: Path) -> str:
    """The source line under a copied table: its files and the LeRobot version its JSON names."""
    src = f"<sub>source: `{_relative(md, readme_dir)}` and `.json`"
    js = md.with_suffix(".json")
    version = lerobot_version(json.loads(js.read_text())) if js.is_file() else None
    return f"{src}; measured on LeRobot {version}</sub>" if version else f"{src}; LeRobot version not recorded</sub>"


def section(results: Path, readme_dir: Path) -> str:
    parts = []
    for md in collect(results):
        text = md.read_text().strip()
        text = text.replace("\n# ", "\n#### ").removeprefix("# ")  # demote the scripts' titles under Results
        png = md.with_suffix(".png")
        plot = f"\n\n![{md.stem}]({_relative(png, readme_dir)})" if png.is_file() else ""
        parts.append(f"### {text}{plot}\n\n{provenance(md, readme_dir)}")
    return "\n\n".join(parts) if parts else "_No measurements recorded yet._"


def update(readme: Path, results: Path) -> str:
    return common.write_block(readme, BEGIN, END, f"\n{section(results, readme.parent)}\n")


def update_backbones(readme: Path, results: Path) -> str:
    """The backbone table of docs/benchmarks.md: `backbone_latency.md` as the script wrote it, title dropped."""
    md = results / "backbone_latency.md"
    body = md.read_text().strip()
    if body.startswith("# "):  # the script's own title line: the README has its own heading
        body = body.split("\n", 1)[1].strip()
    return common.write_block(readme, BACKBONES_BEGIN, BACKBONES_END,
                              f"\n{body}\n\n{provenance(md, readme.parent)}\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--readme", type=Path, default=HERE / "README.md")
    p.add_argument("--results", type=Path, default=HERE / "results")
    p.add_argument("--backbones-doc", "--top-readme", dest="top_readme",
                   type=lambda v: Path(v) if v else None,
                   default=HERE.parent / "docs" / "benchmarks.md",
                   help="the document whose BACKBONES block is rewritten ('' to skip)")
    a = p.parse_args(argv)
    update(a.readme, a.results)
    print(f"updated {a.readme} from {len(collect(a.results))} result file(s)", file=sys.stderr)
    if a.top_readme and (a.results / "backbone_latency.md").exists():
        update_backbones(a.top_readme, a.results)
        print(f"updated the backbone table of {a.top_readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
