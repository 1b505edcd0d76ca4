"""protocol/ must do no I/O: it imports no asyncio, serial, can, socket or file helpers."""

from __future__ import annotations

import ast
import pathlib

FORBIDDEN = {"asyncio", "serial", "can", "socket", "os", "pathlib", "io", "select", "threading", "aiomqtt"}


def test_protocol_imports_no_io_modules() -> None:
    root = pathlib.Path(__file__).resolve().parents[2] / "protocol"
    offenders = []
    for path in sorted(root.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "open":
                offenders.append(f"{path.name}: open()")
    assert offenders == []
