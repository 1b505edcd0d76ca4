"""The packages' import directions, read from the source (like tests/protocol/test_sans_io.py).

protocol imports neither of the others; device_sim imports protocol only, so the simulator runs
and ships on its own; the bridge uses the simulator only in the modules listed here (commands that
run simulated boards, and the evaluation), never in the service, the sources, the sinks or the
pipeline.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "device_sim", "bridge")
#: bridge modules that may import device_sim: the CLI table, the commands that drive simulated
#: boards, and the evaluation harnesses.
BRIDGE_SIM_USERS = ("bridge/cli.py", "bridge/demo.py", "bridge/evaluate.py", "bridge/stance.py",
                    "bridge/paper_float.py", "bridge/gps/evaluate.py")  # fmt: skip


def _imports(path: pathlib.Path) -> set[str]:
    """Top-level packages (of ours) that a module imports, lazily or not."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & set(PACKAGES)


def _modules(package: str) -> list[pathlib.Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("path", _modules("protocol"), ids=lambda p: str(p.relative_to(REPO)))
def test_protocol_imports_neither_bridge_nor_simulator(path: pathlib.Path) -> None:
    assert _imports(path) <= {"protocol"}


@pytest.mark.parametrize("path", _modules("device_sim"), ids=lambda p: str(p.relative_to(REPO)))
def test_simulator_imports_protocol_only(path: pathlib.Path) -> None:
    assert _imports(path) <= {"protocol", "device_sim"}


@pytest.mark.parametrize("path", _modules("bridge"), ids=lambda p: str(p.relative_to(REPO)))
def test_bridge_uses_the_simulator_only_in_commands_and_evaluation(path: pathlib.Path) -> None:
    if str(path.relative_to(REPO)) in BRIDGE_SIM_USERS:
        return
    assert "device_sim" not in _imports(path)


def test_the_checks_see_a_violation(tmp_path: pathlib.Path) -> None:
    """The parser finds imports in every form the rules rely on (a rule that reads nothing passes)."""
    probe = tmp_path / "probe.py"
    probe.write_text("import os\nfrom bridge.errors import UsageError\ndef f():\n    import device_sim.cli\n")
    assert _imports(probe) == {"bridge", "device_sim"}
