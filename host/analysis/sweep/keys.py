"""The keys a study may set or vary, and how each value is checked (SI units).

Shared by the ``[scenario]`` table and the ``[axes]`` of a study file
(:mod:`host.analysis.sweep.study`): a key is one of :data:`DEFAULTS`' names, ``board.<field>``
(a :class:`~virtual_board.config.BoardConfig` field) or ``params.<name>`` (a writable
firmware parameter, protocol/params.py); :data:`UNSUPPORTED` keys are refused with the
reason. A quantity may be a number in SI units or a string with a unit suffix (``"5nm"``).
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

from host.config import ConfigError, param_value
from host.units import UnitError, parse_quantity
from virtual_board.config import BoardConfig
from virtual_board.stage import MAX_MISMATCH, config_from_table

__all__ = ["StudyError", "UNSUPPORTED", "DEFAULTS", "check_value", "quantity"]


class StudyError(ValueError):
    """A study file that cannot be run; the one-line message names the key."""


#: axes a sweep cannot vary yet, with the reason (refused by name)
UNSUPPORTED: dict[str, str] = {
    "board.noise_rms_m": "use noise_m (the run's interferometer noise replaces the stage's)",
}

_BOARD_FIELDS = {f.name: f.type for f in fields(BoardConfig)}
#: a scalar key -> (kind, low, high); kind is a parse_quantity dimension, "float", "enum" or "bool"
_SCALARS: dict[str, tuple[str, float, float]] = {
    "tick_hz": ("frequency", 1e3, 2e5),
    "noise_m": ("length", 0.0, 1e-6),
    "jitter": ("float", 0.0, math.nextafter(1.0, 0.0)),
    "missed_tick_rate": ("float", 0.0, 0.5),
    "dwell_s": ("time", 1e-6, 1.0),
    "mismatch": ("float", 0.0, MAX_MISMATCH),
    "rate_limit": ("bool", 0, 1),
    "controller": ("enum", 0, 0),
    "fine": ("enum", 0, 0),
}
_CHOICES = {"controller": ("uf", "bc"), "fine": ("pi", "2dof")}
#: the scenario's defaults, those of ``stickslip sim move``
DEFAULTS: dict[str, Any] = {"controller": "uf", "fine": "pi", "rate_limit": True, "tick_hz": 20_000.0,
                            "noise_m": 1e-9, "jitter": 0.0, "dwell_s": 5e-3, "mismatch": 0.0,
                            "missed_tick_rate": 0.0}
#: a board field's unit by its name's suffix, for values given with a unit
_BOARD_DIMENSION = {"_m": "length", "_v": "voltage", "_s": "time", "_hz": "frequency", "_v_per_s": "rate"}


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise StudyError(f"{key}: expected a number, got {value!r}")
    return float(value)


def quantity(value: Any, key: str, dimension: str | None) -> float:
    if isinstance(value, str) and dimension is not None:
        try:
            return parse_quantity(value, dimension, name=key)
        except UnitError as exc:
            raise StudyError(str(exc)) from None
    return _number(value, key)


def check_value(key: str, value: Any) -> Any:
    """``value`` of ``key`` (scenario or axis key) validated and normalised (SI floats,
    enum names, bools, ints for integer board fields). Raises StudyError naming the key."""
    if key in UNSUPPORTED:
        raise StudyError(f"{key}: {UNSUPPORTED[key]}")
    if key in _SCALARS:
        kind, lo, hi = _SCALARS[key]
        if kind == "enum":
            if value not in _CHOICES[key]:
                raise StudyError(f"{key}: {value!r} is not one of {', '.join(_CHOICES[key])}")
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise StudyError(f"{key}: expected true or false, got {value!r}")
            return value
        number = quantity(value, key, None if kind == "float" else kind)
        if not lo <= number <= hi:
            raise StudyError(f"{key}: {value!r} outside [{lo:g}, {hi:g}]")
        return number
    if key.startswith("board."):
        name = key[len("board."):]
        if name not in _BOARD_FIELDS:
            raise StudyError(f"unknown key {key!r} (not a board parameter)")
        dimension = next((d for s, d in _BOARD_DIMENSION.items() if name.endswith(s)), None)
        number = quantity(value, key, dimension)
        if _BOARD_FIELDS[name] == "int":
            if number != int(number):
                raise StudyError(f"{key}: {value!r} must be an integer")
            number = int(number)
        try:
            config_from_table({name: number})
        except ValueError as exc:
            raise StudyError(f"{key}: {exc}") from None
        return number
    if key.startswith("params."):
        try:  # the config file's rule for a parameter value (host.config)
            return param_value(key[len("params."):], value, "params.")
        except ConfigError as exc:
            raise StudyError(str(exc)) from None
    allowed = ", ".join(sorted(_SCALARS)) + ", board.<field>, params.<name>"
    raise StudyError(f"unknown key {key!r} (allowed: {allowed})")
