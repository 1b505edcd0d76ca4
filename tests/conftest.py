from __future__ import annotations

import os
import pathlib
from collections.abc import Iterator

import pytest

from tests.support import PrivateBroker
from tests.system.package_build import BUILD


def pytest_collection_finish(session: pytest.Session) -> None:
    """test_package.py's sdist and wheel start building now, beside the tests before it
    (tests/system/package_build.py)."""
    if any(item.path.name == "test_package.py" for item in session.items):
        BUILD.start()


def pytest_sessionfinish(session: pytest.Session) -> None:
    BUILD.close()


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
