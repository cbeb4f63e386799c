"""Parse and format physical quantities with unit suffixes.

Users type values such as ``100nm``, ``1.5um``, ``2mm``, ``80V``, ``1kHz``, ``20ms`` or
``1e6V/s``. :func:`parse_quantity` turns one into a float in SI units (m, V, Hz, s, V/s)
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
_VOLTAGE = {"mv": 1e-3, "v": 1.0, "kv": 1e3}
_FREQUENCY = {"hz": 1.0, "khz": 1e3, "mhz": 1e6}
_TIME = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}
_RATE = {"v/s": 1.0, "v/ms": 1e3, "v/us": 1e6, "v/µs": 1e6, "kv/s": 1e3, "mv/s": 1e-3}

#: dimension name -> (suffix table, SI unit name). Suffixes are matched case-insensitively.
DIMENSIONS: dict[str, tuple[dict[str, float], str]] = {
    "length": (_LENGTH, "m"),
    "voltage": (_VOLTAGE, "V"),
    "frequency": (_FREQUENCY, "Hz"),
    "time": (_TIME, "s"),
    "rate": (_RATE, "V/s"),
}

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
        if suffix is None:
            scale = 1.0
        else:
            key = suffix.lower()
            if key not in table:
                units = ", ".join(sorted({k for k in table}))
                raise UnitError(f"{name}: unit {suffix!r} in {text!r} is not a {dimension} unit ({units})")
            scale = table[key]
    result = value * scale
    if not math.isfinite(result):
        raise UnitError(f"{name}: {text!r} is not a finite {dimension}")
    return result


def _example(dimension: str) -> str:
    return {"length": "nm", "voltage": "V", "frequency": "Hz", "time": "ms", "rate": "V/s"}[dimension]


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
