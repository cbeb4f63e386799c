"""Generate the CAN database (``protocol/stickslip.dbc``) from the message table.

The DBC lists every message for node 0 (frame id = message id); a tool addressing node N
ORs in ``N << 5`` (as ODrive's older DBCs do), or asks for explicit nodes with
``generate_dbc(nodes=...)``, which prefixes names with ``N<node>_``. Fixed-point fields
become scaled signals (factor = scale, offset 0), f32 fields are marked with
``SIG_VALTYPE_ ... : 1``, enum fields get value tables, and COMMAND messages get a trailing
``seq`` byte (see :mod:`protocol.can`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from protocol.can import can_dlc, can_id, is_extended
from protocol.messages import MESSAGES, PROTOCOL_VERSION, SCHEMA_HASH, Direction, Field, Reliability

__all__ = ["generate_dbc", "DBC_PATH", "SENDERS"]

DBC_PATH = Path(__file__).with_name("stickslip.dbc")

#: DBC node (ECU) names per direction: (transmitter, receiver)
SENDERS: dict[Direction, tuple[str, str]] = {
    Direction.HOST_TO_FW: ("HOST", "FIRMWARE"),
    Direction.FW_TO_HOST: ("FIRMWARE", "HOST"),
    Direction.FW_TO_BOARD: ("FIRMWARE", "BOARD"),
    Direction.BOARD_TO_FW: ("BOARD", "FIRMWARE"),
    # simulation only: the virtual board's ground truth to a judge (never on a real bus)
    Direction.BOARD_TO_OBSERVER: ("BOARD", "OBSERVER"),
}


def _num(x: float) -> str:
    if float(x).is_integer() and abs(x) < 1e18:
        return str(int(x))
    return repr(float(x))


def _quote(text: str) -> str:
    return text.replace('"', "'")


def _ends(direction: Direction) -> tuple[list[str], list[str]]:
    tx: list[str] = []
    rx: list[str] = []
    for bit, (t, r) in SENDERS.items():
        if direction & bit:
            if t not in tx:
                tx.append(t)
            if r not in rx:
                rx.append(r)
    return tx, rx


def _signal(f: Field, start: int, receivers: str) -> str:
    sign = "-" if f.signed else "+"
    if f.kind in ("float", "scaled"):
        lo_s, hi_s = _num(f.lo), _num(f.hi)
    else:  # exact integers (a u64 bound does not survive a float)
        rlo, rhi = f.raw_range()
        lo_s, hi_s = str(rlo), str(rhi)
    factor = _num(f.scale)
    return (
        f' SG_ {f.name} : {start}|{f.bits}@1{sign} ({factor},0) [{lo_s}|{hi_s}] "{_quote(f.unit)}" {receivers}'
    )


def generate_dbc(nodes: Sequence[int] = (0,)) -> str:
    """The DBC text (deterministic: the committed file must equal this)."""
    out = [
        f'VERSION "stickslip protocol v{PROTOCOL_VERSION} schema 0x{SCHEMA_HASH:08x}"',
        "",
        "NS_ :",
        "\tCM_",
        "\tVAL_",
        "\tSIG_VALTYPE_",
        "\tBO_TX_BU_",
        "",
        "BS_:",
        "",
        "BU_: HOST FIRMWARE BOARD OBSERVER",
        "",
    ]
    comments: list[str] = []
    values: list[str] = []
    valtypes: list[str] = []
    txlist: list[str] = []
    prefix_names = list(nodes) != [0]
    for node in nodes:
        prefix = f"N{node}_" if prefix_names else ""
        for m in MESSAGES:
            frame_id = can_id(node, m.id) | (0x80000000 if is_extended(m.id) else 0)  # DBC: bit 31 = extended
            tx, rx = _ends(m.direction)
            receivers = ",".join(rx)
            out.append(f"BO_ {frame_id} {prefix}{m.name}: {can_dlc(m.id)} {tx[0]}")
            sim = "; simulation only" if m.direction.simulation_only else ""
            comments.append(f'CM_ BO_ {frame_id} "{_quote(m.doc)} [{m.reliability.value}; {m.direction.describe()}{sim}]";')
            for f, start in zip(m.fields, m.bit_offsets(), strict=True):
                out.append(_signal(f, start, receivers))
                if f.doc:
                    comments.append(f'CM_ SG_ {frame_id} {f.name} "{_quote(f.doc)}";')
                if f.type == "f32":
                    valtypes.append(f"SIG_VALTYPE_ {frame_id} {f.name} : 1;")
                if f.enum is not None:
                    pairs = " ".join(f'{int(v)} "{v.name}"' for v in f.enum)
                    values.append(f"VAL_ {frame_id} {f.name} {pairs} ;")
            if m.reliability is Reliability.COMMAND:
                out.append(f' SG_ seq : {m.size * 8}|8@1+ (1,0) [0|255] "" {receivers}')
                comments.append(f'CM_ SG_ {frame_id} seq "command sequence number (CAN only)";')
            out.append("")
            if len(tx) > 1:
                txlist.append(f"BO_TX_BU_ {frame_id} : {','.join(tx)};")
    out.extend(txlist)
    out.append("")
    out.extend(comments)
    out.extend(values)
    out.extend(valtypes)
    out.append("")
    return "\n".join(out)
