"""Every `lerobot` import in the package, the tests, the benchmarks and the experiments resolves on the installed LeRobot.

Module-level imports fail loudly at import time, but most LeRobot imports here are local to a function (heavy
modules load on first use), so a name LeRobot removed (0.6.1's `envs.configs.MetaworldEnv`, `async_inference`,
`policies.pretrained._build_card_context`, ...) would only surface when that function runs. This reads every file's
syntax tree and resolves each `from lerobot... import name` / `import lerobot...` against the installed package.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*(ROOT / "lerobot_policy_advla").rglob("*.py"), *(ROOT / "tests").rglob("*.py"),
                  *(ROOT / "benchmarks").glob("*.py"), *(ROOT / "experiments").glob("*.py")])


def lerobot_imports(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, module, name or None) for each import of a `lerobot` module in `path` (relative imports skipped)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                (node.module == "lerobot" or node.module.startswith("lerobot.")):
            found += [(node.lineno, node.module, alias.name) for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, None) for alias in node.names
                      if alias.name == "lerobot" or alias.name.startswith("lerobot.")]
    return found


def unresolved(imports: list[tuple[int, str, str | None]]) -> list[str]:
    bad = []
    for line, module, name in imports:
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            bad.append(f"line {line}: import {module}: {e}")
            continue
        if name is not None and name != "*" and not hasattr(mod, name):
            try:  # a submodule imported by name (`from lerobot.datasets import factory`)
                importlib.import_module(f"{module}.{name}")
            except ImportError:
                bad.append(f"line {line}: from {module} import {name}: no such name")
    return bad


def test_the_scan_covers_the_benchmarks_and_the_experiments():
    scanned = {p.parent.name for p in SOURCES}
    assert {"benchmarks", "experiments"} <= scanned and ROOT / "experiments" / "studylib.py" in SOURCES


def test_the_scan_sees_a_removed_name(tmp_path):
    """The check itself: 0.6.1's MetaWorld config import, written inside a function, is reported."""
    src = tmp_path / "old.py"
    src.write_text("def f():\n    from lerobot.envs.configs import MetaworldEnv\n    import lerobot.async_inference\n")
    bad = unresolved(lerobot_imports(src))
    assert len(bad) == 2 and "MetaworldEnv" in bad[0] and "async_inference" in bad[1]


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_lerobot_import_resolves(path):
    bad = unresolved(lerobot_imports(path))
    assert not bad, (f"{path.relative_to(ROOT)} imports what the installed LeRobot does not have:\n  " + "\n  ".join(bad)
                     + "\nPort it to the installed LeRobot's API (../shared/docs/lerobot-0.7-migration.md maps 0.6.1 "
                       "names to 0.7.1's).")
