"""Parse and format physical quantities with unit suffixes.

Users type values such as ``100nm``, ``1.5um``, ``2mm``, ``80V``, ``1kHz``, ``20ms`` or
``1e6V/s`` or ``0.5mm/s``. :func:`parse_quantity` turns one into a float in SI units (m, V,
Hz, s, V/s, m/s)
and refuses a value whose unit has the wrong dimension, with a one-line message naming
the value. A bare number is read in the caller's default unit.
"""

from __future__ import annotations

import math
import re

__all__ = ["UnitError", "parse_quantity", "format_length", "DIMENSIONS"]


class UnitError(ValueError):
    """A value that could not be read as the quantity asked for."""


_LENGTH = {"pm": 1e-12, "nm": 1e-9, "um": 1e-6, "µm": 1e-6, "mm": 1e-3, "cm": 1e-2, "m": 1.0}
_VOLTAGE = {"mV": 1e-3, "V": 1.0, "kV": 1e3}
_FREQUENCY = {"mHz": 1e-3, "Hz": 1.0, "kHz": 1e3, "MHz": 1e6}
_TIME = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}
_RATE = {"V/s": 1.0, "V/ms": 1e3, "V/us": 1e6, "V/µs": 1e6, "kV/s": 1e3, "mV/s": 1e-3}
_VELOCITY = {"nm/s": 1e-9, "um/s": 1e-6, "µm/s": 1e-6, "mm/s": 1e-3, "m/s": 1.0}

#: dimension name -> (suffix table, SI unit name). A suffix is matched as written (``mHz``
#: is milli, ``MHz`` mega); another capitalisation is accepted only where it names one
#: unit of the table (``khz``, ``v``), and refused where it could be two (``mhz``).
DIMENSIONS: dict[str, tuple[dict[str, float], str]] = {
    "length": (_LENGTH, "m"),
    "voltage": (_VOLTAGE, "V"),
    "frequency": (_FREQUENCY, "Hz"),
    "time": (_TIME, "s"),
    "rate": (_RATE, "V/s"),
    "velocity": (_VELOCITY, "m/s"),
}

#: the Greek small letter mu (U+03BC), which keyboards type for micro, and the micro sign
#: (U+00B5) that the tables use: the two look identical
_GREEK_MU, _MICRO_SIGN = "\u03bc", "\u00b5"


def _scale(suffix: str, table: dict[str, float], dimension: str, name: str, text: str) -> float:
    """The factor of ``suffix`` in ``table`` (see :data:`DIMENSIONS` for the case rule)."""
    suffix = suffix.replace(_GREEK_MU, _MICRO_SIGN)
    if suffix in table:
        return table[suffix]
    same = [k for k in table if k.lower() == suffix.lower()]
    if len(same) == 1:
        return table[same[0]]
    units = ", ".join(sorted(table))
    if len(same) > 1:
        raise UnitError(f"{name}: unit {suffix!r} in {text!r} is ambiguous: write {' or '.join(sorted(same))}")
    raise UnitError(f"{name}: unit {suffix!r} in {text!r} is not a {dimension} unit ({units})")


_NUMBER = re.compile(r"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([^\s\d].*?)?\s*$")


def parse_quantity(text: str | float | int, dimension: str, *, name: str = "value") -> float:
    """Return ``text`` in SI units of ``dimension`` (one of :data:`DIMENSIONS`).

    ``name`` appears in the error message (for example the CLI option). A bare number is
    taken in the SI unit of the dimension. NaN and infinity are refused.
    """
    if dimension not in DIMENSIONS:
        raise ValueError(f"unknown dimension {dimension!r}")
    table = DIMENSIONS[dimension][0]
    if isinstance(text, int | float) and not isinstance(text, bool):
        value = float(text)
        scale = 1.0
    else:
        match = _NUMBER.match(str(text))
        if match is None:
            raise UnitError(f"{name}: cannot read {text!r} as a {dimension} (e.g. 100{_example(dimension)})")
        value = float(match.group(1))
        suffix = match.group(2)
        scale = 1.0 if suffix is None else _scale(suffix, table, dimension, name, str(text))
    result = value * scale
    if not math.isfinite(result):
        raise UnitError(f"{name}: {text!r} is not a finite {dimension}")
    return result


def _example(dimension: str) -> str:
    return {"length": "nm", "voltage": "V", "frequency": "Hz", "time": "ms", "rate": "V/s",
            "velocity": "mm/s"}[dimension]


def format_length(meters: float, signed: bool = False) -> str:
    """A length with nm resolution whatever its size (``1.000000 mm``, ``523.412 um``,
    ``12.3 nm``); ``signed`` always shows the sign."""
    sign = "+" if signed else ""
    a = abs(meters)
    if a >= 1e-3:
        return f"{meters * 1e3:{sign}.6f} mm"
    if a >= 1e-6:
        return f"{meters * 1e6:{sign}.3f} um"
    return f"{meters * 1e9:{sign}.1f} nm"
