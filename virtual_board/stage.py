"""Stages that differ from the model: one read from a TOML file, or one drawn at random.

SPEC §3.3: "the controller's alpha, U0 and plant model are its own parameters: the stage
it drives may differ (mismatch) and it must still work". A stage is a
:class:`~virtual_board.config.BoardConfig`; only the board is built from it, the firmware
keeps its own nominal parameters.

A stage file is TOML with one ``[board]`` table of BoardConfig fields, SI numbers (the
same keys and units as the dataclass; no unit suffixes)::

    [board]
    alpha_m_per_v = 1.8e-9        # m/V, step per volt above U0
    u0_v = 30.0                   # V, dead zone of the step law
    plant_gain_scale = 1.2        # x the sub-step model's static gain (0.947 nm/V)
    plant_pole_scale = 0.8        # x every pole of the sub-step model
    friction_variation = 0.15     # peak relative step variation along the travel

Anything else (another table, an unknown key, a value that is not a number) is refused
with one line naming it, and so is a file that is not TOML text.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, fields, replace
from pathlib import Path

from virtual_board.config import BoardConfig

__all__ = ["load_stage", "read_toml", "config_from_table", "draw_mismatch", "stage_summary", "MISMATCH_KEYS", "MAX_MISMATCH"]

#: the BoardConfig fields :func:`draw_mismatch` draws, in the order of the draws
MISMATCH_KEYS = ("alpha_m_per_v", "u0_v", "plant_gain_scale", "plant_pole_scale", "friction_variation")
#: largest relative mismatch :func:`draw_mismatch` accepts (dimensionless): beyond it a
#: draw can reach a non-positive alpha or plant scale
MAX_MISMATCH = 0.9

_FLOAT_FIELDS = frozenset(f.name for f in fields(BoardConfig) if f.type == "float")


def config_from_table(table: Mapping[str, object], base: BoardConfig | None = None) -> BoardConfig:
    """``base`` (default: nominal) with a ``[board]`` table's values applied.

    Every key must be a BoardConfig field and every value a number (TOML integer or
    float; booleans and strings are refused); the ranges are BoardConfig's own. Raises
    ValueError naming the key."""
    values: dict[str, object] = {}
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"board config {key}={value!r} is not a number")
        values[key] = float(value) if key in _FLOAT_FIELDS else value  # TOML 30 for 30.0
    # from_mapping refuses an unknown key by name; the base supplies the rest
    return BoardConfig.from_mapping({**asdict(base or BoardConfig()), **values})


def read_toml(path: str | Path, where: str) -> dict[str, object]:
    """The parsed TOML document at ``path``; every way a file can be wrong (missing, a
    directory, unreadable, binary, not TOML) is one ValueError starting ``where:``. Shared
    by stage files and the stack's ``--config`` (host/config.py)."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{where}: not found") from None
    except IsADirectoryError:
        raise ValueError(f"{where}: is a directory, not a TOML file") from None
    except OSError as exc:
        raise ValueError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{where}: not a TOML text file (not UTF-8; binary?)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{where}: not valid TOML ({exc})") from None


def load_stage(path: str | Path) -> BoardConfig:
    """Read a stage file (see the module docstring) into a BoardConfig.

    Raises ValueError, one line starting ``stage file '<path>':``, for a missing file, a
    directory, a binary or non-TOML file, a missing ``[board]`` table, another top-level
    key, an unknown ``[board]`` key or a value out of range."""
    where = f"stage file {str(path)!r}"
    data = read_toml(path, where)
    for key in data:
        if key != "board":
            raise ValueError(f"{where}: unknown top-level key {key!r} (a stage file has only a [board] table)")
    table = data.get("board")
    if not isinstance(table, dict):
        raise ValueError(f"{where}: no [board] table")
    try:
        return config_from_table(table)
    except ValueError as exc:
        raise ValueError(f"{where}: [board]: {exc}") from None


def draw_mismatch(x: float, seed: int, base: BoardConfig | None = None) -> BoardConfig:
    """A stage drawn around ``base`` (default: nominal): each of :data:`MISMATCH_KEYS`
    (alpha m/V, U0 V, plant gain and pole scales, friction variation, all positive)
    times an independent factor uniform in [1 - x, 1 + x].

    ``x`` is the relative mismatch (dimensionless, 0 <= x <= 0.9; 0 returns ``base``'s
    values); ``seed`` (integer >= 0) seeds numpy's default Generator (PCG64), so a seed
    always gives the same stage. The factors are drawn in one call in the order of
    :data:`MISMATCH_KEYS`. Raises ValueError for x or seed out of range, or a drawn value
    outside BoardConfig's ranges (possible only around an extreme ``base``)."""
    if isinstance(x, bool) or not isinstance(x, int | float) or not (math.isfinite(x) and 0.0 <= x <= MAX_MISMATCH):
        raise ValueError(f"mismatch {x!r} outside [0, {MAX_MISMATCH:g}]")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"mismatch seed {seed!r} must be an integer >= 0")
    cfg = base or BoardConfig()
    import numpy as np  # here, not at import: hosts read stage files without numpy

    factors = np.random.default_rng(seed).uniform(1.0 - x, 1.0 + x, size=len(MISMATCH_KEYS))
    drawn = {key: getattr(cfg, key) * float(k) for key, k in zip(MISMATCH_KEYS, factors, strict=True)}
    try:
        return replace(cfg, **drawn)
    except ValueError as exc:
        raise ValueError(f"mismatch draw: {exc}") from None


def stage_summary(config: BoardConfig) -> dict[str, float]:
    """The stage's values that may differ from the model (:data:`MISMATCH_KEYS`), for reports."""
    return {key: getattr(config, key) for key in MISMATCH_KEYS}
