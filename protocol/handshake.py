"""The connect-time identity check (MAVLink's CRC_EXTRA idea, done once per session).

The requester sends IDENTIFY with its own identity; the responder answers IDENTIFY_REPLY
with its identity and, if the schema hashes or protocol versions differ, also NACKs with
SCHEMA_MISMATCH and refuses every command until a matching IDENTIFY arrives. Either side
raises :class:`~protocol.errors.SchemaMismatch` on a mismatch. IDENTIFY, IDENTIFY_REPLY, ACK
and NACK have frozen ids and layouts, so peers with different tables can still say so.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.enums import ErrorCode
from protocol.errors import ProtocolError, SchemaMismatch
from protocol.messages import PROTOCOL_VERSION, SCHEMA_HASH, Message, Role

__all__ = ["Identity", "local_identity", "identity_message", "check_peer"]


@dataclass(frozen=True)
class Identity:
    """Who a peer is and which protocol it speaks."""

    role: Role
    node_id: int = 0
    protocol_version: int = PROTOCOL_VERSION
    schema_hash: int = SCHEMA_HASH

    @classmethod
    def from_message(cls, msg: Message) -> Identity:
        if msg.name not in ("IDENTIFY", "IDENTIFY_REPLY"):
            raise ProtocolError(f"expected IDENTIFY or IDENTIFY_REPLY, got {msg.name}")
        return cls(Role(msg["role"]), msg["node_id"], msg["protocol_version"], msg["schema_hash"])

    def describe(self) -> str:
        return (
            f"{self.role.name.lower()} node {self.node_id}, protocol v{self.protocol_version}, "
            f"schema 0x{self.schema_hash:08x}"
        )


def local_identity(role: Role, node_id: int = 0) -> Identity:
    """Our identity with this build's protocol version and schema hash."""
    return Identity(role, node_id)


def identity_message(me: Identity, *, reply: bool, seq: int = 0) -> Message:
    """IDENTIFY (``reply=False``) or IDENTIFY_REPLY carrying ``me``."""
    return Message(
        "IDENTIFY_REPLY" if reply else "IDENTIFY",
        {
            "protocol_version": me.protocol_version,
            "schema_hash": me.schema_hash,
            "role": me.role,
            "node_id": me.node_id,
        },
        seq,
    )


def check_peer(me: Identity, peer: Identity, expected_role: Role | None = None) -> Identity:
    """Return ``peer`` if it speaks our protocol; raise :class:`SchemaMismatch` saying how it differs."""
    if peer.protocol_version != me.protocol_version:
        raise SchemaMismatch(
            f"{ErrorCode.SCHEMA_MISMATCH.name}: peer ({peer.describe()}) speaks protocol "
            f"v{peer.protocol_version}, we speak v{me.protocol_version}"
        )
    if peer.schema_hash != me.schema_hash:
        raise SchemaMismatch(
            f"{ErrorCode.SCHEMA_MISMATCH.name}: peer ({peer.describe()}) has schema hash "
            f"0x{peer.schema_hash:08x}, ours is 0x{me.schema_hash:08x}: it was built from another "
            "message table; refusing to talk to it"
        )
    if expected_role is not None and peer.role != expected_role:
        raise SchemaMismatch(
            f"{ErrorCode.SCHEMA_MISMATCH.name}: expected a {expected_role.name.lower()}, "
            f"peer is {peer.describe()}"
        )
    return peer
