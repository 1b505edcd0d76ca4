"""`accelbridge sim`: run simulated boards over a transport.

Prints one JSON line `{"event": "ready", ...}` when the transport is up (with the pty path or
TCP port to connect to) and `{"event": "done", ...}` at the end. Ctrl-C or SIGTERM end the
run cleanly. A live run lasts its scenario's duration (`--duration`): stderr says so when it starts
and when it ends, since a bridge connected to it sees only a link that went away.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import pathlib
import signal
import sys
from typing import Any

from protocol import Mode

from . import adc_trace, gps, scenarios
from .board import SimBoard, Timing
from .errors import UsageError
from .runner import RunResult, TruthWriter, load_log, play, play_rendered, precompute, run_boards
from .sensor import PROFILES, SensorConfig, profile
from .transports import (
    FILE_SUFFIXES,
    CanBusLink,
    FileLink,
    Link,
    SlcanPty,
    SocketcandServer,
    UartPty,
    UartTcpServer,
)

TRANSPORTS = ("virtual", "socketcand", "slcan", "socketcan", "uart-pty", "uart-tcp", "file")
SOCKETCAND_PORT = 29536  # socketcand's own default
DEFAULT_PERIOD_US = 10000
DEFAULT_OVERSAMPLE = 8


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sim", help="run simulated boards over CAN, UART or into a file")
    p.add_argument("--list", action="store_true", help="list scenarios and sensor profiles")
    p.add_argument("--play", type=pathlib.Path, metavar="LOG",
                   help="send a recorded CAN log (.log, .asc, .blf) instead of simulating boards")  # fmt: skip
    p.add_argument("--precompute", action="store_true",
                   help="simulate the whole run first, then send it in real time (a cheap load: "
                        "commands are counted, not obeyed)")  # fmt: skip
    p.add_argument("--scenario", default="stop_and_go", help="a name from --list, or a .csv file")
    p.add_argument("--node", type=int, action="append", help="node id 1..127 (repeat for several)")
    p.add_argument("--mode", choices=("raw", "position"), default="raw")
    p.add_argument("--period-us", type=int, help=f"sample period (default {DEFAULT_PERIOD_US})")
    p.add_argument("--timing", choices=("seed",), help="seed: 842.5 us per triple, period = n triples")
    p.add_argument(
        "--oversample", type=int, help=f"conversions per sample 1..64 (default {DEFAULT_OVERSAMPLE}, seed 64)"
    )
    p.add_argument("--profile", default="datasheet", help="sensor error profile (see --list)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a sensor field")
    p.add_argument("--listing-compatible", action="store_true", help="reproduce the seed listing's bugs")
    p.add_argument("--temp-start", type=float, default=25.0, help="degC at the start")
    p.add_argument("--temp-ramp", type=float, default=0.0, help="degC per minute")
    p.add_argument("--transport", choices=TRANSPORTS, default="uart-pty")
    p.add_argument("--channel", help="python-can channel (virtual, socketcan) or socketcand bus name")
    p.add_argument("--host", default="127.0.0.1", help="bind address of TCP transports")
    p.add_argument("--port", type=int, help="TCP port (socketcand default 29536, uart-tcp default: any free)")
    p.add_argument(
        "--wait-client",
        action="store_true",
        help="TCP transports: start once a client can receive (socketcand: after its rawmode handshake)",
    )
    p.add_argument("--out", type=pathlib.Path, help="file transport: .log (candump), .asc, .blf or .bin (UART)")
    p.add_argument("--truth", type=pathlib.Path, help="write ground truth here (.csv or .npz)")
    p.add_argument("--adc-trace", type=pathlib.Path,
                   help="one node: write every ADC conversion here, for firmware/sim/fil_harness")  # fmt: skip
    p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0)
    gps.add_arguments(p)  # --gps...: a GPS receiver's NMEA (device_sim/gps.py)
    p.add_argument("--start-time", type=float, help="epoch of the first frame (fast runs: 1700000000)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", dest="realtime", action="store_true", default=None)
    pace.add_argument("--fast", dest="realtime", action="store_false")
    p.set_defaults(func=run)


def sensor_config(profile_name: str, sets: list[str]) -> SensorConfig:
    """A named profile with `FIELD=VALUE` overrides (`--set`, here and in `accelbridge evaluate`)."""
    try:
        cfg = profile(profile_name)
    except KeyError:
        raise UsageError(f"unknown profile {profile_name!r} (choose from {', '.join(PROFILES)})") from None
    overrides: dict[str, Any] = {}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"--set wants FIELD=VALUE, got {item!r}")
        overrides[key.strip()] = value.strip()
    try:
        return cfg.with_overrides(overrides)
    except KeyError as exc:
        raise UsageError(f"--set: unknown sensor field {exc.args[0]!r}") from None
    except ValueError as exc:
        raise UsageError(f"--set: {exc}") from None


def _timing(args: argparse.Namespace) -> Timing:
    n = args.oversample if args.oversample is not None else (64 if args.timing == "seed" else DEFAULT_OVERSAMPLE)
    if not 1 <= n <= 64:
        raise UsageError(f"--oversample must be 1..64 (got {n})")
    if args.timing == "seed":
        if args.period_us is not None:
            raise UsageError("--timing seed and --period-us exclude each other")
        return Timing.seed(n)
    period = args.period_us if args.period_us is not None else DEFAULT_PERIOD_US
    if not 100 <= period <= 10_000_000:
        raise UsageError(f"--period-us must be 100..10000000 (got {period})")
    return Timing(period, n)


def _link(args: argparse.Namespace) -> Link:
    t = args.transport
    if t == "file":
        if args.out is None or args.out.suffix.lower() not in FILE_SUFFIXES:
            raise UsageError(f"--transport file needs --out with a suffix of {', '.join(FILE_SUFFIXES)}")
        return FileLink(args.out)
    if args.out is not None:
        raise UsageError("--out goes with --transport file")
    if t == "virtual":
        return CanBusLink(interface="virtual", channel=args.channel or "accelbridge")
    if t == "socketcan":
        return CanBusLink(interface="socketcan", channel=args.channel or "vcan0")
    if t == "socketcand":
        return SocketcandServer(args.host, SOCKETCAND_PORT if args.port is None else args.port, args.channel or "vcan0")
    if t == "uart-tcp":
        return UartTcpServer(args.host, args.port or 0)
    if t == "slcan":
        return SlcanPty()
    return UartPty()


def build_boards(args: argparse.Namespace) -> list[SimBoard]:
    nodes = args.node or [1]
    for node in nodes:
        if not 1 <= node <= 127:
            raise UsageError(f"--node must be 1..127 (got {node})")
    if len(set(nodes)) != len(nodes):
        raise UsageError("--node values must differ")
    if args.adc_trace is not None and len(nodes) != 1:
        raise UsageError("--adc-trace records one node: give a single --node")
    sensor, timing = sensor_config(args.profile, args.set), _timing(args)
    boards = []
    for node in nodes:
        try:
            scenario = scenarios.get(args.scenario, seed=args.seed + node, duration_s=args.duration)
        except KeyError:
            raise UsageError(f"unknown scenario {args.scenario!r} (see --list)") from None
        except (OSError, ValueError) as exc:
            raise UsageError(f"scenario {args.scenario}: {exc}") from exc
        boards.append(
            SimBoard(
                node=node,
                scenario=scenario,
                sensor=sensor,
                timing=timing,
                mode=Mode.RAW if args.mode == "raw" else Mode.POSITION,
                seed=args.seed,
                listing_compatible=args.listing_compatible,
                temperature=(args.temp_start, args.temp_ramp),
                record_adc=args.adc_trace is not None,
            )
        )
    return boards


def _print_list() -> int:
    print("scenarios:")
    for name, (text, _) in scenarios.SCENARIOS.items():
        print(f"  {name:22} {text}")
    print("  FILE.csv               t,ax,ay,az or t,px,py,pz rows (world frame)")
    print("profiles:")
    for name, text in PROFILES.items():
        print(f"  {name:22} {text}")
    return 0


def _emit(obj: dict[str, Any]) -> None:
    print(json.dumps(obj), flush=True)


async def _open(args: argparse.Namespace, link: Link, nodes: list[int], **extra: Any) -> asyncio.Event:
    """Signals set the returned event; the link is started and "ready" printed."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        info = await link.start()
    except OSError as exc:
        raise UsageError(f"cannot open {args.transport}: {exc.strerror or exc}") from exc
    _emit({"event": "ready", "transport": args.transport, "nodes": nodes, **extra, **info})
    return stop


