"""Generate ``PROTOCOL.md`` from the message table, the stable codes and the parameter table.

Everything a second client needs is here, with worked hex examples computed by the codec
itself, so the document cannot drift from the code (a test compares the committed file).
"""

from __future__ import annotations

import inspect
import re
from enum import Enum, IntEnum, IntFlag
from pathlib import Path

from protocol import enums
from protocol.can import can_dlc, encode_can, is_extended
from protocol.dispatch import RECEIVES, required
from protocol.framing import CRC_CHECK, CRC_VARIANT, MAX_FRAME, MIN_FRAME, encode_frame
from protocol.messages import (
    MAX_MSG_ID,
    MESSAGES,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Field,
    Message,
    MessageSpec,
    Reliability,
    Role,
    make,
    schema_text,
)
from protocol.params import PARAMS, Param
from protocol.reliable import ReliableReceiver, RetransmitPolicy

__all__ = ["generate_protocol_md", "PROTOCOL_MD_PATH"]

PROTOCOL_MD_PATH = Path(__file__).resolve().parent.parent / "PROTOCOL.md"


def _member_docs(enum: type[Enum]) -> dict[str, str]:
    """The ``#:`` comments of an enum's members, read from its source."""
    try:
        src = inspect.getsource(enum)
    except (OSError, TypeError):
        return {}
    docs = {}
    for m in re.finditer(r"^\s+([A-Z_][A-Z0-9_]*)\s*=\s*[^#\n]+#:\s*(.*)$", src, re.M):
        docs[m.group(1)] = m.group(2).strip()
    return docs


def _enum_table(enum: type[Enum]) -> list[str]:
    docs = _member_docs(enum)
    flag = issubclass(enum, IntFlag)
    head = "| bit value | name | meaning |" if flag else "| value | name | meaning |"
    rows = [head, "|---:|---|---|"]
    for m in enum:
        assert isinstance(m, IntEnum | IntFlag)
        value = f"0x{int(m):04x}" if flag else str(int(m))
        rows.append(f"| {value} | `{m.name}` | {docs.get(str(m.name), '')} |")
    return rows


def _g(x: float) -> str:
    if x == int(x) and abs(x) < 1e16:
        return str(int(x))
    return f"{x:.10g}"


def _range(f: Field) -> tuple[str, str]:
    if f.kind == "float":
        if f.minimum is None and f.maximum is None:
            return "finite", "finite"
        return _g(f.lo), _g(f.hi)
    if f.kind in ("scaled",):
        return _g(f.lo), _g(f.hi)
    if f.kind == "bool":
        return "0", "1"
    if f.kind == "enum":
        assert f.enum is not None
        return "", f"`{f.enum.__name__}`"
    if f.kind == "flags":
        assert f.enum is not None
        return "0", f"`{f.enum.__name__}` bits (mask 0x{f.raw_range()[1]:x})"
    lo, hi = f.raw_range()
    return str(lo), str(hi)


def _hex(data: bytes) -> str:
    return data.hex(" ")


def _message_section(m: MessageSpec) -> list[str]:
    out = [f"### {m.id} `{m.name}`", ""]
    facts = [
        f"direction: {m.direction.describe()}",
        f"class: {m.reliability.value}",
        f"payload: {m.size} bytes",
        f"CAN data length: {can_dlc(m.id)}",
    ]
    if m.replies:
        facts.append("replies: " + ", ".join(f"`{r}`" for r in m.replies))
    if m.direction.simulation_only:
        facts.append("**simulation only** (a real board need not implement it; the firmware never uses it)")
    out.append(m.doc)
    out.append("")
    out.append("; ".join(facts) + ".")
    out.append("")
    if not m.fields:
        out.append("No fields (empty payload).")
        out.append("")
        return out
    out.append("| byte.bit | field | type | unit | scale | min | max | meaning |")
    out.append("|---|---|---|---|---|---|---|---|")
    for f, bit in zip(m.fields, m.bit_offsets(), strict=True):
        lo, hi = _range(f)
        pos = f"{bit // 8}" if bit % 8 == 0 and not f.is_bitfield else f"{bit // 8}.{bit % 8}"
        scale = "" if f.kind not in ("scaled",) else f"{f.scale:g}"
        out.append(f"| {pos} | `{f.name}` | {f.type} | {f.unit} | {scale} | {lo} | {hi} | {f.doc} |")
    out.append("")
    return out


