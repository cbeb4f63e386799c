"""Serial framing: CRC variant, bit-flip rejection, truncation, garbage recovery, fuzzing."""

from __future__ import annotations

import contextlib
import itertools
import sys

import crcmod
import numpy as np
import pytest

from protocol.errors import DecodeError, FrameError
from protocol.framing import (
    CRC_CHECK,
    CRC_VARIANT,
    MAX_FRAME,
    MIN_FRAME,
    Deframer,
    Frame,
    NeedMore,
    Skip,
    crc16,
    encode_frame,
    parse_frame,
)
from protocol.messages import MESSAGES, Message, decode, decode_frame, encode
from protocol.samples import example_message


def _frames_of_every_message() -> list[bytes]:
    """One frame per message type and value set (min, max, middle): 90 frames."""
    out = []
    for s in MESSAGES:
        for which in range(3):
            msg = example_message(s, which, seq=(s.id * 37 + which * 101) % 256)
            msg_id, payload = encode(msg)
            out.append(encode_frame(msg.seq, msg_id, payload))
    return out


FRAMES = _frames_of_every_message()


def accepted(data: bytes) -> list[object]:
    """What a receiver would act on: frames that deframe *and* decode."""
    out = []
    for fr in Deframer().feed(data):
        with contextlib.suppress(DecodeError):
            out.append(decode(fr.msg_id, fr.payload, fr.seq))
    return out


def test_crc_variant_and_check_value() -> None:
    assert CRC_VARIANT == "crc-16-mcrf4xx"
    assert crc16(b"123456789") == CRC_CHECK == 0x6F91
    # Klipper's ack for seq 1 (`05 11 8f 08 7e`, CRC big endian there) uses the same CRC
    assert crc16(bytes([0x05, 0x11])) == 0x8F08


def test_crcmod_uses_its_c_extension() -> None:
    ext = sys.modules.get("crcmod._crcfunext")
    assert ext is not None, "crcmod's C extension is not importable"
    impl = sys.modules["crcmod.crcmod"]
    assert getattr(impl, "_usingExtension", True)
    defaults = crc16.__defaults__ or ()
    assert any(getattr(ext, name, None) is d for d in defaults for name in dir(ext)), defaults
    assert crcmod.Crc  # the package itself imported fine


def test_frame_layout_and_limits() -> None:
    frame = encode_frame(5, 13, b"\xe8\x03\x00\x00")
    assert frame[:4] == bytes([0x7E, 4, 5, 13]) and len(frame) == 10
    assert int.from_bytes(frame[-2:], "little") == crc16(frame[1:-2])
    assert parse_frame(frame) == Frame(10, 5, 13, b"\xe8\x03\x00\x00")
    assert MIN_FRAME == 6 and MAX_FRAME == 14
    assert max(len(f) for f in FRAMES) <= MAX_FRAME
    with pytest.raises(FrameError, match="exceeds the maximum of 8"):
        encode_frame(0, 1, bytes(9))
    with pytest.raises(FrameError):
        encode_frame(256, 1, b"")


def test_every_frame_is_accepted_intact() -> None:
    got = accepted(b"".join(FRAMES))
    assert len(got) == len(FRAMES)


def _flip(frame: bytes, bits: tuple[int, ...]) -> bytes:
    b = bytearray(frame)
    for bit in bits:
        b[bit >> 3] ^= 1 << (bit & 7)
    return bytes(b)


def test_every_1_and_2_bit_flip_is_rejected_exhaustively() -> None:
    trials = 0
    for frame in FRAMES:
        nbits = len(frame) * 8
        for n in (1, 2):
            for bits in itertools.combinations(range(nbits), n):
                bad = _flip(frame, bits)
                assert not accepted(bad), (frame.hex(), bits)
                trials += 1
    assert trials > 100_000  # 90 frames x (n + n(n-1)/2) flips


def test_random_3_bit_flips_are_rejected() -> None:
    rng = np.random.default_rng(3)
    trials = 120_000
    idx = rng.integers(0, len(FRAMES), trials)
    keys = rng.random((trials, MAX_FRAME * 8))
    for t in range(trials):
        frame = FRAMES[idx[t]]
        nbits = len(frame) * 8
        bits = tuple(np.argpartition(keys[t, :nbits], 3)[:3])  # 3 distinct bit positions
        bad = _flip(frame, bits)
        assert not accepted(bad), (frame.hex(), bits)


def test_truncated_frames_are_rejected() -> None:
    for frame in FRAMES:
        for n in range(len(frame)):
            cut = frame[:n]
            assert not accepted(cut)
            r = parse_frame(cut)
            assert isinstance(r, NeedMore) or (isinstance(r, Skip) and n == 0)
        # a truncated frame followed by a good one: the good one still arrives
        got = accepted(frame[:-3] + frame)
        assert len(got) == 1


def test_oversize_and_zero_length_frames_are_rejected() -> None:
    assert parse_frame(b"") == NeedMore(1)
    assert Deframer().feed(b"") == []
    for n in range(9, 256):  # LEN beyond 8, even with a correct CRC
        body = bytes([n, 0, 13]) + bytes(n)
        frame = b"\x7e" + body + crc16(body).to_bytes(2, "little")
        assert isinstance(parse_frame(frame), Skip)
        assert not accepted(frame)
    # well-formed frames whose LEN does not match the message: refused by the codec
    for s in MESSAGES:
        for n in range(0, 9):
            if n == s.size:
                continue
            frame = encode_frame(0, s.id, bytes(n))
            assert isinstance(parse_frame(frame), Frame)
            with pytest.raises(DecodeError, match="BAD_LENGTH|bytes, expected"):
                decode(s.id, bytes(n))
            assert not accepted(frame)


