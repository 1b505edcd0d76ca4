"""`accelbridge status`: what the bridge says on MQTT, as a table (retained states and stats).

It reaches the broker with the same client arguments as the bridge (bridge/sinks/mqtt_client.py's
client_settings: TLS, credentials, protocol), under its own client id.

Everything it shows was written by whoever may publish under the base topic, so it is read as
hostile: a node state that is not a JSON object, or sits on a topic that is not a node id, is
refused in one line; every remote string is stripped of control characters (ANSI escapes
included), shortened, and handed to rich as plain Text, never as markup.

Availability (the one rule; bridge/sinks/mqtt.py's module docstring states it for subscribers):
a node is available only while its own state says `"online": true` and the bridge state it
names (`availability_topic`, `<base>/bridge/state` when a state names none) says `online`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import pathlib
import sys
import time
import unicodedata
from typing import Any, Final

from protocol import node_from_text

from .. import config as config_mod
from ..errors import UsageError
from ..sinks.mqtt_client import MqttClient, MqttError, ProtocolRefused, client_settings

MAX_TEXT: Final = 48  # characters of one remote string shown in a cell or a line
MAX_UNREADABLE: Final = 20  # refused states named one by one (then only counted)
MAX_TOPIC: Final = 256  # an availability_topic longer than this is not one
ONLINE: Final = "online"
_JSON_KIND: Final = {list: "array", str: "string", int: "number", float: "number", bool: "boolean", type(None): "null"}


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("status", help="show every node's state and counters from the broker")
    p.add_argument("--config", type=pathlib.Path, help="bridge config (for the broker and base topic)")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to listen (retained states come at once)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=run)


async def collect(cfg: config_mod.MqttConfig, wait: float) -> dict[str, Any]:
    base = cfg.base_topic
    out: dict[str, Any] = {"bridge": None, "stats": None, "nodes": {}, "instances": [], "availability": {}}
    settings = client_settings(cfg, client_id=f"{cfg.client_id}-status")
    try:
        async with MqttClient(settings) as client:
            await _listen(client, cfg, [(f"{base}/+/state", 1), (f"{base}/bridge/stats", 0)], wait, out)
            # bridge states a node names outside <base>/+/state: their retained values come at once
            extra = sorted({t for t in map(_availability_topic, out["nodes"].values()) if t} - {f"{base}/bridge/state"})
            if extra:  # (named by remote states: one the broker refuses is noted, not fatal)
                await _listen(client, cfg, [(t, 1) for t in extra], min(wait, 1.0), out, refusable=True)
    except ProtocolRefused as exc:
        raise UsageError(f"mqtt.protocol: {exc}") from None
    except MqttError as exc:
        raise UsageError(f"cannot reach the broker at {cfg.url}: {exc}") from None
    out["available"] = {node: available(st, out, base) for node, st in out["nodes"].items()}
    return out


async def _listen(client: MqttClient, cfg: config_mod.MqttConfig, filters: list[tuple[str, int]], wait: float,
                  out: dict[str, Any], refusable: bool = False) -> None:  # fmt: skip
    granted = await client.subscribe(filters)
    refused = [g for g in granted if g.refused]
    if refused and refusable:
        out["availability_refused"] = {g.topic: g.reason for g in refused}
    elif refused:
        raise UsageError(f"the broker at {cfg.url} refused the subscription to {clean(refused[0].topic)}: "
                         f"{clean(refused[0].reason)}")  # fmt: skip
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(wait):
            async for m in client.messages():
                _take(out, cfg.base_topic, m.topic, m.payload, m.retain)


def _take(out: dict[str, Any], base: str, topic: str, payload: bytes, retained: bool = False) -> None:
    leaf = topic[len(base) + 1 :] if topic.startswith(base + "/") else ""
    if leaf == "bridge/state":
        out["bridge"] = payload.decode(errors="replace")
        out["availability"][topic] = out["bridge"]
    elif leaf == "bridge/stats":
        try:
            stats = _loads(payload)
        except (ValueError, RecursionError):  # (RecursionError: nested deeper than the parser goes)
            return _unreadable(out, topic, "not JSON")
        out["stats"] = stats
        instance = _dict(_dict(stats).get("mqtt")).get("instance")
        # a running bridge's stats are live; a retained one is as old as whoever retained it
        known = out["instances"]
        if not retained and isinstance(instance, str) and instance not in known and len(known) < MAX_UNREADABLE:
            known.append(instance)
    elif leaf.endswith("/state") and leaf.count("/") == 1:
        if node_from_text(leaf.split("/")[0]) is None:
            return _unreadable(out, topic, "the topic is not a node id")
        try:
            state = _loads(payload)
        except (ValueError, RecursionError):
            return _unreadable(out, topic, "not JSON")
        if not isinstance(state, dict):
            return _unreadable(out, topic, f"a JSON {_JSON_KIND.get(type(state), 'value')}, not an object")
        out["nodes"][leaf.split("/")[0]] = state
    else:  # a bridge state a node named elsewhere
        out["availability"][topic] = payload.decode(errors="replace")


def _loads(payload: bytes) -> Any:
    """JSON as the bridge writes it (orjson: no NaN, no infinity), so that `--json` prints JSON
    that strict parsers read: NaN, Infinity or 1e400 is a ValueError like any other non-JSON."""
    return json.loads(payload, parse_constant=_not_json, parse_float=_finite)


def _not_json(text: str) -> Any:
    raise ValueError(f"{text} is not JSON")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is out of range")
    return value


def _unreadable(out: dict[str, Any], topic: str, why: str) -> None:
    """A refused state: counted, and named (up to MAX_UNREADABLE) for one line each."""
    out["unreadable"] = out.get("unreadable", 0) + 1
    named = out.setdefault("unreadable_topics", {})
    if len(named) < MAX_UNREADABLE:
        named[topic] = why


def _availability_topic(state: dict[str, Any]) -> str | None:
    topic = state.get("availability_topic")
    if isinstance(topic, str) and 0 < len(topic) <= MAX_TOPIC and not set(topic) & {"+", "#", "\0"}:
        return topic
    return None


def available(state: dict[str, Any], out: dict[str, Any], base: str) -> bool:
    """The availability rule (module docstring): the node's own word and its bridge's, both online."""
    topic = _availability_topic(state) if "availability_topic" in state else f"{base}/bridge/state"
    return state.get("online") is True and topic is not None and out["availability"].get(topic) == ONLINE


def clean(value: object, limit: int = MAX_TEXT) -> str:
    """Remote text made safe for a terminal: control and format characters (ESC, CR, bidi
    overrides) shown as `?`, then shortened. Markup is handled by never parsing it (Text)."""
    text = value if isinstance(value, str) else json.dumps(value) if isinstance(value, int | float | bool) else "-"
    text = "".join("?" if unicodedata.category(ch)[0] == "C" else ch for ch in text)
    return text if len(text) <= limit else text[: limit - 1] + "~"


def _age(now: float, at: object) -> str:
    return f"{max(0.0, now - at):.0f}" if isinstance(at, int | float) and not isinstance(at, bool) else "-"


def _dict(value: object) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def broker_problems(stats: object) -> list[str]:
    """What the bridge's own stats say the broker refused, in lines for the table's footer."""
    mqtt = stats.get("mqtt") if isinstance(stats, dict) else None
    if not isinstance(mqtt, dict):
        return []
    out = []
    protocol = clean(mqtt.get("protocol", "?"))
    if mqtt.get("refused"):
        topics = ", ".join(clean(t) for t in sorted(_dict(mqtt.get("refused_by_topic")))[:5])
        out.append(f"the broker refused {clean(mqtt['refused'])} publishes (MQTT {protocol} PUBACK): {topics}")
    for topic, reason in list(_dict(mqtt.get("refused_subscriptions")).items())[:5]:
        out.append(f"the broker refused the bridge's subscription to {clean(topic)}: {clean(reason)}")
    canary = mqtt.get("canary")
    if isinstance(canary, dict) and canary.get("missing"):
        out.append(
            f"canary: {clean(canary['missing'])} of the estimates published to {clean(canary.get('topic'))} never "
            f"came back (the broker may be refusing them; MQTT {protocol} cannot say so)"
        )
    if mqtt.get("incoming_dropped"):
        out.append(f"the bridge dropped {clean(mqtt['incoming_dropped'])} incoming messages (mqtt.incoming_queue full)")
    return out


def notes(result: dict[str, Any], base: str) -> list[str]:
    """Lines under the table: refused states, and what the states say about the bridges."""
    out = [f"{clean(t, 120)}: refused ({why}), not shown" for t, why in _dict(result.get("unreadable_topics")).items()]
    hidden = result.get("unreadable", 0) - len(_dict(result.get("unreadable_topics")))
    if hidden > 0:
        out.append(f"{hidden} more unreadable states refused")
    instances = result.get("instances") or []
    if len(instances) > 1:
        out.append(f"{len(instances)} bridges publish under {clean(base)} (instances {', '.join(map(clean, instances))}): "
                   f"each overwrites the other's retained states; give each its own mqtt.base_topic")  # fmt: skip
    elif instances and result.get("bridge") != ONLINE:
        out.append(f"a running bridge (instance {clean(instances[0])}) publishes stats under {clean(base)} while "
                   f"{clean(base)}/bridge/state says {clean(result.get('bridge') or 'nothing')}: another bridge on "
                   f"this base topic wrote that state")  # fmt: skip
    for topic, reason in _dict(result.get("availability_refused")).items():
        out.append(f"the broker refused the subscription to {clean(topic, 120)} ({clean(reason)}), a bridge "
                   f"state a node names: its nodes are not available")  # fmt: skip
    stale = [n for n, st in result["nodes"].items() if st.get("online") is True and not result["available"].get(n)]
    if stale:
        out.append(f"not available although their own state says online (their bridge's state is not online): "
                   f"{', '.join(sorted(stale, key=lambda n: node_from_text(n) or 0))}")  # fmt: skip
    return out


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    if not args.wait > 0:
        raise UsageError("--wait must be > 0")
    result = asyncio.run(collect(cfg.mqtt, args.wait))
    if args.json:
        print(json.dumps(result))  # (ASCII: json escapes every control character)
        return 0
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    base = cfg.mqtt.base_topic
    title = f"bridge: {clean(result['bridge']) if result['bridge'] is not None else 'unknown'}  ({cfg.mqtt.url}/{base})"
    table = Table(title=Text(title))
    now = time.time()
    for col in ("node", "available", "state", "mode", "period us", "n", "samples", "gaps", "reboots", "bad",
                "calibration", "age s"):  # fmt: skip
        table.add_column(col, justify="right")
    for node, st in sorted(result["nodes"].items(), key=lambda kv: node_from_text(kv[0]) or 0):
        c, cal = _dict(st.get("counters")), _dict(st.get("calibration"))
        cells = (node, "yes" if result["available"].get(node) else "no", clean(st.get("state", "?")),
                 clean(st.get("mode", "-")), clean(st.get("period_us", "-")), clean(st.get("oversample", "-")),
                 clean(c.get("samples", 0)), clean(c.get("gaps", 0)), clean(c.get("reboots", 0)),
                 clean(c.get("bad_value", 0)), clean(cal.get("source", "-")), _age(now, st.get("at")))  # fmt: skip
        table.add_row(*(Text(cell) for cell in cells))  # Text: remote "[...]" is never markup
    Console(file=sys.stdout).print(table)
    for line in broker_problems(result.get("stats")) + notes(result, base):
        print(line)
    if not result["nodes"]:
        print("no node states on the broker (is a bridge running with this base topic?)")
    return 0
