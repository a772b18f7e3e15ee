"""benchmarks/report.py labels every copied results table with the LeRobot version its JSON was measured on, and
every generated block (docs/findings.md, docs/benchmarks.md) is what its writer writes from the stored results."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import report  # noqa: E402


def _results(tmp_path: Path) -> Path:
    results = tmp_path / "results"
    results.mkdir()
    (results / "latency_cpu_tiny.md").write_text("# Latency per chunk\n\n| variant | median ms |\n|---|---|\n| a | 1 |\n")
    (results / "latency_cpu_tiny.json").write_text(json.dumps({"machine": {"lerobot": "0.6.1"}, "rows": []}))
    # a multi-stage study nests one machine record per stage
    (results / "sim_success.md").write_text("# MetaWorld success\n\n| mode | success |\n|---|---|\n| adv | 50% |\n")
    (results / "sim_success.json").write_text(json.dumps({"stages": {"eval": {"machine": {"lerobot": "0.7.1"}}}}))
    (results / "verifier_x.md").write_text("# Verifier\n\n| a |\n|---|\n| 1 |\n")  # no JSON beside it
    return results


def test_each_copied_table_names_the_lerobot_version_of_its_own_json(tmp_path):
    results = _results(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text(f"{report.BEGIN}\nold\n{report.END}\n")
    body = report.update(readme, results).split(report.BEGIN)[1]
    blocks = {b.split("\n", 1)[0]: b for b in body.split("### ")[1:]}
    assert "measured on LeRobot 0.6.1" in blocks["Latency per chunk"]
    assert "measured on LeRobot 0.7.1" in blocks["MetaWorld success"]  # nested record found, not the other file's
    assert "LeRobot version not recorded" in blocks["Verifier"]


def test_the_committed_results_all_name_a_lerobot_version():
    """Every committed results JSON (benchmarks/ and experiments/) says which LeRobot it was measured on (or is a
    pure computation, listed)."""
    root = Path(__file__).resolve().parents[1]
    no_lerobot = {"backbone_sizes"}  # sizes from configs: no LeRobot code runs
    files = sorted([*(root / "benchmarks" / "results").glob("*.json"),
                    *(root / "experiments" / "results").glob("*.json")])
    assert any(js.parent.parent.name == "experiments" for js in files)  # the studies' results are checked too
    missing = [js.stem for js in files
               if js.stem not in no_lerobot and report.lerobot_version(json.loads(js.read_text())) is None]
    assert not missing, f"results without a LeRobot version in their machine record: {missing}"


def test_every_generated_block_is_what_its_writer_writes_from_the_stored_results(tmp_path):
    """docs/findings.md's five study blocks equal their studies' `readme_summary` of experiments/results/, and
    docs/benchmarks.md's BACKBONES block equals report.py's copy of results/backbone_latency.md: a block edited by
    hand, or a writer changed without regenerating, fails here. In-test mutation: one changed number is seen."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import findings

    assert findings.stale(ROOT / "docs" / "findings.md") == []
    edited = tmp_path / "findings.md"
    edited.write_text((ROOT / "docs" / "findings.md").read_text().replace("172/240", "173/240", 1))
    assert findings.stale(edited) == ["<!-- MULTIMODAL-FAUCET:BEGIN"]
    doc = tmp_path / "docs" / "benchmarks.md"  # the same place relative to the results, for the source line
    doc.parent.mkdir()
    doc.write_text((ROOT / "docs" / "benchmarks.md").read_text())
    results = tmp_path / "benchmarks" / "results"
    results.mkdir(parents=True)
    for name in ("backbone_latency.md", "backbone_latency.json"):
        (results / name).write_text((ROOT / "benchmarks" / "results" / name).read_text())
    assert report.update_backbones(doc, results) == (ROOT / "docs" / "benchmarks.md").read_text()
