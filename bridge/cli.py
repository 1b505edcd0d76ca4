"""The `accelbridge` command: one parser, a subcommand per job.

User mistakes (bad arguments, unreadable files, invalid configuration) print one line on
stderr and exit 2; nothing a user can do on the command line gives a traceback. A running
service whose task failed prints one line and exits 1.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from device_sim.errors import UsageError as SimUsageError

from .errors import ServiceError, UsageError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("accelbridge")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="accelbridge", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"accelbridge {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    from device_sim import cli as sim_cli

    from . import calibrate_cmd, decode_cmd, demo, evaluate, replay, run_cmd, status_cmd

    run_cmd.add_parser(sub)
    demo.add_parser(sub)
    sim_cli.add_parser(sub)
    replay.add_parser(sub)
    status_cmd.add_parser(sub)
    evaluate.add_parser(sub)
    calibrate_cmd.add_parser(sub)
    decode_cmd.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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


if __name__ == "__main__":
    sys.exit(main())
