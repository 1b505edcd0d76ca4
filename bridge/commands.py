"""MQTT command topics to COMMAND frames: parsing, the allowlist and the rate limit.

A command arrives on `<base>/<node>/cmd/<name>` with a small payload: empty for commands that
take no argument, otherwise a decimal integer (`20000`) or, for `set_mode`, a mode name
(`raw`, `position`, `idle`). `recalibrate` is a host command: it re-runs the bridge's own rest
calibration for that node and sends nothing to the board. Anything else is refused with a
reason; a refused command never reaches a bus.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Final

from protocol import Command, Mode, Opcode, command_arg_problem, node_from_text

from .config import HOST_COMMANDS, CommandsConfig
from .pipeline.node import PERIOD_MAX_US, PERIOD_MIN_US

MAX_PAYLOAD: Final = 32
NODE_MAX: Final = 127


class CommandRefused(Exception):
    """Why a command message was not forwarded; the text is logged and counted."""

    def __init__(self, reason: str, counter: str) -> None:
        super().__init__(reason)
        self.counter = counter


@dataclass(frozen=True, slots=True)
class HostCommand:
    node: int
    name: str


def parse_command(node_text: str, name: str, payload: bytes) -> Command | HostCommand:
    """The command a topic's node and name segments and a payload stand for, or CommandRefused."""
    node = node_from_text(node_text, broadcast=True)
    if node is None:
        raise CommandRefused(f"node {node_text[:16]!r} is not 0..{NODE_MAX}", "bad_node")
    if len(payload) > MAX_PAYLOAD:
        raise CommandRefused(f"payload longer than {MAX_PAYLOAD} bytes", "bad_payload")
    try:
        text = payload.decode("ascii").strip()
    except UnicodeDecodeError:
        raise CommandRefused("payload is not ASCII", "bad_payload") from None
    if name in HOST_COMMANDS:
        if text:
            raise CommandRefused(f"{name} takes no argument", "bad_payload")
        if node == 0:
            raise CommandRefused(f"{name} needs a node id, not broadcast", "bad_node")
        return HostCommand(node, name)
    try:
        opcode = Opcode[name.upper()]
    except KeyError:
        raise CommandRefused(f"unknown command {name[:32]!r}", "unknown_command") from None
    if opcode is Opcode.SET_MODE and text.upper() in Mode.__members__:
        arg = int(Mode[text.upper()])
    elif text == "":
        arg = 0
    elif text.isdigit() and len(text) <= 10:
        arg = int(text)
    else:
        raise CommandRefused(f"argument {text[:16]!r} is not a non-negative integer", "bad_payload")
    problem = command_arg_problem(opcode, arg)
    if problem is None and opcode is Opcode.SET_PERIOD and not PERIOD_MIN_US <= arg <= PERIOD_MAX_US:
        # the protocol takes any period; this bridge would make the node `unsupported` (node.py)
        problem = f"period_us must be {PERIOD_MIN_US}..{PERIOD_MAX_US}, what this bridge serves (got {arg})"
    if problem is not None:
        raise CommandRefused(problem, "bad_argument")
    return Command(node, opcode, arg)


class TokenBucket:
    """`rate` tokens per second, at most `burst` saved up."""

    def __init__(self, rate: float, burst: int, clock=time.monotonic) -> None:  # type: ignore[no-untyped-def]
        self.rate, self.burst, self._clock = rate, burst, clock
        self._tokens = float(burst)
        self._last = clock()

    def take(self) -> bool:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class CommandGate:
    """Applies the config: enabled, allowed names, allowed nodes, one rate limit per node."""

    def __init__(self, config: CommandsConfig, clock=time.monotonic) -> None:  # type: ignore[no-untyped-def]
        self.config = config
        self._clock = clock
        self._buckets: dict[int, TokenBucket] = {}

    def bucket(self, node: int) -> TokenBucket:
        bucket = self._buckets.get(node)
        if bucket is None:
            bucket = self._buckets[node] = TokenBucket(self.config.rate_per_s, self.config.burst, self._clock)
        return bucket

    def check(self, node_text: str, name: str, payload: bytes, retained: bool) -> Command | HostCommand:
        if not self.config.enabled:
            raise CommandRefused("commands are disabled (commands.enabled = false)", "disabled")
        if retained:
            raise CommandRefused("retained command ignored (commands are never retained)", "retained")
        if name not in self.config.allow:
            raise CommandRefused(f"command {name[:32]!r} is not in commands.allow", "not_allowed")
        cmd = parse_command(node_text, name, payload)
        if self.config.nodes and cmd.node not in self.config.nodes:
            raise CommandRefused(f"node {cmd.node} is not in commands.nodes", "not_allowed")
        if not self.bucket(cmd.node).take():
            raise CommandRefused(f"rate limit for node {cmd.node} ({self.config.rate_per_s}/s)", "rate_limited")
        return cmd


@dataclass(frozen=True, slots=True)
class Fix:
    """An external position fix: metres in the node's frame, 1-sigma per axis."""

    node: int
    position: tuple[float, float, float]
    sd: tuple[float, float, float]


MAX_FIX_PAYLOAD: Final = 512


def parse_fix(node_text: str, payload: bytes) -> Fix:
    """`{"position": [x, y, z], "sd": s}` (or `"sd": [sx, sy, sz]`) on `<base>/<node>/fix`."""
    node = node_from_text(node_text)
    if node is None:
        raise CommandRefused(f"node {node_text[:16]!r} is not 1..{NODE_MAX}", "bad_node")
    if len(payload) > MAX_FIX_PAYLOAD:
        raise CommandRefused(f"fix payload longer than {MAX_FIX_PAYLOAD} bytes", "bad_payload")
    try:
        data = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        raise CommandRefused("fix payload is not JSON", "bad_payload") from None
    if not isinstance(data, dict) or set(data) - {"position", "sd", "t"}:
        raise CommandRefused('fix must be {"position": [x, y, z], "sd": s}', "bad_payload")
    pos, sd = data.get("position"), data.get("sd")
    if isinstance(sd, int | float) and not isinstance(sd, bool):
        sd = [sd, sd, sd]

    def finite(x: object) -> bool:
        if isinstance(x, bool) or not isinstance(x, int | float):
            return False
        try:
            return math.isfinite(x)
        except OverflowError:  # an int too large for a float (JSON integers have no bound)
            return False

    def triple(v: object) -> bool:
        return isinstance(v, list) and len(v) == 3 and all(finite(x) for x in v)

    if not triple(pos):
        raise CommandRefused("fix position must be three finite numbers (metres)", "bad_value")
    if not triple(sd) or not all(0 < x < 1e6 for x in sd):  # type: ignore[union-attr]
        raise CommandRefused("fix sd must be a positive finite number or three of them (metres)", "bad_value")
    return Fix(node, tuple(float(x) for x in pos), tuple(float(x) for x in sd))  # type: ignore[arg-type, union-attr]
