"""What the firmware-in-the-loop tests share: device_sim's trace of one board at the seed timing,
the board's EEPROM image, the harness's command line, the test's end of its pty, and the check
that a bridge reading the firmware tracked the scenario's truth."""

from __future__ import annotations

import asyncio
import json
import pathlib
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol import FrameError, Message, Status, UartDecoder, encode_uart
from tests.support import Collector, cli, read_truth

from .conftest import FIRMWARE

NODE = 5
SEED_PERIOD_US = 53920


def sim_trace(tmp: pathlib.Path, mode: str, duration_s: float, scenario: str = "stop_and_go") -> int:
    """device_sim's run of one board at the seed timing: its ADC trace, its UART frames, truth;
    the number of samples."""
    done = cli("sim", "--transport", "file", "--out", str(tmp / "expected.bin"), "--adc-trace", str(tmp / "trace.adc"),
               "--timing", "seed", "--node", str(NODE), "--mode", mode, "--scenario", scenario, "--seed", "4",
               "--duration", str(duration_s), "--truth", str(tmp / "truth.csv"))  # fmt: skip
    assert done.returncode == 0, done.stderr
    return int(json.loads(done.stdout.splitlines()[-1])["samples"][str(NODE)])


def eeprom(tmp: pathlib.Path, mode: str) -> pathlib.Path:
    out = tmp / f"eeprom-{mode}.bin"
    subprocess.run([sys.executable, str(FIRMWARE / "tools" / "eeprom.py"), "--node", str(NODE), "--mode", mode,
                    "--out", str(out)], check=True)  # fmt: skip
    return out


def harness_command(build: pathlib.Path, tmp: pathlib.Path, *extra: str,
                    elf: str = "at90can128/accelbridge.elf") -> list[str]:  # fmt: skip
    """fil_harness running `elf` (under the build directory) on the trace's ADC codes."""
    return [str(build / "host" / "fil_harness"), "--elf", str(build / elf), "--adc", str(tmp / "trace.adc"), *extra]


def messages(data: bytes) -> list[Message]:
    events = UartDecoder().feed(data)
    assert not [e for e in events if isinstance(e, FrameError)]
    return [e for e in events if not isinstance(e, FrameError)]


def states(collector: Collector) -> list[dict[str, Any]]:
    return [json.loads(p) for p in collector.topic(f"accelbridge/{NODE}/state")]


async def within(check: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    """Whether `check` came true within `timeout_s` (the test asserts it later, with context)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return True
        await asyncio.sleep(0.1)
    return False


def assert_tracked(collector: Collector, tmp: pathlib.Path, samples: int) -> None:
    """The bridge's estimates of the trace's samples follow the truth (all but the start-up
    rest's first second are there, RMS error under 0.25 m) and the scenario moved."""
    truth = read_truth(tmp / "truth.csv")
    mine = [e for e in collector.estimates() if e["node"] == NODE and e["seq"] < samples]
    assert len(mine) >= samples - 40, (len(mine), samples)
    errors = [np.linalg.norm(np.subtract(e["position"], truth[NODE, e["seq"]])) for e in mine]
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms < 0.25, rms
    assert max(np.linalg.norm(truth[NODE, e["seq"]]) for e in mine) > 0.3


class Link:
    """The test's end of the harness's pty: pyserial, as a host program would open it."""

    def __init__(self, device: str) -> None:
        import serial

        self.port = serial.Serial(device, 38400, timeout=0.2)
        self.decoder = UartDecoder()
        self.seen: list[Message] = []

    def send(self, msg: Message) -> None:
        self.port.write(encode_uart(msg))

    def status(self, want: Callable[[Status], bool] = lambda s: True, timeout_s: float = 20.0) -> Status:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for event in self.decoder.feed(self.port.read(4096)):
                assert not isinstance(event, FrameError), event
                self.seen.append(event)
                if isinstance(event, Status) and want(event):
                    return event
        raise TimeoutError("no such STATUS")
