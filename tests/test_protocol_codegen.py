"""The generated codec equals the reference converters it is built around, byte for byte
and error for error (protocol.codegen)."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.codegen import field_decoder, field_encoder
from protocol.errors import DecodeError, EncodeError
from protocol.framing import encode_frame, parse_frame
from protocol.messages import BY_NAME, MESSAGES, MessageSpec, decode
from protocol.samples import example_message

_FMT = {"u8": "B", "i8": "b", "u16": "H", "i16": "h", "u32": "I", "i32": "i", "u64": "Q", "i64": "q", "f32": "f"}


def _layout(m: MessageSpec) -> tuple[str, list[list[tuple[int, int, int]]]]:
    """struct format and, per struct slot, the (field index, shift, bits) it carries."""
    fmt, slots, group, shift = "<", [], [], 0
    for i, f in enumerate(m.fields):
        if f.is_bitfield:
            group.append((i, shift, f.bits))
            shift += f.bits
            if shift == 8:
                fmt += "B"
                slots.append(group)
                group, shift = [], 0
        else:
            fmt += _FMT[f.type]
            slots.append([(i, 0, f.bits)])
    return fmt, slots


def reference_encode(m: MessageSpec, values: dict[str, Any]) -> bytes:
    fmt, slots = _layout(m)
    raws = []
    for slot in slots:
        word = 0
        for i, shift, _bits in slot:
            f = m.fields[i]
            raw = field_encoder(m.name, f, i)(values[f.name])
            if len(slot) == 1 and not f.is_bitfield:
                word = raw
            else:
                word |= raw << shift
        raws.append(word)
    return struct.pack(fmt, *raws)


def reference_decode(m: MessageSpec, payload: bytes) -> dict[str, Any]:
    fmt, slots = _layout(m)
    out = {}
    for word, slot in zip(struct.unpack(fmt, payload), slots, strict=True):
        for i, shift, bits in slot:
            f = m.fields[i]
            raw = (word >> shift) & ((1 << bits) - 1) if f.is_bitfield else word
            out[f.name] = field_decoder(m.name, f, i)(raw)
    return out


@pytest.mark.parametrize("name", [m.name for m in MESSAGES])
@pytest.mark.parametrize("which", [0, 1, 2])
def test_generated_encode_frame_decode_equal_the_reference(name: str, which: int) -> None:
    m = BY_NAME[name]
    values = dict(example_message(m, which).values)
    payload = m.encode(values)
    assert payload == reference_encode(m, values)
    assert m.pack(*values.values()) == payload
    assert m.frame(0x5A, *values.values()) == encode_frame(0x5A, m.id, payload)
    assert m.decode(payload) == reference_decode(m, payload)
    fr = parse_frame(m.frame(7, *values.values()))
    assert decode(fr.msg_id, fr.payload, fr.seq).values == reference_decode(m, payload)  # type: ignore[union-attr]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([m.name for m in MESSAGES if m.size]), st.data())
def test_any_payload_decodes_like_the_reference_or_fails_the_same_way(name: str, data: st.DataObject) -> None:
    m = BY_NAME[name]
    payload = data.draw(st.binary(min_size=m.size, max_size=m.size))
    try:
        ours: Any = m.decode(payload)
    except DecodeError as exc:
        ours = (exc.code, exc.field_index, str(exc))
    try:
        ref: Any = reference_decode(m, payload)
    except DecodeError as exc:
        ref = (exc.code, exc.field_index, str(exc))
    if isinstance(ours, dict) and isinstance(ref, dict):
        # NaN never decodes (range check), so plain equality holds
        assert ours == ref
    else:
        assert ours == ref


_BAD = [1e300, -1e300, float("nan"), float("inf"), "1", None, True, 2**70, -1, 0.5]


@pytest.mark.parametrize("name", [m.name for m in MESSAGES if m.fields])
def test_bad_values_raise_the_reference_error(name: str) -> None:
    m = BY_NAME[name]
    good = dict(example_message(m, 2).values)
    for i, f in enumerate(m.fields):
        for bad in _BAD:
            values = dict(good, **{f.name: bad})
            try:
                expected: Any = reference_encode(m, values)
            except EncodeError as exc:
                expected = (str(exc), exc.field_index)  # type: ignore[attr-defined]
            try:
                got: Any = m.encode(values)
            except EncodeError as exc:
                got = (str(exc), exc.field_index)  # type: ignore[attr-defined]
                assert got[1] == i
            assert got == expected, (f.name, bad)


def test_missing_and_unknown_keys_are_named() -> None:
    m = BY_NAME["DRIVE_DC"]
    with pytest.raises(EncodeError, match="missing field\\(s\\) ramp_time"):
        m.encode({"volts": 1.0})
    with pytest.raises(EncodeError, match="unknown field\\(s\\) ramp"):
        m.encode({"volts": 1.0, "ramp": 0.0})
    with pytest.raises(EncodeError, match="unknown field\\(s\\) extra"):
        m.encode({"volts": 1.0, "ramp_time": 0.0, "extra": 1})


def test_the_generated_source_is_kept_for_reading() -> None:
    src = BY_NAME["BOARD_SAMPLE"].source
    assert "def pack(" in src and "def decode(p):" in src and "def frame(seq," in src


# ---------------------------------------------------------------- the compiled-code cache
_CACHE_PROBE = """
import hashlib, json, sys
import protocol.codegen as cg
from protocol.messages import MESSAGES
import marshal
h = hashlib.sha256()
for m in MESSAGES:  # the sources and the code of every generated function
    h.update(m.source.encode())
    for fn in (m.pack, m.encode, m.frame, m.frame_values, m.decode, m.decode_message):
        h.update(marshal.dumps(fn.__code__))
print(json.dumps({"compiled": cg._CODE_CACHE.compiled, "path": cg._CodeCache.path(), "digest": h.hexdigest(),
                  "n": len(cg._CODE_CACHE._entries or {})}))
"""


def _probe(prefix: Path, *, write: bool = True) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["PYTHONPYCACHEPREFIX"] = str(prefix)
    if not write:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    # -c: the probe itself is not a module; the package's bytecode goes to the prefix too
    out = subprocess.run([sys.executable, "-c", _CACHE_PROBE], env=env, capture_output=True, text=True,
                         timeout=60, check=True, stdin=subprocess.DEVNULL)
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def test_the_compiled_codecs_are_kept_for_the_next_process_and_give_the_same_codecs(tmp_path: Path) -> None:
    first = _probe(tmp_path / "pyc")
    assert first["compiled"] == first["n"] == len(MESSAGES)
    cache = Path(first["path"])
    assert cache.is_file() and str(cache).startswith(str(tmp_path)) and cache.name.endswith(".codecs")
    second = _probe(tmp_path / "pyc")
    # the second process compiled nothing (no new entry) and built the same codecs
    assert second["compiled"] == 0 and second["n"] == len(MESSAGES)
    assert second["digest"] == first["digest"]
    # a damaged file is only a miss: the codecs are compiled again, the same
    cache.write_bytes(cache.read_bytes()[:100])
    third = _probe(tmp_path / "pyc")
    assert third["digest"] == first["digest"] and third["compiled"] == len(MESSAGES)
    # PYTHONDONTWRITEBYTECODE: read, never written
    fresh = tmp_path / "ro"
    ro = _probe(fresh, write=False)
    assert ro["digest"] == first["digest"] and not Path(ro["path"]).exists()
