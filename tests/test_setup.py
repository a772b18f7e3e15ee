"""Fresh-machine set-up: the Python range, the CI interpreter search, the LeRobot pins, extras and console scripts,
LeRobot's torchcodec fallback message."""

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


LEROBOT_SPEC = ">=0.7.1,<0.8"


def _lerobot_requirements(pyproject: dict) -> dict[str, str]:
    """{where: requirement} for every `lerobot[...]` requirement in dependencies, extras and dependency groups."""
    project = pyproject["project"]
    found = {"dependencies": project["dependencies"],
             **{f"extra {k}": v for k, v in project["optional-dependencies"].items()},
             **{f"group {k}": v for k, v in pyproject.get("dependency-groups", {}).items()}}
    return {f"{where}: {req}": req for where, reqs in found.items() for req in reqs
            if isinstance(req, str) and re.match(r"lerobot(\[|\s*[<>=]|$)", req)}


def test_every_lerobot_requirement_is_071_and_the_async_server_is_gone():
    """One LeRobot range everywhere (a stale extra would let pip resolve an old LeRobot); no `async` extra or
    `advla-policy-server` (LeRobot 0.7 removed `lerobot.async_inference`: its `remote` extra serves instead)."""
    from packaging.requirements import Requirement

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    reqs = _lerobot_requirements(pyproject)
    assert reqs, "no lerobot requirement found in pyproject.toml"
    wrong = [where for where, req in reqs.items() if str(Requirement(req).specifier) != str(Requirement(
        f"lerobot{LEROBOT_SPEC}").specifier)]
    assert not wrong, f"expected lerobot{LEROBOT_SPEC} everywhere, got: {wrong}"
    extras = pyproject["project"]["optional-dependencies"]
    assert "async" not in extras, "the `async` extra installs LeRobot 0.6's gRPC server, gone in 0.7: use `remote`"
    assert any(Requirement(r).name == "lerobot" and "remote" in Requirement(r).extras for r in extras["remote"])
    assert "advla-policy-server" not in pyproject["project"]["scripts"]


def test_installed_plugin_matches_pyproject_and_lerobot_is_071():
    """The environment the tests run in is this pyproject's: its console scripts, a LeRobot in range, and LeRobot's
    own server (`lerobot-policy-server`, which serves `advla`) instead of ours."""
    from importlib import metadata

    from packaging.specifiers import SpecifierSet

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    installed = {ep.name: ep.value for ep in metadata.distribution("lerobot_policy_advla").entry_points
                 if ep.group == "console_scripts"}
    assert installed == scripts, f"installed console scripts {installed} != pyproject's {scripts}: reinstall (uv sync)"
    version = metadata.version("lerobot")
    assert version in SpecifierSet(LEROBOT_SPEC), f"lerobot {version} installed, pyproject needs {LEROBOT_SPEC}"
    assert (Path(sys.executable).parent / "lerobot-policy-server").exists()
    assert not (Path(sys.executable).parent / "advla-policy-server").exists(), "a stale advla-policy-server script"


def test_readme_install_lines_name_extras_that_exist():
    """Every `pip install "lerobot_policy_advla[<extra>]"` in the README names an extra of pyproject.toml."""
    extras = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    named = re.findall(r"lerobot_policy_advla\[([\w,-]+)\]", (ROOT / "README.md").read_text())
    assert named, "the README shows no install line with an extra"
    unknown = sorted({e for group in named for e in group.split(",")} - extras)
    assert not unknown, (f"README installs extras {unknown} that pyproject.toml does not define "
                         f"(it has {sorted(extras)}): fix the README's install line")


def test_lerobots_torchcodec_fallback_warning_is_short_without_a_traceback():
    """Why the plugin no longer filters this warning: LeRobot 0.6.1 logged torchcodec's whole load error (~60 lines,
    one traceback per FFmpeg version) for every dataset config; 0.7 logs two lines and no traceback, and its
    choice (pyav) is what lerobot-train uses. If a LeRobot update brings the traceback back, this fails."""
    import logging

    from lerobot.configs.default import DatasetConfig
    from lerobot.utils.import_utils import get_safe_default_video_backend

    class Capture(logging.Handler):
        def __init__(self):
            super().__init__()
            self.records: list[list[str]] = []

        def emit(self, record):
            self.records.append(self.format(record).splitlines())

    logger, capture = logging.getLogger("lerobot.utils.import_utils"), Capture()
    logger.addHandler(capture)
    try:
        backends = {get_safe_default_video_backend() for _ in range(3)}
        DatasetConfig(repo_id="local/x"), DatasetConfig(repo_id="local/y")
    finally:
        logger.removeHandler(capture)
    if backends == {"torchcodec"}:
        pytest.skip("torchcodec decodes on this machine (FFmpeg present): LeRobot prints no fallback warning")
    assert backends == {"pyav"}
    assert capture.records, "expected LeRobot's fallback warning (torchcodec cannot load FFmpeg here)"
    lines = [line for record in capture.records for line in record]
    assert not any("Traceback" in line for line in lines), lines[:20]
    assert all(len(record) <= 2 and "pyav" in record[-1] for record in capture.records), capture.records[:3]
