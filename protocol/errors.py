"""Exceptions of the protocol package.

ProtocolError
 +-- EncodeError   a local mistake: the caller asked to encode a message whose fields are out
                   of range. Remote input never raises: decoders return FrameError events.
"""


class ProtocolError(Exception):
    """Base of every exception raised by `protocol`."""


class EncodeError(ProtocolError, ValueError):
    """A message could not be encoded because a field is out of its documented range."""