async def _wait_client(args: argparse.Namespace, link: Link, stop: asyncio.Event) -> None:
    if args.wait_client and isinstance(link, (SocketcandServer, UartTcpServer)):
        waiter = asyncio.ensure_future(link.wait_for_client())
        stopper = asyncio.ensure_future(stop.wait())
        await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        stopper.cancel()


def _emit_done(result: RunResult, link: Link) -> None:
    _emit({"event": "done", "seconds": round(result.sim_seconds, 6), "behind_s": round(result.behind_s, 3),
           "frames": {str(k): v for k, v in sorted(result.frames.items())},
           "samples": {str(k): v for k, v in sorted(result.samples.items())},
           "commands": result.commands, "counters": dict(link.counters)})  # fmt: skip


async def _main(args: argparse.Namespace, boards: list[SimBoard], link: Link, truth: TruthWriter | None) -> int:
    stop = await _open(args, link, [b.node for b in boards])
    realtime = args.realtime if args.realtime is not None else args.transport != "file"
    sim_gps = None
    try:
        await _wait_client(args, link, stop)
        sim_gps = await gps.start_sim(args, boards[0], stop)
        duration = args.duration if args.duration is not None else max(b.scenario.duration_s for b in boards)
        if args.transport != "file":
            _say(f"running {args.scenario} for {duration:g} s, then the boards stop and the {args.transport} link "
                 f"closes (--duration to run longer; Ctrl-C or SIGTERM end it sooner)")  # fmt: skip
        result = await run_boards(boards, link, duration_s=duration, realtime=realtime,
                                  epoch=args.start_time, truth=truth, stop=stop)  # fmt: skip
    finally:
        if sim_gps is not None:
            await sim_gps.close()
        await link.close()
        if truth is not None:
            truth.close()
    if args.adc_trace is not None:
        try:
            adc_trace.write(args.adc_trace, boards[0])
        except OSError as exc:
            raise UsageError(f"--adc-trace {args.adc_trace}: {exc.strerror}") from exc
    _emit_done(result, link)
    _say_end(args, result, stop)
    return 0


