"""`accelbridge watch`: a live table of every node's latest estimate, from any broker.

Built on the client library (bridge/client.py): validated, deduplicated estimates of every node
under the base topic, and the nodes' availability from their retained states (the rule in
bridge/sinks/mqtt.py's module docstring). On a terminal a rich table refreshes REFRESH_HZ times a
second; with --json (or when stdout is not a terminal) one JSON line per node the first time it
is seen and then every --every seconds, each with `since_start_s`, how long after the command
started the line's node was first seen.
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
from typing import Any, Final

from ..client import Client, ClientError
from ..errors import UsageError
from ..pipeline.estimate import Estimate
from .cmd import mqtt_config
from .status import clean

REFRESH_HZ: Final = 4.0
#: the first connection must come within this (then reconnects are quiet): a wrong URL or a broker
#: that is down is one line and exit 2, as in `status` and `cmd`, not a silent wait
FIRST_CONNECT_S: Final = 5.0


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("watch", help="a live table of every node's latest estimate from the broker")
    p.add_argument("--config", type=pathlib.Path, help="bridge config (for the broker and base topic)")
    p.add_argument("--url", help="broker URL (overrides the config's): mqtt://host:port")
    p.add_argument("--base-topic", help="base topic (overrides the config's)")
    p.add_argument("--kind", choices=("filtered", "smoothed"), default="filtered")
    p.add_argument("--json", action="store_true", help="JSON lines instead of the table")
    p.add_argument("--every", type=float, default=1.0, help="--json: seconds between a node's lines (default 1)")
    p.add_argument("--duration", type=float, default=None, help="seconds, then exit (default: until Ctrl-C)")
    p.set_defaults(func=run)


class View:
    """The latest estimate and availability of each node, and when each was first seen."""

    def __init__(self, base: str) -> None:
        self.base = base
        self.started = time.monotonic()
        self.latest: dict[int, Estimate] = {}
        self.first_seen: dict[int, float] = {}
        self.counts: dict[int, int] = {}
        self.states: dict[str, dict[str, Any]] = {}
        self.bridge: dict[str, str] = {}  # availability topic -> its last payload

    def take(self, est: Estimate) -> bool:
        """True the first time the node is seen."""
        first = est.node not in self.latest
        if first:
            self.first_seen[est.node] = time.monotonic() - self.started
        self.latest[est.node] = est
        self.counts[est.node] = self.counts.get(est.node, 0) + 1
        return first

    def available(self, node: int) -> bool | None:
        state = self.states.get(str(node))
        if state is None:
            return None
        topic = state.get("availability_topic")
        topic = topic if isinstance(topic, str) else f"{self.base}/bridge/state"
        return state.get("online") is True and self.bridge.get(topic) == "online"

    def row(self, node: int) -> dict[str, Any]:
        e = self.latest[node]
        return {"node": node, "since_start_s": round(self.first_seen[node], 3), "t": e.t, "seq": e.seq,
                "timeline": e.timeline, "kind": e.kind, "position": list(e.position),
                "speed": math.hypot(*e.velocity), "std": list(e.std), "stationary": e.stationary,
                "available": self.available(node), "received": self.counts[node]}  # fmt: skip


def run(args: argparse.Namespace) -> int:
    cfg = mqtt_config(args)
    if not args.every > 0:
        raise UsageError("--every must be > 0")
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be > 0")
    as_json = args.json or not sys.stdout.isatty()
    with contextlib.suppress(TimeoutError):
        asyncio.run(_watch(cfg.mqtt, args.kind, as_json, args.every, args.duration))
    return 0


async def _watch(mqtt: Any, kind: str, as_json: bool, every: float, duration: float | None) -> None:
    view = View(mqtt.base_topic)
    wait = FIRST_CONNECT_S if duration is None else min(FIRST_CONNECT_S, duration)
    try:
        async with Client(mqtt=mqtt) as client:
            started = time.monotonic()
            try:
                await client.wait_connected(wait)
            except TimeoutError:
                raise UsageError(f"cannot reach the broker at {mqtt.url} within {wait:g} s") from None
            left = None if duration is None else max(0.0, duration - (time.monotonic() - started))
            async with asyncio.timeout(left), asyncio.TaskGroup() as tg:
                tg.create_task(_states(client, view), name="watch:states")
                if as_json:
                    tg.create_task(_lines(client, view, kind, every), name="watch:lines")
                else:
                    tg.create_task(_feed(client, view, kind), name="watch:feed")
                    tg.create_task(_table(view, client), name="watch:table")
    except ClientError as exc:
        raise UsageError(str(exc)) from None


async def _states(client: Client, view: View) -> None:
    base = view.base
    async for m in client.messages(f"{base}/+/state"):
        leaf = m.topic[len(base) + 1 :]
        if leaf == "bridge/state":
            view.bridge[m.topic] = m.payload.decode(errors="replace")
            continue
        try:
            state = json.loads(m.payload)
        except (ValueError, RecursionError):
            continue
        if isinstance(state, dict):
            view.states[leaf.split("/")[0]] = state
            topic = state.get("availability_topic")
            if isinstance(topic, str) and topic not in view.bridge and topic != f"{base}/bridge/state":
                view.bridge[topic] = "?"
                asyncio.get_running_loop().create_task(_bridge_state(client, view, topic))


async def _bridge_state(client: Client, view: View, topic: str) -> None:
    with contextlib.suppress(ClientError):
        async for m in client.messages(topic):
            view.bridge[topic] = m.payload.decode(errors="replace")


async def _feed(client: Client, view: View, kind: str) -> None:
    async for est in client.estimates(kind=kind):
        view.take(est)


async def _lines(client: Client, view: View, kind: str, every: float) -> None:
    last: dict[int, float] = {}
    async for est in client.estimates(kind=kind):
        first = view.take(est)
        now = time.monotonic()
        if first or now - last.get(est.node, 0.0) >= every:
            last[est.node] = now
            print(json.dumps(view.row(est.node)), flush=True)


async def _table(view: View, client: Client) -> None:
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table
    from rich.text import Text

    def render() -> Table:
        title = f"{client.config.url}/{view.base}" + ("" if client.connected else "  (reconnecting)")
        table = Table(title=Text(title))
        for col in ("node", "available", "x m", "y m", "z m", "speed m/s", "std m", "rest", "seq", "age s", "n"):
            table.add_column(col, justify="right")
        now = time.time()
        for node in sorted(view.latest):
            r = view.row(node)
            avail = {True: "yes", False: "no", None: "?"}[r["available"]]
            cells = (str(node), avail, *(f"{v:+.3f}" for v in r["position"]), f"{r['speed']:.3f}",
                     f"{max(r['std']):.3f}", "yes" if r["stationary"] else "no", str(r["seq"]),
                     f"{max(0.0, now - r['t']):.1f}", str(r["received"]))  # fmt: skip
            table.add_row(*(Text(clean(c)) for c in cells))
        if not view.latest:
            table.caption = "no estimates yet (is a bridge publishing under this base topic?)"
        return table

    with Live(render(), console=Console(file=sys.stdout), refresh_per_second=REFRESH_HZ) as live:
        while True:
            await asyncio.sleep(1.0 / REFRESH_HZ)
            live.update(render())
