"""Commands over a real broker: what is never a command (retained, even forwarded live; empty;
larger than mqtt.max_packet_size), one rate limit per board for unicast and broadcast, and
a bounded log under a flood."""

from __future__ import annotations

import json
import pathlib
import signal
from collections.abc import Iterator

import aiomqtt
import pytest

from bridge.core.commands import LOG_BURST
from tests.support import PrivateBroker, Proc, bridge_config, stats_until, uart_source

NODE = 41
FLOOD = 2000


@pytest.fixture
def broker(tmp_path: pathlib.Path) -> Iterator[PrivateBroker]:
    """A private Mosquitto that queues the whole flood for the bridge: its default
    max_queued_messages (1000) dropped the flood's tail whenever load slowed the bridge's
    reading ("Outgoing messages are being dropped"), and the counts below never came."""
    b = PrivateBroker(tmp_path)
    b.conf.write_text(b.conf.read_text() + f"max_queued_messages {4 * FLOOD}\n")
    b.start()
    try:
        yield b
    finally:
        b.stop()


async def test_commands_refused_limited_and_logged_in_bounds(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(NODE), "--realtime", "--duration", "40",
               stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    commands = ('[commands]\nenabled = true\nallow = ["request_status", "stop", "start", "set_period"]\n'
                "rate_per_s = 0.01\nburst = 2\n")  # fmt: skip
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]),
                        mqtt="state_interval_s = 0.5\nincoming_queue = 8192", tables=commands)  # fmt: skip
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    topic = f"accelbridge/{NODE}/cmd"
    try:
        await stats_until(broker.port, lambda s: s["nodes"].get(str(NODE), {}).get("state") == "running")
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.publish(f"{topic}/stop", b"0", qos=1, retain=True)  # forwarded live (3.1.1: retain=0)
            await client.publish(f"{topic}/stop", b"", qos=1, retain=True)  # clearing it (mosquitto_pub -r -n)
            await client.publish(f"{topic}/stop", b"", qos=1)  # empty: never a command
            await client.publish(f"{topic}/set_period", b"1" * 1_000_000, qos=1)  # over max_packet_size
            for _ in range(5):
                await client.publish(f"{topic}/request_status", b"0", qos=1)
                await client.publish("accelbridge/0/cmd/request_status", b"0", qos=1)  # broadcast
            for _ in range(FLOOD):
                await client.publish(f"{topic}/launch", b"0", qos=1)
        # at least: an exact count never seen (one lost or repeated under load) would hide what the asserts below say
        running = await stats_until(
            broker.port, lambda s: s["service"].get("commands_refused_not_allowed", 0) >= FLOOD, timeout=45
        )
    finally:
        assert bridge.stop(signal.SIGINT) == 0
        sim.stop()
    assert running["nodes"][str(NODE)]["state"] == "running"  # the retained stop never reached the board
    err = (tmp_path / "bridge.err").read_text()
    stats = json.loads(err.strip().splitlines()[-1])
    service, mqtt = stats["service"], stats["mqtt"]
    assert service["commands_refused_not_allowed"] == FLOOD, service
    assert service["commands_refused_retained"] == 2
    assert service["commands_refused_empty"] == 1
    # one bucket per board: 2 tokens for 5 unicasts and 5 broadcasts together (not 2 each)
    assert service["commands_sent"] == 2
    assert service["commands_refused_rate_limited"] == 8
    assert mqtt["commands_received"] == 2 + 1 + 10 + FLOOD  # the 1 MB message never reached the bridge
    refusal_lines = [x for x in err.splitlines() if "refused:" in x]
    assert LOG_BURST <= len(refusal_lines) <= LOG_BURST + 5, len(refusal_lines)
    assert any("not logged" in x for x in refusal_lines) or len(refusal_lines) == LOG_BURST
    assert sum("forwarded to" in x for x in err.splitlines()) == 2
    assert "Traceback" not in err
