"""``stickslip protocol ...``: regenerate the DBC and PROTOCOL.md, decode frames for debugging."""

from __future__ import annotations

import argparse
import json
import sys
from enum import Enum
from pathlib import Path
from typing import Any

from host.cli.common import CliError

__all__ = ["register"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("protocol", help="wire protocol: DBC, PROTOCOL.md, frame decoding")
    sub = p.add_subparsers(dest="protocol_command", required=True, parser_class=type(p))

    dbc = sub.add_parser("dbc", help="print the CAN database generated from the message table")
    dbc.add_argument("-o", "--output", help="write it to this file instead of stdout (the repository's copy: "
                                            "protocol/stickslip.dbc)")
    dbc.add_argument("--node", type=int, action="append", dest="nodes",
                     help="expand for this CAN node id (repeatable; default: node 0, ids = message ids)")
    dbc.set_defaults(func=_cmd_dbc)

    doc = sub.add_parser("doc", help="print PROTOCOL.md generated from the message table")
    doc.add_argument("-o", "--output", help="write it to this file instead of stdout (the repository's copy: "
                                            "PROTOCOL.md)")
    doc.set_defaults(func=_cmd_doc)

    dec = sub.add_parser("decode", help="decode a serial frame (hex) or, with --can ID, CAN data")
    dec.add_argument("hex", nargs="*", help="bytes in hex, spaces/colons allowed (e.g. '7e 04 00 0d e8 03 00 00 ..')")
    dec.add_argument("--can", metavar="ID", help="decode as CAN data with this identifier (hex, e.g. 0x2d or 2d)")
    dec.add_argument("--extended", action="store_true",
                     help="with --can: a 29-bit extended identifier (messages 32..255: node << 8 | id; "
                          "implied by an id above 0x7FF)")
    dec.add_argument("--json", action="store_true", help="print JSON")
    dec.add_argument("--file", metavar="LOG", help="replay a monitor log as a table: CAN .asc/.blf/.log, tap .csv")
    dec.set_defaults(func=_cmd_decode)


def _write(text: str, output: str | None, default: Path) -> int:
    """Generators print to stdout unless given ``-o FILE`` (they once overwrote the
    repository's copy by default); ``default`` is only named in the help."""
    if output in (None, "-"):
        sys.stdout.write(text)
        return 0
    path = Path(output)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from exc
    print(f"wrote {path}")
    return 0


def _cmd_dbc(args: argparse.Namespace) -> int:
    from protocol.can import MAX_NODE
    from protocol.dbc import DBC_PATH, generate_dbc

    nodes = tuple(args.nodes or (0,))
    bad = [n for n in nodes if not 0 <= n <= MAX_NODE]
    if bad:
        raise CliError(f"CAN node id {bad[0]} outside [0, {MAX_NODE}]")
    return _write(generate_dbc(nodes), args.output, DBC_PATH)


def _cmd_doc(args: argparse.Namespace) -> int:
    from protocol.doc import PROTOCOL_MD_PATH, generate_protocol_md

    return _write(generate_protocol_md(), args.output, PROTOCOL_MD_PATH)


def _parse_hex(parts: list[str]) -> bytes:
    text = "".join(parts).replace(":", "").replace(" ", "").replace("_", "")
    if text.lower().startswith("0x"):
        text = text[2:]
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise CliError(f"not hex bytes: {' '.join(parts)!r}") from None


def _jsonable(v: Any) -> Any:
    if isinstance(v, Enum):
        return {"value": int(v.value), "name": v.name}
    return v


def _cmd_decode(args: argparse.Namespace) -> int:
    from protocol.can import decode_can, split_can_id
    from protocol.errors import DecodeError
    from protocol.framing import Frame, parse_frame
    from protocol.messages import Message, decode

    if args.file is not None:
        if args.hex or args.can is not None or args.json:
            raise CliError("--file replays a log: give no hex bytes, --can or --json with it")
        from host.cli.monitor import replay_command

        return replay_command(args.file)
    data = _parse_hex(args.hex)
    info: dict[str, Any] = {}
    try:
        if args.can is not None:
            try:
                arb = int(args.can, 16)
            except ValueError:
                raise CliError(f"--can: not a hex identifier: {args.can!r}") from None
            ext = bool(args.extended) or arb > 0x7FF  # a 29-bit id is extended whatever the flag says
            if not 0 <= arb <= (0x1FFFFFFF if ext else 0x7FF):
                raise CliError(f"--can: 0x{arb:x} is not a CAN identifier")
            node, msg_id = split_can_id(arb, ext)
            info.update(transport="can", can_id=arb, extended=ext, node=node, msg_id=msg_id)
            msg: Message = decode_can(arb, data, ext)
        else:
            if not data:
                raise CliError("no bytes given (a serial frame is at least 6 bytes)")
            r = parse_frame(data)
            if not isinstance(r, Frame):
                if data and data[0] != 0x7E:
                    raise CliError("not a frame: it does not start with 0x7E")
                if hasattr(r, "needed"):
                    raise CliError(f"incomplete frame: {len(data)} bytes, need {r[0]} more")
                raise CliError(f"bad frame: {r[1]}")
            if r.length != len(data):
                raise CliError(f"frame is {r.length} bytes, {len(data) - r.length} trailing bytes given")
            info.update(transport="serial", seq=r.seq, msg_id=r.msg_id, payload=r.payload.hex())
            msg = decode(r.msg_id, r.payload, r.seq)
    except DecodeError as exc:
        raise CliError(f"{exc} ({exc.code.name})") from exc
    s = msg.spec
    info.update(name=msg.name, seq=msg.seq, reliability=s.reliability.value, direction=s.direction.describe())
    if args.json:
        info["fields"] = {k: _jsonable(v) for k, v in msg.values.items()}
        print(json.dumps(info, indent=2, sort_keys=False))
        return 0
    where = f"CAN id 0x{info['can_id']:03x} node {info['node']}" if args.can is not None else f"seq {msg.seq}"
    print(f"{msg.name} (id {s.id}, {s.reliability.value}, {s.direction.describe()}), {where}")
    units = {f.name: f.unit for f in s.fields}
    for k, v in msg.values.items():
        shown = f"{type(v).__name__}.{v.name}" if isinstance(v, Enum) and v.name else repr(v)
        if isinstance(v, float):
            shown = f"{v:.12g}"
        print(f"  {k} = {shown} {units.get(k, '')}".rstrip())
    return 0
