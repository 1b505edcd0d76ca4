"""The protocol's test vectors: the messages, and how SPEC.md and vectors.json show them.

`vectors.json` is the single source of vectors for every implementation (this package's tests,
SPEC.md, the C firmware's host tests). `tools/gen_protocol_artifacts.py` writes it from
CASES with the codec of the day; after that the file is frozen and the tests hold the codec to
it, so a codec change that alters bytes fails until someone regenerates on purpose.

This module does no I/O.
"""

from __future__ import annotations

import json
from typing import Any, Final

from .can_codec import encode_can
from .messages import (
    Axis,
    Command,
    IntegratorFlag,
    Message,
    Mode,
    Opcode,
    Position,
    RawSample,
    Status,
    StatusFlag,
    Velocity,
    message_to_dict,
)
from .uart import cobs_encode, crc16_ccitt_false, encode_uart

CASES: Final[list[tuple[str, Message]]] = [
    ("status_raw_mode", Status(5, 1, Mode.RAW, 16, StatusFlag.CALIBRATED | StatusFlag.STREAMING, 16000)),
    ("status_seed_boot", Status(1, 1, Mode.POSITION, 64, StatusFlag.BOOTED | StatusFlag.CALIBRATED, 53920)),
    ("raw_sample", RawSample(5, 0, 8100, 8286, 11428)),
    ("raw_sample_extremes", RawSample(127, 65535, 0, 1023, 65472)),
    ("position_x", Position(5, 42, Axis.X, IntegratorFlag(0), 123456)),
    ("position_z_negative", Position(5, 42, Axis.Z, IntegratorFlag.MOVEMENT_END | IntegratorFlag.WRAPPED, -1)),
    ("velocity_y", Velocity(5, 42, Axis.Y, IntegratorFlag.MOVEMENT_END, -7890)),
    ("command_start", Command(5, Opcode.START)),
    ("command_stop_broadcast", Command(0, Opcode.STOP)),
    ("command_set_mode", Command(5, Opcode.SET_MODE, int(Mode.POSITION))),
    ("command_set_period", Command(5, Opcode.SET_PERIOD, 10000)),
    ("command_set_oversample", Command(5, Opcode.SET_OVERSAMPLE, 64)),
    ("command_calibrate", Command(5, Opcode.CALIBRATE)),
    ("command_reset_integrator", Command(5, Opcode.RESET_INTEGRATOR)),
    ("command_request_status", Command(0, Opcode.REQUEST_STATUS)),
]


def _bad_crc() -> bytes:
    head = bytes((3, 5)) + bytes(8)
    body = head + ((crc16_ccitt_false(head) ^ 0x0001).to_bytes(2, "little"))
    return cobs_encode(body) + b"\x00"


def _short_payload() -> bytes:
    head = bytes((3, 5)) + bytes(4)
    return cobs_encode(head + crc16_ccitt_false(head).to_bytes(2, "little")) + b"\x00"


def _unknown_type() -> bytes:
    head = bytes((9, 5)) + bytes(8)
    return cobs_encode(head + crc16_ccitt_false(head).to_bytes(2, "little")) + b"\x00"


#: UART byte strings that must be refused, with the ErrorKind value they are counted under.
UART_ERROR_CASES: Final[list[tuple[str, bytes, str]]] = [
    ("bad_crc", _bad_crc(), "crc"),
    ("bad_cobs", bytes((0x05, 0x03, 0x05, 0x00)), "cobs"),
    ("short_payload", _short_payload(), "length"),
    ("unknown_type", _unknown_type(), "unknown_type"),
    ("overlong", bytes([0x01] * 70) + b"\x00", "overlong"),
]


def build_vectors() -> dict[str, Any]:
    messages = []
    for name, msg in CASES:
        arbitration_id, data = encode_can(msg)
        messages.append(
            {
                "name": name,
                "message": message_to_dict(msg),
                "can_id": f"0x{arbitration_id:03X}",
                "can_data": data.hex(),
                "uart": encode_uart(msg).hex(),
            }
        )
    errors = [{"name": name, "uart": raw.hex(), "kind": kind} for name, raw, kind in UART_ERROR_CASES]
    return {
        "crc16_ccitt_false": {"input": "123456789", "check": "0x29B1"},
        "messages": messages,
        "uart_errors": errors,
    }


def render_vectors_json(vectors: dict[str, Any]) -> str:
    return json.dumps(vectors, indent=2) + "\n"


def render_spec_tables(vectors: dict[str, Any]) -> str:
    """The Markdown tables SPEC.md carries between its vector markers."""
    lines = [
        "| name | message | CAN id | CAN data | UART frame |",
        "|---|---|---|---|---|",
    ]
    for v in vectors["messages"]:
        fields = json.dumps(v["message"], separators=(", ", ": "))
        lines.append(f"| {v['name']} | `{fields}` | `{v['can_id']}` | `{v['can_data']}` | `{v['uart']}` |")
    lines += ["", "| name | UART bytes | counted as |", "|---|---|---|"]
    for e in vectors["uart_errors"]:
        lines.append(f"| {e['name']} | `{e['uart']}` | `{e['kind']}` |")
    return "\n".join(lines) + "\n"
