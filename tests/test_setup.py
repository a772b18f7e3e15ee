"""Fresh-machine set-up: the Python range, the CI interpreter search, LeRobot's torchcodec fallback message."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ci_python_range_is_pyprojects_requires_python():
    """.ci/run looks for exactly the CPython minors that pyproject.toml (and so uv.lock) allows."""
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    lo, hi = re.fullmatch(r">=3\.(\d+),\s*<3\.(\d+)", spec).groups()
    ci = (ROOT / ".ci" / "run").read_text()
    assert f"PY_MIN={lo}\n" in ci and f"PY_MAX={int(hi) - 1}\n" in ci, (spec, "edit PY_MIN/PY_MAX in .ci/run")
    locked = re.search(r'^requires-python = "(.*)"$', (ROOT / "uv.lock").read_text(), re.M).group(1)
    expected = f"==3.{lo}.*" if int(hi) == int(lo) + 1 else f">=3.{lo}, <3.{hi}"  # uv's normal form
    assert locked == expected, f"uv.lock says {locked!r}, pyproject {spec!r}: run `uv lock` after editing either"


def _ci_find_python(env: dict) -> subprocess.CompletedProcess:
    """Run .ci/run's interpreter search (PY_MIN/PY_MAX, then py_ok() up to the error exit) on its own."""
    ci = (ROOT / ".ci" / "run").read_text()
    limits = ci[ci.index("PY_MIN="): ci.index("PY_MAX=")] + ci[ci.index("PY_MAX="):].split("\n", 1)[0]
    search = limits + "\n" + ci[ci.index("py_ok() {"): ci.index('echo "python: $PY')]
    return subprocess.run(["bash", "-c", f"set -uo pipefail\n{search}\necho \"$PY\""], env=env, text=True,
                          capture_output=True, timeout=60)


def test_ci_finds_an_interpreter_without_pyenv_paths_or_says_what_to_install(tmp_path):
    """No hard-coded pyenv layout: an interpreter on PATH is found; with none, the error names what to install."""
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "python3.12").symlink_to(sys.executable)  # the interpreter running the tests (3.12)
    base = {"HOME": str(tmp_path), "PATH": f"{fake_bin}:/usr/bin:/bin"}
    found = _ci_find_python(base)
    assert found.returncode == 0 and found.stdout.strip() == str(fake_bin / "python3.12"), found

    (fake_bin / "python3.12").unlink()
    (fake_bin / "python3.12").write_text("#!/bin/sh\nexit 127\n")  # a pyenv-style shim that does not run
    (fake_bin / "python3.12").chmod(0o755)
    system = [Path(d, n) for d in ("/usr/bin", "/usr/local/bin", "/bin") for n in ("python3.12", "python3")]
    if any(p.exists() and subprocess.run([p, "-c", "import sys; sys.exit(sys.version_info[:2] != (3, 12))"],
                                         capture_output=True).returncode == 0 for p in system):
        pytest.skip("this machine has a system Python 3.12, so the 'nothing found' branch cannot be reached")
    missing = _ci_find_python(base)
    assert missing.returncode == 1, missing
    assert "no CPython 3.12-3.12 found" in missing.stderr and "uv python install 3.12" in missing.stderr


def test_torchcodec_load_failure_is_one_line_not_a_traceback_per_dataset():
    """LeRobot logs torchcodec's whole load error (~60 lines) for every dataset config; with the plugin: one line."""
    import logging

    import lerobot_policy_advla  # noqa: F401  (installs the filter, as every CLI's plugin import does)
    from lerobot.configs.default import DatasetConfig
    from lerobot.utils.import_utils import get_safe_default_video_backend

    probe = subprocess.run([sys.executable, "-c", "import torchcodec"], capture_output=True, text=True, timeout=120)
    if probe.returncode == 0:
        pytest.skip("torchcodec loads on this machine (FFmpeg present): LeRobot prints no fallback warning")

    class Capture(logging.Handler):
        def __init__(self):
            super().__init__()
            self.lines: list[str] = []

        def emit(self, record):
            self.lines += self.format(record).splitlines()

    logger, capture = logging.getLogger("lerobot.utils.import_utils"), Capture()
    logger.addHandler(capture)
    try:
        backends = {get_safe_default_video_backend() for _ in range(3)}
        DatasetConfig(repo_id="local/x"), DatasetConfig(repo_id="local/y")
    finally:
        logger.removeHandler(capture)
    assert backends == {"pyav"}  # LeRobot's own choice is unchanged
    assert not any("Traceback" in line for line in capture.lines), capture.lines[:20]
    # one line per process: here 0 if an earlier test already printed it, else exactly the one-liner
    assert len(capture.lines) <= 1 and all("pyav" in x and "FFmpeg" in x for x in capture.lines), capture.lines[:20]
