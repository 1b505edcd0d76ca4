"""The `accelbridge` command: one parser, a subcommand per job.

User mistakes (bad arguments, unreadable files, invalid configuration) print one line on
stderr and exit 2; nothing a user can do on the command line gives a traceback. A running
service whose task failed prints one line and exits 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Final, NoReturn

from device_sim.errors import UsageError as SimUsageError

from ..errors import ServiceError, UsageError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("accelbridge")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


#: Every subcommand and the module that implements it (an `add_parser(sub)` and a `run(args)`), in
#: the order --help lists them. A module is imported only when its command runs (or for --help):
#: `accelbridge status` does not load numpy, the pipeline or the simulator.
COMMANDS: Final = {
    "run": "bridge.cli.run",
    "demo": "bridge.cli.demo",
    "sim": "device_sim.cli",
    "replay": "bridge.cli.replay",
    "status": "bridge.cli.status",
    "cmd": "bridge.cli.cmd",
    "watch": "bridge.cli.watch",
    "evaluate": "bridge.cli.evaluate",
    "calibrate": "bridge.cli.calibrate",
    "decode": "bridge.cli.decode",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser, or with `command` one that knows only that subcommand (what main runs)."""
    parser = _Parser(prog="accelbridge", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"accelbridge {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module in COMMANDS.items():
        if command is None or name == command:
            importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # the first word that is not an option names the command (the top level has options only)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UsageError, SimUsageError) as exc:
        print(f"accelbridge {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:  # the service failed and shut down (its states say offline)
        print(f"accelbridge {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `accelbridge decode x.log | head`
        sys.stderr.close()
        return 0
    except BaseExceptionGroup as group:  # `accelbridge watch --json | head`: the pipe closed in a TaskGroup
        if group.split(BrokenPipeError)[1] is not None:
            raise
        sys.stderr.close()
        return 0
