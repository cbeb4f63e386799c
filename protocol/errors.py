"""Exception tree of the protocol package, rooted on builtins so callers can catch broadly.

``EncodeError`` and ``DecodeError`` are also ``ValueError`` (a bad value), ``LinkTimeout`` is
also ``TimeoutError`` and ``LinkClosed`` is also ``ConnectionError``, as python-can's
``CanTimeoutError(CanError, TimeoutError)`` does. Errors that correspond to a negative
acknowledgement carry the stable :class:`protocol.enums.ErrorCode` in ``.code``.
"""

from __future__ import annotations

from protocol.enums import ErrorCode

__all__ = [
    "ProtocolError",
    "EncodeError",
    "DecodeError",
    "FrameError",
    "ChecksumError",
    "SchemaMismatch",
    "NackError",
    "LinkError",
    "LinkTimeout",
    "LinkClosed",
]


class ProtocolError(Exception):
    """Base of every error raised by :mod:`protocol`."""

    code: ErrorCode = ErrorCode.INTERNAL


class EncodeError(ProtocolError, ValueError):
    """A message could not be encoded: unknown name, missing/unknown field, value out of range."""

    code = ErrorCode.OUT_OF_RANGE


class DecodeError(ProtocolError, ValueError):
    """A payload could not be decoded; ``code`` says why (unknown id, bad length, out of range)."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.OUT_OF_RANGE, field_index: int = 255) -> None:
        super().__init__(message)
        self.code = code
        self.field_index = field_index  #: index of the offending field, 255 = not a field


class FrameError(ProtocolError, ValueError):
    """A serial frame could not be built or parsed (bad length, bad trailer)."""

    code = ErrorCode.BAD_LENGTH


class ChecksumError(FrameError):
    """A serial frame's CRC-16 did not match."""


class SchemaMismatch(ProtocolError):
    """The peer speaks another message table or protocol version (handshake refused)."""

    code = ErrorCode.SCHEMA_MISMATCH


class NackError(ProtocolError):
    """The peer refused a command with a negative acknowledgement."""

    def __init__(self, message: str, code: ErrorCode, field_index: int = 255) -> None:
        super().__init__(message)
        self.code = code
        self.field_index = field_index


class LinkError(ProtocolError, OSError):
    """A link-level failure (the transport raised, or the link is unusable)."""

    code = ErrorCode.NOT_CONNECTED


class LinkTimeout(ProtocolError, TimeoutError):
    """No answer within the timeout (after the allowed retransmissions)."""

    code = ErrorCode.NOT_CONNECTED


class LinkClosed(LinkError, ConnectionError):
    """The link was closed locally or the peer went away."""
