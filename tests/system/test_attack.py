"""The bridge attacked from outside: a board stand-in written from protocol/SPEC.md alone.

Frames are built here by hand from the spec's byte layouts (COBS, CRC-16/CCITT-FALSE, the payload
tables), not with protocol/'s encoder, and written into a real pty that a real `accelbridge run`
reads as its UART; a real Mosquitto and a real subscriber watch what comes out. Each test sends
hostile but valid input of one class and checks the bridge stays up, connected and truthful."""

from __future__ import annotations

import json
import math
import os
import pathlib
import pty
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterator
from typing import Any

import paho.mqtt.client as mqtt
import pytest

from tests.support import PrivateBroker, Proc, bridge_config, uart_source

# --- the board stand-in: SPEC.md, "UART" and "Payloads" ----------------------------------------


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, not reflected, no final xor."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in data:
        if b:
            block.append(b)
            if len(block) == 254:
                out += bytes([255]) + block
                block.clear()
        else:
            out += bytes([len(block) + 1]) + block
            block.clear()
    return bytes(out + bytes([len(block) + 1]) + block)


def frame(kind: int, node: int, payload: bytes) -> bytes:
    body = bytes([kind, node]) + payload
    return cobs(body + struct.pack("<H", crc16(body))) + b"\0"


def status(node: int, *, mode: int, oversample: int = 16, flags: int = 0b1011, period_us: int = 1000) -> bytes:
    return frame(2, node, struct.pack("<BBBBI", 1, mode, oversample, flags, period_us))


def raw(node: int, seq: int, x: int, y: int, z: int) -> bytes:
    return frame(3, node, struct.pack("<HHHH", seq & 0xFFFF, x, y, z))


def integrator(kind: int, node: int, seq: int, axis: int, value: int, flags: int = 0) -> bytes:
    """kind 4 POSITION, 5 VELOCITY; `value` is wrapped to i32 as a board's integrator wraps."""
    wrapped = (value + 2**31) % 2**32 - 2**31
    return frame(kind, node, struct.pack("<HBBi", seq & 0xFFFF, axis, flags, wrapped))


def test_the_stand_in_matches_the_spec_vectors() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert raw(5, 0, 8100, 8286, 11428).hex() == "0303050109a41f5e20a42ce3c400"
    assert integrator(4, 5, 42, 2, -1, 3).hex() == "0404052a090203ffffffff892d00"


# --- the rig: pty -> accelbridge run -> Mosquitto -> subscriber --------------------------------


