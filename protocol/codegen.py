"""Codecs generated from the message table, once, at import (Klipper's idea in Python).

For every :class:`~protocol.messages.MessageSpec` this module writes the source of five
straight-line functions and ``exec``-s it:

* ``pack(v0, v1, ...) -> bytes``: the payload of the field values, positional in table order;
* ``encode(values) -> bytes``: the same from a mapping of field names (what a
  :class:`~protocol.messages.Message` carries);
* ``frame(seq, v0, v1, ...) -> bytes``: the whole serial frame of :mod:`protocol.framing`
  (SOF, LEN, SEQ, MSG_ID, payload, CRC-16/MCRF4XX) packed with one ``struct`` call, and
  ``frame_values(seq, values)``, the same from a mapping;
* ``decode(payload) -> dict``: field values in engineering units, and
  ``decode_message(payload, seq, node)``, the same as a :class:`~protocol.messages.Message`.

The generated code does the range checks of the table inline (a comparison per field) and
only on failure calls the per-field converters of :func:`field_encoder` /
:func:`field_decoder`, which are the reference implementation of each check: they raise the
:class:`~protocol.errors.EncodeError` / :class:`~protocol.errors.DecodeError` (with the
field index and ErrorCode a receiver NACKs with), and they accept the unusual types
(numpy scalars, enum members of flags) the fast path hands over. So the bytes and the errors
are exactly those of the closure codec, at a fraction of the calls. The source of each
generated function is kept on the spec (``spec.source``) for reading and debugging.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import marshal
import math
import numbers
import operator
import os
import struct
import sys
import types
from collections.abc import Callable
from enum import IntEnum, IntFlag
from typing import TYPE_CHECKING, Any

from protocol.enums import ErrorCode
from protocol.errors import DecodeError, EncodeError
from protocol.framing import CRC_C, CRC_INIT, CRC_TABLE

if TYPE_CHECKING:
    from protocol.messages import Field, MessageSpec

__all__ = ["field_encoder", "field_decoder", "flag_mask", "Generated", "generate", "save_code_cache"]

_INT_FMT = {"u8": "B", "i8": "b", "u16": "H", "i16": "h", "u32": "I", "i32": "i", "u64": "Q", "i64": "q"}
_SOF = 0x7E


def flag_mask(enum: type[IntEnum] | type[IntFlag]) -> int:
    """All defined bits of a flag enum (or all values of an enum) OR-ed together."""
    mask = 0
    for member in enum:
        mask |= int(member)
    return mask


def _fmt(x: float) -> str:
    return f"{x:g}"


# --------------------------------------------------------------------------------------
# reference converters (slow path: the errors, and the unusual input types)
# --------------------------------------------------------------------------------------
def field_encoder(msg: str, f: Field, index: int) -> Callable[[Any], Any]:
    """Engineering value -> raw wire value of ``f``, or :class:`EncodeError` naming the field."""
    where = f"{msg}.{f.name}"
    unit = f" {f.unit}" if f.unit else ""
    kind = f.kind
    lo, hi = f.lo, f.hi

    def refuse(value: Any, why: str) -> EncodeError:
        err = EncodeError(f"{where}: {value!r} {why}")
        err.field_index = index  # type: ignore[attr-defined]
        return err

    def real(v: Any) -> float:
        t = type(v)
        if t is float or t is int or isinstance(v, numbers.Real) and not isinstance(v, bool):
            return float(v)
        raise refuse(v, "is not a number")

    if kind == "scaled":
        scale = f.scale

        def enc_scaled(v: Any) -> int:
            x = real(v)
            if not lo <= x <= hi:  # also refuses NaN
                raise refuse(v, f"outside [{_fmt(lo)}, {_fmt(hi)}]{unit}")
            return round(x / scale)

        return enc_scaled
    if kind == "float":

        def enc_float(v: Any) -> float:
            x = real(v)
            if not math.isfinite(x):
                raise refuse(v, "is not finite")
            if not lo <= x <= hi:
                raise refuse(v, f"outside [{_fmt(lo)}, {_fmt(hi)}]{unit}")
            return x

        return enc_float
    if kind == "bool":

        def enc_bool(v: Any) -> int:
            if v is True:
                return 1
            if v is False:
                return 0
            if type(v) is not str and v in (0, 1):  # ints 0/1, numpy bools
                return 1 if v else 0
            raise refuse(v, "is not a bool")

        return enc_bool

    ilo, ihi = f.raw_range()
    if kind == "enum":
        assert f.enum is not None
        enum = f.enum
        allowed = frozenset(int(m) for m in enum)

        def enc_enum(v: Any) -> int:
            try:
                i = operator.index(v)
            except TypeError as exc:
                raise refuse(v, f"is not a {enum.__name__} value") from exc
            if i not in allowed:
                raise refuse(v, f"is not a {enum.__name__} value")
            return i

        return enc_enum
    if kind == "flags":
        assert f.enum is not None
        flags = f.enum
        mask = flag_mask(flags)

        def enc_flags(v: Any) -> int:
            try:
                i = operator.index(v)
            except TypeError as exc:
                raise refuse(v, f"is not {flags.__name__} bits") from exc
            if i < 0 or i & ~mask:
                raise refuse(v, f"has bits outside {flags.__name__} (mask 0x{mask:x})")
            return i

        return enc_flags

    def enc_int(v: Any) -> int:
        try:
            i = operator.index(v)
        except TypeError as exc:
            raise refuse(v, "is not an integer") from exc
        if not ilo <= i <= ihi:
            raise refuse(v, f"outside [{ilo}, {ihi}]{unit}")
        return i

    return enc_int


def field_decoder(msg: str, f: Field, index: int) -> Callable[[Any], Any]:
    """Raw wire value -> engineering value of ``f``, or :class:`DecodeError` (OUT_OF_RANGE)."""
    where = f"{msg}.{f.name}"
    kind = f.kind

    def refuse(raw: Any, why: str) -> DecodeError:
        return DecodeError(f"{where}: raw value {raw!r} {why}", ErrorCode.OUT_OF_RANGE, index)

    if kind == "float":
        lo, hi = f.lo, f.hi

        def dec_float(raw: float) -> float:
            if not lo <= raw <= hi:  # also refuses NaN and inf
                raise refuse(raw, f"outside [{_fmt(lo)}, {_fmt(hi)}]")
            return raw

        return dec_float
    if kind == "bool":
        return bool
    rlo, rhi = f.raw_range()
    if kind == "scaled":
        scale = f.scale

        def dec_scaled(raw: int) -> float:
            if not rlo <= raw <= rhi:
                raise refuse(raw, f"outside [{rlo}, {rhi}] (x {scale:g} {f.unit})")
            return raw * scale  # the same operation cantools applies: bit-identical results

        return dec_scaled
    if kind in ("enum", "flags"):
        assert f.enum is not None
        table = enum_table(f)
        name = f.enum.__name__
        why = f"is not a {name} value" if kind == "enum" else f"has bits outside {name}"
        flags = kind == "flags"

        def dec_enum(raw: int) -> Any:
            member = table.get(raw)
            if member is None and flags:
                member = flag_member(f, raw)
            if member is None:
                raise refuse(raw, why)
            return member

        return dec_enum

    def dec_int(raw: int) -> int:
        if not rlo <= raw <= rhi:
            raise refuse(raw, f"outside [{rlo}, {rhi}]")
        return raw

    return dec_int


def enum_table(f: Field) -> dict[int, Any]:
    """Raw value -> enum member. An enum's table holds every member. A flag enum's table is
    shared by every field of that enum and filled on first use by :func:`flag_member`
    (building every combination up front cost ~0.5 s per process start for 14-bit
    StatusFlag; constructing an IntFlag costs about 1 us, so each value is built once)."""
    assert f.enum is not None
    enum = f.enum
    if f.kind == "enum":
        return {int(m): m for m in enum}
    table = _FLAG_TABLES.get(enum)
    if table is None:
        table = _FLAG_TABLES[enum] = {}
    return table


#: flag enum -> its shared, lazily filled raw value -> member table
_FLAG_TABLES: dict[type[Any], dict[int, Any]] = {}


def flag_member(f: Field, raw: int) -> Any:
    """The member of flag field ``f`` for ``raw``, entered into the shared table, or
    ``None`` when ``raw`` has bits outside the enum (or is not an int)."""
    assert f.enum is not None
    if type(raw) is not int or raw < 0 or raw & ~flag_mask(f.enum):
        return None
    member = enum_table(f)[raw] = f.enum(raw)
    return member


# --------------------------------------------------------------------------------------
# code generation
# --------------------------------------------------------------------------------------
class Generated:
    """The generated functions of one message, and what they were made from."""

    __slots__ = ("pack", "encode", "frame", "frame_values", "decode", "decode_message", "struct", "source",
                 "offsets")

    def __init__(self, pack: Callable[..., bytes], encode: Callable[[Any], bytes],
                 frame: Callable[..., bytes], frame_values: Callable[[int, Any], bytes],
                 decode: Callable[[Any], dict[str, Any]], decode_message: Callable[[Any, int, int], Any],
                 st: struct.Struct, source: str, offsets: tuple[int, ...]) -> None:
        self.pack = pack
        self.encode = encode
        self.frame = frame
        self.frame_values = frame_values
        self.decode = decode
        self.decode_message = decode_message
        self.struct = st
        self.source = source
        self.offsets = offsets


def _encode_lines(i: int, f: Field, ns: dict[str, Any]) -> list[str]:
    """Source lines computing raw value ``r{i}`` from argument ``v{i}``."""
    v, r, slow = f"v{i}", f"r{i}", f"E{i}"
    kind = f.kind
    if kind in ("scaled", "float"):
        ns[f"LO{i}"], ns[f"HI{i}"] = f.lo, f.hi
        conv = f"round({v} / S{i})" if kind == "scaled" else v
        if kind == "scaled":
            ns[f"S{i}"] = f.scale
        return [
            f"t = type({v})",
            f"if (t is float or t is int) and LO{i} <= {v} <= HI{i}:",
            f"    {r} = {conv}",
            "else:",
            f"    {r} = {slow}({v})",
        ]
    if kind == "bool":
        return [
            f"if {v} is True:",
            f"    {r} = 1",
            f"elif {v} is False:",
            f"    {r} = 0",
            "else:",
            f"    {r} = {slow}({v})",
        ]
    if kind == "enum":
        assert f.enum is not None
        ns[f"EN{i}"] = f.enum
        ns[f"AL{i}"] = frozenset(int(m) for m in f.enum)
        return [
            f"t = type({v})",
            f"if t is EN{i} or (t is int and {v} in AL{i}):",
            f"    {r} = {v}",
            "else:",
            f"    {r} = {slow}({v})",
        ]
    lo, hi = f.raw_range()
    ns[f"LO{i}"], ns[f"HI{i}"] = lo, hi
    extra = ""
    if kind == "flags":
        assert f.enum is not None
        ns[f"NM{i}"] = ~flag_mask(f.enum)
        extra = f" and not {v} & NM{i}"
    return [
        f"if type({v}) is int and LO{i} <= {v} <= HI{i}{extra}:",
        f"    {r} = {v}",
        "else:",
        f"    {r} = {slow}({v})",
    ]


def _decode_expr(i: int, f: Field, raw: str, ns: dict[str, Any], checks: list[str]) -> str:
    """The expression of field ``i``'s engineering value from raw expression ``raw``
    (appending the range-check lines it needs to ``checks``)."""
    kind = f.kind
    slow = f"D{i}"
    if kind == "float":
        ns[f"DL{i}"], ns[f"DH{i}"] = f.lo, f.hi
        checks += [f"if not DL{i} <= {raw} <= DH{i}:", f"    {slow}({raw})"]
        return raw
    if kind == "bool":
        return f"{raw} == 1"
    if kind in ("enum", "flags"):
        ns[f"T{i}"] = enum_table(f)  # a flag value's first decode goes the slow way and enters it
        checks += [f"x{i} = T{i}.get({raw})", f"if x{i} is None:", f"    x{i} = {slow}({raw})"]
        return f"x{i}"
    rlo, rhi = f.raw_range()
    if kind == "scaled":
        ns[f"DS{i}"] = f.scale
    if (rlo, rhi) != f.raw_limits() or f.is_bitfield and kind != "int":
        ns[f"DL{i}"], ns[f"DH{i}"] = rlo, rhi
        checks += [f"if not DL{i} <= {raw} <= DH{i}:", f"    {slow}({raw})"]
    return f"{raw} * DS{i}" if kind == "scaled" else raw


class _CodeCache:
    """The compiled code of the generated sources, kept between processes: ``compile`` of
    the table's ~40 codecs is ~65 ms of every process's start (a board, a firmware, each
    CLI command), the rest of the generation ~10 ms. Entries are keyed by a hash of the
    source text and the interpreter's bytecode magic, so a changed table, generator or
    Python never finds an old entry. One file beside this module's bytecode
    (``__pycache__``, or under ``sys.pycache_prefix``), read once and written once (atomic
    rename) when something new was compiled, with the entries this process used (so the
    file holds one table's codecs, not every table's since the first); never written under
    ``sys.dont_write_bytecode``. Any problem with the file only means compiling again."""

    def __init__(self) -> None:
        self._entries: dict[bytes, types.CodeType] | None = None
        self._used: dict[bytes, types.CodeType] = {}
        self._new = False
        #: sources compiled in this process (0 when every codec came from the file)
        self.compiled = 0

    @staticmethod
    def path() -> str:
        base = importlib.util.cache_from_source(__file__)  # .../__pycache__/codegen.cpython-311.pyc
        return base[: -len(".pyc")] + ".codecs"

    def _load(self) -> dict[bytes, types.CodeType]:
        entries: dict[bytes, types.CodeType] = {}
        try:
            with open(self.path(), "rb") as f:
                if f.read(len(importlib.util.MAGIC_NUMBER)) == importlib.util.MAGIC_NUMBER:
                    loaded = marshal.load(f)
                    if isinstance(loaded, dict):
                        entries = {k: v for k, v in loaded.items()
                                   if isinstance(k, bytes) and isinstance(v, types.CodeType)}
        except (OSError, EOFError, ValueError, TypeError):
            pass
        return entries

    def code(self, source: str, filename: str) -> types.CodeType:
        if self._entries is None:
            self._entries = self._load()
        key = hashlib.sha256(importlib.util.MAGIC_NUMBER + filename.encode() + b"\0" + source.encode()).digest()
        co = self._entries.get(key)
        if co is None:
            co = compile(source, filename, "exec")
            self._entries[key] = co
            self._new = True
            self.compiled += 1
        self._used[key] = co
        return co

    def save(self, *, force: bool = False) -> None:
        """Write the file if something was compiled (called once the table is built);
        ``force``: write it even if nothing was, and under ``sys.dont_write_bytecode``."""
        if self._entries is None or (not force and (not self._new or sys.dont_write_bytecode)):
            return
        self._new = False
        path = self.path()
        tmp = f"{path}.{os.getpid()}.tmp"
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(importlib.util.MAGIC_NUMBER)
                marshal.dump(self._used, f)
            os.replace(tmp, path)
        except OSError:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


_CODE_CACHE = _CodeCache()


def save_code_cache(*, force: bool = False) -> None:
    """Keep what :func:`generate` compiled for the next process (``protocol.messages``
    calls it once, after the whole table). ``force`` writes the file even under
    ``PYTHONDONTWRITEBYTECODE`` (the test session does, into the ``__pycache__`` it removes
    when it ends, so that its child processes do not each compile the codecs)."""
    _CODE_CACHE.save(force=force)


def generate(m: MessageSpec, message_class: Callable[..., Any]) -> Generated:
    """Compile the codec of one message (raises ``ValueError`` for an impossible layout);
    ``decode_message`` builds ``message_class(name, values, seq, node, payload)``."""
    ns: dict[str, Any] = {"CRCC": CRC_C, "CRCI": CRC_INIT, "CRCT": CRC_TABLE, "CRC": struct.Struct("<H").pack,
                          "DecodeError": DecodeError,
                          "BAD_LENGTH": ErrorCode.BAD_LENGTH, "make_message": message_class}
    fmt: list[str] = []
    offsets: list[int] = []
    enc_body: list[str] = []
    raws: list[str] = []  # struct arguments, in wire order
    dec_fields: list[tuple[str, str]] = []  # (name, expression)
    dec_checks: list[str] = []
    group: list[tuple[int, int]] = []  # (field index, shift) of the open bit group
    group_bits = 0
    bit = 0
    for i, f in enumerate(m.fields):
        if f.kind != "float":
            rlo, rhi = f.raw_range()
            tlo, thi = f.raw_limits()
            if not (tlo <= rlo <= rhi <= thi):
                raise ValueError(f"{m.name}.{f.name}: range does not fit {f.type}")
            if f.kind == "scaled" and not math.isclose(rhi * f.scale, f.hi, rel_tol=1e-9, abs_tol=f.scale * 1e-6):
                raise ValueError(f"{m.name}.{f.name}: maximum is not a multiple of the scale")
        ns[f"E{i}"] = field_encoder(m.name, f, i)
        ns[f"D{i}"] = field_decoder(m.name, f, i)
        enc_body += _encode_lines(i, f, ns)
        offsets.append(bit)
        if f.is_bitfield:
            group.append((i, group_bits))
            raw = f"w{len(raws)}"
            dec_fields.append((f.name, _decode_expr(i, f, f"(({raw} >> {group_bits}) & {(1 << f.bits) - 1})", ns,
                                                    dec_checks)))
            group_bits += f.bits
            bit += f.bits
            if group_bits > 8:
                raise ValueError(f"{m.name}.{f.name}: bit fields cross a byte boundary")
            if group_bits == 8:
                fmt.append("B")
                raws.append(" | ".join(f"(r{j} << {s})" if s else f"r{j}" for j, s in group))
                group, group_bits = [], 0
            continue
        if group_bits:
            raise ValueError(f"{m.name}.{f.name}: bit fields before it do not fill a byte")
        fmt.append("f" if f.type == "f32" else _INT_FMT[f.type])
        dec_fields.append((f.name, _decode_expr(i, f, f"w{len(raws)}", ns, dec_checks)))
        raws.append(f"r{i}")
        bit += f.bits
    if group_bits:
        raise ValueError(f"{m.name}: trailing bit fields do not fill a byte")
    payload = struct.Struct("<" + "".join(fmt))
    ns["PACK"] = payload.pack
    ns["UNPACK"] = payload.unpack
    ns["FPACK"] = struct.Struct("<BBBB" + "".join(fmt)).pack
    ns["SIZE"] = payload.size
    ns["NAME"] = m.name
    ns["explain"] = m.explain_keys
    args = ", ".join(f"v{i}" for i in range(len(m.fields)))
    body = [f"    {line}" for line in enc_body]
    raw_args = ", ".join(raws)
    src: list[str] = [f"def pack({args}):", *body, f"    return PACK({raw_args})", ""]
    src += ["def encode(values):", f"    if len(values) != {len(m.fields)}:", "        explain(values)"]
    if m.fields:
        src += ["    try:"]
        src += [f"        v{i} = values[{f.name!r}]" for i, f in enumerate(m.fields)]
        src += ["    except KeyError:", "        explain(values)", "        raise"]
    src += [*body, f"    return PACK({raw_args})", ""]
    seq_args = "seq" + (", " + args if args else "")
    fpack = f"    raw = FPACK({_SOF}, {payload.size}, seq, {m.id}{', ' + raw_args if raw_args else ''})"
    src += [f"def frame({seq_args}):", *body, fpack, "    return raw + CRC(CRCC(raw[1:], CRCI, CRCT))", ""]
    src += ["def frame_values(seq, values):", f"    if len(values) != {len(m.fields)}:", "        explain(values)"]
    if m.fields:
        src += ["    try:"]
        src += [f"        v{i} = values[{f.name!r}]" for i, f in enumerate(m.fields)]
        src += ["    except KeyError:", "        explain(values)", "        raise"]
    src += [*body, fpack, "    return raw + CRC(CRCC(raw[1:], CRCI, CRCT))", ""]
    dec_head = ["    if len(p) != SIZE:",
                "        raise DecodeError(f'{NAME}: payload is {len(p)} bytes, expected {SIZE}', BAD_LENGTH)"]
    if raws:
        dec_head += [f"    {', '.join(f'w{k}' for k in range(len(raws)))}{',' if len(raws) == 1 else ''} = UNPACK(p)"]
    dec_head += [f"    {line}" for line in dec_checks]
    dec_dict = "{" + ", ".join(f"{name!r}: {expr}" for name, expr in dec_fields) + "}"
    src += ["def decode(p):", *dec_head, f"    return {dec_dict}", ""]
    # the whole receive step in one call: payload -> Message
    src += ["def decode_message(p, seq, node):", *dec_head,
            f"    return make_message(NAME, {dec_dict}, seq, node, p if type(p) is bytes else bytes(p))", ""]
    source = "\n".join(src)
    exec(_CODE_CACHE.code(source, f"<codec {m.name}>"), ns)  # noqa: S102 - our own generated source
    return Generated(ns["pack"], ns["encode"], ns["frame"], ns["frame_values"], ns["decode"], ns["decode_message"],
                     payload, source, tuple(offsets))
