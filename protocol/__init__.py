"""accelbridge wire protocol: messages, CAN codec, UART framing. Sans-I/O.

The byte-exact specification is SPEC.md beside this file; `accelbridge.dbc` describes the CAN
side for CAN tools; `vectors.json` holds the test vectors both SPEC.md and the tests use.
Nothing in this package imports asyncio, serial or can, or touches files or sockets.
"""

from .can_codec import CanFrameLike, can_id, decode_can, decode_can_message, encode_can, split_id
from .errors import EncodeError, ProtocolError
from .messages import (
    ADC_MAX,
    NODE_BROADCAST,
    NODE_MAX,
    NODE_MIN,
    OVERSAMPLE_MAX,
    OVERSAMPLE_MIN,
    PROTOCOL_VERSION,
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
    message_from_dict,
    message_to_dict,
    node_from_text,
    type_name,
)
from .payload import command_arg_problem
from .seq import SeqEvent, SeqTracker
from .uart import UartDecoder, crc16_ccitt_false, encode_uart

__all__ = [
    "ADC_MAX",
    "NODE_BROADCAST",
    "NODE_MAX",
    "NODE_MIN",
    "OVERSAMPLE_MAX",
    "OVERSAMPLE_MIN",
    "PROTOCOL_VERSION",
    "Axis",
    "CanFrameLike",
    "Command",
    "EncodeError",
    "ErrorKind",
    "FrameError",
    "IntegratorFlag",
    "Message",
    "Mode",
    "MsgType",
    "Opcode",
    "Position",
    "ProtocolError",
    "RawSample",
    "SeqEvent",
    "SeqTracker",
    "Status",
    "StatusFlag",
    "UartDecoder",
    "Velocity",
    "can_id",
    "command_arg_problem",
    "crc16_ccitt_false",
    "decode_can",
    "decode_can_message",
    "encode_can",
    "encode_uart",
    "message_from_dict",
    "message_to_dict",
    "node_from_text",
    "split_id",
    "type_name",
]
