"""`accelbridge run --config bridge.toml`: the service until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import importlib
import inspect
import json
import logging
import os
import pathlib
import re
import sys
import time
from collections.abc import Callable
from typing import Final

import aiomqtt

from .. import config as config_mod
from ..config import RANGES, Config, SourceConfig, can_interface_problem
from ..core.logs import setup_logging
from ..core.service import Service
from ..errors import ConfigError, UsageError
from ..fs import TRANSIENT_ERRNOS, describe, write_problem
from ..state import settle
from .signals import stop_on_signals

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
    restore = stop_on_signals(loop, stop)
    if duration is not None:
        loop.call_later(duration, stop.set)
    try:
        await service.run(stop)
    finally:
        restore()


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


#: option types of interfaces whose constructor says nothing (no annotation, no default)
OPTION_TYPES: Final[dict[str, dict[str, type]]] = {"socketcand": {"host": str, "port": int}}
_SIMPLE: Final[dict[str, type]] = {"int": int, "float": float, "str": str, "bool": bool}


def _option_type(interface: str, param: inspect.Parameter) -> type | None:
    """The simple type an interface's constructor wants for one keyword, if it says."""
    if (known := OPTION_TYPES.get(interface, {}).get(param.name)) is not None:
        return known
    ann = param.annotation
    if isinstance(ann, str):
        ann = _SIMPLE.get(ann, ann)
    if ann in _SIMPLE.values():
        return ann  # type: ignore[no-any-return]
    default = param.default
    if param.annotation is inspect.Parameter.empty and type(default) in _SIMPLE.values():
        return type(default)
    return None


def _options_problem(interface: str, options: tuple[tuple[str, object], ...]) -> str | None:
    """Whether can.Bus(**options) would take these keywords: a wrong one is a config mistake that
    every reopen would repeat, so `--check` refuses it (the interface's signature, and
    OPTION_TYPES where it has none)."""
    from can.interfaces import BACKENDS

    module, name = BACKENDS[interface]
    try:
        params = inspect.signature(getattr(importlib.import_module(module), name)).parameters
    except (TypeError, ValueError):  # no signature to read: python-can will say at open
        return None
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for key, value in options:
        param = params.get(key)
        if param is None:
            if takes_any:
                continue
            known = ", ".join(k for k, p in params.items() if k != "channel" and p.kind is not p.VAR_POSITIONAL)
            return f"{key}: the {interface} interface takes no such option (it takes: {known})"
        want = _option_type(interface, param)
        if want is None:
            continue
        ok = isinstance(value, want) and (want is bool or not isinstance(value, bool))
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            return f"{key}: the {interface} interface wants {want.__name__} (got {type(value).__name__})"
        port_problem = RANGES["sources[].port port"].problem
        if key == "port" and isinstance(value, int) and (problem := port_problem(value)) is not None:
            return f"{key}: {problem}"
    return None


#: what slcanBus (and bridge/sources/slcan_loop.py) reads of its keywords besides channel and
#: bitrate; it takes any other and ignores it, so a misspelt one would change nothing, silently
SLCAN_OPTIONS: Final = frozenset({"tty_baudrate", "btr", "timing", "sleep_after_open", "rtscts", "listen_only",
                                  "timeout", "can_filters", "receive_own_messages", "reader"})  # fmt: skip


def _slcan_device(source: SourceConfig) -> str:
    """The serial device an slcan source opens (python-can's config may name it), without `@baud`."""
    import can

    try:
        channel = can.util.load_config(config={"interface": "slcan", "channel": source.channel}).get("channel")
    except can.CanError:
        channel = source.channel
    return str(channel or "").partition("@")[0]


def _slcan_problem(source: SourceConfig) -> str | None:
    """What python-can's slcanBus (or slcan_loop.py) would refuse at every open, named by key."""
    from can.interfaces.slcan import slcanBus

    options = dict(source.options)
    if unknown := sorted(set(options) - SLCAN_OPTIONS):
        return (f"options.{unknown[0]}: the slcan interface takes no such option "
                f"(it takes: {', '.join(sorted(SLCAN_OPTIONS))})")  # fmt: skip
    if not _slcan_device(source):
        return "channel: missing: slcan needs a serial device (e.g. /dev/ttyACM0)"
    if "@" in (source.channel or "") and not re.fullmatch(r"[^@]+@[0-9]+", source.channel or ""):
        return "channel: the baud rate after @ must be a whole number (e.g. /dev/ttyACM0@115200)"
    codes = slcanBus._BITRATES  # noqa: SLF001  (python-can's table of slcan's S codes)
    if source.bitrate is not None and source.bitrate not in codes:
        return f"bitrate: slcan has no code for {source.bitrate} (one of {', '.join(map(str, codes))}; or options.btr)"
    if source.bitrate is not None and "btr" in options:
        return "options.btr: give bitrate or btr, not both"
    return None


