"""``stickslip monitor`` (issue 12 item 5): the CAN listener on a lock-step CanStack, the
TCP tap (bit-for-bit relay, problems shown), log round trips (.asc/.blf/.log, tap CSV),
cantools parity, and the CLI's refusals."""

from __future__ import annotations

import contextlib
import itertools
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from enum import Enum
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from host.cli import main
from host.client import Positioner
from host.monitor import CanMonitor, Row, SeqTracker, TablePrinter, Tap, TapCsvWriter, replay
from host.monitor.logs import read_tap_csv
from host.stack.can_stack import CanStack
from host.stack.processes import Stack
from protocol.can import decode_can
from protocol.dbc import DBC_PATH
from protocol.enums import ErrorCode, Mode
from protocol.framing import encode_frame
from protocol.messages import Reliability, make

_channels = itertools.count()


def _channel() -> str:
    return f"stickslip-monitor-{os.getpid()}-{next(_channels)}"


def _frame(name: str, seq: int, **values: Any) -> bytes:
    m = make(name, seq=seq, **values)
    assert m.payload is not None
    return encode_frame(seq, m.id, m.payload)


# ---------------------------------------------------------------------- sequence checks
def test_seq_tracker_gaps_duplicates_retransmits_and_wrap() -> None:
    t = SeqTracker()
    seen = [t.check(s) for s in (254, 255, 0, 1, 1, 4, 2, 3, 4, 5)]
    assert seen == ["", "", "", "", "duplicate seq 1", "gap: expected seq 2, 2 missing", "retransmit seq 2",
                    "retransmit seq 3", "retransmit seq 4", ""]
    t.reset()
    assert t.check(17) == ""  # a new session starts anywhere


# ---------------------------------------------------------------------- CAN
def _resend(row: Row) -> bool:
    return row.problem.startswith(("duplicate seq", "retransmit seq"))


def _plain(values: dict[str, Any]) -> dict[str, Any]:
    return {k: int(v.value) if isinstance(v, Enum) else int(v) if isinstance(v, bool) else v
            for k, v in values.items()}


