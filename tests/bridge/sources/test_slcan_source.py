"""The slcan source over a real pty, against a device in another process: the simulator's slcan
adapter, and a small hostile one (PEER) that writes given bytes once the host has opened the
channel, then stays or goes away.

Tests marked with the `reader` fixture run over both readers of `interface = "slcan"`: the loop
reader (bridge/sources/slcan_loop.py, the default) and python-can's slcanBus in its Notifier
thread (`options.reader = "notifier"`). Lines that are not frames are the loop reader's alone:
python-can's reader raises on some (its Notifier then fails the bus and the source reopens it) and
takes others as frames (tests/bridge/sources/test_slcan_lines.py holds the two readers' lines).
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading

import pytest

from bridge.backoff import Backoff
from bridge.buffer import DropOldest
from bridge.config import SourceConfig
from bridge.sources import Item, base, make_source
from bridge.sources.can import CanSource
from bridge.sources.slcan import send_line
from bridge.sources.slcan_loop import SlcanSource
from protocol import Command, Opcode, RawSample, Status, encode_can
from tests.slcan_peer import peer
from tests.support import Proc, source_running, until


@pytest.fixture(params=["loop", "notifier"])
def reader(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def source(device: str, out: DropOldest[Item], reader: str = "loop") -> CanSource:
    config = SourceConfig(type="can", name="adapter", interface="slcan", channel=device, bitrate=500000,
                          options=(("reader", reader), ("sleep_after_open", 0)))  # fmt: skip
    src = make_source(config, out)
    assert isinstance(src, CanSource) and isinstance(src, SlcanSource) == (reader == "loop")
    return src


def frame(msg: RawSample | Status) -> bytes:
    return send_line(*encode_can(msg))


SAMPLES = [RawSample(node=5, seq=i, x=i, y=2, z=3) for i in range(20)]
#: what an adapter (or a bad cable) might send that is not a frame, each counted once
NOT_FRAMES = [
    b"t28",  # torn short
    b"t2852zz00",  # data not hex
    b"t2859" + b"00" * 9,  # 9 bytes on classic CAN
    b"t 852AABB",  # a space: python-can's int() reads it
    b"t2858AA",  # data shorter than its length
    b"garbage",
    b"\xff\xfe",  # not ASCII (python-can's reader keeps failing after one of these)
    b"t" * 500,  # longer than any line
]


async def test_the_simulators_frames_arrive_in_order_and_a_command_reaches_it(reader: str) -> None:
    sim = Proc("sim", "--transport", "slcan", "--node", "3", "--realtime", "--duration", "30")
    try:
        out: DropOldest[Item] = DropOldest(100_000)
        src = source(sim.event("ready")["device"], out, reader)
        got: list[object] = []
        async with source_running(src):
            await until(lambda: src.counters["frames"] >= 100, 20, "100 frames")
            await src.send(Command(3, Opcode.SET_PERIOD, 20000))

            def slowed() -> bool:
                got.extend(e for _, _, e in out.take(100_000))
                return any(isinstance(e, Status) and e.period_us == 20000 for e in got)

            await until(slowed, 20, "a STATUS with the new period")
    finally:
        sim.stop()
    raws = [e for e in got if isinstance(e, RawSample)]
    assert len(raws) > 50 and all(r.node == 3 for r in raws)
    assert [r.seq for r in raws] == list(range(raws[0].seq, raws[0].seq + len(raws)))
    assert src.counters["failures"] == 0, dict(src.counters)


async def test_lines_that_are_not_frames_are_skipped_and_counted(caplog: pytest.LogCaptureFixture) -> None:
    """Every frame around them arrives, on one opening: nothing reopens; warned of once."""
    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    stream = b"".join(frame(s) + b"\r" for s in SAMPLES[len(NOT_FRAMES) :])
    stream = b"".join(frame(s) + b"\r" + bad + b"\r" for s, bad in zip(SAMPLES, NOT_FRAMES, strict=False)) + stream
    out: DropOldest[Item] = DropOldest(100)
    with peer(stream) as (_, device):
        src = source(device, out)
        async with source_running(src):
            await until(lambda: src.counters["frames"] >= len(SAMPLES), 20, "every frame")
            await until(lambda: src.counters["malformed_lines"] >= len(NOT_FRAMES), 20, "every line counted")
    assert [e for _, _, e in out.take(100)] == SAMPLES
    assert src.counters["malformed_lines"] == len(NOT_FRAMES), dict(src.counters)
    assert src.counters["failures"] == 0 and src.counters["connects"] == 1, dict(src.counters)
    assert caplog.text.count("not a frame") == 1, caplog.text


async def test_the_open_commands_and_a_command_are_python_cans(reader: str) -> None:
    """What the device is sent: python-can's bit-rate and open commands, then the command as a
    `t` line; on close `C`."""
    out: DropOldest[Item] = DropOldest(100)
    with peer(frame(SAMPLES[0]) + b"\r") as (proc, device):
        src = source(device, out, reader)
        async with source_running(src):
            await until(lambda: src.counters["frames"] >= 1, 20, "a frame")
            await src.send(Command(5, Opcode.SET_PERIOD, 2000))
            wrote = [proc.event("wrote")["line"] for _ in range(6)]
        assert proc.event("wrote")["line"] == "C"
    assert wrote == ["C", "S6", "", "O", "O", send_line(*encode_can(Command(5, Opcode.SET_PERIOD, 2000)))[:-1].decode()]


async def test_a_device_that_goes_away_is_noticed_at_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reader: str
) -> None:
    """The device's side of the pty closes (a USB adapter pulled): the link fails on it, not after
    the silence watchdog's SILENCE_S (made longer than the test here), and the source keeps
    retrying a device that is not there, saying why."""
    monkeypatch.setattr(base, "SILENCE_S", 600.0)
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))
    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    with peer(frame(SAMPLES[0]) + b"\r") as (proc, device):
        src = source(device, DropOldest(16), reader)
        async with source_running(src):
            await until(lambda: src.counters["frames"] >= 1, 20, "a frame")
            proc.proc.send_signal(signal.SIGUSR1)
            await until(lambda: src.counters["failures"] >= 2, 30, "the link failed and a reopen failed")
    assert src.counters["connects"] == 1, dict(src.counters)
    gone = {"loop": ("slcan: the device hung up", "slcan: receive failed: Input/output error"),
            "notifier": ("Could not read from serial device",)}  # fmt: skip
    assert any(g in caplog.text for g in gone[reader]) and "nothing received" not in caplog.text, caplog.text
    assert "cannot open" in caplog.text or "could not open" in caplog.text, caplog.text


async def test_a_wake_up_with_nothing_to_read_is_no_hang_up() -> None:
    """The descriptor was readable and another reader of the same tty (ModemManager probing it, a
    `cat`) took the bytes first: the read returns nothing (pyserial's tty settings make an empty
    read return 0 bytes, not EAGAIN), and the device is still there: the link stays up."""
    with peer(frame(SAMPLES[0])) as (_, device):
        src = source(device, DropOldest(16))
        async with source_running(src):
            await until(lambda: src.counters["frames"] >= 1, 20, "a frame")
            assert isinstance(src, SlcanSource)
            src._on_readable()  # noqa: SLF001  (the read callback, woken with nothing there to read)
            await asyncio.sleep(0.05)
            assert src.counters["failures"] == 0 and src.connected, dict(src.counters)


async def test_a_mute_device_is_reopened(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
                                         reader: str) -> None:  # fmt: skip
    """Opened, then nothing, the device still there: the silence watchdog fails the link and the
    source opens the device again."""
    monkeypatch.setattr(base, "SILENCE_S", 0.3)
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))
    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    with peer(b"") as (_, device):
        src = source(device, DropOldest(16), reader)
        async with source_running(src):
            await until(lambda: src.counters["connects"] >= 2, 30, "opened twice")
    assert src.counters["failures"] >= 1, dict(src.counters)
    assert "nothing received" in caplog.text


async def test_a_flood_pauses_reading_and_drops_nothing() -> None:
    """A device faster than the consumer: while the lane is half full the loop reader stops reading
    (the tty's buffer fills and the writer waits), so every frame arrives, in order, none dropped;
    and no thread took part."""
    sent = [RawSample(node=5, seq=i % 65536, x=i % 1000, y=2, z=3) for i in range(20_000)]
    out: DropOldest[Item] = DropOldest(2_000)  # half of it, plus one read's frames, fits
    got: list[object] = []
    with peer(b"".join(frame(s) + b"\r" for s in sent)) as (_, device):
        src = source(device, out)
        threads = most_threads = threading.active_count()
        async with source_running(src):
            while len(got) < len(sent) and src.counters["failures"] == 0:
                got += [e for _, _, e in out.take(200)]
                await asyncio.sleep(0.002)
                most_threads = max(most_threads, threading.active_count())
    assert most_threads == threads  # no thread opens or reads the device
    assert out.dropped == 0 and src.counters["failures"] == 0, dict(src.counters)
    assert src.counters["paused"] >= 1, dict(src.counters)
    assert got == sent


def test_the_reader_is_chosen_by_options_and_channel() -> None:
    def made(channel: str, *options: tuple[str, object]) -> type:
        config = SourceConfig(type="can", name="s", interface="slcan", channel=channel, options=options)
        return type(make_source(config, DropOldest(4)))

    assert made("/dev/ttyACM0") is SlcanSource
    assert made("/dev/ttyACM0", ("reader", "loop")) is SlcanSource
    assert made("/dev/ttyACM0", ("reader", "notifier")) is CanSource
    assert made("loop://") is CanSource  # a pyserial URL: no descriptor to watch
