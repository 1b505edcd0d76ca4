"""`accelbridge run --config bridge.toml`: the service until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import pathlib
import signal
import sys
import time

import aiomqtt

from . import config as config_mod
from .config import Config
from .errors import UsageError
from .service import Service


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run the bridge service (sources -> pipeline -> MQTT)")
    p.add_argument("--config", type=pathlib.Path, required=True, help="bridge TOML config")
    p.add_argument("--check", action="store_true", help="validate the config and exit")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until signalled)")
    p.set_defaults(func=run)


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
               "msg": record.getMessage()}  # fmt: skip
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def setup_logging(cfg: Config) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if cfg.log_format == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(cfg.log_level.upper())
    quiet()


def quiet() -> None:
    # python-can's socketcand client warns on every partial TCP read ("Got incomplete message")
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def _exception_handler(loop: asyncio.AbstractEventLoop, context: dict[str, object]) -> None:
    # aiomqtt leaves a failed future behind when a connection drops while we shut down; it was
    # handled (the sink reconnects or stops), so it is not worth an ERROR with a traceback
    exc = context.get("exception")
    if isinstance(exc, aiomqtt.MqttError):
        logging.getLogger("accelbridge.mqtt").debug("after disconnect: %s", exc)
        return
    loop.default_exception_handler(context)


async def serve(service: Service, duration: float | None = None) -> None:
    """Run until SIGINT/SIGTERM (or `duration`), then shut down cleanly."""
    loop = asyncio.get_running_loop()
    loop.set_exception_handler(_exception_handler)
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if duration is not None:
        loop.call_later(duration, stop.set)
    try:
        await service.run(stop)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config)
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be > 0")
    if args.check:
        print(f"{args.config}: ok ({len(cfg.sources)} sources, mqtt {cfg.mqtt.url if cfg.mqtt.enabled else 'off'})")
        return 0
    if not cfg.sources:
        raise UsageError(f"{args.config}: no [[sources]]: nothing to bridge")
    setup_logging(cfg)
    service = Service(cfg)
    started = time.monotonic()
    asyncio.run(serve(service, args.duration))
    stats = service.stats()
    stats["seconds"] = round(time.monotonic() - started, 3)
    print(json.dumps(stats), file=sys.stderr)
    return 0
