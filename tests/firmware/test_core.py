"""The firmware's portable core (firmware/core/, plain C) against the same sources of truth as
the Python side: protocol/vectors.json for the wire format and device_sim/firmware.py for the
algorithm. The C runs in firmware/build/host/ab_probe, driven line by line (its header lists
the requests)."""

from __future__ import annotations

import json
import pathlib
import random
import subprocess

import pytest

from device_sim.firmware import Firmware
from protocol import Command, FrameError, Opcode, Status, StatusFlag, UartDecoder
from protocol.payload import decode_payload, encode_payload
from tests.support import REPO

VECTORS = json.loads((REPO / "protocol" / "vectors.json").read_text())


class Probe:
    def __init__(self, build: pathlib.Path) -> None:
        self.proc = subprocess.Popen([str(build / "host" / "ab_probe")], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)  # fmt: skip

    def ask(self, line: str, until: str | None = None, lines: int = 1) -> list[str]:
        """Send one request; read `lines` answer lines, or lines up to and including `until`."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        out = [self.proc.stdout.readline().strip() for _ in range(lines)]
        while until is not None and out[-1] != until:
            out.append(self.proc.stdout.readline().strip())
        assert out[-1] != "bad request", line
        return out

    @staticmethod
    def frames(lines: list[str]) -> list[tuple[int, int, bytes] | str]:
        out: list[tuple[int, int, bytes] | str] = []
        for text in lines:
            words = text.split()
            if words[0] == "frame":
                out.append((int(words[1]), int(words[2]), bytes.fromhex(words[3])))
            elif words[0] == "error":
                out.append(words[1])
        return out

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(5)


@pytest.fixture
def probe(firmware: pathlib.Path):  # type: ignore[no-untyped-def]
    p = Probe(firmware)
    yield p
    p.close()


def _python_events(data: bytes) -> list[tuple[int, int, bytes] | str]:
    """The Python decoder's view of a byte stream, in the probe's terms."""
    out: list[tuple[int, int, bytes] | str] = []
    for event in UartDecoder().feed(data):
        if isinstance(event, FrameError):
            out.append(event.kind.value)
        else:
            kind, node, payload = encode_payload(event)
            out.append((int(kind), node, payload))
    return out


def test_crc_check_value(probe: Probe) -> None:
    crc = VECTORS["crc16_ccitt_false"]
    assert probe.ask("crc " + crc["input"].encode().hex()) == [f"crc {crc['check']}"]


@pytest.mark.parametrize("vector", VECTORS["messages"], ids=lambda v: v["name"])
def test_message_vectors_both_ways(probe: Probe, vector: dict) -> None:
    can_id = int(vector["can_id"], 16)
    kind, node = can_id >> 7, can_id & 0x7F
    data = vector["can_data"]
    assert probe.ask(f"encode {kind} {node} {data}") == [f"can 0x{can_id:03X} {data} uart {vector['uart']}"]
    assert probe.frames(probe.ask("decode " + vector["uart"], until="end")) == [(kind, node, bytes.fromhex(data))]
    assert probe.frames(probe.ask(f"can {can_id:x} {data}")) == [(kind, node, bytes.fromhex(data))]


@pytest.mark.parametrize("vector", VECTORS["uart_errors"], ids=lambda v: v["name"])
def test_error_vectors(probe: Probe, vector: dict) -> None:
    assert probe.frames(probe.ask("decode " + vector["uart"], until="end")) == [vector["kind"]]


def test_can_frames_refused_like_python(probe: Probe) -> None:
    cases = {
        (0x000, "0000000000000000"): "unknown_type",   # type 0
        (0x300, "0000000000000000"): "unknown_type",   # type 6
        (0x100, "01011003803e0000"): "identifier",     # STATUS from node 0
        (0x105, "01031003803e0000"): "value",          # mode 3
        (0x105, "01010003803e0000"): "value",          # oversample 0
        (0x205, "2a000300ffffffff"): "value",          # axis 3
        (0x085, "0100000000000001"): "value",          # padding not zero
        (0x085, "0900000000000000"): "value",          # opcode 9
        (0x085, "0301000000000000"): None,             # set_mode raw
        (0x085, "0303000000000000"): "value",          # set_mode 3
        (0x085, "0541000000000000"): "value",          # oversample 65
        (0x085, "0400000000000000"): "value",          # period 0
        (0x185, "0000a41f5e20"): "length",             # 6 bytes
    }  # fmt: skip
    for (can_id, data), kind in cases.items():
        payload = bytes.fromhex(data)
        py = decode_payload(can_id >> 7, can_id & 0x7F, payload)
        assert (py.kind.value if isinstance(py, FrameError) else None) == kind, (hex(can_id), data)
        got = probe.frames(probe.ask(f"can {can_id:x} {data}"))
        assert got == [kind if kind else (can_id >> 7, can_id & 0x7F, payload)], (hex(can_id), data)


def test_random_streams_decode_the_same_in_c_and_python(probe: Probe) -> None:
    """Valid frames with noise between and inside them: both decoders see the same events."""
    rng = random.Random(8)
    valid = [bytes.fromhex(v["uart"]) for v in VECTORS["messages"]]
    for _ in range(300):
        parts = []
        for _ in range(rng.randint(1, 8)):
            frame = bytearray(rng.choice(valid))
            roll = rng.random()
            if roll < 0.2:
                frame[rng.randrange(len(frame) - 1)] ^= 1 << rng.randrange(8)  # a flipped bit
            elif roll < 0.3:
                frame = bytearray(rng.randbytes(rng.randint(1, 90))) + b"\x00"  # garbage
            elif roll < 0.35:
                frame = frame[: rng.randint(1, len(frame) - 1)]  # cut short, runs into the next
            parts.append(bytes(frame))
        stream = b"".join(parts)
        assert probe.frames(probe.ask("decode " + stream.hex(), until="end")) == _python_events(stream), stream.hex()


def test_integrator_matches_device_sim_bit_for_bit(probe: Probe) -> None:
    """Random walks of sums, rests (movement end) and a long full-scale push (32-bit wrap)."""
    rng = random.Random(3)
    for oversample in (64, 16, 1):
        cal = [rng.randint(400, 620) * 1024 + rng.randrange(1024) for _ in range(3)]
        fw = Firmware(oversample=oversample)
        fw.calibrate(cal)
        probe.ask(f"init 9 2 {oversample} 10000")
        assert probe.ask("calibrate {} {} {}".format(*cal)) == ["zero {} {} {}".format(*fw.zero)]
        level = [z * oversample for z in fw.zero]
        steps = [("walk", 400), ("rest", 60), ("push", 3600)] if oversample == 1 else [("walk", 300), ("rest", 40)]
        seq = 0
        wrapped = False
        for kind, count in steps:
            for _ in range(count):
                if kind == "walk":
                    level = [min(1023 * oversample, max(0, v + rng.randint(-9, 9) * oversample)) for v in level]
                    sums = level
                elif kind == "rest":
                    sums = [z * oversample + rng.randint(0, 2 * oversample) for z in fw.zero]
                else:
                    sums = [1023 * oversample] * 3
                step = fw.step(sums)
                wrapped |= any(step.wrapped)
                got = probe.frames(probe.ask("sample {} {} {}".format(*sums), lines=6))
                want = []
                for axis in range(3):
                    flags = 2 if step.wrapped[axis] else 0
                    want.append(
                        (
                            4,
                            9,
                            seq.to_bytes(2, "little")
                            + bytes((axis, flags))
                            + step.position[axis].to_bytes(4, "little", signed=True),
                        )
                    )
                for axis in range(3):
                    flags = 1 if step.movement_end[axis] else 0
                    want.append(
                        (
                            5,
                            9,
                            seq.to_bytes(2, "little")
                            + bytes((axis, flags))
                            + step.velocity[axis].to_bytes(4, "little", signed=True),
                        )
                    )
                assert got == want, (oversample, kind, seq)
                seq += 1
        assert wrapped == (oversample == 1), "only the full-scale push wraps the 32-bit position"


def _status(lines: list[str]) -> Status:
    frame = Probe.frames(lines)[-1]
    assert isinstance(frame, tuple) and frame[0] == 2
    msg = decode_payload(frame[0], frame[1], frame[2])
    assert isinstance(msg, Status)
    return msg


def _command(probe: Probe, node: int, opcode: Opcode, arg: int = 0) -> tuple[int, Status | None]:
    _, _, payload = encode_payload(Command(node, opcode, arg))
    lines = probe.ask(f"command {node} {payload.hex()}")
    actions = int(lines[0].split()[1])
    if actions & 1:  # AB_ACT_SEND_STATUS: the probe prints the STATUS on the next line
        assert probe.proc.stdout is not None
        return actions, _status([probe.proc.stdout.readline().strip()])
    return actions, None


def test_commands_follow_the_spec(probe: Probe) -> None:
    probe.ask("init 5 1 64 53920")
    boot = _status(probe.ask("status"))
    assert boot.flags & StatusFlag.BOOTED and boot.flags & StatusFlag.STREAMING
    assert not _status(probe.ask("status")).flags & StatusFlag.BOOTED  # latched once

    assert _command(probe, 6, Opcode.STOP) == (0, None)  # another node's
    actions, st = _command(probe, 0, Opcode.STOP)  # broadcast
    assert st is not None and not st.flags & StatusFlag.STREAMING and actions == 1
    assert probe.ask("sample 100 100 100") == ["none"]
    actions, st = _command(probe, 5, Opcode.SET_OVERSAMPLE, 16)
    assert st is not None and st.oversample == 16 and actions == 1 | 2 | 8
    actions, st = _command(probe, 5, Opcode.SET_PERIOD, 10000)
    assert st is not None and st.period_us == 10000 and actions == 1 | 2 | 8
    actions, st = _command(probe, 5, Opcode.START)
    assert st is not None and st.flags & StatusFlag.STREAMING and actions == 1 | 2
    assert probe.frames(probe.ask("sample 1 2 3")) == [(3, 5, bytes.fromhex("0000010002000300"))]
    actions, st = _command(probe, 5, Opcode.CALIBRATE)
    assert actions == 1 | 2 | 4
    probe.ask("calibrate 524288 524288 524288")
    assert probe.frames(probe.ask("sample 1 2 3"))[0][2][:2] == b"\x00\x00"  # type: ignore[index]  # seq restarts
    actions, st = _command(probe, 5, Opcode.SET_MODE, 0)
    assert st is not None and st.mode == 0 and not st.flags & StatusFlag.STREAMING and actions == 1 | 8
    actions, st = _command(probe, 5, Opcode.START)
    assert st is not None and not st.flags & StatusFlag.STREAMING  # idle does not stream
    bad = "0900000000000000"  # opcode 9: refused, no STATUS
    assert probe.ask(f"command 5 {bad}") == ["actions 0"]