def _say(text: str) -> None:
    """A line for the person at the terminal (stdout carries the JSON events)."""
    print(f"sim: {text}", file=sys.stderr, flush=True)


def _say_end(args: argparse.Namespace, result: RunResult, stop: asyncio.Event) -> None:
    if args.transport == "file":
        return
    how = "stopped" if stop.is_set() else "ended"
    _say(
        f"{how} after {result.sim_seconds:.1f} s; the {args.transport} link is closed and the boards send nothing more"
    )


async def _play(args: argparse.Namespace, frames: list[Any], link: Link, **extra: Any) -> int:
    """`frames` sent; where the link renders them beforehand (before "ready": then sending costs
    little), only the rendering is kept."""
    realtime = args.realtime if args.realtime is not None else args.transport != "file"
    nodes = sorted({m.node for _, m in frames})
    rendered = link.render(frames) if realtime else None
    if rendered is not None:
        frames.clear()
    stop = await _open(args, link, nodes, **extra)
    try:
        await _wait_client(args, link, stop)
        if rendered is not None:
            result = await play_rendered(rendered, link, stop=stop)
        else:
            result = await play(frames, link, realtime=realtime, stop=stop)
    finally:
        await link.close()
    _emit_done(result, link)
    _say_end(args, result, stop)
    return 0


def _run_play(args: argparse.Namespace) -> int:
    if args.truth is not None or args.adc_trace is not None:
        raise UsageError("--play sends a recording: it has no truth or ADC trace to write")
    try:
        frames, skipped = load_log(args.play)
    except (OSError, ValueError) as exc:
        raise UsageError(f"--play {args.play}: {getattr(exc, 'strerror', None) or exc}") from exc
    if not frames:
        raise UsageError(f"--play {args.play}: no protocol frames in it ({dict(skipped) or 'empty'})")
    try:
        return asyncio.run(_play(args, frames, _link(args), play=str(args.play)))
    except KeyboardInterrupt:
        return 130


def _run_precompute(args: argparse.Namespace, boards: list[SimBoard]) -> int:
    """The boards simulated ahead, then sent as `--play` sends a log: a live run's frames for a
    benchmark, without the simulator's CPU competing with what it measures."""
    if args.transport == "file" or args.realtime is False:
        raise UsageError("--precompute sends in real time: not with --transport file or --fast")
    if args.truth is not None or args.gps is not None or args.adc_trace is not None:
        raise UsageError("--precompute writes no truth or ADC trace and runs no GPS receiver")
    duration = args.duration if args.duration is not None else max(b.scenario.duration_s for b in boards)
    args.realtime = True

    async def main() -> int:
        frames = await precompute(boards, duration_s=duration)
        return await _play(args, frames, _link(args), precomputed=len(frames))

    try:
        return asyncio.run(main())
    except KeyboardInterrupt:
        return 130


def _check_numbers(args: argparse.Namespace) -> None:
    """Ports and times argparse takes as any int or float (nan, -3, 99999): refused here in one
    line rather than as a bind() traceback or a run that silently sends nothing."""
    for option, port in (("--port", args.port), ("--gps-port", args.gps_port)):
        if port is not None and not 0 <= port <= 65535:
            raise UsageError(f"{option} must be 0..65535 (got {port})")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a number of seconds > 0 (got {args.duration:g})")
    for option, value in (("--temp-start", args.temp_start), ("--temp-ramp", args.temp_ramp),
                          ("--start-time", args.start_time)):  # fmt: skip
        if value is not None and not math.isfinite(value):
            raise UsageError(f"{option} must be a finite number (got {value:g})")


def run(args: argparse.Namespace) -> int:
    if args.list:
        return _print_list()
    _check_numbers(args)
    if args.play is not None:
        if args.precompute:
            raise UsageError("--play sends a recording: --precompute is for simulated boards")
        return _run_play(args)
    boards = build_boards(args)
    if args.precompute:
        return _run_precompute(args, boards)
    link = _link(args)
    truth = None
    if args.truth is not None:
        if args.truth.suffix.lower() not in (".csv", ".npz"):
            raise UsageError("--truth must end in .csv or .npz")
        try:
            truth = TruthWriter(args.truth)
        except OSError as exc:
            raise UsageError(f"--truth {args.truth}: {exc.strerror}") from exc
    try:
        return asyncio.run(_main(args, boards, link, truth))
    except KeyboardInterrupt:
        return 130
    finally:
        sys.stdout.flush()
