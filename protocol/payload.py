"""The 8-byte payload layouts shared by CAN and UART (SPEC.md, "Payloads").

`encode_payload` refuses a message whose fields are out of range (EncodeError, a local
mistake); `decode_payload` never raises on remote input: it returns a FrameError event.

This module does no I/O.
"""

from __future__ import annotations

import struct
from typing import Final

from .errors import EncodeError
from .messages import (
    NO_ARG_OPCODES,
    NODE_BROADCAST,
    NODE_MAX,
    NODE_MIN,
    OVERSAMPLE_MAX,
    OVERSAMPLE_MIN,
    PAYLOAD_LEN,
    Axis,
    Command,
    ErrorKind,
    FrameError,
    IntegratorFlag,
    Message,
    Mode,
    MsgType,
    Opcode,
    Position,
    RawSample,
    Status,
    StatusFlag,
    Velocity,
)

_RAW: Final = struct.Struct("<HHHH")
_STATUS: Final = struct.Struct("<BBBBI")
_INTEGRATOR: Final = struct.Struct("<HBBi")
_COMMAND: Final = struct.Struct("<BI3x")

_U16: Final = 0xFFFF
_U32: Final = 0xFFFFFFFF
_I32_MIN: Final = -(1 << 31)
_I32_MAX: Final = (1 << 31) - 1
_MODES: Final = frozenset(int(m) for m in Mode)
_OPCODES: Final = {int(o): o for o in Opcode}


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise EncodeError(what)


def command_arg_problem(opcode: Opcode, arg: int) -> str | None:
    """Why `arg` is not a valid argument for `opcode`, or None when it is."""
    if opcode in NO_ARG_OPCODES:
        return None if arg == 0 else f"{opcode.name} takes no argument (got {arg})"
    if opcode is Opcode.SET_MODE:
        return None if arg in _MODES else f"mode must be 0, 1 or 2 (got {arg})"
    if opcode is Opcode.SET_OVERSAMPLE:
        ok = OVERSAMPLE_MIN <= arg <= OVERSAMPLE_MAX
        return None if ok else f"oversample must be {OVERSAMPLE_MIN}..{OVERSAMPLE_MAX} (got {arg})"
    if opcode is Opcode.SET_PERIOD:
        return None if 0 < arg <= _U32 else f"period_us must be 1..{_U32} (got {arg})"
    return f"unknown opcode {opcode}"


def encode_payload(msg: Message) -> tuple[MsgType, int, bytes]:
    """(type, node, 8-byte payload) for `msg`; EncodeError if a field is out of range."""
    if isinstance(msg, RawSample):
        _check(NODE_MIN <= msg.node <= NODE_MAX, f"node must be {NODE_MIN}..{NODE_MAX}")
        _check(0 <= msg.seq <= _U16, "seq must fit u16")
        for name in ("x", "y", "z"):
            _check(0 <= getattr(msg, name) <= _U16, f"{name} must fit u16")
        return MsgType.RAW_SAMPLE, msg.node, _RAW.pack(msg.seq, msg.x, msg.y, msg.z)
    if isinstance(msg, Status):
        _check(NODE_MIN <= msg.node <= NODE_MAX, f"node must be {NODE_MIN}..{NODE_MAX}")
        _check(0 <= msg.version <= 0xFF, "version must fit u8")
        _check(int(msg.mode) in _MODES, "mode must be 0..2")
        _check(OVERSAMPLE_MIN <= msg.oversample <= OVERSAMPLE_MAX, "oversample must be 1..64")
        _check(0 <= int(msg.flags) <= 0xFF, "flags must fit u8")
        _check(0 < msg.period_us <= _U32, "period_us must be 1..2^32-1")
        payload = _STATUS.pack(msg.version, int(msg.mode), msg.oversample, int(msg.flags), msg.period_us)
        return MsgType.STATUS, msg.node, payload
    if isinstance(msg, (Position, Velocity)):
        _check(NODE_MIN <= msg.node <= NODE_MAX, f"node must be {NODE_MIN}..{NODE_MAX}")
        _check(0 <= msg.seq <= _U16, "seq must fit u16")
        _check(0 <= int(msg.axis) <= 2, "axis must be 0..2")
        _check(0 <= int(msg.flags) <= 0xFF, "flags must fit u8")
        _check(_I32_MIN <= msg.value <= _I32_MAX, "value must fit i32")
        kind = MsgType.POSITION if isinstance(msg, Position) else MsgType.VELOCITY
        return kind, msg.node, _INTEGRATOR.pack(msg.seq, int(msg.axis), int(msg.flags), msg.value)
    if isinstance(msg, Command):
        _check(NODE_BROADCAST <= msg.node <= NODE_MAX, f"node must be 0..{NODE_MAX}")
        _check(int(msg.opcode) in _OPCODES, f"unknown opcode {msg.opcode}")
        problem = command_arg_problem(Opcode(msg.opcode), msg.arg)
        _check(problem is None, problem or "")
        return MsgType.COMMAND, msg.node, _COMMAND.pack(int(msg.opcode), msg.arg)
    raise EncodeError(f"not a protocol message: {type(msg).__name__}")


