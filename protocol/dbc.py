"""Renders accelbridge.dbc: every message of every node, for cantools and other CAN tools.

The node is the low 7 bits of the identifier, so the DBC lists each message type once per
node (STATUS_5 is 0x105, RAW_SAMPLE_5 is 0x185, ...). `tools/gen_protocol_artifacts.py` writes
the file; a test checks that the committed file is what this renders and that cantools
decodes every test vector to the codec's values.

This module does no I/O.
"""

from __future__ import annotations

from typing import Final

from .can_codec import can_id
from .messages import NODE_MAX, NODE_MIN, Axis, Mode, MsgType, Opcode

_HEADER: Final = """VERSION "accelbridge protocol 1"

NS_ :
    CM_
    BA_DEF_
    BA_
    VAL_
    BA_DEF_DEF_

BS_:

BU_: HOST DEVICE

"""

# (name, start bit, length, signed, unit, min, max); little endian (Intel), scale 1, offset 0.
_SIGNALS: Final[dict[MsgType, list[tuple[str, int, int, bool, str, int, int]]]] = {
    MsgType.COMMAND: [
        ("opcode", 0, 8, False, "", 1, 8),
        ("arg", 8, 32, False, "", 0, 4294967295),
    ],
    MsgType.STATUS: [
        ("version", 0, 8, False, "", 0, 255),
        ("mode", 8, 8, False, "", 0, 2),
        ("oversample", 16, 8, False, "", 1, 64),
        ("flags", 24, 8, False, "", 0, 255),
        ("period_us", 32, 32, False, "us", 1, 4294967295),
    ],
    MsgType.RAW_SAMPLE: [
        ("seq", 0, 16, False, "", 0, 65535),
        ("x", 16, 16, False, "counts", 0, 65535),
        ("y", 32, 16, False, "counts", 0, 65535),
        ("z", 48, 16, False, "counts", 0, 65535),
    ],
    MsgType.POSITION: [
        ("seq", 0, 16, False, "", 0, 65535),
        ("axis", 16, 8, False, "", 0, 2),
        ("flags", 24, 8, False, "", 0, 255),
        ("value", 32, 32, True, "count*sample^2", -2147483648, 2147483647),
    ],
    MsgType.VELOCITY: [
        ("seq", 0, 16, False, "", 0, 65535),
        ("axis", 16, 8, False, "", 0, 2),
        ("flags", 24, 8, False, "", 0, 255),
        ("value", 32, 32, True, "count*sample", -2147483648, 2147483647),
    ],
}

_COMMENTS: Final = {
    MsgType.COMMAND: "Host to device. Node 0 broadcasts. Bytes 5..7 are zero.",
    MsgType.STATUS: "Device state; sent periodically and on every change.",
    MsgType.RAW_SAMPLE: "Sums of oversample consecutive 10-bit conversions per axis.",
    MsgType.POSITION: "On-board integrated position of one axis, count*sample^2 units.",
    MsgType.VELOCITY: "On-board integrated velocity of one axis, count*sample units.",
}

_VALUES: Final = {
    "mode": {int(m): m.name for m in Mode},
    "opcode": {int(o): o.name for o in Opcode},
    "axis": {int(a): a.name for a in Axis},
}


def _name(kind: MsgType, node: int) -> str:
    return f"{kind.name}_BROADCAST" if node == 0 else f"{kind.name}_{node}"


def render_dbc() -> str:
    out = [_HEADER]
    comments: list[str] = []
    values: list[str] = []
    for kind in MsgType:
        first = 0 if kind is MsgType.COMMAND else NODE_MIN
        sender = "HOST" if kind is MsgType.COMMAND else "DEVICE"
        receiver = "DEVICE" if kind is MsgType.COMMAND else "HOST"
        for node in range(first, NODE_MAX + 1):
            frame_id = can_id(kind, node)
            out.append(f"BO_ {frame_id} {_name(kind, node)}: 8 {sender}\n")
            for name, start, length, signed, unit, lo, hi in _SIGNALS[kind]:
                sign = "-" if signed else "+"
                out.append(f' SG_ {name} : {start}|{length}@1{sign} (1,0) [{lo}|{hi}] "{unit}" {receiver}\n')
                if name in _VALUES:
                    table = " ".join(f'{k} "{v}"' for k, v in _VALUES[name].items())
                    values.append(f"VAL_ {frame_id} {name} {table} ;\n")
            out.append("\n")
            comments.append(f'CM_ BO_ {frame_id} "{_COMMENTS[kind]} Node {node}.";\n')
    return "".join(out) + "".join(comments) + "\n" + "".join(values)