def _examples() -> list[str]:
    me = make("IDENTIFY", protocol_version=PROTOCOL_VERSION, schema_hash=SCHEMA_HASH, role=Role.HOST, node_id=0)
    cases: list[tuple[str, Message]] = [
        ("host -> firmware: IDENTIFY (request seq 1)", me.with_seq(1)),
        ("host -> firmware: MOVE_ABS to +100 nm (command seq 0)", make("MOVE_ABS", position=100e-9)),
        ("firmware -> host: ACK of that command", make("ACK", ref_seq=0, ref_id=13)),
        ("host -> firmware: STOP (command seq 1, empty payload)", make("STOP", seq=1)),
        ("host -> firmware: SET_PARAM info.tick_hz = 5000 Hz, a read-only parameter (command seq 2)",
         make("SET_PARAM", seq=2, param_id=60, value=5000.0)),
        ("firmware -> host: its answer, NACK of seq 2, READ_ONLY (field index 255: the write as a whole; "
         "tests/test_protocol_artifacts.py checks that the firmware sends exactly this)",
         make("NACK", seq=2, ref_seq=2, ref_id=23, error=enums.ErrorCode.READ_ONLY, field_index=255)),
        ("firmware -> board: DRIVE_DC -12.5 V over 50 us (stream seq 7)",
         make("DRIVE_DC", seq=7, volts=-12.5, ramp_time=50e-6)),
        ("firmware -> board: ADVANCE to t = 1 ms (request seq 3)", make("ADVANCE", seq=3, time_ns=1_000_000)),
        ("board -> firmware: BOARD_SAMPLE, 81 counts, 12.345 V, 3 periods run, valid, generator RUNNING, "
         "index bit 1 (reply seq 3)",
         make("BOARD_SAMPLE", seq=3, counts=81, voltage=12.345, periods=3, valid=True, generator=2, faults=0,
              index=True)),
        ("host -> firmware: SESSION with token 0123456789ab, request CONTROL (command seq 3; an extended "
         "CAN id)", make("SESSION", seq=3, token_lo=0x456789AB, token_hi=0x0123, request=enums.SessionRequest.CONTROL)),
        ("firmware -> host: SESSION_STATE before the ACK: controller, not engineering, GRANTED, 2 clients",
         make("SESSION_STATE", access=enums.Access.CONTROLLER, engineering=0, reason=enums.SessionReason.GRANTED,
              clients=2)),
    ]
    out = [
        "Each example gives the message, then the serial frame (`7E LEN SEQ ID payload CRC_lo CRC_hi`),",
        "then the CAN frame for node 1 (`id#data`).",
        "",
    ]
    for title, msg in cases:
        s = msg.spec
        payload = s.encode(msg.values)
        frame = encode_frame(msg.seq, s.id, payload)
        arb, data = encode_can(msg, node=1)
        can_text = f"{arb:08X}" if is_extended(s.id) else f"{arb:03X}"
        out += [
            f"* {title}: `{msg}`",
            f"  * payload: `{_hex(payload) or '(empty)'}`",
            f"  * serial: `{_hex(frame)}`",
            f"  * CAN: `{can_text}#{data.hex().upper()}`",
        ]
    out.append("")
    return out


def _param_table() -> list[str]:
    rows = [
        "| id | name | unit | kind | min | max | default | writable | safe range | meaning |",
        "|---:|---|---|---|---|---|---|---|---|---|",
    ]
    for p in sorted(PARAMS.values(), key=lambda p: p.id):
        doc = p.doc + (f" (choices: {', '.join(f'{i}={c}' for i, c in enumerate(p.choices))})" if p.choices else "")
        rows.append(
            f"| {p.id} | `{p.name}` | {p.unit} | {p.kind} | {_g(p.minimum)} | {_g(p.maximum)} | "
            f"{_g(p.default)} | {'yes' if p.writable else 'no'} | {_safe(p)} | {doc} |"
        )
    return rows


def _safe(p: Param) -> str:
    if not p.guarded:
        return "all"
    lo = _g(p.safe_minimum if p.safe_minimum is not None else p.minimum)
    hi = _g(p.safe_maximum if p.safe_maximum is not None else p.maximum)
    return f"[{lo}, {hi}]: {p.safe_reason}"


def _free_ids() -> str:
    free = [str(i) for i in range(MAX_MSG_ID + 1) if i not in {m.id for m in MESSAGES}]
    return f"{', '.join(free)} {'is' if len(free) == 1 else 'are'} free" if free else "all are taken"


