"""The firmware's live parameter values, validated against :mod:`protocol.params`.

Validation happens at the boundary (STYLE item 8): construction overrides with an
unknown name or id raise ``KeyError``, bad values ``ValueError``; at run time
:meth:`ParamStore.check` returns the nack code a SET_PARAM would get and
:meth:`ParamStore.set` applies a value only if that code is ``OK`` (never half-applied).
Cross-parameter rules (checked on every write and on construction):

* ``limits.soft_min`` < ``limits.soft_max``;
* ``fine.ff_voltage_limit`` <= ``fine.voltage_limit``;
* ``telemetry.rate_hz`` <= ``info.tick_hz`` (one sample per tick at most: a higher rate
  was accepted and silently meant the tick rate).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from protocol.enums import ErrorCode
from protocol.params import PARAMS, PARAMS_BY_NAME, Param, param, validate_value

__all__ = ["ParamStore"]


class ParamStore:
    """Parameter values by id. ``tick_hz`` fills the read-only ``info.tick_hz``."""

    def __init__(self, tick_hz: float, overrides: Mapping[str | int, float] | None = None) -> None:
        self._values: dict[int, float] = {p.id: float(p.default) for p in PARAMS.values()}
        self._values[param("info.tick_hz").id] = float(tick_hz)
        for key, value in (overrides or {}).items():
            p = param(key)  # KeyError names an unknown key
            if not p.writable:
                raise ValueError(f"{p.name} is read-only")
            self._values[p.id] = validate_value(p, float(value))
        problem = self._cross_check(self._values)
        if problem:
            raise ValueError(problem)
        #: the same values by name, kept in step with every write: a plain dict, so the
        #: tick reads a parameter with one C-level lookup (never write to it directly)
        self.by_name: dict[str, float] = {PARAMS[pid].name: v for pid, v in self._values.items()}

    def __getitem__(self, name: str) -> float:
        """Value of the parameter called ``name`` (``KeyError`` if unknown)."""
        return self.by_name[name]

    def get(self, pid: int) -> tuple[ErrorCode, float]:
        """(OK, value) or (UNKNOWN_PARAM, nan)."""
        if pid not in PARAMS:
            return ErrorCode.UNKNOWN_PARAM, math.nan
        return ErrorCode.OK, self._values[pid]

    def check(self, pid: int, value: float) -> ErrorCode:
        """The code writing ``value`` to ``pid`` would get; changes nothing."""
        p: Param | None = PARAMS.get(pid)
        if p is None:
            return ErrorCode.UNKNOWN_PARAM
        if not p.writable:
            return ErrorCode.READ_ONLY
        try:
            v = validate_value(p, float(value))
        except (TypeError, ValueError):
            return ErrorCode.OUT_OF_RANGE
        trial = dict(self._values)
        trial[pid] = v
        return ErrorCode.OUT_OF_RANGE if self._cross_check(trial) else ErrorCode.OK

    def set(self, pid: int, value: float) -> ErrorCode:
        """Write ``value`` if :meth:`check` says OK; returns that code."""
        code = self.check(pid, value)
        if code == ErrorCode.OK:
            self._values[pid] = float(value)
            self.by_name[PARAMS[pid].name] = float(value)
        return code

    def snapshot(self) -> dict[str, float]:
        """All values by name."""
        return {PARAMS[pid].name: v for pid, v in sorted(self._values.items())}

    @staticmethod
    def _cross_check(values: Mapping[int, float]) -> str:
        def v(name: str) -> float:
            return values[PARAMS_BY_NAME[name].id]

        if not v("limits.soft_min") < v("limits.soft_max"):
            return "limits.soft_min must be below limits.soft_max"
        if v("fine.ff_voltage_limit") > v("fine.voltage_limit"):
            return "fine.ff_voltage_limit must not exceed fine.voltage_limit"
        if v("telemetry.rate_hz") > v("info.tick_hz"):
            return "telemetry.rate_hz must not exceed the tick rate info.tick_hz"
        return ""
