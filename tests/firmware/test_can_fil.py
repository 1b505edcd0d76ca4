"""Firmware in the loop over CAN: the board ELF (firmware/build/at90can128/accelbridge.elf) runs in
firmware/sim/fil_harness on its AT90CAN128 core with the CAN controller model
(firmware/sim/can_model.c); the harness's socketcand server is the bus, and python-can's own
socketcand interface (or the bridge's CAN source) is the other node. The same checks as the UART
path (test_fil.py), now on CAN frames: bit-equal to device_sim's for the same ADC codes, the
bridge tracking a scenario, commands taking effect; and what only CAN has: the MOb acceptance
filters, broadcasts, and a burst larger than the free MObs."""

from __future__ import annotations

import contextlib
import pathlib
import signal
import subprocess
import time
from collections.abc import Callable
from typing import Any

import aiomqtt
import can
import numpy as np
import pytest

from protocol import (
    Command,
    Message,
    MsgType,
    Opcode,
    RawSample,
    Status,
    StatusFlag,
    decode_can,
    encode_can,
)
from tests.support import PrivateBroker, Proc, bridge_config, bridge_run, clean_exit, socketcand_source

from .support import NODE, SEED_PERIOD_US, assert_tracked, eeprom, harness_command, messages, sim_trace, states, within

CHANNEL = "can0"
pytestmark = pytest.mark.slow

Frame = tuple[int, bytes]


def _harness(build: pathlib.Path, tmp: pathlib.Path, mode: str, *extra: str) -> Proc:
    args = harness_command(build, tmp, "--no-pty", "--can-port", "0", "--can-channel", CHANNEL, "--can-trace",
                           str(tmp / "can.trace"), "--eeprom", str(eeprom(tmp, mode)), *extra)  # fmt: skip
    return Proc(*args, stderr=tmp / "harness.err", command=True)


def _bus(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", channel=CHANNEL, host="127.0.0.1", port=port)


def _send(bus: can.BusABC, msg: Command) -> None:
    arbitration_id, data = encode_can(msg)
    bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))


def _trace_lines(tmp: pathlib.Path) -> list[list[str]]:
    """The harness's --can-trace: [simulated s, tx|rx, id, data, outcome] per frame."""
    return [line.split() for line in (tmp / "can.trace").read_text().splitlines()]


def _burst_seen(counters: dict[str, int]) -> int:
    return counters["rx_accepted"] + counters["rx_lost"] + counters["rx_filtered"]


def _counters(harness: Proc) -> dict[str, Any]:
    harness.proc.send_signal(signal.SIGUSR1)
    return harness.event("can")


def _expected_frames(tmp: pathlib.Path) -> list[Frame]:
    """device_sim's messages for the same conversions, as CAN frames."""
    want = messages((tmp / "expected.bin").read_bytes())
    return [(i, bytes(d)) for i, d in (encode_can(m) for m in want)]


def _capture(harness: Proc, bus: can.BusABC) -> list[Frame]:
    """Every frame the board sends until the harness stops on its own (--after-s)."""
    got: list[Frame] = []
    while harness.proc.poll() is None:
        try:
            msg = bus.recv(0.1)
        except can.CanError:  # the harness closed the connection as it exited
            break
        if msg is not None:
            got.append((msg.arbitration_id, bytes(msg.data)))
    for _ in range(20):  # what was sent before it exited
        try:
            msg = bus.recv(0.05)
        except can.CanError:
            break
        if msg is None:
            break
        got.append((msg.arbitration_id, bytes(msg.data)))
    return got


