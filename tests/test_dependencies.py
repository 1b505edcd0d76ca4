"""What `pip install accelbridge` pulls is what the service imports, and nothing more.

The runtime dependencies in pyproject.toml are exactly the third-party distributions that
protocol/, bridge/ and device_sim/ import; what only the tests, tools/, benchmarks/ or an option
of a command need (the reference filter's filterpy and scipy, cantools, matplotlib) lives in an
extra, imported inside the function that needs it, which says which extra to install.
"""

from __future__ import annotations

import ast
import importlib.metadata
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest

from tests.support import REPO

PACKAGES = ("protocol", "bridge", "device_sim")
#: imported with a fallback beside it (estimator.py: the shim when Cython is absent)
WITH_FALLBACK = {"cython"}
#: declared though not imported by name: pyserial-asyncio-fast opens the port through pyserial
#: (its serial_for_url gives uart sources socket://), and the floor matters to us
INDIRECT = {"pyserial"}


def _name(requirement: str) -> str:
    match = re.match(r"[A-Za-z0-9._-]+", requirement)
    assert match, requirement
    return re.sub(r"[-_.]+", "-", match.group(0)).lower()


PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
BASE = {_name(r) for r in PROJECT["dependencies"]}
EXTRAS = {extra: {_name(r) for r in reqs} for extra, reqs in PROJECT["optional-dependencies"].items()}


def _imports(tree: ast.AST, *, top_level_only: bool) -> set[str]:
    """Top-level names of absolute imports; with top_level_only, not those inside a function."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if top_level_only and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split(".")[0])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _third_party(*, top_level_only: bool) -> dict[str, set[str]]:
    """Distribution -> the service's modules that import it."""
    distributions = importlib.metadata.packages_distributions()
    out: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            names = _imports(ast.parse(path.read_text(), str(path)), top_level_only=top_level_only)
            for name in names - set(sys.stdlib_module_names) - set(PACKAGES) - {"__future__"}:
                for dist in distributions.get(name, [name]):
                    out.setdefault(_name(dist), set()).add(str(path.relative_to(REPO)))
    return out


def test_the_runtime_dependencies_are_what_the_service_imports() -> None:
    anywhere = _third_party(top_level_only=False)
    at_import = _third_party(top_level_only=True)
    unused = sorted(BASE - set(anywhere) - INDIRECT)
    assert not unused, f"runtime dependencies the service never imports (move them to an extra): {unused}"
    undeclared = {d: m for d, m in at_import.items() if d not in BASE | WITH_FALLBACK}
    assert not undeclared, f"imported at module level but not a runtime dependency: {undeclared}"
    optional = set().union(*(EXTRAS[e] for e in EXTRAS if e not in ("test", "dev")))
    missing = {d: m for d, m in anywhere.items() if d not in BASE | WITH_FALLBACK | optional}
    assert not missing, f"imported but in no dependency list: {missing}"


def test_test_installs_everything_the_checkout_imports() -> None:
    """`make test` installs '.[test]': it must hold every extra the service has, and what tests,
    tools and benchmarks import (checked by importing them in this environment)."""
    for extra, names in EXTRAS.items():
        if extra not in ("test", "dev"):
            assert names <= EXTRAS["test"], f"[test] lacks the {extra} extra's {sorted(names - EXTRAS['test'])}"
    for name in ("filterpy", "scipy", "cantools", "matplotlib"):
        assert name in EXTRAS["test"] and name not in BASE, name


def test_evaluate_plot_without_matplotlib_names_the_extra(tmp_path: pathlib.Path) -> None:
    """An option whose extra is missing is one line naming the extra, before any work is done."""
    code = ("import sys; sys.modules['matplotlib'] = None\n"  # import matplotlib raises ImportError
            "from bridge.cli import main\n"
            f"sys.exit(main(['evaluate', '--rates', '100', '--seeds', '1', '--plot', {str(tmp_path / 'figs')!r}]))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 2, done
    assert done.stderr.strip() == (
        "accelbridge evaluate: error: --plot needs matplotlib, which is not installed: pip install 'accelbridge[eval]'"
    )
    assert done.stdout == "" and not (tmp_path / "figs").exists()


@pytest.mark.parametrize("module", ["filterpy", "scipy", "cantools", "matplotlib", "aiohttp", "foxglove", "uvloop"])
def test_the_service_starts_without_the_extras(module: str) -> None:
    """The commands a service runs import none of them (each blocked in turn)."""
    code = (f"import sys; sys.modules[{module!r}] = None\n"
            "import bridge.cli.run, bridge.cli.demo, bridge.cli.replay, bridge.cli.status, bridge.core.service\n"
            "from bridge.cli import main\n"
            f"sys.exit(main(['run', '--config', {str(REPO / 'config' / 'bridge.example.toml')!r}, '--check']))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0 and ": ok (" in done.stdout, done
