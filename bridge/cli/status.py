"""`accelbridge status`: what the bridge says on MQTT, as a table (retained states and stats).

It reaches the broker with the same client arguments as the bridge (bridge/sinks/mqtt_client.py's
client_settings: TLS, credentials, protocol), under its own client id.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import pathlib
import sys
import time
from typing import Any

from protocol import node_from_text

from .. import config as config_mod
from ..errors import UsageError
from ..sinks.mqtt_client import MqttClient, MqttError, ProtocolRefused, client_settings


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("status", help="show every node's state and counters from the broker")
    p.add_argument("--config", type=pathlib.Path, help="bridge config (for the broker and base topic)")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to listen (retained states come at once)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=run)


async def collect(cfg: config_mod.MqttConfig, wait: float) -> dict[str, Any]:
    base = cfg.base_topic
    out: dict[str, Any] = {"bridge": None, "stats": None, "nodes": {}}
    settings = client_settings(cfg, client_id=f"{cfg.client_id}-status")
    try:
        async with MqttClient(settings) as client:
            granted = await client.subscribe([(f"{base}/+/state", 1), (f"{base}/bridge/stats", 0)])
            refused = [g for g in granted if g.refused]
            if refused:
                raise UsageError(f"the broker at {cfg.url} refused the subscription to {refused[0].topic}: "
                                 f"{refused[0].reason}")  # fmt: skip
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait):
                    async for m in client.messages():
                        _take(out, base, m.topic, m.payload)
    except ProtocolRefused as exc:
        raise UsageError(f"mqtt.protocol: {exc}") from None
    except MqttError as exc:
        raise UsageError(f"cannot reach the broker at {cfg.url}: {exc}") from None
    return out


def _take(out: dict[str, Any], base: str, topic: str, payload: bytes) -> None:
    leaf = topic[len(base) + 1 :]
    try:
        if leaf == "bridge/state":
            out["bridge"] = payload.decode(errors="replace")
        elif leaf == "bridge/stats":
            out["stats"] = json.loads(payload)
        elif leaf.endswith("/state"):
            out["nodes"][leaf.split("/")[0]] = json.loads(payload)
    except ValueError:  # not ours, or corrupt: counted, never a traceback
        out["unreadable"] = out.get("unreadable", 0) + 1


def _age(now: float, at: object) -> str:
    return f"{max(0.0, now - at):.0f}" if isinstance(at, int | float) else "-"


def broker_problems(stats: object) -> list[str]:
    """What the bridge's own stats say the broker refused, in lines for the table's footer."""
    mqtt = stats.get("mqtt") if isinstance(stats, dict) else None
    if not isinstance(mqtt, dict):
        return []
    out = []
    if mqtt.get("refused"):
        topics = ", ".join(sorted(mqtt.get("refused_by_topic", {}))[:5])
        out.append(
            f"the broker refused {mqtt['refused']} publishes (MQTT {mqtt.get('protocol', '?')} PUBACK): {topics}"
        )
    for topic, reason in (mqtt.get("refused_subscriptions") or {}).items():
        out.append(f"the broker refused the bridge's subscription to {topic}: {reason}")
    canary = mqtt.get("canary")
    if isinstance(canary, dict) and canary.get("missing"):
        out.append(
            f"canary: {canary['missing']} of the estimates published to {canary.get('topic')} never came back "
            f"(the broker may be refusing them; MQTT {mqtt.get('protocol', '?')} cannot say so)"
        )
    if mqtt.get("incoming_dropped"):
        out.append(f"the bridge dropped {mqtt['incoming_dropped']} incoming messages (mqtt.incoming_queue full)")
    return out


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    if not args.wait > 0:
        raise UsageError("--wait must be > 0")
    result = asyncio.run(collect(cfg.mqtt, args.wait))
    if args.json:
        print(json.dumps(result))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"bridge: {result['bridge'] or 'unknown'}  ({cfg.mqtt.url}/{cfg.mqtt.base_topic})")
    now = time.time()
    for col in ("node", "online", "state", "mode", "period us", "n", "samples", "gaps", "reboots", "bad", "calibration",
                "age s"):  # fmt: skip
        table.add_column(col, justify="right")
    for node, st in sorted(result["nodes"].items(), key=lambda kv: node_from_text(kv[0]) or 0):
        c = st.get("counters", {})
        cal = st.get("calibration") or {}
        table.add_row(node, "yes" if st.get("online") else "no", st.get("state", "?"), st.get("mode", "-"),
                      str(st.get("period_us", "-")), str(st.get("oversample", "-")), str(c.get("samples", 0)),
                      str(c.get("gaps", 0)), str(c.get("reboots", 0)), str(c.get("bad_value", 0)),
                      cal.get("source", "-"), _age(now, st.get("at")))  # fmt: skip
    Console(file=sys.stdout).print(table)
    for line in broker_problems(result.get("stats")):
        print(line)
    if not result["nodes"]:
        print("no node states on the broker (is a bridge running with this base topic?)")
    return 0