def loop_factory(event_loop: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """`bridge.event_loop`: uvloop's loop when it is named or (auto) installed; None for asyncio's.
    A UsageError when it is named and not installed."""
    if event_loop == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if event_loop == "uvloop":
            raise UsageError("bridge.event_loop: uvloop is not installed (pip install 'accelbridge[uvloop]')") from None
        return None
    factory: Callable[[], asyncio.AbstractEventLoop] = uvloop.new_event_loop
    return factory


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
        if (problem := _options_problem(str(interface), source.options)) is not None:
            raise ConfigError(f"sources[{i}].options.{problem}")
        if interface == "slcan" and (problem := _slcan_problem(source)) is not None:
            raise ConfigError(f"sources[{i}].{problem}")
    loop_factory(cfg.event_loop)  # a named loop that is not installed: refused here, not at start
    if cfg.record is not None:
        if (why := _unwritable(cfg.record.path.parent)) is not None:
            raise ConfigError(f"record.path: cannot write in {cfg.record.path.parent}: {why}")
        if cfg.record.path.exists() and not cfg.record.path.is_file():
            raise ConfigError(f"record.path: {cfg.record.path} exists and is not a file")
    warnings = list(cfg.deprecations)
    for i, source in enumerate(cfg.sources):
        # not an error: a USB adapter may be plugged in later, and the source retries until it is
        if source.type == "uart" and source.port and "://" not in source.port and not os.path.exists(source.port):
            warnings.append(f"sources[{i}].port: {source.port} does not exist (yet): the source retries until it does")
        device = _slcan_device(source) if source.type == "can" and source.interface == "slcan" else ""
        if device and "://" not in device and not os.path.exists(device):
            warnings.append(f"sources[{i}].channel: {device} does not exist (yet): the source retries until it does")
    if (why := _unwritable(cfg.state_dir)) is not None:
        warnings.append(f"bridge.state_dir: cannot write in {cfg.state_dir}: {why}; "
                        "calibrations will not survive a restart")  # fmt: skip
    return warnings


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config)
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be > 0")
    notes: list[str] = []
    # nothing is moved before every check passed: a refused config leaves the old state in place
    planned = settle(cfg, notes.append, move=False)
    warnings = preflight(planned, args.config)
    if args.check:
        for note in notes:
            print(f"accelbridge run: {note}", file=sys.stderr)
        for warning in warnings:
            print(f"accelbridge run: warning: {warning}", file=sys.stderr)
        print(f"{args.config}: ok ({len(cfg.sources)} sources, mqtt {cfg.mqtt.url if cfg.mqtt.enabled else 'off'}, "
              f"state in {planned.state_dir})")  # fmt: skip
        return 0
    notes.clear()
    cfg = settle(cfg, notes.append)
    setup_logging(cfg)  # the service logs preflight's warnings itself (CalibrationStore.check_writable)
    for note in notes:
        log.info("%s", note)
    for deprecation in cfg.deprecations:
        log.warning("config: %s", deprecation)
    log.info("state in %s", cfg.state_dir)
    try:
        service = Service(cfg)
    except OSError as exc:  # only the recorder opens a file here; preflight tried its directory just now
        if cfg.record is None:
            raise
        raise UsageError(f"record.path: cannot open {cfg.record.path}: {exc.strerror or exc}") from exc
    started = time.monotonic()
    factory = loop_factory(cfg.event_loop)
    log.info("event loop: %s", "uvloop" if factory is not None else "asyncio")
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(serve(service, args.duration))
    stats = service.stats()
    stats["seconds"] = round(time.monotonic() - started, 3)
    # one write, so that a line another thread logs meanwhile cannot land between the JSON and its
    # newline (print writes them apart): the last line of stderr is the stats, whole
    sys.stderr.write(json.dumps(stats) + "\n")
    sys.stderr.flush()
    return 0
