"""`sim --wait-client` over socketcand starts once a client has finished the handshake.

A TCP connection alone (here one that never says `open`) does not start the run: the client that
does open the bus with python-can's own socketcand interface, in this process while the simulator
runs in another, receives the boot STATUS first and every sample from seq 0.
"""

from __future__ import annotations

import pathlib
import socket
import time

import can

from protocol import RawSample, Status, StatusFlag, decode_can
from tests.support import Proc, free_port


def test_socketcand_client_gets_the_boot_status_first(tmp_path: pathlib.Path) -> None:
    port = free_port()
    sim = Proc("sim", "--transport", "socketcand", "--port", str(port), "--wait-client", "--node", "9",
               "--realtime", "--duration", "5", stderr=tmp_path / "sim.err")  # fmt: skip
    idle = None
    try:
        sim.event("ready")
        idle = socket.create_connection(("127.0.0.1", port), timeout=10)
        assert idle.recv(64) == b"< hi >"  # accepted: a run started on accept would begin now
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        try:
            received: list[object] = []
            deadline = time.monotonic() + 10
            while len(received) < 3 and time.monotonic() < deadline:
                msg = bus.recv(0.5)
                if msg is not None:
                    received.append(decode_can(msg.arbitration_id, msg.data))
        finally:
            bus.shutdown()
    finally:
        if idle is not None:
            idle.close()
        sim.stop()
    assert len(received) == 3, received
    first, *samples = received
    assert isinstance(first, Status) and first.node == 9 and StatusFlag.BOOTED in first.flags, received
    assert [s.seq for s in samples if isinstance(s, RawSample)] == [0, 1], received
