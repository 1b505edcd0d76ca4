from __future__ import annotations

import pathlib
from collections.abc import Iterator

import pytest

from tests.support import PrivateBroker


@pytest.fixture
def broker(tmp_path: pathlib.Path) -> Iterator[PrivateBroker]:
    """A private Mosquitto on a free port (tests may stop and restart it)."""
    b = PrivateBroker(tmp_path)
    b.start()
    try:
        yield b
    finally:
        b.stop()