@pytest.mark.parametrize("mode", ["raw", "position"])
def test_can_frames_equal_device_sim(firmware: pathlib.Path, tmp_path: pathlib.Path, mode: str) -> None:
    samples = sim_trace(tmp_path, mode, 12.0)
    harness = _harness(firmware, tmp_path, mode, "--wait-can-client", "--after-s", "0.2")
    try:
        ready = harness.event("ready")
        bus = _bus(ready["can_port"])
        try:
            got = _capture(harness, bus)
        finally:
            bus.shutdown()
        enabled = harness.event("can_enabled")
        counters = harness.event("can")
    finally:
        harness.stop()
    assert enabled["bitrate"] == enabled["bus_bitrate"] == 500000 and enabled["sample_pct"] == 75
    assert enabled["timing_ok"] and enabled["timing_note"] == ""  # the datasheet's row for 4 MHz
    assert counters["tx_unacked"] == 0 and counters["tx_sent"] == len(got)
    want = _expected_frames(tmp_path)
    kinds = (MsgType.RAW_SAMPLE,) if mode == "raw" else (MsgType.POSITION, MsgType.VELOCITY)
    data_got = [f for f in got if f[0] >> 7 in kinds]
    data_want = [f for f in want if f[0] >> 7 in kinds]
    assert len(data_want) == samples * (1 if mode == "raw" else 6) and samples > 200
    assert data_got[: len(data_want)] == data_want  # ids and payload bytes, in order
    status_got = [f for f in got if f[0] >> 7 == MsgType.STATUS]
    status_want = [f for f in want if f[0] >> 7 == MsgType.STATUS]
    assert status_got[0] == status_want[0]  # the boot STATUS, bit for bit
    # the heartbeats carry device_sim's bytes too; their cadence differs (the firmware's comes on
    # the last tick within a second, every 18 ticks of 53920 us; device_sim's once a second of its
    # time), so their contents are compared, and the firmware's gaps against SPEC.md's bound
    assert set(status_got) == set(status_want)
    status_id = f"{MsgType.STATUS << 7 | NODE:x}"
    sent = [float(t) for t, d, ident, *_ in _trace_lines(tmp_path) if d == "tx" and ident.lower() == status_id]
    gaps = np.diff(sent)
    assert len(gaps) >= 10 and gaps.max() <= 1.0, gaps  # "at least once a second"
    assert gaps.min() > 0.9, gaps  # and not much more often (no command is sent in this run)
    boot = decode_can(*status_got[0])
    assert isinstance(boot, Status) and boot.node == NODE and boot.flags & StatusFlag.BOOTED
    assert len({f[1] for f in data_want}) > 50  # the scenario moved the values: equality is not trivial


def _answered(trace: list[list[str]], opcode: int, within_s: float = 0.005) -> list[bool]:
    """Per command with `opcode` that a MOb took: whether a STATUS followed within `within_s`
    simulated seconds (a heartbeat STATUS is due only once a second)."""
    out = []
    for i, (t, direction, ident, data, outcome) in enumerate(trace):
        ident_v = int(ident, 16)
        if direction != "rx" or ident_v >> 7 != MsgType.COMMAND or not outcome.startswith("mob"):
            continue
        if data == "-" or bytes.fromhex(data)[0] != opcode:
            continue
        out.append(
            any(
                d == "tx" and int(x, 16) == (MsgType.STATUS << 7 | NODE) and 0 < float(u) - float(t) <= within_s
                for u, d, x, *_ in trace[i + 1 : i + 40]
            )
        )
    return out


async def test_bridge_tracks_the_firmware_over_can(firmware: pathlib.Path, tmp_path: pathlib.Path,
                                                   broker: PrivateBroker) -> None:  # fmt: skip
    samples = sim_trace(tmp_path, "raw", 20.0)
    harness = _harness(firmware, tmp_path, "raw", "--wait-can-client")
    try:
        ready = harness.event("ready")
        extra = '[commands]\nenabled = true\nallow = ["set_period", "set_mode", "request_status"]\n'
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, socketcand_source(ready["can_port"], CHANNEL),
                            mqtt="state_interval_s = 0.5\n", tables=extra)  # fmt: skip
        async with bridge_run(cfg, broker.port, tmp_path / "bridge.err", linger_s=0.3) as (bridge, collector):
            tracked = await within(
                lambda: any(e["node"] == NODE and e["seq"] >= samples - 1 for e in collector.estimates()), 60
            )
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await client.publish(f"accelbridge/{NODE}/cmd/set_period", b"100000", qos=1)
                period = await within(lambda: any(s.get("period_us") == 100000 for s in states(collector)))
                await client.publish(f"accelbridge/{NODE}/cmd/request_status", b"0", qos=1)
                await client.publish(f"accelbridge/{NODE}/cmd/set_mode", b"position", qos=1)
                mode = await within(lambda: any(s.get("mode") == "position" for s in states(collector)))
            counters = _counters(harness)  # with the bridge still on the bus to acknowledge
            code = bridge.stop(signal.SIGINT)
    finally:
        harness.stop()
    clean_exit(code, tmp_path / "bridge.err")
    assert tracked, "the bridge never saw the last sample over CAN"
    assert period, "set_period did not reach the firmware"
    assert mode, ("set_mode did not reach the firmware", states(collector)[-3:])
    assert _answered(_trace_lines(tmp_path), Opcode.REQUEST_STATUS) == [True]
    assert counters["rx_lost"] == 0 and counters["tx_unacked"] == 0 and counters["bad_lines"] == 0
    assert_tracked(collector, tmp_path, samples)