class Rig:
    def __init__(self, tmp: pathlib.Path, tables: str = "") -> None:
        self.broker = PrivateBroker(tmp)
        self.broker.start()
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        self._slave = slave
        cfg = bridge_config(tmp / "bridge.toml", self.broker.url, uart_source(os.ttyname(slave)),
                            mqtt="state_interval_s = 0.2\npublish_rate_hz = 100000\n", tables=tables,
                            # 127 moving nodes may fill the smoothers' bridge-wide budget (256 MB by
                            # default): 16 MB keeps the RSS bound below about what the design allows
                            bridge="smoother_total_mb = 16\n")  # fmt: skip
        self.messages: list[tuple[str, bytes]] = []
        self.sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        self.sub.on_message = lambda _c, _u, m: self.messages.append((m.topic, bytes(m.payload)))
        self.sub.connect("127.0.0.1", self.broker.port)
        self.sub.subscribe("accelbridge/#", 1)
        self.sub.loop_start()
        self.bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        self.err = tmp / "bridge.err"
        threading.Thread(target=self._drain, daemon=True).start()  # the bridge's commands to the board
        self.wait_for(lambda: self.stats() is not None, "bridge/stats")

    def _drain(self) -> None:
        while True:
            try:
                os.read(self.master, 4096)
            except OSError:
                return

    def send(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view[:4096]) :]

    def wait_for(self, cond: Callable[[], Any], what: str, timeout: float = 30.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.bridge.proc.poll() is None, self.err.read_text()[-2000:]
            if value := cond():
                return value
            time.sleep(0.05)
        raise TimeoutError(f"{what}; bridge log: {self.err.read_text()[-2000:]}")

    def stats(self) -> dict[str, Any] | None:
        got = [p for t, p in self.messages if t == "accelbridge/bridge/stats"]
        return json.loads(got[-1]) if got else None

    def estimates(self, node: int, leaf: str = "position") -> list[dict[str, Any]]:
        return [json.loads(p) for t, p in self.messages if t == f"accelbridge/{node}/{leaf}"]

    def rss_kb(self) -> int:
        text = pathlib.Path(f"/proc/{self.bridge.proc.pid}/status").read_text()
        return int(next(line for line in text.splitlines() if line.startswith("VmRSS")).split()[1])

    def close(self) -> None:
        self.bridge.stop()
        self.sub.loop_stop()
        self.broker.stop()
        os.close(self.master)
        os.close(self._slave)


@pytest.fixture
def rig_factory(tmp_path: pathlib.Path) -> Iterator[Callable[[str], Rig]]:
    rigs: list[Rig] = []

    def make(tables: str = "") -> Rig:
        rigs.append(Rig(tmp_path, tables))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


REST_Z = 717  # counts of 1 g on z (512 + 204.8), the example config's analog chain


def test_hostile_fix_payloads_never_cost_the_mqtt_session(rig_factory: Callable[[str], Rig]) -> None:
    """A fix with an integer too large for a float raised out of the MQTT receiver: the bridge
    dropped its session (and what was in flight) and reconnected, once per such message."""
    rig = rig_factory("[commands]\nenabled = true\nfixes = true\nrate_per_s = 1000\nburst = 1000\n")
    rig.send(status(5, mode=1, period_us=1000) + b"".join(raw(5, k, 512 * 16, 512 * 16, REST_Z * 16)
                                                           for k in range(1500)))  # fmt: skip
    rig.wait_for(lambda: rig.estimates(5), "estimates of node 5")
    hostile = [b'{"position": [0, 0, ' + b"9" * 400 + b'], "sd": 1}', b'{"position": [0, 0, 0], "sd": ' + b"9" * 400 + b"}",
               b'{"position": [0, 0, 0], "sd": [1, -' + b"9" * 400 + b', 1]}']  # fmt: skip
    for payload in hostile:
        rig.sub.publish("accelbridge/5/fix", payload, qos=1)
    stats = rig.wait_for(lambda: (s := rig.stats()) and s["mqtt"].get("fixes_received", 0) >= len(hostile) and
                         s["service"].get("fixes_refused_bad_value", 0) >= len(hostile) and s, "fixes counted")  # fmt: skip
    assert stats["mqtt"]["connects"] == 1 and not stats["mqtt"].get("disconnects")
    assert "Traceback" not in rig.err.read_text()


def _position_sample(node: int, seq: int, p: tuple[int, int, int], flags: int = 0) -> bytes:
    """One position-mode sample as SPEC.md orders it: POSITION x, y, z then VELOCITY x, y, z."""
    out = b"".join(integrator(4, node, seq, axis, p[axis], flags) for axis in range(3))
    return out + b"".join(integrator(5, node, seq, axis, 0, 0) for axis in range(3))


def test_position_mode_estimates_follow_the_board_and_their_std_covers_it(rig_factory: Callable[[str], Rig]) -> None:
    """The bridge meets a position-mode board mid-travel (a bridge restart, a mode change without
    RESET_INTEGRATOR): its filter started at 0 with a std of 0 and lagged the board by half a
    metre with a std under a millimetre. And at 100 us one count*sample^2 is 4.8e-10 m, so the
    32-bit position wraps after 1.03 m (SPEC.md: WRAPPED): a steady 1 m/s across the wrap was
    published as a 2 m jump backwards. Every estimate must be the board's position within its std."""
    rig = rig_factory("[pipeline]\nsmoothing = false\n")
    step = 209_000  # counts*sample per sample: 1.0 m/s at 100 us with 204.8 counts per g
    start = 2**31 - 2000 * step
    frames = [_position_sample(9, k, (start + k * step, 0, 0), 2 if start + k * step >= 2**31 else 0)
              for k in range(4000)]  # fmt: skip
    rig.send(status(9, mode=2, oversample=1, period_us=100) + b"".join(frames))
    rig.wait_for(lambda: (e := rig.estimates(9)) and e[-1]["seq"] >= 3990, "the last estimates of node 9")
    m_per_count = 9.80665 / 204.8 * 1e-4**2
    for e in rig.estimates(9):
        board = (start + e["seq"] * step) * m_per_count
        assert abs(e["position"][0] - board) <= 4 * e["std"][0] + 1e-3, (e, board)


def test_a_node_timeout_shorter_than_the_heartbeat_is_refused(tmp_path: pathlib.Path) -> None:
    """SPEC.md: an idle board sends STATUS at least once a second, the heartbeat that tells it from
    a dead link. pipeline.node_timeout_s = 0.1 was accepted, and every idle board then flapped
    offline and online each second (a warning and two retained states per node per second)."""
    from tests.support import cli

    for value in (0.1, 1.0, 1.9):
        cfg = bridge_config(tmp_path / "bridge.toml", "mqtt://127.0.0.1:1883", uart_source("/dev/null"),
                            tables=f"[pipeline]\nnode_timeout_s = {value}\n")  # fmt: skip
        result = cli("run", "--config", str(cfg), "--check")
        assert result.returncode == 2, (value, result.stderr)
        assert result.stderr.count("\n") == 1 and "pipeline.node_timeout_s" in result.stderr, result.stderr


def _finite_and_valid(e: dict[str, Any]) -> bool:
    vecs = [e[k] for k in ("position", "velocity", "acceleration", "std")]
    return (set(e) == {"node", "t", "seq", "kind", "position", "velocity", "acceleration", "std", "stationary", "timeline",
                       "schema"}
            and 1 <= e["node"] <= 127 and 0 <= e["seq"] <= 65535 and e["kind"] in ("filtered", "smoothed")
            and all(len(v) == 3 and all(isinstance(x, float | int) and math.isfinite(x) for x in v) for v in vecs)
            and math.isfinite(e["t"]) and isinstance(e["stationary"], bool))  # fmt: skip


def test_every_node_at_once_with_hostile_sequences(rig_factory: Callable[[str], Rig]) -> None:
    """Nodes 1..127 at once: STATUS floods that switch mode, oversample, period (at and just past
    the supported edges) and flags; reboots every few samples; seq wraps with gaps; sums at their
    extremes; position-mode integrators at the ends of i32. The bridge stays up and connected,
    publishes only finite, schema-valid estimates, and its memory stays bounded."""
    import random

    rng = random.Random(12)
    rig = rig_factory("[pipeline]\ncalibration_s = 0.05\n")
    before = rig.rss_kb()
    nodes = range(1, 128)
    rig.send(b"".join(status(n, mode=1, oversample=64, period_us=100) for n in nodes))
    for k in range(600):  # every node calibrates (0.05 s at 100 us is 500 samples)
        rig.send(b"".join(raw(n, k, 512 * 64 + rng.randint(-9, 9), 512 * 64, REST_Z * 64) for n in nodes))
    for _ in range(3000):
        n, c = rng.choice(nodes), rng.random()
        if c < 0.2:
            rig.send(status(n, mode=rng.choice([0, 1, 2]), oversample=rng.choice([1, 2, 63, 64]),
                            flags=rng.choice([0, 3, 11, 0x3F]),
                            period_us=rng.choice([99, 100, 101, 1000, 9_999_999, 10_000_000, 10_000_001])))  # fmt: skip
        elif c < 0.6:
            s = rng.choice([65535, 65534, 0, 32767, 32768, rng.randint(0, 65535)])
            rig.send(b"".join(raw(n, s + j, *(rng.choice([0, 1023, 64 * 1023, 512 * 64]) for _ in range(3)))
                              for j in range(rng.randint(1, 40))))  # fmt: skip
        else:
            s = rng.randint(0, 65535)
            values = [rng.choice([2**31 - 1, -(2**31), 0, 1, -1]) for _ in range(3)]
            rig.send(
                b"".join(integrator(4, n, s, a, values[a], rng.choice([0, 1, 2, 3])) for a in range(3))
                + b"".join(integrator(5, n, s, a, -values[a], rng.choice([0, 1, 2, 3])) for a in range(3))
            )
    marker = 77
    rig.send(status(marker, mode=1, oversample=16, period_us=1000) + b"".join(raw(marker, k, 512 * 16, 512 * 16, REST_Z * 16)
                                                                             for k in range(2000)))  # fmt: skip
    rig.wait_for(lambda: any(e["seq"] >= 1900 for e in rig.estimates(marker)), "node 77 estimates after the storm")
    published = [json.loads(p) for t, p in rig.messages if t.endswith(("/position", "/smoothed"))]
    assert published and all(_finite_and_valid(e) for e in published)
    # beyond 1e6 m only dead reckoning of extreme sums goes, and then its std says so (a board's
    # position beyond it is refused: node.py BOARD_POSITION_MAX_M)
    sure_and_far = [(e["node"], e["seq"], e["position"], e["std"]) for e in published
                    if any(abs(x) > 1e6 and sd < 1e3 for x, sd in zip(e["position"], e["std"], strict=True))]  # fmt: skip
    assert not sure_and_far, sure_and_far[:4]
    stats = rig.wait_for(rig.stats, "stats")
    assert stats["mqtt"]["connects"] == 1 and not stats["mqtt"].get("handler_errors")
    assert rig.bridge.proc.poll() is None
    states = [json.loads(p) for t, p in rig.messages if t.endswith("/state") and t != "accelbridge/bridge/state" and p]
    assert len({s["node"] for s in states}) == 127 and not any(s["counters"]["internal_errors"] for s in states)
    # kB: 37.6 to 48 MB measured alone (the smoothers' 16 MB, 127 nodes' state, the input
    # queue) with the MQTT queue near empty; 60 MB is 1.25x the largest. The MQTT queue may hold
    # up to mqtt.buffer_size (10,000) estimates of about 4 kB when the broker lags behind every
    # estimate published (86.5 MB seen in a full CI run): that bound is added. A leak of 1 MB per
    # node (127 MB) still fails it
    assert rig.rss_kb() - before < 60_000 + 10_000 * 4, (before, rig.rss_kb())
    assert "Traceback" not in rig.err.read_text()
