"""The generated artefacts are committed and current; the CLI regenerates and decodes."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from host.cli import main
from protocol.dbc import DBC_PATH, generate_dbc
from protocol.doc import PROTOCOL_MD_PATH, generate_protocol_md
from protocol.enums import ErrorCode, SessionReason
from protocol.framing import encode_frame
from protocol.links.inprocess import InProcessLink
from protocol.messages import MESSAGES, SCHEMA_HASH, encode, make
from protocol.params import PARAMS

STALE = "is stale: run `stickslip protocol {0} -o {1}` and commit the result"


def test_committed_dbc_is_current() -> None:
    assert DBC_PATH.read_text(encoding="utf-8") == generate_dbc(), STALE.format("dbc", "protocol/stickslip.dbc")


def test_committed_protocol_md_is_current() -> None:
    assert PROTOCOL_MD_PATH.read_text(encoding="utf-8") == generate_protocol_md(), STALE.format("doc", "PROTOCOL.md")


def test_protocol_md_covers_what_a_second_client_needs() -> None:
    text = generate_protocol_md()
    for needle in ["crc-16-mcrf4xx", "0x6F91", "0x7E", "little endian", f"0x{SCHEMA_HASH:08x}", "IDENTIFY",
                   "retransmission", "watchdog", "TELEMETRY_AUX", "node_id << 5 | msg_id"]:
        assert needle in text, needle
    for m in MESSAGES:
        assert f"`{m.name}`" in text
    for code in ErrorCode:
        assert f"`{code.name}`" in text
    for p in PARAMS.values():
        assert f"`{p.name}`" in text
    # the worked examples are real frames
    frame = encode_frame(0, *encode(make("MOVE_ABS", position=100e-9)))
    assert frame.hex(" ") in text


def test_cli_regenerates_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.dbc"
    assert main(["protocol", "dbc", "-o", str(out)]) == 0
    assert out.read_text() == generate_dbc()
    out = tmp_path / "P.md"
    assert main(["protocol", "doc", "-o", str(out)]) == 0
    assert out.read_text() == generate_protocol_md()
    capsys.readouterr()
    assert main(["protocol", "dbc", "-o", "-"]) == 0
    assert capsys.readouterr().out == generate_dbc()
    # without -o they print (they once overwrote the repository's files by default)
    before = (PROTOCOL_MD_PATH.stat().st_mtime_ns, DBC_PATH.stat().st_mtime_ns)
    assert main(["protocol", "doc"]) == 0 and capsys.readouterr().out == generate_protocol_md()
    assert main(["protocol", "dbc"]) == 0 and capsys.readouterr().out == generate_dbc()
    assert (PROTOCOL_MD_PATH.stat().st_mtime_ns, DBC_PATH.stat().st_mtime_ns) == before


def test_cli_decodes_serial_and_can(capsys: pytest.CaptureFixture[str]) -> None:
    frame = encode_frame(4, *encode(make("MOVE_ABS", position=100e-9)))
    assert main(["protocol", "decode", frame.hex(" ")]) == 0
    out = capsys.readouterr().out
    assert "MOVE_ABS" in out and "position = 1e-07 m" in out and "seq 4" in out
    assert main(["protocol", "decode", "--json", "--can", "0x2d", "e8030000", "09"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "MOVE_ABS" and info["node"] == 1 and info["seq"] == 9
    assert info["fields"]["position"] == pytest.approx(1e-7)
    frame = encode_frame(0, *encode(make("SET_MODE", mode=1)))
    assert main(["protocol", "decode", "--json", frame.hex()]) == 0
    assert json.loads(capsys.readouterr().out)["fields"]["mode"] == {"value": 1, "name": "FINE"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["zz"], "not hex"),
        (["7e", "04"], "incomplete frame"),
        (["7e 00 00 0f 00 00"], "CRC mismatch"),
        (["01 02"], "does not start with 0x7E"),
        (["--can", "0x20000000", "00"], "not a CAN identifier"),
        (["--can", "0x800", "00"], "unknown message id 0"),  # above 0x7FF: extended, and id 0 never is
        (["--can", "0x1f"], "BOARD_TRUTH: payload is 0 bytes, expected 8 (BAD_LENGTH)"),
        # every 5-bit id is taken (31 = BOARD_TRUTH): an unknown id needs a serial frame
        (["7e 00 00 40 37 7b"], "unknown message id 64"),
    ],
)
def test_cli_decode_errors_exit_2_with_one_line(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["protocol", "decode", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_the_schema_hash_is_rebuilt_from_protocol_md_alone() -> None:
    """An independent implementation of §5's recipe that reads only PROTOCOL.md (issue 10:
    the hash could not be rebuilt from the document): the canonical text block hashes to
    the hash the document states, and every message and field of §7's tables is in it."""
    import hashlib
    import re

    doc = PROTOCOL_MD_PATH.read_text()
    stated = int(re.search(r"schema hash \*\*0x([0-9a-f]{8})\*\*", doc).group(1), 16)  # type: ignore[union-attr]
    block = doc.split("rebuilds the hash from this block and the tables of §7 alone):\n\n```text\n", 1)[1]
    text = block.split("\n```", 1)[0] + "\n"
    assert int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "big") == stated == SCHEMA_HASH
    lines = text.splitlines()
    messages = {int(ln.split()[0]): ln.split()[1] for ln in lines if not ln.startswith(" ")}
    section7 = doc.split("## 7. Messages", 1)[1].split("## 8.", 1)[0]
    headings = re.findall(r"^### (\d+) `(\w+)`", section7, re.M)
    assert {int(i): n for i, n in headings} == messages
    fields = {(ln.split()[0], ln.split()[1]) for ln in lines if ln.startswith("  ")}
    rows = set(re.findall(r"^\| [\d.]+ \| `(\w+)` \| (\w+) \|", section7, re.M))
    assert rows == fields


