"""`python -m device_sim`: the simulator on its own, the same options as `accelbridge sim`.

The simulator imports `protocol` only, so it runs (and ships) without the bridge.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from . import cli
from .errors import UsageError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="device_sim")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    cli.add_parser(sub)
    args = parser.parse_args(["sim", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"device_sim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `python -m device_sim --list | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
