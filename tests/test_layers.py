"""The packages' import directions, read from the source (like tests/protocol/test_sans_io.py).

protocol imports neither of the others; device_sim imports protocol only, so the simulator runs
and ships on its own. Inside bridge, every module belongs to a layer (LAYERS, lowest first) and
imports only from its own layer or lower ones; the simulator is imported only by the commands and
the evaluation; and no two modules import each other, directly or round a longer cycle (a lazy
import inside a function counts: it is still a dependency). docs/decisions/layout.md says why
each boundary is where it is.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "device_sim", "bridge")
#: bridge's layers, lowest first: module-name prefixes (longest match wins).
LAYERS: tuple[tuple[str, ...], ...] = (
    # foundations every layer uses: errors, configuration (geodetic_config is a section of it), files, retry, buffers
    (
        "bridge",
        "bridge.errors",
        "bridge.tables",
        "bridge.config",
        "bridge.geodetic_config",
        "bridge.fs",
        "bridge.backoff",
        "bridge.buffer",
    ),
    ("bridge.pipeline",),  # one node's messages -> estimates; no I/O but the calibration store
    ("bridge.sources", "bridge.sinks"),  # frames in; estimates out (MQTT, recordings, metrics)
    (
        "bridge.core",
        "bridge.gps",
        "bridge.client",
    ),  # the service that wires sources, pipelines and sinks; the GPS chapter it attaches; the client library (bridge/client.py)
    ("bridge.evaluation",),  # harnesses against the simulator's truth and recorded data
    ("bridge.cli",),  # one module per subcommand
)
#: the only bridge layers that may import device_sim
SIM_USERS = ("bridge.evaluation", "bridge.cli")
#: the numpy references that the estimator is held to; the pipeline runs the estimator alone
REFERENCE_MODELS = ("bridge.evaluation.kalman", "bridge.evaluation.zupt")


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported(path: pathlib.Path, name: str | None = None) -> set[str]:
    """Absolute names of the modules (of ours) that a module imports, lazily or not, relative
    imports resolved against `name` (default: where the file is); `from pkg import name` counts
    as pkg.name when that is a module, else pkg."""
    here = (name or _module_name(path)).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                candidate = f"{module}.{alias.name}"
                found.add(candidate if _exists(candidate) else module)
    return {m for m in found if m.split(".")[0] in PACKAGES}


def _exists(module: str) -> bool:
    path = REPO.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _layer(module: str) -> int:
    best, rank = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    return rank


def _modules(package: str) -> list[pathlib.Path]:
    return sorted((REPO / package).rglob("*.py"))


def _ids(p: pathlib.Path) -> str:
    return str(p.relative_to(REPO))


@pytest.mark.parametrize("path", _modules("protocol"), ids=_ids)
def test_protocol_imports_neither_bridge_nor_simulator(path: pathlib.Path) -> None:
    assert {m.split(".")[0] for m in _imported(path)} <= {"protocol"}


@pytest.mark.parametrize("path", _modules("device_sim"), ids=_ids)
def test_simulator_imports_protocol_only(path: pathlib.Path) -> None:
    assert {m.split(".")[0] for m in _imported(path)} <= {"protocol", "device_sim"}


@pytest.mark.parametrize("path", _modules("bridge"), ids=_ids)
def test_bridge_module_imports_only_its_layer_or_lower(path: pathlib.Path) -> None:
    me = _module_name(path)
    rank = _layer(me)
    assert rank >= 0, f"{me} is in no layer: add its package to LAYERS"
    above = sorted(m for m in _imported(path) if m.startswith("bridge") and _layer(m) > rank)
    assert not above, f"{me} (layer {rank}) imports from a higher layer: {above}"
    if "device_sim" in {m.split(".")[0] for m in _imported(path)}:
        assert me.startswith(SIM_USERS), f"{me} imports the simulator (only {SIM_USERS} may)"


@pytest.mark.parametrize("path", _modules("bridge/pipeline"), ids=_ids)
def test_the_pipeline_never_imports_the_reference_models(path: pathlib.Path) -> None:
    """The layer rule forbids it already (evaluation sits above the pipeline); this says why,
    and fails by name if a reference moves back below the evaluation."""
    assert all(_exists(m) and _layer(m) == _layer("bridge.evaluation") for m in REFERENCE_MODELS)
    found = sorted(m for m in _imported(path) if m.startswith(REFERENCE_MODELS))
    assert not found, f"{_ids(path)} imports the numpy reference {found}: the pipeline runs estimator.py"


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in _modules(package):
            me = _module_name(path)
            # a package's __init__ is imported by every module under it: that edge is not a dependency
            graph[me] = {m for m in _imported(path) if m != me and not me.startswith(m + ".")}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as a path of module names, or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def test_no_module_import_cycle() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_checks_see_a_violation(tmp_path: pathlib.Path) -> None:
    """The parser finds imports in every form the rules rely on, the layer rule ranks them, and
    the cycle finder finds a cycle (a rule that reads nothing passes)."""
    probe = tmp_path / "probe.py"
    probe.write_text("import os\nfrom ..errors import UsageError\nfrom ..core import service\n"
                     "def f():\n    import device_sim.cli\n")  # fmt: skip
    assert _imported(probe, "bridge.pipeline.probe") == {"bridge.errors", "bridge.core.service", "device_sim.cli"}
    assert _layer("bridge.core.service") > _layer("bridge.pipeline.probe") > _layer("bridge.config")
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_service_attaches_gps_and_gps_never_reaches_back() -> None:
    """core and gps share a layer, so the rule above allows either direction: the service hands
    GPS what it uses (typed arguments of `bridge.gps.sink.attach`), and no GPS module imports the
    service, so the one direction is the one the imports show."""
    assert "bridge.gps.sink" in _imported(REPO / "bridge/core/service.py")
    for path in _modules("bridge/gps"):
        assert "bridge.core.service" not in _imported(path), f"{_ids(path)} imports the service"
