"""Representative field values of every message: edges of each range and a middle value.

Used by the tests, the documentation examples and the codec benchmark; handy for anyone
exercising a peer ("send one of everything").
"""

from __future__ import annotations

from enum import IntFlag
from typing import Any

from protocol.messages import MESSAGES, Field, Message, MessageSpec

__all__ = ["edge_values", "example_message", "example_messages"]


def edge_values(f: Field) -> list[Any]:
    """Valid values of ``f``: minimum, maximum and one in between (engineering units)."""
    kind = f.kind
    if kind == "bool":
        return [False, True, True]
    if kind in ("enum", "flags"):
        assert f.enum is not None
        members = list(f.enum)
        if kind == "flags":
            assert issubclass(f.enum, IntFlag)
            mask = 0
            for m in members:
                mask |= m.value
            return [f.enum(0), members[0], f.enum(mask)]
        return [members[0], members[-1], members[len(members) // 2]]
    if kind == "float":
        lo, hi = f.lo, f.hi
        if f.minimum is None and f.maximum is None:
            return [-(2.0**127), 2.0**127, 0.5]  # exact in float32
        return [lo, hi, (lo + hi) / 2]
    rlo, rhi = f.raw_range()
    mid = (rlo + rhi) // 2 + 1 if rhi - rlo > 2 else rlo
    if kind == "int":
        return [rlo, rhi, mid]
    return [rlo * f.scale, rhi * f.scale, mid * f.scale]


def example_message(spec: MessageSpec, which: int = 2, seq: int = 0, node: int = 0) -> Message:
    """``which`` = 0: every field at its minimum, 1: maximum, 2: a middle value."""
    return Message(spec.name, {f.name: edge_values(f)[which] for f in spec.fields}, seq, node)


def example_messages(which: int = 2) -> list[Message]:
    """One example of every message in the table."""
    return [example_message(s, which, seq=(s.id * 7 + which) % 256) for s in MESSAGES]
