"""Every simulator transport across processes, read with python-can's own interface classes and
pyserial (never with the simulator's own reader), and the files it writes read by python-can."""

from __future__ import annotations

import json
import pathlib
import time

import can
import pytest
import serial

from protocol import Command, Opcode, RawSample, Status, UartDecoder, decode_can, encode_can, encode_uart
from tests.support import Proc, cli, read_truth


def _collect_can(bus: can.BusABC, seconds: float) -> list:
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None:
            out.append(decode_can(msg.arbitration_id, msg.data))
    return out


def test_slcan_on_a_pty(tmp_path: pathlib.Path) -> None:
    sim = Proc("sim", "--transport", "slcan", "--node", "3", "--realtime", "--duration", "9",
               stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        bus = can.Bus(interface="slcan", channel=ready["device"], bitrate=500000)
        try:
            events = _collect_can(bus, 1.5)
            arb, data = encode_can(Command(3, Opcode.SET_PERIOD, 20000))
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            later = _collect_can(bus, 1.5)
        finally:
            bus.shutdown()
        done = sim.event("done", 20)
    finally:
        sim.stop()
    raws = [e for e in events if isinstance(e, RawSample)]
    assert len(raws) > 50 and all(r.node == 3 for r in raws)
    assert [r.seq for r in raws] == list(range(raws[0].seq, raws[0].seq + len(raws)))
    assert done["commands"] == 1
    assert any(isinstance(e, Status) and e.period_us == 20000 for e in later)


@pytest.mark.parametrize("transport", ["uart-pty", "uart-tcp"])
def test_uart_with_pyserial(tmp_path: pathlib.Path, transport: str) -> None:
    sim = Proc("sim", "--transport", transport, "--node", "4", "--realtime", "--duration", "4",
               *(["--wait-client"] if transport == "uart-tcp" else []), stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        port = serial.serial_for_url(ready.get("device") or ready["url"], baudrate=115200, timeout=0.2)
        decoder, events = UartDecoder(), []
        try:
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                events += decoder.feed(port.read(4096))
            port.write(encode_uart(Command(4, Opcode.STOP, 0)))
            port.flush()
            time.sleep(0.5)
            port.reset_input_buffer()
            quiet = decoder.feed(port.read(4096)) + decoder.feed(port.read(4096))
        finally:
            port.close()
        done = sim.event("done", 20)
    finally:
        sim.stop()
    raws = [e for e in events if isinstance(e, RawSample)]
    assert len(raws) > 50 and decoder.counters.get("crc", 0) == 0
    assert done["commands"] == 1
    assert not any(isinstance(e, RawSample) for e in quiet)  # the board stopped streaming


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_logs_are_read_by_python_can_and_match_the_truth(tmp_path: pathlib.Path, suffix: str) -> None:
    log, truth = tmp_path / f"run{suffix}", tmp_path / "truth.csv"
    result = cli("sim", "--transport", "file", "--out", str(log), "--truth", str(truth), "--node", "5",
                 "--node", "6", "--duration", "5")  # fmt: skip
    assert result.returncode == 0, result.stderr
    raws = [decode_can(m.arbitration_id, m.data) for m in can.LogReader(str(log))]
    raws = [r for r in raws if isinstance(r, RawSample)]
    rows = read_truth(truth)
    assert sorted((r.node, r.seq) for r in raws) == sorted(rows)  # sample for sample
    decoded = cli("decode", str(log))
    assert decoded.returncode == 0
    lines = [json.loads(x) for x in decoded.stdout.splitlines()]
    assert sum(1 for x in lines if x["type"] == "raw_sample") == len(raws)
    summary = decoded.stderr
    assert "raw_sample" in summary


def test_decode_reads_a_can_logger_log(tmp_path: pathlib.Path) -> None:
    """A log written by python-can's own Logger, with a corrupt frame among good ones."""
    path = tmp_path / "bus.log"
    logger = can.Logger(str(path))
    frames = [Status(5, 1, 1, 16, 3, 16000), RawSample(5, 0, 8100, 8286, 11428), RawSample(5, 2, 1, 2, 3)]
    for i, msg in enumerate(frames):
        arb, data = encode_can(msg)
        logger(can.Message(timestamp=1_700_000_000.0 + i * 0.016, arbitration_id=arb, data=data, is_extended_id=False))
    logger(can.Message(timestamp=1_700_000_000.1, arbitration_id=0x185, data=b"\x01\x02", is_extended_id=False))
    logger.stop()
    result = cli("decode", str(path))
    assert result.returncode == 0, result.stderr
    lines = [json.loads(x) for x in result.stdout.splitlines()]
    assert lines[0] == {"t": 1700000000.0, "node": 5, "type": "status", "version": 1, "mode": 1,
                        "oversample": 16, "flags": 3, "period_us": 16000}  # fmt: skip
    assert lines[1] == {"t": 1700000000.016, "node": 5, "type": "raw_sample", "seq": 0, "x": 8100, "y": 8286,
                        "z": 11428}  # fmt: skip
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert summary  # counts per type, errors and gaps
    text = result.stderr
    assert "length" in text and "gap" in text
