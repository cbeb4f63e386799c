"""The generated artefacts are committed and current; the CLI regenerates and decodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from host.cli import main
from protocol.dbc import DBC_PATH, generate_dbc
from protocol.doc import PROTOCOL_MD_PATH, generate_protocol_md
from protocol.enums import ErrorCode
from protocol.framing import encode_frame
from protocol.messages import MESSAGES, SCHEMA_HASH, encode, make
from protocol.params import PARAMS

STALE = "is stale: run `stickslip protocol {}` and commit the result"


def test_committed_dbc_is_current() -> None:
    assert DBC_PATH.read_text(encoding="utf-8") == generate_dbc(), STALE.format("dbc")


def test_committed_protocol_md_is_current() -> None:
    assert PROTOCOL_MD_PATH.read_text(encoding="utf-8") == generate_protocol_md(), STALE.format("doc")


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
        (["--can", "0x800", "00"], "not an 11-bit"),
        (["--can", "0x1f"], "BOARD_TRUTH: payload is 0 bytes, expected 8 (BAD_LENGTH)"),
        # every 5-bit id is taken (31 = BOARD_TRUTH): an unknown id needs a serial frame
        (["7e 00 00 20 31 18"], "unknown message id 32"),
    ],
)
def test_cli_decode_errors_exit_2_with_one_line(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["protocol", "decode", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
