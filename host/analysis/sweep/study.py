"""Study files: what a sweep runs, validated before anything runs.

A study is TOML with three tables (anything else is refused by name, one line)::

    [study]
    name = "robustness"         # default: the file's stem
    seeds = 8                   # seeds per point (stages, noise, jitter: each seed one stage)
    first_seed = 0              # seeds first_seed .. first_seed + seeds - 1
    seed = 0                    # seeds the draws of random axes (not the runs)
    keep = ["settle_max_ms"]    # metric columns to keep (default: all); ids and axes always

    [scenario]                  # the fixed part of every run (any key of KEYS below)
    targets = ["10um", "10.1um", "10.05um"]   # absolute targets from 0, lengths
    controller = "uf"
    [scenario.params]           # firmware parameters (protocol/params.py names)
    "fine.kp" = 3.8e8
    [scenario.board]            # BoardConfig fields of the stage (SI numbers)
    friction_variation = 0.1

    [axes]                      # what varies; the runs are the product of all axes x seeds
    mismatch = [0.0, 0.2, 0.4]                                  # a list
    "params.fine.ki" = { range = [2000, 16000], count = 4, scale = "log" }
    "board.friction_variation" = { distribution = "uniform", low = 0.0, high = 0.3, count = 3 }

Keys (scenario or axes; a quantity may be a number in SI units or a string with a unit
suffix, ``"5nm"``):

* ``controller`` ("uf" | "bc"), ``fine`` ("pi" | "2dof"), ``rate_limit`` (bool);
* ``tick_hz`` (Hz, 1 kHz..200 kHz), ``noise_m`` (m, 0..1 um, the interferometer's RMS),
  ``jitter`` (tick lateness, fraction of a period, 0 <= j < 1, uniform, seeded),
  ``dwell_s`` (s, (0, 1], time on target that ends a segment);
* ``mismatch`` (relative, 0..0.9): alpha, U0, plant gain and poles and the friction
  variation each drawn within +-mismatch of the stage (``draw_mismatch``, seeded by the
  run's seed, so one seed is one stage at every point);
* ``board.<field>``: any :class:`~virtual_board.config.BoardConfig` field but
  ``noise_rms_m`` (that is ``noise_m``); ``params.<name>``: any writable firmware parameter.

``missed_tick_rate`` (0..0.5): the probability that a tick comes a whole period late, so
the firmware misses the next one (seeded: ``VirtualClock(missed_rate=...)``).

A random axis draws its ``count`` values once, from numpy's Generator seeded by
``[study.seed, crc32(axis name)]``: the same file always gives the same values.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from host.analysis.sweep.keys import DEFAULTS, UNSUPPORTED, StudyError, check_value, quantity
from virtual_board.config import BoardConfig
from virtual_board.stage import config_from_table, read_toml

__all__ = ["StudyError", "Study", "RunSpec", "load_study", "parse_study", "run_id_of", "UNSUPPORTED"]


_TOP = {"study", "scenario", "axes"}
_STUDY_KEYS = {"name", "seeds", "first_seed", "seed", "keep"}
_AXIS_FORMS = {"values", "range", "count", "scale", "distribution", "low", "high"}


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run: the scenario with one point of the axes applied, and its seed.

    ``settings`` maps every scenario/axis key to its value (SI units); ``point`` holds the
    axis values only, in the axes' order. Pure data: picklable for any executor. (Slots,
    and the point's tuples shared by its seeds: a study of 10^6 runs stays a few hundred MB.)"""

    run_id: str
    point_id: str
    index: int
    seed: int
    targets_m: tuple[float, ...]
    settings: tuple[tuple[str, Any], ...]
    point: tuple[tuple[str, Any], ...]
    keep: tuple[str, ...] | None

    def get(self, key: str) -> Any:
        return dict(self.settings).get(key, DEFAULTS.get(key))


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=repr)