def decode_payload(kind: int, node: int, payload: bytes) -> Message | FrameError:
    """The message for (type, node, payload), or a FrameError saying why not."""
    if kind == MsgType.RAW_SAMPLE or kind == MsgType.STATUS or kind == MsgType.POSITION or kind == MsgType.VELOCITY:
        if not NODE_MIN <= node <= NODE_MAX:
            return FrameError(ErrorKind.IDENTIFIER, f"node {node} out of range for type {kind}", payload)
    elif kind == MsgType.COMMAND:
        if not NODE_BROADCAST <= node <= NODE_MAX:
            return FrameError(ErrorKind.IDENTIFIER, f"node {node} out of range", payload)
    else:
        return FrameError(ErrorKind.UNKNOWN_TYPE, f"unknown message type {kind}", payload)
    if len(payload) != PAYLOAD_LEN:
        return FrameError(ErrorKind.LENGTH, f"type {kind} needs {PAYLOAD_LEN} bytes, got {len(payload)}", payload)

    if kind == MsgType.RAW_SAMPLE:
        seq, x, y, z = _RAW.unpack(payload)
        return RawSample(node, seq, x, y, z)
    if kind == MsgType.STATUS:
        version, mode, oversample, flags, period_us = _STATUS.unpack(payload)
        if mode not in _MODES:
            return FrameError(ErrorKind.VALUE, f"status mode {mode} unknown", payload)
        if not OVERSAMPLE_MIN <= oversample <= OVERSAMPLE_MAX:
            return FrameError(ErrorKind.VALUE, f"status oversample {oversample} outside 1..64", payload)
        if period_us == 0:
            return FrameError(ErrorKind.VALUE, "status period_us is 0", payload)
        return Status(node, version, Mode(mode), oversample, StatusFlag(flags), period_us)
    if kind == MsgType.COMMAND:
        opcode, arg = _COMMAND.unpack(payload)
        if payload[5:] != b"\x00\x00\x00":
            return FrameError(ErrorKind.VALUE, "command padding bytes 5..7 must be zero", payload)
        op = _OPCODES.get(opcode)
        if op is None:
            return FrameError(ErrorKind.VALUE, f"unknown opcode {opcode}", payload)
        problem = command_arg_problem(op, arg)
        if problem is not None:
            return FrameError(ErrorKind.VALUE, problem, payload)
        return Command(node, op, arg)
    seq, axis, flags, value = _INTEGRATOR.unpack(payload)
    if axis > 2:
        return FrameError(ErrorKind.VALUE, f"axis {axis} outside 0..2", payload)
    cls = Position if kind == MsgType.POSITION else Velocity
    return cls(node, seq, Axis(axis), IntegratorFlag(flags), value)
