"""`accelbridge cmd NODE NAME [VALUE]`: send one command and print its answer (bridge/core/acks.py).

Each answer is printed as one JSON line (a broadcast, NODE 0, prints one per board). The exit
code is 0 when every answer says ok, 1 when any does not (refused, timeout, no answer at all), 2
for bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import pathlib

from .. import config as config_mod
from ..client import COMMAND_MARGIN_S, Answer, Client, ClientError
from ..errors import ConfigError, UsageError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("cmd", help="send a command to a node and print the bridge's answer")
    p.add_argument("node", help="node id 1..127, or 0 for every board")
    p.add_argument("name", help="command name (start, stop, set_period, ...)")
    p.add_argument("value", nargs="?", help="its argument (set_period 20000, set_mode raw); none: 0")
    p.add_argument("--config", type=pathlib.Path, help="bridge config (for the broker and base topic)")
    p.add_argument("--url", help="broker URL (overrides the config's): mqtt://host:port")
    p.add_argument("--base-topic", help="base topic (overrides the config's)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for the answer (default: the config's commands.ack_timeout_s + 1)")  # fmt: skip
    p.set_defaults(func=run)


def mqtt_config(args: argparse.Namespace) -> config_mod.Config:
    """The config from --config, with --url and --base-topic over it (bad ones: UsageError)."""
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    table: dict[str, object] = {}
    if args.url:
        table["url"] = args.url
    if args.base_topic:
        table["base_topic"] = args.base_topic
    if table:
        merged = {"url": cfg.mqtt.url, "base_topic": cfg.mqtt.base_topic, "protocol": cfg.mqtt.protocol, **table}
        try:
            mqtt = config_mod.parse({"mqtt": merged}).mqtt
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        if args.config and args.url is None:  # credentials and TLS stay with the config's broker
            mqtt = dataclasses.replace(cfg.mqtt, base_topic=mqtt.base_topic)
        cfg = dataclasses.replace(cfg, mqtt=mqtt)
    return cfg


def run(args: argparse.Namespace) -> int:
    try:
        node = int(args.node)
    except ValueError:
        raise UsageError(f"node {args.node[:16]!r} is not a number 0..127") from None
    if not 0 <= node <= 127:
        raise UsageError(f"node {node} is not 0..127 (0: every board)")
    if args.name not in config_mod.COMMAND_NAMES:  # the bridge would refuse it after a round trip
        raise UsageError(f"unknown command {args.name[:32]!r} (one of {', '.join(sorted(config_mod.COMMAND_NAMES))})")
    cfg = mqtt_config(args)
    timeout = args.timeout if args.timeout is not None else cfg.commands.ack_timeout_s + COMMAND_MARGIN_S
    if not timeout > 0:
        raise UsageError("--timeout must be > 0")
    answers = asyncio.run(_send(cfg.mqtt, node, args.name, args.value, timeout))
    for answer in answers:
        print(json.dumps(answer.data))
    return 0 if all(a.ok for a in answers) else 1


async def _send(mqtt: config_mod.MqttConfig, node: int, name: str, value: str | None, timeout: float) -> list[Answer]:
    try:
        async with Client(mqtt=mqtt) as client:
            try:
                await client.wait_connected(timeout)
            except TimeoutError:
                raise UsageError(f"cannot reach the broker at {mqtt.url}") from None
            return await client.command(node, name, value, timeout=timeout)
    except ClientError as exc:
        raise UsageError(str(exc)) from None