def run_id_of(scenario: Mapping[str, Any], point: Mapping[str, Any], seed: int | None) -> str:
    """A stable id (12 hex digits) of a run: SHA-256 of the scenario, the point's values and
    the seed (``None``: the point's id, shared by its seeds). Floats enter as their repr,
    so the id changes exactly when a number does."""
    text = _canonical({"scenario": dict(scenario), "point": dict(point), "seed": seed})
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Axis:
    """One axis: its key and its values (validated, in run order)."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Study:
    """A validated study: :meth:`runs` expands it, in a fixed order (axes in file order,
    the last fastest, then seeds)."""

    name: str
    seeds: int
    first_seed: int
    seed: int
    keep: tuple[str, ...] | None
    targets_m: tuple[float, ...]
    scenario: dict[str, Any]
    axes: tuple[Axis, ...]

    def __len__(self) -> int:
        return math.prod(len(a.values) for a in self.axes) * self.seeds

    @property
    def axis_keys(self) -> tuple[str, ...]:
        return tuple(a.key for a in self.axes)

    def runs(self) -> Iterator[RunSpec]:
        """Every run of the study, in order."""
        fixed = {"targets_m": list(self.targets_m), **self.scenario}
        index = 0
        for values in itertools.product(*(a.values for a in self.axes)):
            point = dict(zip(self.axis_keys, values, strict=True))
            point_id = run_id_of(fixed, point, None)
            settings = tuple({**self.scenario, **point}.items())
            for seed in range(self.first_seed, self.first_seed + self.seeds):
                yield RunSpec(run_id_of(fixed, point, seed), point_id, index, seed, self.targets_m,
                              settings, tuple(point.items()), self.keep)
                index += 1

    def find(self, run_id: str) -> RunSpec:
        """The run with ``run_id``; StudyError if the study has none."""
        for spec in self.runs():
            if spec.run_id == run_id:
                return spec
        raise StudyError(f"run id {run_id!r} is not a run of study {self.name!r} (changed since?)")


def _axis(key: str, spec: Any, rng_seed: int) -> Axis:
    if isinstance(spec, list):
        spec = {"values": spec}
    if not isinstance(spec, dict):
        raise StudyError(f"axes.{key}: expected a list or a table (values / range / distribution)")
    for k in spec:
        if k not in _AXIS_FORMS:
            raise StudyError(f"unknown key axes.{key}.{k!r} (allowed: {', '.join(sorted(_AXIS_FORMS))})")
    forms = [f for f in ("values", "range", "distribution") if f in spec]
    if len(forms) != 1:
        raise StudyError(f"axes.{key}: give exactly one of values, range, distribution")
    form = forms[0]
    extra = set(spec) - {"values"} if form == "values" else (
        set(spec) - {"range", "count", "scale"} if form == "range" else set(spec) - {"distribution", "low", "high", "count"})
    if extra:
        raise StudyError(f"axes.{key}: {sorted(extra)[0]!r} does not go with {form}")
    if form == "values":
        raw = spec["values"]
        if not isinstance(raw, list) or not raw:
            raise StudyError(f"axes.{key}.values: expected a non-empty list")
        values = [check_value(key, v) for v in raw]
    else:
        count = spec.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 100_000:
            raise StudyError(f"axes.{key}.count: expected an integer in [1, 100000], got {count!r}")
        if form == "range":
            bounds = spec["range"]
            if not isinstance(bounds, list) or len(bounds) != 2:
                raise StudyError(f"axes.{key}.range: expected [low, high]")
            lo, hi = (check_value(key, b) for b in bounds)
            scale = spec.get("scale", "linear")
            if scale not in ("linear", "log"):
                raise StudyError(f"axes.{key}.scale: {scale!r} is not linear or log")
        else:
            if "low" not in spec or "high" not in spec:
                raise StudyError(f"axes.{key}: a distribution needs low and high")
            lo, hi = check_value(key, spec["low"]), check_value(key, spec["high"])
            scale = spec["distribution"]
            if scale not in ("uniform", "loguniform"):
                raise StudyError(f"axes.{key}.distribution: {scale!r} is not uniform or loguniform")
        if isinstance(lo, bool | str) or isinstance(hi, bool | str):
            raise StudyError(f"axes.{key}: {form} needs numbers; give values for a choice")
        if hi < lo:
            raise StudyError(f"axes.{key}: high {hi!r} < low {lo!r}")
        if scale in ("log", "loguniform") and lo <= 0:
            raise StudyError(f"axes.{key}: a log scale needs low > 0")
        if form == "range":
            grid = (np.geomspace(lo, hi, count) if scale == "log" else np.linspace(lo, hi, count))
        else:
            rng = np.random.default_rng([rng_seed, zlib.crc32(key.encode())])
            u = rng.uniform(0.0, 1.0, size=count)
            grid = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))) if scale == "loguniform" else lo + u * (hi - lo)
        values = [check_value(key, float(min(max(v, lo), hi))) for v in grid]
    if len(set(map(repr, values))) != len(values):
        raise StudyError(f"axes.{key}: repeated values")
    return Axis(key, tuple(values))


def _int(table: Mapping[str, Any], key: str, default: int, lo: int, hi: int) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise StudyError(f"study.{key}: expected an integer in [{lo}, {hi}], got {value!r}")
    return value


def _flatten(table: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The scenario's keys with [scenario.params] and [scenario.board] as dotted keys."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in ("params", "board"):
            if not isinstance(value, dict):
                raise StudyError(f"[{where}.{key}] must be a table")
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def parse_study(data: Mapping[str, Any], name: str = "study") -> Study:
    """Validate a parsed study document (see the module docstring)."""
    from host.analysis.sweep.run import METRICS  # the metric names, for `keep`

    for key in data:
        if key not in _TOP:
            raise StudyError(f"unknown top-level key {key!r} (allowed: axes, scenario, study)")
    for key in _TOP:
        if not isinstance(data.get(key, {}), dict):
            raise StudyError(f"[{key}] must be a table")
    study: Mapping[str, Any] = data.get("study", {})
    for key in study:
        if key not in _STUDY_KEYS:
            raise StudyError(f"unknown key study.{key!r} (allowed: {', '.join(sorted(_STUDY_KEYS))})")
    title = study.get("name", name)
    if not isinstance(title, str) or not title:
        raise StudyError(f"study.name: expected a non-empty string, got {title!r}")
    keep = study.get("keep")
    if keep is not None:
        if not isinstance(keep, list) or not all(isinstance(k, str) for k in keep):
            raise StudyError("study.keep: expected a list of metric names")
        for k in keep:
            if k not in METRICS:
                raise StudyError(f"study.keep: unknown metric {k!r} (allowed: {', '.join(METRICS)})")
        keep = tuple(keep)
    scenario = _flatten(data.get("scenario", {}), "scenario")
    raw_targets = scenario.pop("targets", None)
    if not isinstance(raw_targets, list) or not raw_targets:
        raise StudyError("scenario.targets: expected a non-empty list of lengths (e.g. [\"100nm\", \"10um\"])")
    targets = tuple(quantity(t, "scenario.targets", "length") for t in raw_targets)
    for t in targets:
        if abs(t) > 0.2:
            raise StudyError(f"scenario.targets: {t!r} m outside +-200 mm (the protocol's position range)")
    settings = {k: check_value(k, v) for k, v in scenario.items()}
    seed = _int(study, "seed", 0, 0, 2**63 - 1)
    axes = tuple(_axis(k, v, seed) for k, v in data.get("axes", {}).items())
    for axis in axes:
        if axis.key in settings:
            raise StudyError(f"axes.{axis.key}: also fixed in [scenario]; keep one")
    out = Study(title, _int(study, "seeds", 1, 1, 1_000_000), _int(study, "first_seed", 0, 0, 2**62),
                seed, keep, targets, settings, axes)
    if len(out) > 10_000_000:
        raise StudyError(f"study has {len(out)} runs (> 10^7); split it")
    # a combination of board values can break an ordering BoardConfig needs: find it now
    board_axes = [a for a in axes if a.key.startswith("board.")]
    fixed_board = {k[6:]: v for k, v in settings.items() if k.startswith("board.")}
    for values in itertools.product(*(a.values for a in board_axes)):
        table = {**fixed_board, **{a.key[6:]: v for a, v in zip(board_axes, values, strict=True)}}
        try:
            config_from_table(table)
        except ValueError as exc:
            raise StudyError(f"board values {table}: {exc}") from None
    return out


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; StudyError (one line, naming the key) if it is wrong."""
    where = f"study file {str(path)!r}"
    try:
        data = read_toml(path, where)
    except ValueError as exc:
        raise StudyError(str(exc)) from None
    try:
        return parse_study(data, Path(path).stem)
    except StudyError as exc:
        raise StudyError(f"{where}: {exc}") from None


def board_config_of(spec: RunSpec) -> BoardConfig:
    """The stage a run's board emulates: the scenario's and the point's board values, then
    the ``mismatch`` draw around them chosen by the run's seed."""
    from virtual_board.stage import draw_mismatch

    settings = dict(spec.settings)
    table = {k[6:]: v for k, v in settings.items() if k.startswith("board.")}
    base = config_from_table(table) if table else BoardConfig()
    mismatch = float(settings.get("mismatch", 0.0))
    return draw_mismatch(mismatch, spec.seed, base) if mismatch > 0.0 else base


def asdict_spec(spec: RunSpec) -> dict[str, Any]:
    """``spec`` as plain data (JSON-able)."""
    return asdict(spec)
