"""One error hierarchy for the bridge (bridge/errors.py): every public exception class that
bridge defines is a BridgeError, read from the source so that a new one cannot slip outside."""

from __future__ import annotations

import ast
import builtins
import pathlib
import socket

import pytest

from bridge.config import MqttConfig
from bridge.errors import BridgeError, UsageError
from bridge.sinks.mqtt_client import ConnectRefused, MqttError, ProtocolRefused

REPO = pathlib.Path(__file__).resolve().parents[2]
BUILTIN_ERRORS = {
    name for name, value in vars(builtins).items() if isinstance(value, type) and issubclass(value, BaseException)
}


def _outside(path: pathlib.Path) -> list[str]:
    """Public classes in `path` derived straight from a built-in exception."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
            if bases & BUILTIN_ERRORS:
                found.append(node.name)
    return found


@pytest.mark.parametrize("path", sorted((REPO / "bridge").rglob("*.py")), ids=lambda p: str(p.relative_to(REPO)))
def test_every_bridge_exception_is_a_bridge_error(path: pathlib.Path) -> None:
    allowed = ["BridgeError"] if path == REPO / "bridge" / "errors.py" else []
    assert _outside(path) == allowed


def test_the_check_sees_an_exception_outside() -> None:
    assert _outside(REPO / "bridge" / "errors.py") == ["BridgeError"]


def test_mqtt_errors_are_bridge_errors_but_not_usage_errors() -> None:
    # the CLI's `except UsageError` (exit 2) must not swallow a lost connection
    for cls in (MqttError, ConnectRefused, ProtocolRefused):
        assert issubclass(cls, BridgeError)
        assert not issubclass(cls, UsageError)


async def test_status_still_turns_an_unreachable_broker_into_a_usage_error() -> None:
    from bridge.cli.status import collect

    with socket.socket() as s:  # a port that nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(UsageError, match="cannot reach the broker"):
        await collect(MqttConfig(host="127.0.0.1", port=port, client_id="errors-test"), wait=0.1)