def test_can_monitor_sees_a_lockstep_move_logs_round_trip_and_cantools_agrees(tmp_path: Path) -> None:
    ch = _channel()
    logs = [tmp_path / f"run{ext}" for ext in (".blf", ".asc", ".log")]
    seen: list[list[Row]] = [[] for _ in logs]  # what each monitor showed live, in its order
    live = seen[0]
    buses = [can.Bus(interface="virtual", channel=ch) for _ in logs]  # before the stack: all see every frame
    monitors = [CanMonitor(bus, log=path, sinks=[rows.append])
                for bus, path, rows in zip(buses, logs, seen, strict=True)]
    with CanStack(f"virtual:{ch}", lockstep=True, seed=1) as stack:
        try:
            with stack.positioner(0) as p:
                st = p.move_to("250nm").wait(20)
            stack.stop()
            for m in monitors:
                m.drain(quiet_s=0.1)
        finally:
            for m in monitors:
                m.close()
    assert abs(st.position_m - 250e-9) <= 5e-9
    # a busy machine may make the host resend a command (its RTO is wall time): shown, not wrong
    assert not [r for r in live if r.problem and not _resend(r)], [r for r in live if r.problem][:3]
    assert monitors[0].frames == monitors[1].frames == monitors[2].frames == len(live) > 200
    # python-can's virtual bus fans a frame out to its receivers one queue at a time, without a
    # lock: when the host and the firmware send at once, two receivers may see the two frames in
    # opposite orders (CI: a GET_STATUS and an ADVANCE swapped in the .log monitor). A real bus
    # orders frames once; here each sender's own order holds, and every monitor sees every frame.
    assert all(sorted(r.key() for r in rows) == sorted(r.key() for r in live) for rows in seen)
    for rows in seen:
        for sender in {r.link for r in live}:
            assert [r.key() for r in rows if r.link == sender] == [r.key() for r in live if r.link == sender]
    by_name: dict[str, list[Row]] = {}
    for r in live:
        by_name.setdefault(r.name, []).append(r)
    move = by_name["MOVE_ABS"][0]
    assert move.link == "1:02D" and move.direction == "host>fw" and move.fields == "position=2.5e-07 m"
    assert move.data[:4] == (2500).to_bytes(4, "little", signed=True) and move.seq == move.data[4]
    acks = [r for r in by_name["ACK"] if r.link == "1:022" and r.fields == f"ref_seq={move.seq}, ref_id=13"]
    assert len(acks) >= 1 and live.index(acks[0]) > live.index(move)
    session = by_name["SESSION"][0]  # message 32: a 29-bit identifier node << 8 | 32
    assert session.link == "1:00000120" and session.fields.endswith("request=OBSERVE")
    assert {r.link for r in by_name["SESSION_STATE"]} == {"1:00000121"}
    # every sample the firmware received crossed the bus and was shown: counted in its own
    # ticks, not the wall's (a loaded machine runs fewer lock-step ticks per wall second, and
    # the shutdown ramp ends as soon as the board shows 0 V)
    counters = stack.firmware(0).status().counters
    samples, advances = len(by_name["BOARD_SAMPLE"]), len(by_name["ADVANCE"])
    print(f"FIGURE CAN monitor: {counters.ticks} ticks, {samples} BOARD_SAMPLE, {advances} ADVANCE")
    assert {r.link for r in by_name["ADVANCE"]} == {"33:428"} and {r.link for r in by_name["BOARD_SAMPLE"]} == {"33:429"}
    assert counters.ticks >= 20  # a fine step and its 0.2 ms on-target dwell: > 1 ms at 20 kHz
    assert counters.ticks - counters.board_timeouts <= samples <= advances, (counters, samples, advances)

    # every log replays to the rows its monitor showed, in its order, at the same relative times
    for path, shown in zip(logs, seen, strict=True):
        rows = list(replay(path))
        assert [r.key() for r in rows] == [r.key() for r in shown], path.suffix
        t0, r0 = shown[0].time, rows[0].time
        assert max(abs((a.time - t0) - (b.time - r0)) for a, b in zip(shown, rows, strict=True)) < 2e-6

    # cantools with our DBC decodes every logged frame as our codec does
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    with can.LogReader(str(logs[0])) as reader:
        frames = list(reader)
    names = set()
    for f in frames:
        ext = bool(f.is_extended_id)
        ours = decode_can(f.arbitration_id, bytes(f.data), ext)
        msg_id = f.arbitration_id & (0xFF if ext else 0x1F)
        theirs = db.get_message_by_frame_id(msg_id, force_extended_id=ext).decode(
            bytes(f.data), decode_choices=False, scaling=True)
        expected = _plain(dict(ours.values))
        if ours.spec.reliability is Reliability.COMMAND:
            expected["seq"] = ours.seq
        assert theirs == pytest.approx(expected), (ours.name, f)
        names.add(ours.name)
    assert {"MOVE_ABS", "SESSION", "SESSION_STATE", "ACK", "STATUS", "ADVANCE", "BOARD_SAMPLE"} <= names


