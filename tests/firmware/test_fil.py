"""Firmware in the loop: the compiled firmware (simavr build, firmware/Makefile) runs in
firmware/sim/fil_harness with its ADC fed the conversion codes device_sim drew for a scenario.
Its UART output must equal device_sim's emulation bit for bit, and `accelbridge run` reading
the harness's pty must track the scenario's truth and reach the firmware with commands."""

from __future__ import annotations

import json
import pathlib
import signal
import subprocess

import aiomqtt
import pytest

from protocol import Command, Message, Opcode, Position, RawSample, Status, StatusFlag, Velocity
from tests.support import PrivateBroker, Proc, bridge_config, bridge_run, clean_exit, uart_source

from .support import (
    NODE,
    SEED_PERIOD_US,
    Link,
    assert_tracked,
    eeprom,
    harness_command,
    messages,
    sim_trace,
    states,
    within,
)

pytestmark = pytest.mark.slow


def _run_offline(build: pathlib.Path, tmp: pathlib.Path, mode: str) -> tuple[list[Message], list[Message]]:
    """(firmware's messages, device_sim's messages) for the same conversions."""
    args = harness_command(build, tmp, "--no-pty", "--tee", str(tmp / "firmware.bin"), "--after-s", "0.2",
                    "--eeprom", str(eeprom(tmp, mode)))  # fmt: skip
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1])["state"] == "stopped"
    return messages((tmp / "firmware.bin").read_bytes()), messages((tmp / "expected.bin").read_bytes())


def test_raw_sums_equal_device_sim(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    samples = sim_trace(tmp_path, "raw", 12.0)
    got, want = _run_offline(firmware, tmp_path, "raw")
    raw_got = [m for m in got if isinstance(m, RawSample)]
    raw_want = [m for m in want if isinstance(m, RawSample)]
    assert len(raw_want) == samples > 200
    assert raw_got[:samples] == raw_want  # node, seq and the three sums of 64 conversions
    assert len(raw_got) > samples  # it keeps sampling (the last codes) after the trace ran out
    boot = got[0]
    assert isinstance(boot, Status) and boot.node == NODE and boot.period_us == SEED_PERIOD_US
    assert boot.flags == StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED
    assert boot.oversample == 64
    assert len({m.x for m in raw_want}) > 50  # the scenario moved the sums: equality is not trivial


def test_position_values_equal_device_sim(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    samples = sim_trace(tmp_path, "position", 12.0)
    got, want = _run_offline(firmware, tmp_path, "position")
    kinds = (Position, Velocity)
    int_got = [m for m in got if isinstance(m, kinds)]
    int_want = [m for m in want if isinstance(m, kinds)]
    assert len(int_want) == 6 * samples
    assert int_got[: len(int_want)] == int_want  # seq, axis, flags (movement end) and value
    assert any(m.flags for m in int_want if isinstance(m, Velocity))  # the movement-end check fired
    assert max(abs(m.value) for m in int_want if isinstance(m, Position)) > 1000


async def test_bridge_tracks_the_firmware_over_a_pty(firmware: pathlib.Path, tmp_path: pathlib.Path,
                                                     broker: PrivateBroker) -> None:  # fmt: skip
    samples = sim_trace(tmp_path, "raw", 20.0)
    harness = Proc(*harness_command(firmware, tmp_path, "--wait-client", "--eeprom", str(eeprom(tmp_path, "raw"))),
                   stderr=tmp_path / "harness.err", command=True)  # fmt: skip
    try:
        ready = harness.event("ready")
        extra = '[commands]\nenabled = true\nallow = ["set_period", "request_status"]\n'
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["device"]), mqtt="state_interval_s = 0.5\n",
                            tables=extra)  # fmt: skip
        async with bridge_run(cfg, broker.port, tmp_path / "bridge.err", linger_s=0.3) as (bridge, collector):
            # the trace plays much faster than real time
            await within(lambda: any(e["node"] == NODE and e["seq"] >= samples - 1 for e in collector.estimates()), 60)
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await client.publish(f"accelbridge/{NODE}/cmd/set_period", b"100000", qos=1)
            period = await within(lambda: any(s.get("period_us") == 100000 for s in states(collector)), 10)
            code = bridge.stop(signal.SIGINT)
    finally:
        harness.stop()
    stats = clean_exit(code, tmp_path / "bridge.err")
    assert stats["errors"] == {}
    assert_tracked(collector, tmp_path, samples)
    assert period, "set_period did not reach the firmware"


def test_commands_eeprom_and_period_limits_in_the_firmware(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    sim_trace(tmp_path, "raw", 3.0)
    saved = tmp_path / "saved.bin"
    args = harness_command(firmware, tmp_path, "--eeprom", str(eeprom(tmp_path, "raw")), "--eeprom-out", str(saved))
    harness = Proc(*args, stderr=tmp_path / "harness.err", command=True)
    try:
        link = Link(harness.event("ready")["device"])
        link.status(lambda s: s.oversample == 64 and s.period_us == SEED_PERIOD_US)
        link.send(Command(NODE, Opcode.SET_OVERSAMPLE, 16))
        assert link.status(lambda s: s.oversample == 16).period_us == SEED_PERIOD_US
        # shorter than a burst of 16 triples plus its margin: clamped to what Timer1 realises
        link.send(Command(NODE, Opcode.SET_PERIOD, 1000))
        assert link.status(lambda s: s.period_us != SEED_PERIOD_US).period_us == 5505
        link.send(Command(NODE, Opcode.SET_PERIOD, 5_000_000))
        assert link.status(lambda s: s.period_us != 5505).period_us == 1_000_000  # at most 1 s
        link.send(Command(NODE + 1, Opcode.SET_OVERSAMPLE, 8))  # another node's: ignored
        link.send(Command(0, Opcode.REQUEST_STATUS, 0))  # broadcast: answered
        last = link.status()
        assert last.oversample == 16 and last.flags & StatusFlag.STREAMING
        # the sums after the first STATUS that says 16 are sums of 16 conversions (a loaded machine
        # may show only a few samples, the older ones sums of 64: only the order of frames counts)
        since = next(i for i, m in enumerate(link.seen) if isinstance(m, Status) and m.oversample == 16)
        sums = [m for m in link.seen[since:] if isinstance(m, RawSample)]
        assert sums and max(max(m.x, m.y, m.z) for m in sums) <= 16 * 1023
    finally:
        harness.stop()
    config = saved.read_bytes()[:12]
    assert config[:3] == b"AB\x01" and config[3] == NODE and config[5] == 16
    assert int.from_bytes(config[6:10], "little") == 1_000_000
    # a reboot with that EEPROM comes up with the saved configuration
    harness = Proc(
        *harness_command(firmware, tmp_path, "--eeprom", str(saved)), stderr=tmp_path / "h2.err", command=True
    )
    try:
        boot = Link(harness.event("ready")["device"]).status(lambda s: bool(s.flags & StatusFlag.BOOTED))
        assert (boot.oversample, boot.period_us, boot.node) == (16, 1_000_000, NODE)
    finally:
        harness.stop()
