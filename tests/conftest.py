from __future__ import annotations

import os
import pathlib
from collections.abc import Iterator

import pytest

from tests.support import PrivateBroker


@pytest.fixture(scope="session", autouse=True)
def _private_state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The default bridge.state_dir is the user's state directory: tests (and the CLI processes
    they start, which inherit the environment) keep theirs in a temporary one."""
    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("xdg-state"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


@pytest.fixture
def broker(tmp_path: pathlib.Path) -> Iterator[PrivateBroker]:
    """A private Mosquitto on a free port (tests may stop and restart it)."""
    b = PrivateBroker(tmp_path)
    b.start()
    try:
        yield b
    finally:
        b.stop()
