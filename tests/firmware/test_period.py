"""The shortest period the firmware realises, measured in simavr (firmware/README.md quotes it).

.venv/bin/python -m pytest tests/firmware/test_period.py -q -s   # prints the realised periods
"""

from __future__ import annotations

import pathlib

import pytest

from protocol import Command, Opcode
from tests.support import Proc

from .support import NODE, SEED_PERIOD_US, Link, eeprom, harness_command, sim_trace

#: conversions per sample -> the shortest period (us) STATUS reports after SET_PERIOD 1000, as
#: realised by the firmware in simavr at 4 MHz (a burst plus 1/16 of it plus 200 us, in Timer1 steps)
SHORTEST_US = {64: 21418, 16: 5505}


@pytest.mark.parametrize("oversample", sorted(SHORTEST_US))
def test_shortest_period_the_firmware_realises(firmware: pathlib.Path, tmp_path: pathlib.Path,
                                               oversample: int) -> None:  # fmt: skip
    sim_trace(tmp_path, "raw", 3.0)
    harness = Proc(*harness_command(firmware, tmp_path, "--eeprom", str(eeprom(tmp_path, "raw"))),
                   stderr=tmp_path / "harness.err", command=True)  # fmt: skip
    try:
        link = Link(harness.event("ready")["device"])
        link.status(lambda s: s.oversample == 64 and s.period_us == SEED_PERIOD_US)
        if oversample != 64:
            link.send(Command(NODE, Opcode.SET_OVERSAMPLE, oversample))
            link.status(lambda s: s.oversample == oversample)
        link.send(Command(NODE, Opcode.SET_PERIOD, 1000))  # far below what a burst takes: clamped
        realised = link.status(lambda s: s.period_us != SEED_PERIOD_US).period_us
    finally:
        harness.stop()
    print(f"oversample {oversample}: shortest realised period {realised} us")
    assert realised == SHORTEST_US[oversample]