@contextlib.contextmanager
def _firmware_and_host(name: str) -> Iterator[tuple[Any, InProcessLink]]:
    """A lock-step firmware served on an in-process host link: (the stack, the host's end,
    already IDENTIFY'd). Everything closed on the way out."""
    from firmware_py.host_server import FirmwareServer
    from host.sim.lockstep import build_lockstep
    from protocol.messages import Role
    from protocol.peer import Peer

    with build_lockstep(seed=0) as stack:
        server = FirmwareServer(stack.firmware)
        host_end, fw_end = InProcessLink.pair(name)
        server.attach(fw_end)
        assert server.peer is not None
        fw_end.set_handler(server.peer.handle)
        host = Peer(host_end, role=Role.HOST)
        host.handshake()
        try:
            yield stack, host_end
        finally:
            host.close()
            server.detach()


def test_the_documented_nack_example_is_what_the_firmware_sends() -> None:
    """§8's READ_ONLY example once showed field 1 while the firmware sends 255."""
    from protocol.doc import _examples

    doc = "\n".join(_examples())
    assert "SET_PARAM(param_id=60, value=5000)" in doc
    assert "NACK(ref_seq=2, ref_id=23, error=ErrorCode.READ_ONLY, field_index=255)" in doc
    with _firmware_and_host("doc") as (_, host_end):
        host_end.send(make("SET_PARAM", seq=2, param_id=60, value=5000.0))
        answer = host_end.recv(1.0)
        if answer is not None and answer.name == "SESSION_STATE":  # control taken implicitly, first
            assert answer["reason"] == SessionReason.IMPLICIT
            answer = host_end.recv(1.0)
        assert answer is not None and answer.name == "NACK"
        assert dict(answer.values) == {"ref_seq": 2, "ref_id": 23, "error": ErrorCode.READ_ONLY, "field_index": 255}

def test_wrong_direction_messages_are_handled_as_the_document_says() -> None:
    """§5 "What a second client must know": a command or request in the wrong direction is
    NACKed UNKNOWN_MESSAGE, a stream or reply dropped; the firmware powers up IDLE."""
    from protocol.enums import Mode

    doc = PROTOCOL_MD_PATH.read_text()
    assert "refused as if unknown: a command or request gets `NACK UNKNOWN_MESSAGE`" in doc
    with _firmware_and_host("dir") as (stack, host_end):
        assert stack.firmware.status().mode == Mode.IDLE
        sent = [make("DRIVE_DC", seq=5, volts=1.0, ramp_time=0.0), make("DRIVE_STOP", seq=0, ramp_rate=1000),
                make("ADVANCE", seq=9, time_ns=5),
                make("BOARD_SAMPLE", seq=1, counts=0, voltage=0.0, periods=0, valid=True, generator=0, faults=0,
                     index=False)]
        answers = []
        for m in sent:
            host_end.send(m)
            a = host_end.recv(0.2)
            answers.append(None if a is None else (a.name, a["ref_id"], a["error"]))
        assert answers == [None, ("NACK", 7, ErrorCode.UNKNOWN_MESSAGE), ("NACK", 8, ErrorCode.UNKNOWN_MESSAGE), None]
        assert stack.firmware.status().mode == Mode.IDLE  # nothing was applied


def test_cli_decodes_an_extended_can_id(capsys: pytest.CaptureFixture[str]) -> None:
    """Messages 32..255 travel in 29-bit frames (node << 8 | id); --extended says so."""
    assert main(["protocol", "decode", "--can", "0x120", "--extended", "--json", "01 00 00 00 02 00 01 04"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["name"], info["node"], info["extended"], info["seq"]) == ("SESSION", 1, True, 4)
    assert info["fields"]["token_hi"] == 2 and info["fields"]["request"] == {"name": "CONTROL", "value": 1}
