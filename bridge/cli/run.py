"""`accelbridge run --config bridge.toml`: the service until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import json
import logging
import pathlib
import signal
import sys
import time

import aiomqtt

from .. import config as config_mod
from ..config import Config, can_interface_problem
from ..core.logs import setup_logging
from ..core.service import Service
from ..errors import ConfigError, UsageError
from ..fs import TRANSIENT_ERRNOS, describe, write_problem

log = logging.getLogger("accelbridge.run")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run the bridge service (sources -> pipeline -> MQTT)")
    p.add_argument("--config", type=pathlib.Path, required=True, help="bridge TOML config")
    p.add_argument("--check", action="store_true", help="validate the config and exit")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until signalled)")
    p.set_defaults(func=run)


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


def _unwritable(directory: pathlib.Path) -> str | None:
    exc = write_problem(directory)
    return None if exc is None or exc.errno in TRANSIENT_ERRNOS else describe(exc)


def _backend_problem(interface: str) -> str | None:
    """Import the interface's class as can.Bus would: a missing vendor library or Python package
    is a setup mistake, not a bus failure to retry forever."""
    from can.interfaces import BACKENDS

    module, name = BACKENDS[interface]
    chatter = logging.getLogger("can")  # some backends log a warning at import when a library is missing
    level = chatter.level
    chatter.setLevel(logging.CRITICAL)
    try:
        getattr(importlib.import_module(module), name)
    except Exception as exc:  # ImportError, OSError, AttributeError (ctypes.windll off Windows), ...
        return f"python-can cannot load the {interface} interface here: {exc}"
    finally:
        chatter.setLevel(level)
    return None


def preflight(cfg: Config, path: pathlib.Path) -> list[str]:
    """Every check `run` makes before it opens a source or connects; `run --check` runs exactly
    these. Raises UsageError for what would stop the service; returns warnings for what would
    only degrade it. The metrics port is not bound here: a running bridge may hold it."""
    if not cfg.sources:
        raise UsageError(f"{path}: no [[sources]]: nothing to bridge")
    for i, source in enumerate(cfg.sources):
        if source.type != "can":
            continue
        interface = source.interface
        if interface is None:
            import can

            try:  # what python-can itself will pick up (CAN_INTERFACE, ~/.canrc, ...)
                interface = can.util.load_config(config={"channel": source.channel}).get("interface")
            except can.CanError:
                interface = None
            if not interface:
                raise ConfigError(f"sources[{i}].interface: missing here and in python-can's own config")
            if (problem := can_interface_problem(str(interface))) is not None:
                raise ConfigError(f"sources[{i}].interface (from python-can's config): {problem}")
        if (problem := _backend_problem(str(interface))) is not None:
            raise ConfigError(f"sources[{i}].interface: {problem}")
    if cfg.record is not None:
        if (why := _unwritable(cfg.record.path.parent)) is not None:
            raise ConfigError(f"record.path: cannot write in {cfg.record.path.parent}: {why}")
        if cfg.record.path.exists() and not cfg.record.path.is_file():
            raise ConfigError(f"record.path: {cfg.record.path} exists and is not a file")
    warnings = []
    if (why := _unwritable(cfg.state_dir)) is not None:
        warnings.append(f"bridge.state_dir: cannot write in {cfg.state_dir}: {why}; "
                        "calibrations will not survive a restart")  # fmt: skip
    return warnings


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config)
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be > 0")
    warnings = preflight(cfg, args.config)
    if args.check:
        for warning in warnings:
            print(f"accelbridge run: warning: {warning}", file=sys.stderr)
        print(f"{args.config}: ok ({len(cfg.sources)} sources, mqtt {cfg.mqtt.url if cfg.mqtt.enabled else 'off'})")
        return 0
    setup_logging(cfg)  # the service logs preflight's warnings itself (CalibrationStore.check_writable)
    try:
        service = Service(cfg)
    except OSError as exc:  # only the recorder opens a file here; preflight tried its directory just now
        if cfg.record is None:
            raise
        raise UsageError(f"record.path: cannot open {cfg.record.path}: {exc.strerror or exc}") from exc
    started = time.monotonic()
    asyncio.run(serve(service, args.duration))
    stats = service.stats()
    stats["seconds"] = round(time.monotonic() - started, 3)
    print(json.dumps(stats), file=sys.stderr)
    return 0