def generate_protocol_md() -> str:
    """The complete PROTOCOL.md text (deterministic)."""
    pol = RetransmitPolicy()
    hist = ReliableReceiver().history
    summary = ["| id | name | direction | class | bytes | replies |", "|---:|---|---|---|---:|---|"]
    for m in MESSAGES:
        summary.append(
            f"| {m.id} | [`{m.name}`](#{m.id}-{m.name.lower()}) | {m.direction.describe()}"
            f"{' (simulation only)' if m.direction.simulation_only else ''} | "
            f"{m.reliability.value} | {m.size} | {', '.join(m.replies)} |"
        )
    lines = [
        "# stickslip wire protocol",
        "",
        "<!-- Generated by `stickslip protocol doc -o PROTOCOL.md` from protocol/messages.py, protocol/enums.py and",
        "     protocol/params.py. Do not edit: a test fails when this file is stale. -->",
        "",
        f"Protocol version **{PROTOCOL_VERSION}**, schema hash **0x{SCHEMA_HASH:08x}**.",
        "",
        "Three parties talk: the **host** (CLI, Python client), the **firmware** (the controller) and",
        "the **board** (the driver board: amplifier, sawtooth generator, interferometer). The host",
        "commands the firmware; the firmware commands the board. Each pair talks over its own link:",
        "a byte stream (serial port, pty, TCP) with the framing below, or a CAN bus with one message",
        "per frame. The *commander* is the host (towards the firmware) or the firmware (towards the",
        "board); the *device* is the other end.",
        "",
        "A fourth party exists only in simulation: an **observer** (a judge or test on the host side)",
        "connects to the virtual board's own observer port and receives its ground truth",
        "(`BOARD_TRUTH`, the true body position), on which closed-loop figures are judged, and on the",
        "wall clock `BOARD_SILENCE` (how long the firmware's commands were missing: a judge extends a",
        "segment's timeout by the silent time within it). Messages",
        "to it are marked *simulation only*: a real board need not implement them and the firmware",
        "never sends or receives them. The observer identifies itself with `IDENTIFY` (role host) as",
        "a commander does; it sends nothing else.",
        "",
        "## 1. Encoding of fields",
        "",
        "* All multi-byte values are **little endian**; fields follow each other without padding.",
        "* Integer types `u8 i8 u16 i16 u32 i32 u64 i64` (two's complement), `f32` (IEEE 754 binary32),",
        "  and bit fields `b1` (bool) / `uN` (N < 8 bits, unsigned) packed from the least significant",
        "  bit of one byte upwards (byte.bit positions in the tables).",
        "* A fixed-point field carries `raw = round(value / scale)`; the receiver computes",
        "  `value = raw * scale`. Positions are `i32` with scale 1e-10 m (0.1 nm), range +-0.2 m.",
        "* Ranges are part of the contract: a sender must not send, and a receiver refuses with",
        "  NACK `OUT_OF_RANGE` (and the field index), a value outside `[min, max]`, an enum value",
        "  not listed, or flag bits not defined. Nothing of a refused command is applied.",
        "* Every payload is at most 8 bytes (one classic CAN frame); COMMAND payloads at most 7.",
        "",
        "## 2. Serial framing",
        "",
        "```",
        "+------+-----+-----+--------+-----------------+--------+--------+",
        "| 0x7E | LEN | SEQ | MSG_ID | PAYLOAD (LEN B) | CRC lo | CRC hi |",
        "+------+-----+-----+--------+-----------------+--------+--------+",
        "```",
        "",
        "* `0x7E` starts a frame. It is **not** escaped: payload and CRC bytes may equal 0x7E.",
        f"* `LEN` is the payload length, 0..8; a frame is therefore {MIN_FRAME}..{MAX_FRAME} bytes"
        f" (maximum frame size {MAX_FRAME}).",
        f"* `SEQ` is the sequence number (section 4), `MSG_ID` the message id (0..{MAX_MSG_ID}).",
        f"* `CRC` is **CRC-16/MCRF4XX** (crcmod name `'{CRC_VARIANT}'`): polynomial 0x1021 reflected,",
        f"  initial value 0xFFFF, no final XOR, check value 0x{CRC_CHECK:04X} for the ASCII bytes",
        "  `123456789`. It covers `LEN`, `SEQ`, `MSG_ID` and the payload (not the 0x7E), and is sent",
        "  low byte first. It is the CRC of MAVLink and of Klipper.",
        "* **Receiving:** look at the first buffered byte. Not 0x7E: drop bytes up to the next 0x7E.",
        "  0x7E: wait for `LEN`; `LEN` > 8: bad; wait for the whole frame; CRC mismatch: bad. For a",
        "  bad candidate drop the 0x7E and everything up to the next 0x7E *after* it, and retry",
        "  there (never skip past the candidate's claimed end: a real frame may start inside it).",
        "  A valid frame is then decoded: unknown `MSG_ID` -> NACK `UNKNOWN_MESSAGE`, `LEN` not the",
        "  message's payload size -> NACK `BAD_LENGTH`.",
        "* Write each frame with one write call (TCP: one segment; set TCP_NODELAY on both ends).",
        "  Put ptys in raw mode before any traffic.",
        "",
        "## 3. CAN mapping",
        "",
        "* Classic CAN. Messages 0..31: standard 11-bit identifiers `id = node_id << 5 | msg_id`",
        "  (node 0..63). Messages 32..255 (the 5-bit space is full: the session messages and",
        "  later additions): 29-bit extended identifiers `id = node_id << 8 | msg_id`; the IDE",
        "  bit tells the two kinds apart, so they never collide. A receiver takes both kinds for",
        "  its node and decodes a message id of 32 or more only from an extended frame (and 0..31",
        "  only from a standard one); anything else is an unknown message.",
        "  The node id is always the device's: the commander addresses device N with N's ids and",
        "  device N answers with its own. Every message has a fixed direction, so each identifier",
        "  has exactly one transmitter.",
        "* Data = the payload, then for **COMMAND** messages one sequence byte (data length =",
        "  payload + 1). Other messages carry no sequence number on CAN: their replies are",
        "  matched by message id, and the device's ACK/NACK echo the command's sequence byte.",
        "* `protocol/stickslip.dbc` describes every message for node 0 (frame id = message id;",
        "  extended frames with bit 31 set, the DBC convention); OR in `node << 5` (standard) or",
        "  `node << 8` (extended) for other nodes.",
        "",
        "## 4. Reliability and sequence numbers",
        "",
        "| class | acknowledged | retransmitted | `SEQ` |",
        "|---|---|---|---|",
        "| command | ACK / NACK | yes, by the commander | command counter: 0, 1, ... 255, 0, ... without gaps |",
        "| request | by its replies (or NACK) | repeated by the requester | requester's choice; replies and NACK echo it |",
        "| stream | no (a refused one is NACKed) | no: sent on every change and refreshed (the firmware: every 1 ms), latest wins | free-running, informative |",
        "| reply | no | no | echoes the request's or command's `SEQ` |",
        "| telemetry | no | no | free-running, informative |",
        "",
        "Commands (go-back-N, as Klipper):",
        "",
        f"* The commander keeps at most {pol.window} commands unacknowledged. When the oldest has",
        "  waited the retransmission timeout (RTO) it resends every unacknowledged command, in",
        "  order, and doubles the RTO (up to 64x). After",
        f"  {pol.max_retries} resends of one command it declares the link dead.",
        "* RTO: as TCP (RFC 6298): `srtt`, `rttvar` with gains 1/8 and 1/4, `rto = srtt + 4 rttvar`",
        f"  clamped to [{pol.rto_min * 1e3:g} ms, {pol.rto_max:g} s], {pol.rto_initial * 1e3:g} ms before the"
        " first measurement;",
        "  round trips of retransmitted commands are not measured (Karn).",
        "* Every command frame that arrives intact (CRC or CAN checked) with the next expected",
        "  `SEQ` consumes that `SEQ` and gets exactly one ACK or NACK: executed and acknowledged,",
        "  refused on execution, **or refused before execution** (`BAD_LENGTH`, `OUT_OF_RANGE`",
        "  with the field index). A frame with an unknown message id and the expected `SEQ` is",
        "  NACKed `UNKNOWN_MESSAGE` and consumes it too (it may have been meant as a command).",
        f"* A command whose `SEQ` *and message id* are one of the last {hist} answered is a",
        "  duplicate (its answer was lost): the device resends the stored ACK/NACK and does",
        "  **not** execute it again. A command behind the expected `SEQ` that is not such a",
        "  duplicate (another command reusing an old `SEQ`) is NACKed `BAD_SEQUENCE` and not",
        "  executed. A `SEQ` ahead of the expected one (a gap: something was lost) is dropped",
        "  without an answer; the commander goes back. Before the first command of a session",
        "  (after IDENTIFY) any `SEQ` is accepted as the start.",
        "* ACK/NACK payloads carry the command's `SEQ` and message id.",
        "",
        "Requests must be idempotent (ADVANCE advances *to* a time, GET_* read). A requester",
        "repeats a request whose replies have not all arrived within its timeout (default 250 ms,",
        "3 repeats). A NACK (same `SEQ` and message id) ends the request with its error.",
        "",
        "## 5. Handshake",
        "",
        "1. The commander sends `IDENTIFY` with its protocol version, schema hash, role and node id.",
        "2. The device answers `IDENTIFY_REPLY` with its own. If the version or hash differs it",
        "   also sends `NACK SCHEMA_MISMATCH` for message id 0 and refuses every command and",
        "   request with `NACK SCHEMA_MISMATCH` until an `IDENTIFY` with matching values arrives.",
        "   Otherwise it resets its command sequence state (a new session).",
        "3. The commander refuses a device whose version or hash differs from its own",
        "   (\"peer has schema hash 0x..., ours is 0x...\").",
        "",
        "Messages 0..3 (`IDENTIFY`, `IDENTIFY_REPLY`, `ACK`, `NACK`) never change id or layout.",
        "",
        "**Schema hash:** the first 4 bytes, read big endian, of SHA-256 over the canonical text",
        "of the table: per message in id order the line `ID NAME DIRECTION_BITS CLASS REPLIES`",
        "(replies comma separated), then per field `  NAME TYPE SCALE MIN MAX ENUM` (Python",
        "`repr` of the float scale and bounds, `-` if no enum), each line ending in `\\n`.",
        "The canonical text of this table, whole (a second implementation hashes its own table's",
        "text and compares it with this one line by line; `tests/test_protocol_artifacts.py`",
        "rebuilds the hash from this block and the tables of §7 alone):",
        "",
        "```text",
        *schema_text().splitlines(),
        "```",
        "",
        "Direction bits: host->fw 1, fw->host 2, fw->board 4, board->fw 8, board->observer 16"
        " (simulation only).",
        "",
        "### What a second client must know",
        "",
        "* The firmware powers up in mode `IDLE` (0 V out). Moves are refused (`BAD_MODE`) until",
        "  a `SET_MODE` selects `FINE`, `COARSE` or `AUTO`; the Python client sends `SET_MODE AUTO`",
        "  before its first move.",
        "* CAN node ids (`stickslip up --can`): axis *i* has firmware node `1 + i` (hosts talk to",
        "  it) and board node `33 + i`, i.e. the board's node is the firmware's + 32. Node 0 and 63",
        "  are left free.",
        "* A message in the wrong direction (say `DRIVE_DC` sent by a host to the firmware) is",
        "  refused as if unknown: a command or request gets `NACK UNKNOWN_MESSAGE`; a stream,",
        "  telemetry or reply message is dropped without an answer.",
        "* The firmware serves each host connection's frames in the order they arrive and",
        "  answers each in turn, so a client may pipeline: the Python client sends `MOVE_ABS`",
        "  right behind `GET_STATUS` (the status is the state before the move) and then waits",
        "  for both answers, one round trip per move instead of two. On a serial or TCP link",
        "  a request's replies arrive as one write.",
        "",
        "### Sessions and access",
        "",
        "After `IDENTIFY` a host opens a **session** with `SESSION` (token, request). Each host",
        "connection has an access level (`Access`):",
        "",
        "* `NONE`: a connection to a firmware started with a token (every `stickslip up` makes a",
        "  random 48-bit one and writes it, as 12 hex digits, into its state file of mode 0600)",
        "  starts here. Only `IDENTIFY` and `SESSION` are answered; everything else is NACKed",
        "  `TOKEN_REQUIRED`. A `SESSION` with a wrong token is NACKed `TOKEN_REQUIRED` and the",
        "  connection is closed. A firmware without a token (lock-step; a bare",
        "  `stickslip firmware`) starts every connection as an observer and ignores the token.",
        "* `OBSERVER`: `GET_STATUS`, `GET_PARAM`, writes of `telemetry.*` parameters, telemetry and",
        "  heartbeats, and `STOP` / `ESTOP` (stopping is always allowed).",
        "* `CONTROLLER`: everything else (moves, `SET_MODE`, open loop, `SET_PARAM`,",
        "  `CLEAR_FAULT`). At most one connection controls. An observer's first such command",
        "  takes control if nobody holds it (`SESSION_STATE` reason `IMPLICIT`); while another",
        "  connection holds it the command is NACKed `CONTROL_HELD`. `SESSION TAKE_OVER` takes",
        "  control explicitly: the old controller gets `SESSION_STATE` reason `TAKEN_OVER` and",
        "  becomes an observer.",
        "",
        "`SESSION` requests: `OBSERVE` (present the token; a controller giving it releases",
        "control), `CONTROL`, `TAKE_OVER`, `RELEASE` (back to observer), `ENGINEERING` (a",
        "controller enters the engineering level) and `LOCK` (leaves it). The firmware answers",
        "every granted request with `SESSION_STATE` (access, engineering, reason, connected",
        "clients) and then the ACK.",
        "",
        "**A lost controller stops its move.** If the connection that commanded the running move",
        "(`MOVE_ABS`, `MOVE_REL`, `OPEN_LOOP_SAWTOOTH`, `OPEN_LOOP_STEPS`, `REFERENCE`) closes or breaks",
        "without `SESSION RELEASE`",
        "first, the firmware stops the move and holds (the host watchdog of client moves, on by",
        "default). `RELEASE` detaches a move on purpose (`stickslip move --no-wait`).",
        "",
        "**Safety parameters** (section 11, column *safe range*) are written outside their safe",
        "range only at the engineering level; otherwise NACK `LOCKED` and nothing changes. The",
        "firmware logs each unlock, and `StatusFlag.SAFETY_UNLOCKED` is set while any safety",
        "parameter is outside its safe range. Leaving the engineering level keeps the values.",
        "",
        "On a CAN host bus or a pty every frame is the same connection (the bus or the pty is",
        "the trust boundary, as on ODrive); sessions still decide who controls.",
        "",
        "### Referencing and the frame of a position",
        "",
        "The interferometer is relative: `BOARD_SAMPLE.counts` counts from wherever the stage",
        "was at power-up. Every position on the host link (`MOVE_ABS.position`, `STATUS.position`,",
        "`STATUS_TARGET.target`, `TELEMETRY*`, and parameters 40/41, the soft limits) is in the",
        "firmware's **present frame**, which `StatusFlag.REFERENCED` names:",
        "",
        "* REFERENCED clear (after power-up): positions are relative to the **power-up position**,",
        "  `counts x 1.24 nm`. Moves are allowed; the soft limits apply in this frame.",
        "* REFERENCED set: positions are relative to the **reference mark**,",
        "  `(counts - latched) x 1.24 nm`, with `latched` the count the board latched at the mark",
        "  (`BOARD_INDEX.latched`). The soft limits apply in this frame.",
        "",
        "`REFERENCE` (direction, range) finds the mark: modes `COARSE` and `AUTO` (`BAD_MODE`",
        "otherwise; the Python client switches `IDLE` to `AUTO` first, as for a move). The firmware",
        "steps (full-amplitude sawtooth at parameter 100, `reference.speed`) in the given direction",
        "(`0`: forward for `range`, then back to `range` behind the start) until",
        "`BOARD_SAMPLE.index` toggles, ends the period at 0 V, reads `BOARD_INDEX` (the third reply",
        "to `GET_BOARD_STATUS`) and changes frame in one tick: position and target jump by the",
        "offset, REFERENCED is set, `moves_done` counts it, and the axis holds where it stopped",
        "(past the mark by the search's latency, a tick and the stop: 0.2-0.6 um in lock-step at",
        "20 or 2 kHz; fine hold in `AUTO`). `STATUS.flags` has `MOVING` while it",
        "runs; moves are NACKed `BUSY` and `STOP` ends it (holding, the frame unchanged). Not found",
        "within the range: `MOVE_FAILED` with `last_error` `REFERENCE_NOT_FOUND` (a stage that does",
        "not step: `MOVE_NO_STEPS`), the frame unchanged. Soft limits do not stop the search (the",
        "range bounds it). A client that only watches can therefore tell the frame of every",
        "position it reads from the flags of the same `STATUS` (`HEARTBEAT.flags` too; `TELEMETRY`",
        "carries no flags: the change shows there as a jump by the offset); a client that commands",
        "a move should read `STATUS` after `REFERENCE` has ended (not `MOVING`), never during it.",
        "A second `REFERENCE` re-zeroes on the mark again: the latched count carries one draw of",
        "the interferometer's noise, so the zero repeats to a few counts (worst 2.3 counts over 20",
        "seeds: `benchmarks/reference_zero.py`).",
        "",
        "## 6. Timing rules",
        "",
        f"* Command retransmission: RTO {pol.rto_initial * 1e3:g} ms initially, adaptive within"
        f" [{pol.rto_min * 1e3:g} ms, {pol.rto_max:g} s],",
        f"  doubling per timeout, at most {pol.window} in flight, {pol.max_retries} resends.",
        "* Host link watchdog: if parameter 50 `watchdog.host_timeout` is non-zero and no valid",
        "  frame from the host arrives for that long, the firmware holds position and sets",
        "  `HOST_WATCHDOG`. Any valid frame feeds it; a host that has nothing to say polls",
        "  `GET_STATUS`.",
        "* Board link watchdog (firmware side): no `BOARD_SAMPLE` for parameter 51",
        "  `watchdog.board_timeout` -> fault `BOARD_WATCHDOG`, output ramped to 0 V.",
        "* Board watchdog (board side): no valid command for its timeout (0.3 s on the virtual",
        "  board; longer than the firmware's, so the firmware notices first) -> the board ramps",
        "  to 0 V within the stick limit and sets `BoardFault.WATCHDOG`. The firmware sends at",
        "  least one board command every tick in lock-step (`ADVANCE`), and on the wall clock a",
        "  `DRIVE_*` at least every 1 ms (the refresh).",
        "* Drive lease, per drive: with `DRIVE_SAWTOOTH.leased`, no period starts once the board's",
        "  completed-period count has reached `lease_end` (7 bits: read modulo 128 within +-64 of the",
        "  count; at or behind it the period in progress finishes and none follows). The generator",
        "  parks at 0 V at the period boundary (`generator` `IDLE`, no slip, no fault) until the next",
        "  `DRIVE_SAWTOOTH`, which starts a period at once. The coarse loop and the reference search",
        "  anchor `lease_end` at the count of the sample they planned from, min(f x 4 ms, periods the",
        "  remaining error or search leg needs) ahead: a late or stalled firmware, or periods run while",
        "  the drive travelled, cost speed, never a run past the target (or far past the mark); a",
        "  stall shorter than the board watchdog faults nothing.",
        "* Drive lease, board side: whatever a drive states (`leased` false: none), a sawtooth is good",
        "  for 100 periods after the last `DRIVE_*` message (`drive_lease_periods`); unrefreshed, the",
        "  board ramps the output to 0 V within the stick limit from wherever it is in the period",
        "  and sets `BoardFault.LEASE`: a dead or stalled firmware leaves at most 100 steps (18 um)",
        "  of blind travel. The firmware refreshes an unchanged drive every 1 ms. A `LEASE` bit",
        "  (late by > 100 periods) is counted (`lease_trips`) and cleared, and stepping goes on; on",
        "  `WATCHDOG` in a `BOARD_SAMPLE` it latches FAULT (`StatusFlag.BOARD_FAULT`, last_error",
        "  `BOARD_FAULT`), never resuming a move silently; `CLEAR_FAULT` also sends",
        "  `CLEAR_BOARD_FAULT`. A lost board link is `BOARD_WATCHDOG` with last_error `BOARD_LOST`;",
        "  the firmware keeps serving hosts.",
        "* `HEARTBEAT`: the firmware sends one at parameter 81 `telemetry.heartbeat_hz` (default",
        "  10 Hz, every 100 ms); the board sends one to the firmware every 100 ms of board time",
        "  (uptime = board time, mode = `BoardMode`, flags = `BoardFault` bits).",
        "* Telemetry: `TELEMETRY` immediately followed by `TELEMETRY_AUX` per sample, at",
        "  parameter 80 `telemetry.rate_hz` (default 0 = off; at most the tick rate); pair them by",
        "  `time_tag == time_us mod 256`. Unreliable: a receiver keeps the latest and counts gaps.",
        "* Ticks, lock-step: the firmware exchanges one DRIVE_* + ADVANCE/BOARD_SAMPLE with the",
        "  board per tick (20 kHz by default): the firmware's clock is the board's.",
        "* Ticks, wall clock: no tick waits on a round trip. After `IDENTIFY` the board streams",
        "  `BOARD_SAMPLE` unrequested on its own sample clock (`board --sample-hz`, default 10 kHz;",
        "  seq = a sample counter mod 256, so a reader counts lost samples), dropping samples rather",
        "  than queueing more than ~1 KB for a reader that has stalled. The firmware uses the newest",
        "  sample it holds (a tick with none new holds its output, or runs the fine loop on the held",
        "  sample's delay-compensated prediction), sends its `DRIVE_*` as soon as",
        "  the tick computed it, `DRIVE_STOP` / `CLEAR_BOARD_FAULT` without waiting for the ACK,",
        "  and asks `GET_BOARD_STATUS` without waiting (the replies re-anchor the period count when",
        "  they arrive). An `ADVANCE` ends the stream until the next `IDENTIFY`: a firmware that asks",
        "  for each sample (`firmware --board-io advance`) gets only its replies.",
        "* Live timing: `GET_TIMING` page 0 (ticks run, missed, overrun slots, number of tasks),",
        "  page 1 (lateness p50 / p99 / max in ns, control ticks without a fresh sample), page",
        "  2 + i (task i in priority order: calls, calls over the task's budget, mean and max",
        "  execution time in ns); 48-bit values. Page 0 takes a snapshot the later pages of the",
        "  same connection read, so that one reading agrees with itself.",
        "* Up to 8 host connections at once on a TCP listener (one more is closed at once); 8 host",
        "  messages per tick in all, shared equally (at least 2 per connection).",
        "* Wrapping counters (`periods`, `clamp_count`, ...) are compared modulo their width.",
        "",
        "### The sawtooth generator on the wire (`BOARD_SAMPLE.generator`, `.periods`)",
        "",
        "* `IDLE`: no period in progress (DC output, or a sawtooth parked at 0 V by f = 0,",
        "  U = 0 or its drive's `lease_end`). `PRE_RAMP`: a `DRIVE_SAWTOOTH` arrived while the output was at a DC level other",
        "  than 0 V; the board ramps it to 0 V below the stick limit and **no period has run**.",
        "  `RUNNING`: a period is in progress and another will follow; parameters sent now take",
        "  effect when it ends (at 0 V). `FINISHING`: a `DRIVE_STOP` arrived during a period; that",
        "  period completes, then the generator is `IDLE` at 0 V.",
        "* `periods` counts periods that ran to their end at 0 V (a whole rise and fall), modulo",
        "  256; `BOARD_COUNTERS.period_count` is the same count, modulo 2^32. The count moves at",
        "  the instant of a period's end, so a sample taken after a boundary includes it. A",
        "  receiver unwraps `periods` by differences modulo 256 while samples come less than",
        "  256 periods apart (12.8 ms at 20 kHz), and re-anchors on `period_count` after longer",
        "  gaps (the firmware: after 5 ms without a sample and every 100 ms).",
        "* A controller books the step of a period only while `generator` is `RUNNING` or",
        "  `FINISHING` (a period is in progress) and counts it as run when `periods` moves. A",
        "  `PRE_RAMP` sample means no step yet: booking one then was the supervisor bug of",
        "  issue 9.",
        "* `generator` replaces the older `sawtooth_active` bit (active = not `IDLE`); the slip",
        "  count moved from the sample to `BOARD_COUNTERS.slip_count` (a real board cannot sense",
        "  slips; the virtual board reports its emulated ones there, and the firmware only",
        "  counts them).",
        "",
        "## 7. Messages",
        "",
        *summary,
        "",
        "What each receiving end must handle (derived from the table by `protocol/dispatch.py`;",
        "everything else that arrives is the handshake, an ACK/NACK or the reply to a request the",
        "receiver sent itself). A device answers a command or request it has no handler for with",
        "NACK `UNKNOWN_MESSAGE`; a second client (host role) must at least take the telemetry and",
        "heartbeat messages listed, or ignore them explicitly.",
        "",
        "| receiver | listens to | must handle |",
        "|---|---|---|",
        *(f"| {role} | {direction.describe()} | {', '.join(f'`{n}`' for n in sorted(required(direction)))} |"
          for role, direction in RECEIVES.items()),
        "",
    ]
    for m in MESSAGES:
        lines += _message_section(m)
    lines += ["## 8. Worked examples", "", *_examples()]
    lines += ["## 9. Error codes (`ErrorCode`)", "", *_enum_table(enums.ErrorCode), ""]
    lines += ["## 10. Enumerations", ""]
    for enum in (Role, enums.Mode, enums.StatusFlag, enums.BoardMode, enums.GeneratorState, enums.BoardFault,
                 enums.SessionRequest, enums.Access, enums.SessionReason, enums.TimingItem, enums.TimingTask):
        lines += [f"### `{enum.__name__}`", "", (enum.__doc__ or "").strip().splitlines()[0], ""]
        lines += _enum_table(enum)
        lines.append("")
    lines += [
        "## 11. Parameters (GET_PARAM / SET_PARAM)",
        "",
        "Values travel as f32 in the unit shown. Writes are validated against this table:",
        "unknown id -> NACK `UNKNOWN_PARAM`, not writable -> `READ_ONLY`, outside [min, max] or",
        "not an integer for int/bool/enum kinds -> `OUT_OF_RANGE`; a safety parameter outside its",
        "safe range without the engineering level -> `LOCKED` (section 5, Sessions and access).",
        "",
        *_param_table(),
        "",
        f"Message ids 0..{MAX_MSG_ID} are available; " + _free_ids() + ".",
        "",
    ]
    assert all(m.reliability in Reliability for m in MESSAGES)
    return "\n".join(lines)