def test_can_monitor_marks_unknown_ids_bad_lengths_and_nacks() -> None:
    ch = _channel()
    rows: list[Row] = []
    with can.Bus(interface="virtual", channel=ch) as sender, \
            CanMonitor(can.Bus(interface="virtual", channel=ch), sinks=[rows.append]) as mon:
        nack = make("NACK", ref_seq=4, ref_id=13, error=ErrorCode.SOFT_LIMIT, field_index=0)
        assert nack.payload is not None
        for arb, data, ext in ((1 << 5 | 13, b"\x01\x02\x03\x04\x05", True),  # id 13 in an extended frame
                               (1 << 5 | 13, b"\x01\x02", False),  # MOVE_ABS, 2 bytes
                               (1 << 5 | 3, nack.payload, False),
                               (1 << 5 | 13, b"\x10\x00\x00\x00\x07", False),
                               (1 << 5 | 13, b"\x10\x00\x00\x00\x09", False)):
            sender.send(can.Message(arbitration_id=arb, data=data, is_extended_id=ext))
        mon.drain(quiet_s=0.05)
    assert [r.problem.split(":")[0] for r in rows] == [
        "UNKNOWN_MESSAGE", "BAD_LENGTH", "NACK SOFT_LIMIT (seq 4, id 13)", "", "gap"]
    assert rows[4].problem == "gap: expected seq 8, 1 missing"
    text = TablePrinter(_Sink(), colour=False).format(rows[1])
    assert "MOVE_ABS" in text and "!! BAD_LENGTH" in text


class _Sink:
    def __init__(self) -> None:
        self.text = ""

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass


