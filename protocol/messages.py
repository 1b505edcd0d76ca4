"""Messages of the accelbridge wire protocol, as frozen dataclasses.

Every message carries raw protocol values only (ADC count sums, integrator units,
microseconds); conversion to metres and m/s^2 happens in the bridge pipeline, never here.
Construction does not validate (decoding builds thousands of these per second); the codecs
validate on the way in (decode) and on the way out (encode). See SPEC.md for the layouts.

This module does no I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Final, Union

PROTOCOL_VERSION: Final = 1
NODE_BROADCAST: Final = 0
NODE_MIN: Final = 1
NODE_MAX: Final = 127


def node_from_text(text: str, *, broadcast: bool = False) -> int | None:
    """A node id written in decimal (an MQTT topic segment, a config key), or None if it is not one.

    ASCII digits only: `str.isdigit` also accepts '²' and other digits `int` rejects.
    """
    if not (0 < len(text) <= 3 and text.isascii() and text.isdigit()):
        return None
    node = int(text)
    return node if (NODE_BROADCAST if broadcast else NODE_MIN) <= node <= NODE_MAX else None


OVERSAMPLE_MIN: Final = 1
OVERSAMPLE_MAX: Final = 64
ADC_MAX: Final = 1023
PAYLOAD_LEN: Final = 8  # every message type has an 8-byte payload, on CAN and UART alike


class MsgType(enum.IntEnum):
    COMMAND = 1  # host -> device
    STATUS = 2  # device -> host
    RAW_SAMPLE = 3  # device -> host
    POSITION = 4  # device -> host, one frame per axis per sample
    VELOCITY = 5  # device -> host, one frame per axis per sample


class Mode(enum.IntEnum):
    IDLE = 0
    RAW = 1
    POSITION = 2


class Opcode(enum.IntEnum):
    START = 1
    STOP = 2
    SET_MODE = 3  # arg: Mode
    SET_PERIOD = 4  # arg: sample period in microseconds
    SET_OVERSAMPLE = 5  # arg: conversions per sample, 1..64
    CALIBRATE = 6  # re-run the 1024-conversion rest calibration
    RESET_INTEGRATOR = 7  # zero position and velocity
    REQUEST_STATUS = 8


class Axis(enum.IntEnum):
    X = 0
    Y = 1
    Z = 2


class StatusFlag(enum.IntFlag):
    CALIBRATED = 0x01  # the device holds a rest calibration
    STREAMING = 0x02  # samples are being sent
    LISTING_COMPATIBLE = 0x04  # the device reproduces the seed listing's bugs
    BOOTED = 0x08  # first STATUS since power-on or reset: seq restarts at 0
    SATURATED = 0x10  # an ADC conversion hit 0 or 1023 since the last STATUS
    OVERFLOW = 0x20  # an integrator wrapped since the last STATUS


class IntegratorFlag(enum.IntFlag):
    MOVEMENT_END = 0x01  # the movement-end check zeroed this axis' velocity at this sample
    WRAPPED = 0x02  # the 32-bit integrator wrapped at this sample


#: Opcodes whose argument must be zero.
NO_ARG_OPCODES: Final = frozenset(
    {Opcode.START, Opcode.STOP, Opcode.CALIBRATE, Opcode.RESET_INTEGRATOR, Opcode.REQUEST_STATUS}
)


@dataclass(frozen=True, slots=True)
class Command:
    node: int  # 0 broadcasts to every node
    opcode: Opcode
    arg: int = 0


@dataclass(frozen=True, slots=True)
class Status:
    node: int
    version: int
    mode: Mode
    oversample: int
    flags: StatusFlag
    period_us: int


@dataclass(frozen=True, slots=True)
class RawSample:
    """x, y, z are each the SUM of `oversample` consecutive 10-bit conversions."""

    node: int
    seq: int
    x: int
    y: int
    z: int


@dataclass(frozen=True, slots=True)
class Position:
    """One axis of the on-board integrator, in count*sample^2 units (see SPEC.md)."""

    node: int
    seq: int
    axis: Axis
    flags: IntegratorFlag
    value: int


@dataclass(frozen=True, slots=True)
class Velocity:
    """One axis of the on-board integrator, in count*sample units (see SPEC.md)."""

    node: int
    seq: int
    axis: Axis
    flags: IntegratorFlag
    value: int


Message = Union[Command, Status, RawSample, Position, Velocity]  # noqa: UP007  (a runtime alias, used with isinstance)

TYPE_OF: Final[dict[type, MsgType]] = {
    Command: MsgType.COMMAND,
    Status: MsgType.STATUS,
    RawSample: MsgType.RAW_SAMPLE,
    Position: MsgType.POSITION,
    Velocity: MsgType.VELOCITY,
}


class ErrorKind(enum.Enum):
    """Why a frame was refused; the decoders count these."""

    CRC = "crc"
    COBS = "cobs"
    OVERLONG = "overlong"  # more bytes than a frame can hold before a delimiter
    LENGTH = "length"  # payload length wrong for the type
    UNKNOWN_TYPE = "unknown_type"
    IDENTIFIER = "identifier"  # extended, remote or error frame, or a node out of range
    VALUE = "value"  # a field outside its documented range


@dataclass(frozen=True, slots=True)
class FrameError:
    """A refused frame: an event, not an exception. `raw` is what was refused (capped)."""

    kind: ErrorKind
    detail: str
    raw: bytes = b""


def type_name(msg: Message) -> str:
    return TYPE_OF[type(msg)].name.lower()


def message_to_dict(msg: Message) -> dict[str, Any]:
    """The JSON shape of a message, as `accelbridge decode` prints it."""
    out: dict[str, Any] = {"node": msg.node, "type": type_name(msg)}
    if isinstance(msg, RawSample):
        out.update(seq=msg.seq, x=msg.x, y=msg.y, z=msg.z)
    elif isinstance(msg, Status):
        out.update(
            version=msg.version,
            mode=int(msg.mode),
            oversample=msg.oversample,
            flags=int(msg.flags),
            period_us=msg.period_us,
        )
    elif isinstance(msg, (Position, Velocity)):
        out.update(seq=msg.seq, axis=msg.axis.name.lower(), flags=int(msg.flags), value=msg.value)
    else:
        out.update(opcode=msg.opcode.name.lower(), arg=msg.arg)
    return out


def message_from_dict(obj: dict[str, Any]) -> Message:
    """Inverse of message_to_dict (used by the test vectors). Raises KeyError/ValueError."""
    kind = obj["type"]
    node = int(obj["node"])
    if kind == "raw_sample":
        return RawSample(node, int(obj["seq"]), int(obj["x"]), int(obj["y"]), int(obj["z"]))
    if kind == "status":
        return Status(
            node,
            int(obj["version"]),
            Mode(obj["mode"]),
            int(obj["oversample"]),
            StatusFlag(obj["flags"]),
            int(obj["period_us"]),
        )
    if kind in ("position", "velocity"):
        cls = Position if kind == "position" else Velocity
        return cls(node, int(obj["seq"]), Axis[obj["axis"].upper()], IntegratorFlag(obj["flags"]), int(obj["value"]))
    if kind == "command":
        return Command(node, Opcode[obj["opcode"].upper()], int(obj.get("arg", 0)))
    raise ValueError(f"unknown message type {kind!r}")
