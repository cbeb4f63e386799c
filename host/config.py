"""The TOML configuration file (``--config FILE``): ports, tick rate, gains and limits.

Layout (every section and key optional; anything not listed is refused by name)::

    [host]
    port = "socket://127.0.0.1:7700"      # where the CLI/client reaches the firmware

    [firmware]
    tick_hz = 2000                         # wall-clock tick rate (Hz)
    board = "/dev/pts/5"                   # link URL to the board
    listen = "socket://127.0.0.1:7700"     # link URL the host connects to
    node_id = 1                            # CAN node id of this axis

    [firmware.params]                      # any name of protocol/params.py
    "fine.kp" = 2.0e8
    "ontarget.window" = 5e-9

    [board]                                # the same table as a stage file (`sim move --stage`)
    seed = 0
    listen = "socket://127.0.0.1:7701"
    alpha_m_per_v = 1.8e-9                 # any field of virtual_board.BoardConfig, SI numbers
    plant_gain_scale = 1.2
    [board.physics]                        # the same fields (older files); not both places
    noise_rms_m = 1e-9

Values are SI numbers, or strings with unit suffixes where a quantity is expected
(``"1nm"``, ``"2kHz"``). Validation is complete before anything is used: a bad file is
one :class:`ConfigError` naming the key, and nothing is half-applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from host.units import UnitError, parse_quantity
from protocol.params import PARAMS_BY_NAME, validate_value
from virtual_board.config import BoardConfig
from virtual_board.stage import config_from_table, read_toml

__all__ = ["ConfigError", "StackConfig", "load_config", "parse_config", "param_value", "UNIT_DIMENSIONS"]

#: parameter unit -> dimension understood by :func:`host.units.parse_quantity`
UNIT_DIMENSIONS = {"m": "length", "V": "voltage", "Hz": "frequency", "s": "time", "V/s": "rate"}


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the key."""


@dataclass(frozen=True)
class StackConfig:
    """A validated configuration. ``None`` means: use the command-line value or default."""

    host_port: str | None = None
    firmware_tick_hz: float | None = None
    firmware_board: str | None = None
    firmware_listen: str | None = None
    firmware_node_id: int | None = None
    firmware_params: dict[str, float] = field(default_factory=dict)
    board_seed: int | None = None
    board_listen: str | None = None
    board_physics: dict[str, Any] = field(default_factory=dict)

    def board_config(self, **overrides: Any) -> BoardConfig:
        """The board's physics with this file's values (and ``overrides``) applied."""
        return config_from_table({**self.board_physics, **overrides})


_SECTIONS: dict[str, set[str]] = {
    "host": {"port"},
    "firmware": {"tick_hz", "board", "listen", "node_id", "params"},
    "board": {"seed", "listen", "physics"} | {f.name for f in fields(BoardConfig)},
}


def _refuse_unknown(table: dict[str, Any], allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            choices = ", ".join(sorted(allowed))
            raise ConfigError(f"unknown key {where}{key!r} (allowed: {choices})")


def _string(value: Any, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{key}: expected a non-empty string, got {value!r}")
    return value


def _number(value: Any, key: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{key}: {value!r} outside [{lo:g}, {hi:g}]")
    return float(value)


def param_value(name: str, value: Any, prefix: str = "") -> float:
    """A firmware parameter's value from a file (config, study): a number, a string with a
    unit (``"5nm"``) or an enum name, checked against :data:`protocol.params.PARAMS`.
    Raises :class:`ConfigError` naming ``prefix + name`` (unknown, read-only, out of range)."""
    key = prefix + name
    p = PARAMS_BY_NAME.get(name)
    if p is None:
        raise ConfigError(f"unknown key {key!r} (not a firmware parameter)")
    if not p.writable:
        raise ConfigError(f"{key}: read-only parameter")
    if isinstance(value, str) and p.kind == "enum" and value in p.choices:
        value = p.choices.index(value)
    elif isinstance(value, str) and p.unit in UNIT_DIMENSIONS:
        try:
            value = parse_quantity(value, UNIT_DIMENSIONS[p.unit], name=key)
        except UnitError as exc:
            raise ConfigError(str(exc)) from None
    number = _number(value, key, -math.inf, math.inf)
    try:
        return validate_value(p, number)
    except ValueError as exc:
        raise ConfigError(f"{prefix}{exc}") from None


def parse_config(data: dict[str, Any]) -> StackConfig:
    """Validate a parsed TOML document."""
    _refuse_unknown(data, set(_SECTIONS), "")
    for name, allowed in _SECTIONS.items():
        section = data.get(name, {})
        if not isinstance(section, dict):
            raise ConfigError(f"[{name}] must be a table")
        _refuse_unknown(section, allowed, f"{name}.")
    host = data.get("host", {})
    fw = data.get("firmware", {})
    board = data.get("board", {})

    params: dict[str, float] = {}
    raw_params = fw.get("params", {})
    if not isinstance(raw_params, dict):
        raise ConfigError("[firmware.params] must be a table")
    for name, value in raw_params.items():
        params[name] = param_value(name, value, "firmware.params.")

    raw_physics = board.get("physics", {})
    if not isinstance(raw_physics, dict):
        raise ConfigError("[board.physics] must be a table")
    known = {f.name for f in fields(BoardConfig)}
    for name in raw_physics:
        if name not in known:
            raise ConfigError(f"unknown key board.physics.{name!r} (not a board parameter)")
    direct = {k: v for k, v in board.items() if k in known}
    both = sorted(set(direct) & set(raw_physics))
    if both:
        raise ConfigError(f"board.{both[0]} is given in [board] and in [board.physics]: keep one")
    physics: dict[str, Any] = {**raw_physics, **direct}
    try:  # the one board-table parser, shared with stage files (virtual_board.stage)
        config_from_table(physics)
    except ValueError as exc:
        raise ConfigError(f"board: {exc}") from None

    seed = board.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        raise ConfigError(f"board.seed: expected an integer in [0, 2^63), got {seed!r}")
    node = fw.get("node_id")
    if node is not None and (isinstance(node, bool) or not isinstance(node, int) or not 0 <= node <= 63):
        raise ConfigError(f"firmware.node_id: expected an integer in [0, 63], got {node!r}")
    tick = fw.get("tick_hz")
    if isinstance(tick, str):  # "2kHz": unit strings are accepted wherever a quantity is expected
        try:
            tick = parse_quantity(tick, "frequency", name="firmware.tick_hz")
        except UnitError as exc:
            raise ConfigError(str(exc)) from None
    return StackConfig(
        host_port=_string(host["port"], "host.port") if "port" in host else None,
        firmware_tick_hz=_number(tick, "firmware.tick_hz", 100.0, 100_000.0) if tick is not None else None,
        firmware_board=_string(fw["board"], "firmware.board") if "board" in fw else None,
        firmware_listen=_string(fw["listen"], "firmware.listen") if "listen" in fw else None,
        firmware_node_id=node,
        firmware_params=params,
        board_seed=seed,
        board_listen=_string(board["listen"], "board.listen") if "listen" in board else None,
        board_physics=physics,
    )


def load_config(path: str | Path) -> StackConfig:
    """Read and validate a TOML file."""
    try:
        data = read_toml(path, f"config file {str(path)!r}")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return parse_config(data)
