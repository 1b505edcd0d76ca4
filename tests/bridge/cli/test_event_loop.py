"""`bridge.event_loop`: which loop `accelbridge run` serves on (docs/decisions/loop-native-links.md)."""

from __future__ import annotations

import asyncio
import sys

import pytest

from bridge.cli.run import loop_factory
from bridge.errors import UsageError


def test_asyncio_is_asyncio_s_own() -> None:
    assert loop_factory("asyncio") is None


def test_uvloop_when_named_or_installed() -> None:
    uvloop = pytest.importorskip("uvloop")
    assert loop_factory("uvloop") is uvloop.new_event_loop
    assert loop_factory("auto") is uvloop.new_event_loop
    with asyncio.Runner(loop_factory=loop_factory("uvloop")) as runner:
        assert isinstance(runner.get_loop(), uvloop.Loop)


def test_without_uvloop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "uvloop", None)  # import uvloop raises ImportError
    assert loop_factory("auto") is None
    with pytest.raises(UsageError, match=r"uvloop is not installed \(pip install 'accelbridge\[uvloop\]'\)"):
        loop_factory("uvloop")
