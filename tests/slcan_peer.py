"""A hostile slcan adapter on a pty, in a process of its own: what tests/bridge/sources/
test_slcan_source.py and benchmarks/slcan_rate.py read from. `peer(payload)` starts it and gives
the device path; once the host has opened the channel it writes `payload` (blocking: as fast as the
host reads), then prints each line the host writes as a JSON `wrote` event; on SIGUSR1 it ends,
closing both sides of the pty (a USB adapter pulled)."""

from __future__ import annotations

import contextlib
import sys
import tempfile
from collections.abc import Iterator

from tests.support import Proc

#: an slcan adapter on a pty: prints {"device": path}; once the host has opened the channel writes the
#: bytes of the file given, then prints each line the host writes; on SIGUSR1 it ends, closing the pty
PEER = r"""
import json, os, pty, signal, sys, tty
signal.signal(signal.SIGUSR1, lambda *_: os._exit(0))  # the device goes away: both sides of the pty closed
master, slave = pty.openpty()
tty.setraw(slave)
print(json.dumps({"event": "ready", "device": os.ttyname(slave)}), flush=True)  # the slave kept open: no
# hang-up on the master while the host has it closed (between its openings)
payload = open(sys.argv[1], "rb").read()
seen = b""
while seen.count(b"O\r") < 2:  # opened: after a bit rate python-can's opening (and ours) sends O twice
    seen += os.read(master, 4096)
view = memoryview(payload)
while view:
    view = view[os.write(master, view):]
while True:
    try:
        chunk = os.read(master, 4096)
    except OSError:  # the host closed its side: wait for it to open again
        chunk = b""
    seen += chunk
    while b"\r" in seen:
        line, seen = seen.split(b"\r", 1)
        print(json.dumps({"event": "wrote", "line": line.decode("ascii", "replace")}), flush=True)
"""


@contextlib.contextmanager
def peer(payload: bytes) -> Iterator[tuple[Proc, str]]:
    with tempfile.NamedTemporaryFile(prefix="slcan-peer-") as f:
        f.write(payload)
        f.flush()
        proc = Proc(sys.executable, "-c", PEER, f.name, command=True)
        try:
            yield proc, proc.event("ready")["device"]
        finally:
            proc.stop()