class Node:
    """The test's node on the bus: python-can's socketcand client."""

    def __init__(self, port: int) -> None:
        self.bus = _bus(port)
        self.seen: list[Message] = []

    def send(self, msg: Command) -> None:
        _send(self.bus, msg)

    def status(self, want: Callable[[Status], bool] = lambda s: True, timeout_s: float = 30.0) -> Status:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.1)
            if msg is None:
                continue
            event = decode_can(msg.arbitration_id, bytes(msg.data))
            self.seen.append(event)  # type: ignore[arg-type]
            if isinstance(event, Status) and want(event):
                return event
        raise TimeoutError("no such STATUS")


def test_mob_filters_broadcasts_and_a_burst(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    sim_trace(tmp_path, "raw", 3.0)
    harness = _harness(firmware, tmp_path, "raw", "--wait-can-client")
    try:
        node = Node(harness.event("ready")["can_port"])
        try:
            node.status(lambda s: s.oversample == 64 and s.period_us == SEED_PERIOD_US)
            # another node's command: the MOb masks keep it from the firmware
            node.send(Command(NODE + 1, Opcode.SET_OVERSAMPLE, 8))
            node.send(Command(NODE, Opcode.SET_OVERSAMPLE, 16))
            node.status(lambda s: s.oversample == 16)
            # a broadcast one reaches it (MOb 1)
            node.send(Command(0, Opcode.SET_OVERSAMPLE, 32))
            node.status(lambda s: s.oversample == 32)
            before = _counters(harness)
            # a burst: CALIBRATE holds the firmware for 3072 conversions while 20 more arrive for
            # two receive MObs. The harness is stopped while they are written, so that they reach
            # the bus back to back however this process is scheduled.
            harness.proc.send_signal(signal.SIGSTOP)
            try:
                node.send(Command(NODE, Opcode.CALIBRATE, 0))
                for _ in range(20):
                    node.send(Command(NODE, Opcode.REQUEST_STATUS, 0))
            finally:
                harness.proc.send_signal(signal.SIGCONT)
            deadline = time.monotonic() + 30
            while (after := _counters(harness))["host_frames"] < before["host_frames"] + 21:
                assert time.monotonic() < deadline, after
            # each frame of the burst is taken by a MOb, lost (its MOb still holds an unread
            # one) or finds no MOb enabled (the firmware has not yet re-armed the one it read)
            while _burst_seen(after := _counters(harness)) < _burst_seen(before) + 21:
                assert time.monotonic() < deadline, after
            # no hang: once the calibration is over the firmware takes commands again (one sent
            # while it still runs is lost like the burst: a host resends) and answers REQUEST_STATUS
            for _ in range(20):
                node.send(Command(NODE, Opcode.SET_OVERSAMPLE, 64))
                with contextlib.suppress(TimeoutError):
                    node.status(lambda s: s.oversample == 64, timeout_s=2.0)
                    break
            else:
                raise AssertionError("SET_OVERSAMPLE not taken after the burst")
            node.send(Command(NODE, Opcode.REQUEST_STATUS, 0))
            node.status()
            final = _counters(harness)
        finally:
            node.bus.shutdown()
    finally:
        harness.stop()
    assert not any(isinstance(m, Status) and m.oversample == 8 for m in node.seen)
    trace = _trace_lines(tmp_path)
    other = [t for t in trace if t[1] == "rx" and int(t[2], 16) == (MsgType.COMMAND << 7 | (NODE + 1))]
    assert [t[4] for t in other] == ["filtered"]
    broadcast = [t for t in trace if t[1] == "rx" and int(t[2], 16) == MsgType.COMMAND << 7]
    assert [t[4] for t in broadcast] == ["mob1"]
    # some of the burst is lost or finds no MOb armed, and is counted: how much depends on how
    # the harness spreads the frames it reads over simulated time (18-20 lost under load, 11-13
    # on a quiet machine, where the firmware reads its MObs between frames until CALIBRATE holds
    # it), never none
    lost = after["rx_lost"] - before["rx_lost"]
    unarmed = after["rx_filtered"] - before["rx_filtered"]
    assert 1 <= lost + unarmed <= 20, (before, after)
    taken = after["rx_accepted"] - before["rx_accepted"]
    assert taken == 21 - lost - unarmed, (before, after)
    assert final["host_dropped"] == 0 and final["bad_lines"] == 0
    # the REQUEST_STATUS after the burst was answered at once (the one a MOb held through the
    # calibration is answered after it, later than the 5 ms _answered allows)
    answers = _answered(trace, Opcode.REQUEST_STATUS)
    assert len(answers) == taken and answers[-1], answers
    assert any(isinstance(m, RawSample) for m in node.seen[-30:])  # still sampling


def test_alone_on_the_bus_and_on_a_bus_of_another_rate(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    """Two faults a first board meets: no other node acknowledges (the error counter climbs to
    error passive, the UART carries on), and a bus at another bit rate (nothing passes)."""
    sim_trace(tmp_path, "raw", 3.0)
    alone = _harness(firmware, tmp_path, "raw", "--tee", str(tmp_path / "uart.bin"), "--after-s", "0.3")
    try:
        alone.event("ready")
        counters = alone.event("can")
        assert alone.wait(60) == 0
    finally:
        alone.stop()
    assert counters["tx_sent"] == 0 and counters["tx_unacked"] > 0 and counters["tec"] == 128, counters
    uart = messages((tmp_path / "uart.bin").read_bytes()[:-20])  # the tail may be a torn frame
    assert sum(isinstance(m, RawSample) for m in uart) > 50

    other = _harness(firmware, tmp_path, "raw", "--wait-can-client", "--can-bitrate", "250000")
    try:
        node = Node(other.event("ready")["can_port"])
        try:
            enabled = other.event("can_enabled")
            node.send(Command(NODE, Opcode.REQUEST_STATUS, 0))
            deadline = time.monotonic() + 30
            while not ((c := _counters(other))["rx_ignored"] >= 1 and c["tx_blocked"]):
                assert time.monotonic() < deadline, c
        finally:
            node.bus.shutdown()
    finally:
        other.stop()
    assert enabled["bitrate"] == 500000 and enabled["bus_bitrate"] == 250000 and not enabled["timing_ok"]
    assert c["tx_sent"] == 0 and c["rx_accepted"] == 0 and c["timing_mismatch"] >= 1
    assert not node.seen


def test_canit_interrupt_in_the_harness(firmware: pathlib.Path, tmp_path: pathlib.Path) -> None:
    """The CANIT vector, which the firmware leaves off: firmware/sim/canit_echo.c answers every
    frame from its interrupt handler, with the identifier plus one and CANSIT2 in byte 7."""
    sim_trace(tmp_path, "raw", 1.0)
    args = harness_command(firmware, tmp_path, "--no-pty", "--can-port", "0", "--can-channel", CHANNEL,
                           "--wait-can-client", elf="test/canit_echo.elf")  # fmt: skip
    harness = Proc(*args, stderr=tmp_path / "harness.err", command=True)
    echoes: list[can.Message] = []
    try:
        bus = _bus(harness.event("ready")["can_port"])
        try:
            for k in range(5):
                bus.send(can.Message(arbitration_id=0x123 + 2 * k, data=bytes([k, 1, 2, 3, 4, 5, 6, 0]),
                                     is_extended_id=False))  # fmt: skip
                deadline = time.monotonic() + 30
                while len(echoes) <= k:
                    assert time.monotonic() < deadline, echoes
                    msg = bus.recv(0.1)
                    if msg is not None:
                        echoes.append(msg)
        finally:
            bus.shutdown()
        counters = _counters(harness)
    finally:
        harness.stop()
    assert [m.arbitration_id for m in echoes] == [0x124 + 2 * k for k in range(5)]
    assert [bytes(m.data[:7]) for m in echoes] == [bytes([k, 1, 2, 3, 4, 5, 6]) for k in range(5)]
    assert all(m.data[7] & 0x01 for m in echoes)  # SIT0: MOb 0's reception raised it
    assert counters["rx_accepted"] == 5 and counters["tx_sent"] == 5 and counters["rx_lost"] == 0


@pytest.mark.parametrize(
    ("option", "value"), [("--can-port", "abc"), ("--can-port", "70000"), ("--can-bitrate", "5"), ("--can-bitrate", "")]
)
def test_bad_can_options_are_one_line_and_exit_2(firmware: pathlib.Path, option: str, value: str) -> None:
    done = subprocess.run([str(firmware / "host" / "fil_harness"), "--elf", "x.elf", "--adc", "x.adc", option, value],
                          capture_output=True, text=True, timeout=30)  # fmt: skip
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and option in done.stderr, done.stderr