def test_cli_monitors_a_can_channel_and_replays_its_candump_log(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    ch = _channel()
    log = tmp_path / "cli.log"
    with CanStack(f"virtual:{ch}", lockstep=True):
        assert main(["monitor", f"can:virtual:{ch}", "--count", "40", "--duration", "20", "--log", str(log),
                     "--colour", "never"]) == 0
    live = capsys.readouterr()
    assert main(["protocol", "decode", "--file", str(log)]) == 0
    replayed = capsys.readouterr()
    lines, again = live.out.splitlines(), replayed.out.splitlines()
    assert lines[0].split() == ["time/s", "link", "direction", "seq", "message", "fields"]
    assert len(lines) == len(again) == 41 and "40 rows" in live.err and "40 rows" in replayed.err
    assert [line[14:] for line in lines] == [line[14:] for line in again]  # all but the time column


# ---------------------------------------------------------------------- TCP tap
def _until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


@contextlib.contextmanager
def _recording_server(reply: bytes) -> Iterator[tuple[int, bytearray]]:
    """A loopback TCP server: sends ``reply`` to its one client and records what it gets."""
    got = bytearray()
    srv = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.sendall(reply)
            while data := conn.recv(4096):
                got.extend(data)

    t = threading.Thread(target=serve, name="recording-server", daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1], got
    finally:
        t.join(5)
        srv.close()


def test_tap_relays_bit_for_bit_and_shows_every_problem(tmp_path: Path) -> None:
    good = [_frame("SET_MODE", 0, mode=Mode.AUTO), _frame("MOVE_ABS", 1, position=1e-6)]
    bad_crc = bytearray(_frame("MOVE_REL", 2, distance=2e-7))
    bad_crc[-1] ^= 0x40  # an injected CRC error
    sent = b"".join((*good, b"\x00\x11", bytes(bad_crc), _frame("STOP", 2), _frame("STOP", 2),
                     _frame("ESTOP", 5), encode_frame(6, 99, b"\x01"), encode_frame(7, 13, b"\x01\x02")))
    reply = _frame("ACK", 1, ref_seq=1, ref_id=13) + _frame(
        "NACK", 2, ref_seq=2, ref_id=15, error=ErrorCode.BAD_MODE, field_index=0)
    rows: list[Row] = []
    csv_path = tmp_path / "tap.csv"
    with _recording_server(reply) as (port, got), TapCsvWriter(csv_path) as log, \
            Tap(f"socket://127.0.0.1:{port}", sinks=[rows.append, log]) as tap:
        with socket.create_connection(("127.0.0.1", tap.port)) as client:
            for i in range(0, len(sent), 7):  # in pieces: frames cross chunk boundaries
                client.sendall(sent[i:i + 7])
            back = b""
            while len(back) < len(reply):
                back += client.recv(4096)
            client.shutdown(socket.SHUT_WR)
            assert client.recv(10) == b""  # the tap closes our end when the server's ends
        assert tap.drain()
        assert tap.stats.bytes_to_device == len(sent) and tap.stats.bytes_from_device == len(reply)
    assert bytes(got) == sent and back == reply  # unchanged, both ways
    to_dev = [r for r in rows if r.direction == "host>fw"]
    assert b"".join(r.data for r in to_dev) == sent  # every byte is in exactly one row
    assert [(r.name, r.problem.split(":")[0]) for r in to_dev] == [
        ("SET_MODE", ""), ("MOVE_ABS", ""), ("?", "2 junk bytes"), ("?", "CRC mismatch"), ("STOP", ""),
        ("STOP", "duplicate seq 2"), ("ESTOP", "gap"), ("id 99", "UNKNOWN_MESSAGE"), ("MOVE_ABS", "BAD_LENGTH")]
    assert to_dev[1].fields == "position=1e-06 m" and to_dev[1].link == "tcp#1"
    assert to_dev[6].problem == "gap: expected seq 3, 2 missing"
    from_dev = [r for r in rows if r.direction == "fw>host"]
    assert [r.fields for r in from_dev] == ["ref_seq=1, ref_id=13", "ref_seq=2, ref_id=15, error=BAD_MODE, field_index=0"]
    assert from_dev[1].problem == "NACK BAD_MODE (seq 2, id 15)"
    # the CSV replays to the same rows
    again = list(read_tap_csv(csv_path))
    assert [r.key() for r in again] == [r.key() for r in rows]
    assert [round(r.time, 6) for r in again] == [round(r.time, 6) for r in rows]


def test_tap_between_a_positioner_and_the_firmware_processes() -> None:
    """Positioner -> tap A -> tap B -> firmware: B receives exactly what A received, both
    ways, the token's SESSION passes, and a frame with a bad CRC shows up on its own."""
    a_rows: list[Row] = []
    b_rows: list[Row] = []
    with Stack(lockstep=True, seed=2) as stack, Tap(stack.host_url, sinks=[b_rows.append]) as tap_b, \
            Tap(tap_b.url, sinks=[a_rows.append]) as tap_a:
        with Positioner(tap_a.url, token=stack.token) as p:
            st = p.move_to("300nm").wait(20)
            assert abs(st.position_m - 300e-9) <= 5e-9
        with socket.create_connection(("127.0.0.1", tap_a.port)) as raw:
            frame = bytearray(_frame("GET_STATUS", 9))
            frame[-2] ^= 0xFF
            raw.sendall(bytes(frame))
            _until(lambda: any(r.link == "tcp#2" for r in a_rows) and tap_b.stats.bytes_to_device
                   == tap_a.stats.bytes_to_device)
        assert tap_a.drain() and tap_b.drain()
    for direction in ("host>fw", "fw>host"):
        a = b"".join(r.data for r in a_rows if r.direction == direction)
        b = b"".join(r.data for r in b_rows if r.direction == direction)
        assert a == b and len(a) > 60, direction
    names = [r.name for r in a_rows if r.link == "tcp#1"]
    assert names[0] == "IDENTIFY" and {"IDENTIFY_REPLY", "SESSION", "MOVE_ABS"} <= set(names)
    move = [r for r in a_rows if r.name == "MOVE_ABS"][0]
    assert move.fields == "position=3e-07 m" and not move.problem
    assert [r.problem for r in a_rows if r.link == "tcp#2"] == ["CRC mismatch"]
    # a busy machine may make the client resend (its RTO is wall time): shown, not wrong
    assert not [r for r in a_rows if r.problem and r.link == "tcp#1" and not _resend(r)]


# ---------------------------------------------------------------------- CLI refusals
@pytest.mark.parametrize("argv, message", [
    (["monitor"], "give a source"),
    (["monitor", "socket://127.0.0.1:7700"], "cannot be sniffed"),
    (["monitor", "can:virtual"], "can:INTERFACE:CHANNEL"),
    (["monitor", "can:virtual:x?node=1"], "every node"),
    (["monitor", "can:udp_multicast:239.0.0.1"], "udp_multicast"),
    (["monitor", "can:virtual:x", "--log", "x.txt"], ".asc, .blf, .log"),
    (["monitor", "--tap", "0", "--to", "/dev/pts/3"], "socket://HOST:PORT"),
    (["monitor", "--tap", "70000", "--to", "socket://127.0.0.1:1"], "outside"),
    (["monitor", "--tap", "0", "--to", "socket://127.0.0.1:1", "--log", "x.blf"], "CSV"),
    (["monitor", "--to", "socket://127.0.0.1:1"], "needs --tap"),
    (["monitor", "can:virtual:x", "--duration", "0"], "--duration"),
    (["protocol", "decode", "--file", "/nonexistent/x.blf"], "no such log"),
    (["protocol", "decode", "--file", "x.pcap", "7e"], "give no hex"),
])
def test_cli_bad_input_is_one_line_and_exit_2(argv: list[str], message: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_replay_refuses_unknown_formats_and_damaged_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.pcap").write_bytes(b"")
    (tmp_path / "bad.csv").write_text("time,direction\n")
    for name, message in (("x.pcap", "unknown log format"), ("bad.csv", "not a stickslip tap log")):
        assert main(["protocol", "decode", "--file", str(tmp_path / name)]) == 2
        assert message in capsys.readouterr().err


def test_readme_example_tap_in_front_of_a_stack() -> None:
    """The README's monitor example, as written there (the table to a string here)."""
    import io

    out = io.StringIO()
    # --- README
    from host.client import Positioner
    from host.monitor import TablePrinter, Tap
    from host.stack.processes import Stack

    with Stack(lockstep=True) as stack, Tap(stack.host_url, sinks=[TablePrinter(out)]) as tap:
        with Positioner(tap.url, token=stack.token) as axis:  # the client talks to the tap
            axis.move_to("200nm").wait(10)
        tap.drain()
    # ---
    lines = out.getvalue().splitlines()
    assert lines[0].split()[:3] == ["time/s", "link", "direction"]
    assert any("MOVE_ABS" in line and "position=2e-07 m" in line for line in lines)
    assert not [line for line in lines if "!!" in line and "seq" not in line]  # resends aside


def test_cli_tap_relays_prints_and_logs_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a free port for the tap (the CLI prints it, but on stderr)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sent = _frame("SET_MODE", 4, mode=Mode.AUTO) + _frame("MOVE_ABS", 5, position=-3e-6) + _frame("STOP", 7)
    log = tmp_path / "cli.csv"
    result: list[int] = []
    with _recording_server(b"") as (up_port, got):
        cli = threading.Thread(target=lambda: result.append(main(
            ["monitor", "--tap", str(port), "--to", f"socket://127.0.0.1:{up_port}", "--count", "3",
             "--duration", "20", "--log", str(log), "--colour", "never"])), name="cli-monitor")
        cli.start()
        deadline = time.monotonic() + 10
        while True:
            try:
                client = socket.create_connection(("127.0.0.1", port))
                break
            except ConnectionRefusedError:
                assert time.monotonic() < deadline
                time.sleep(0.02)
        with client:
            client.sendall(sent)
            cli.join(20)
    assert result == [0] and bytes(got) == sent
    out = capsys.readouterr()
    rows = out.out.splitlines()[1:]
    assert [line.split()[4] for line in rows] == ["SET_MODE", "MOVE_ABS", "STOP"]
    assert "position=-3e-06 m" in rows[1] and "!! gap: expected seq 6, 1 missing" in rows[2]
    assert f"tap socket://127.0.0.1:{port}" in out.err and "3 rows" in out.err
    assert [r.name for r in replay(log)] == ["SET_MODE", "MOVE_ABS", "STOP"]