def test_frames_in_random_garbage_are_all_recovered_in_order() -> None:
    rng = np.random.default_rng(11)
    frames = [FRAMES[i] for i in rng.integers(0, len(FRAMES), 3000)]
    parts = []
    for fr in frames:
        n = int(rng.integers(0, 40))
        garbage = rng.integers(0, 256, n, dtype=np.uint8)
        garbage[rng.random(n) < 0.1] = 0x7E  # plenty of false starts
        parts.append(garbage.tobytes())
        parts.append(fr)
    parts.append(rng.integers(0, 256, 30, dtype=np.uint8).tobytes())
    stream = b"".join(parts)
    # feed in random chunk sizes, as a serial port delivers
    d = Deframer()
    got = []
    pos = 0
    while pos < len(stream):
        n = int(rng.integers(1, 64))
        got.extend(d.feed(stream[pos : pos + n]))
        pos += n
    expected = [parse_frame(f) for f in frames]
    assert got == expected
    assert d.stats.skipped_bytes > 0


def test_deframer_never_raises_on_arbitrary_input() -> None:
    rng = np.random.default_rng(5)
    blob = rng.integers(0, 256, 4_000_000, dtype=np.uint8)
    blob[rng.random(blob.size) < 0.08] = 0x7E  # bias towards frame starts
    small = rng.random(blob.size) < 0.15
    blob[small] = blob[small] % 10  # and towards plausible LEN bytes
    data = blob.tobytes()
    lengths = rng.integers(0, 40, 100_000)
    d = Deframer()
    pos = 0
    total = 0
    for i, n in enumerate(lengths):
        chunk = data[pos : pos + int(n)]
        pos += int(n)
        total += len(d.feed(chunk))
        assert d.pending < MAX_FRAME
        if i % 997 == 0:
            d = Deframer()
    assert pos > 1_000_000
    # parse_frame itself, at every offset of random buffers
    for i in range(0, 20_000):
        buf = data[i * 7 : i * 7 + 20]
        r = parse_frame(buf)
        assert isinstance(r, (NeedMore, Skip, Frame))
        if isinstance(r, Skip):
            assert 1 <= r.nbytes <= len(buf)


# ------------------------------------------------------------------ decode_frame: check + decode
def test_decode_frame_agrees_with_parse_then_decode_on_every_frame() -> None:
    for fr in FRAMES:
        parsed = parse_frame(fr)
        assert isinstance(parsed, Frame)
        got = decode_frame(b"\x00\x7e" + fr, 2)  # at an offset, as in a deframer's buffer
        assert type(got) is Message
        assert got == decode(parsed.msg_id, parsed.payload, parsed.seq)
        assert got.payload == parsed.payload


def test_decode_frame_hands_back_a_frame_that_does_not_decode() -> None:
    unknown = encode_frame(9, 200, b"")  # id 200 is not in the table
    wrong_length = encode_frame(9, 5, b"\x00")  # DRIVE_DC carries 8 bytes
    out_of_range = encode_frame(9, 5, (2**31 - 1).to_bytes(4, "little", signed=True) + bytes(4))  # volts >> 150 V
    for bad in (unknown, wrong_length, out_of_range):
        got = decode_frame(bad)
        assert got == parse_frame(bad) and type(got) is Frame
        with pytest.raises(DecodeError):
            decode(got.msg_id, got.payload, got.seq)


def test_decode_frame_answers_as_parse_frame_on_every_offset_of_garbage() -> None:
    rng = np.random.default_rng(17)
    blob = rng.integers(0, 256, 200_000, dtype=np.uint8)
    blob[rng.random(blob.size) < 0.08] = 0x7E
    data = blob.tobytes() + b"".join(FRAMES)
    for start in range(0, len(data) - 1, 3):
        buf = data[start : start + 20]
        got, ref = decode_frame(buf), parse_frame(buf)
        if type(got) is Message:
            assert type(ref) is Frame and got == decode(ref.msg_id, ref.payload, ref.seq)
        else:
            assert got == ref


def test_a_decoding_deframer_yields_what_a_framing_one_decodes() -> None:
    rng = np.random.default_rng(23)
    frames = [FRAMES[i] for i in rng.integers(0, len(FRAMES), 2000)]
    frames.insert(500, encode_frame(3, 200, b"\x01"))  # intact but undecodable: stays a Frame
    stream = b"".join(rng.integers(0, 256, int(rng.integers(0, 20)), dtype=np.uint8).tobytes() + f for f in frames)
    plain: Deframer[Frame] = Deframer()
    decoding: Deframer[Message | Frame] = Deframer(decode_frame)
    got_plain: list[Frame] = []
    got: list[Message | Frame] = []
    pos = 0
    while pos < len(stream):
        n = int(rng.integers(1, 64))
        got_plain.extend(plain.feed(stream[pos : pos + n]))
        got.extend(decoding.feed(stream[pos : pos + n]))
        pos += n
    assert len(got) == len(got_plain) >= len(frames)
    for m, fr in zip(got, got_plain, strict=True):
        if type(m) is Message:
            assert m == decode(fr.msg_id, fr.payload, fr.seq)
        else:
            assert m == fr
    assert sum(type(m) is Frame for m in got) >= 1
    assert decoding.stats.as_dict() == plain.stats.as_dict()
