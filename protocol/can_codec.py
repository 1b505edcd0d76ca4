"""CAN 2.0A framing: `id = (type << 7) | node`, payload layouts from `payload`.

This module does no I/O: it maps (arbitration_id, data) to messages and back. The caller
(a python-can source in the bridge, a transport in the simulator) owns the bus.
"""

from __future__ import annotations

from typing import Final, Protocol

from .errors import EncodeError
from .messages import ErrorKind, FrameError, Message, MsgType
from .payload import decode_payload, encode_payload

NODE_BITS: Final = 7
NODE_MASK: Final = (1 << NODE_BITS) - 1
STANDARD_ID_MAX: Final = 0x7FF


def can_id(kind: MsgType | int, node: int) -> int:
    """The 11-bit identifier of message type `kind` from (or to) `node`."""
    if not 0 <= node <= NODE_MASK:
        raise EncodeError(f"node must be 0..{NODE_MASK}")
    return (int(kind) << NODE_BITS) | node


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(type, node) of an 11-bit identifier."""
    return arbitration_id >> NODE_BITS, arbitration_id & NODE_MASK


def encode_can(msg: Message) -> tuple[int, bytes]:
    """(arbitration_id, data) for `msg`; EncodeError if a field is out of range."""
    kind, node, payload = encode_payload(msg)
    return can_id(kind, node), payload


def decode_can(
    arbitration_id: int,
    data: bytes | bytearray,
    *,
    is_extended_id: bool = False,
    is_remote_frame: bool = False,
    is_error_frame: bool = False,
) -> Message | FrameError:
    """The message in one CAN frame, or a FrameError event. Never raises on any input."""
    payload = bytes(data)
    if is_extended_id or is_remote_frame or is_error_frame:
        what = "extended" if is_extended_id else "remote" if is_remote_frame else "error"
        return FrameError(ErrorKind.IDENTIFIER, f"{what} frame 0x{arbitration_id:X} is not ours", payload)
    if not 0 <= arbitration_id <= STANDARD_ID_MAX:
        return FrameError(ErrorKind.IDENTIFIER, f"identifier 0x{arbitration_id:X} is not 11-bit", payload)
    kind, node = split_id(arbitration_id)
    return decode_payload(kind, node, payload)


class CanFrameLike(Protocol):
    """What decode_can_message reads: the attributes of a `can.Message` (duck-typed, so that
    this package never imports python-can). Read-only properties, so that a `Message` whose
    `data` is a bytearray matches."""

    @property
    def arbitration_id(self) -> int: ...
    @property
    def data(self) -> bytes | bytearray: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def is_remote_frame(self) -> bool: ...
    @property
    def is_error_frame(self) -> bool: ...


def decode_can_message(msg: CanFrameLike) -> Message | FrameError:
    """decode_can for a python-can `Message` (or anything with its attributes). Never raises."""
    return decode_can(msg.arbitration_id, msg.data if msg.data is not None else b"", is_extended_id=msg.is_extended_id,
                      is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame)  # fmt: skip


def is_our_type(arbitration_id: int) -> bool:
    """True when an 11-bit id carries one of the protocol's message types."""
    return (arbitration_id >> NODE_BITS) in MsgType._value2member_map_
