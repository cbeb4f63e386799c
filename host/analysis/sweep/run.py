"""The run function: one :class:`~host.analysis.sweep.study.RunSpec` in, one flat row out.

A run is a deterministic lock-step ``sim move`` (:func:`host.sim.lockstep.run_moves`) of
the scenario's targets on the run's stage, judged on the board's TRUE position (SPEC §6).
The function is pure apart from the wall clock it reports (``wall_s``, ``rtf``: the only
columns that differ between two runs of the same spec, see :data:`TIMING`), so any executor
(a process pool, a Dask worker) gives the same row.

Columns (lengths nm, times ms, voltages V):

* ids: ``run_id``, ``point_id``, ``index`` (order in the study), ``seed``; the axes as
  ``p.<key>``; the drawn stage as ``stage.<field>``;
* per target ``i`` (``t<i>.``): ``reached`` (on truth), ``settle_time_ms``,
  ``overshoot_nm``, ``final_error_nm``, ``efficiency``, ``handovers``, ``fine_slip_events``,
  ``failed`` (the firmware's named reason, or "");
* run-wide (:data:`METRICS`): ``success`` (every target reached on truth, no slip while the
  fine loop drove, no fault, no error), ``n_reached``, ``settle_max_ms`` (the slowest target;
  None if one was not reached), ``settle_total_ms``, ``overshoot_max_nm``,
  ``final_error_max_nm`` (largest |final error|), ``efficiency`` (the longest move's),
  ``handovers``, ``arrival_resteps``, ``slip_events``, ``fine_slip_events``, ``faults``,
  ``fault_reason``, ``max_abs_voltage_v``, ``max_fine_slew_v_per_s``, ``board_clamp_count``,
  ``sim_time_s``, ``ticks``, ``error`` (a run whose values the stack refused), ``wall_s``,
  ``rtf`` (simulated s per wall-clock s).
"""

from __future__ import annotations

import time
from typing import Any

from host.analysis.sweep.study import RunSpec, board_config_of

__all__ = ["run_one", "run_batch", "trace_of", "METRICS", "TARGET_METRICS", "TIMING", "columns_of"]

#: per-target columns (``t<i>.<name>``) and their kinds
TARGET_METRICS: dict[str, str] = {
    "reached": "bool", "settle_time_ms": "float", "overshoot_nm": "float", "final_error_nm": "float",
    "efficiency": "float", "handovers": "int", "fine_slip_events": "int", "failed": "str",
}
#: run-wide metric columns and their kinds (``study.keep`` chooses among these; ``success``
#: and ``error`` are always kept, ``targets`` stands for the per-target columns)
METRICS: dict[str, str] = {
    "success": "bool", "n_reached": "int", "settle_max_ms": "float", "settle_total_ms": "float",
    "overshoot_max_nm": "float", "final_error_max_nm": "float", "efficiency": "float",
    "handovers": "int", "arrival_resteps": "int", "slip_events": "int", "fine_slip_events": "int",
    "faults": "int", "fault_reason": "str", "max_abs_voltage_v": "float", "max_fine_slew_v_per_s": "float",
    "board_clamp_count": "int", "sim_time_s": "float", "ticks": "int", "missed_ticks": "int", "error": "str",
    "wall_s": "float", "rtf": "float", "targets": "per-target",
}
#: columns that are wall-clock measurements (differ between two runs of one spec)
TIMING = ("wall_s", "rtf")
_STAGE_FIELDS = ("alpha_m_per_v", "u0_v", "plant_gain_scale", "plant_pole_scale", "friction_variation")


def columns_of(spec: RunSpec) -> dict[str, str]:
    """Every column of ``spec``'s row and its kind (bool, int, float, str; axes by value)."""
    cols: dict[str, str] = {"run_id": "str", "point_id": "str", "index": "int", "seed": "int"}
    for key, value in spec.point:
        cols[f"p.{key}"] = ("bool" if isinstance(value, bool) else "str" if isinstance(value, str)
                            else "int" if isinstance(value, int) else "float")
    cols.update({f"stage.{f}": "float" for f in _STAGE_FIELDS})
    keep = (*spec.keep, "success", "error") if spec.keep else tuple(METRICS)  # the judgement always
    cols.update({m: METRICS[m] for m in METRICS if m in keep and m != "targets"})
    if "targets" in keep:
        for i in range(len(spec.targets_m)):
            cols.update({f"t{i}.{m}": kind for m, kind in TARGET_METRICS.items()})
    return cols


def _max(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return max(present) if present else None


def _moves(spec: RunSpec, trace_every: int | None = None) -> tuple[dict[str, Any], Any]:
    """``spec``'s lock-step run: (the ``sim move`` report, the trace or None)."""
    from host.sim.lockstep import run_moves

    params = {k[7:]: float(v) for k, v in spec.settings if k.startswith("params.")}
    return run_moves(
        list(spec.targets_m), controller=spec.get("controller"), fine_controller=spec.get("fine"),
        tick_hz=spec.get("tick_hz"), noise_m=spec.get("noise_m"), jitter=spec.get("jitter"),
        rate_limit=spec.get("rate_limit"), seed=spec.seed, dwell_s=spec.get("dwell_s"),
        params=params, board_config=board_config_of(spec), trace_every=trace_every,
        missed_tick_rate=spec.get("missed_tick_rate"),
    )


def trace_of(spec: RunSpec, every: int = 1) -> Any:
    """The signals of ``spec``'s run, recorded every ``every`` ticks
    (:class:`host.sim.lockstep.Trace`: time s, true position m, target m, piezo V): the
    same run as :func:`run_one`'s, for the worst-case plots."""
    return _moves(spec, trace_every=every)[1]


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Run ``spec`` and return its row (see the module docstring). Deterministic: the same
    spec gives the same row, apart from :data:`TIMING`."""
    row: dict[str, Any] = {"run_id": spec.run_id, "point_id": spec.point_id, "index": spec.index,
                           "seed": spec.seed}
    row.update({f"p.{k}": v for k, v in spec.point})
    cols = columns_of(spec)
    wall0 = time.perf_counter()
    try:
        stage = board_config_of(spec)
        row.update({f"stage.{f}": float(getattr(stage, f)) for f in _STAGE_FIELDS})
        report, _ = _moves(spec)
    except ValueError as exc:  # a combination the stack refuses: a failed row, not a dead study
        row["error"] = str(exc)
        row["success"] = False
        row["wall_s"] = time.perf_counter() - wall0
        return {c: row.get(c, "" if kind == "str" else None) for c, kind in cols.items()}
    wall = time.perf_counter() - wall0
    targets = report["targets"]
    settles = [t.get("settle_time_ms") for t in targets]
    for i, t in enumerate(targets):
        for m, kind in TARGET_METRICS.items():
            value = t.get(m, "" if kind == "str" else None)
            if m == "failed" and "refused" in t:
                value = f"refused {t['refused']}"
            row[f"t{i}.{m}"] = value
    longest = max(range(len(targets)), key=lambda i: targets[i].get("distance_nm", 0.0))
    reached = [bool(t.get("reached")) for t in targets]
    row.update({
        "n_reached": sum(reached),
        "settle_max_ms": _max(settles) if all(reached) else None,
        "settle_total_ms": sum(s for s in settles if s is not None) if all(reached) else None,
        "overshoot_max_nm": _max([t.get("overshoot_nm") for t in targets]),
        "final_error_max_nm": _max([abs(t["final_error_nm"]) for t in targets if "final_error_nm" in t]),
        "efficiency": targets[longest].get("efficiency"),
        "handovers": report["handovers_to_fine"] + report["handovers_to_coarse"],
        "arrival_resteps": report["arrival_resteps"],
        "slip_events": report["slip_events"],
        "fine_slip_events": report["fine_slip_events"],
        "faults": report["faults"],
        "fault_reason": str(report["fault_reason"] or ""),
        "max_abs_voltage_v": report["max_abs_voltage_v"],
        "max_fine_slew_v_per_s": report["max_fine_slew_v_per_s"],
        "board_clamp_count": report["board_clamp_count"],
        "sim_time_s": report["sim_time_s"],
        "ticks": report["ticks"],
        "missed_ticks": report["missed_ticks"],
        "error": "",
        "wall_s": wall,
        "rtf": report["sim_time_s"] / wall if wall > 0 else None,
    })
    row["success"] = all(reached) and report["fine_slip_events"] == 0 and report["faults"] == 0
    return {c: row.get(c, "" if kind == "str" else None) for c, kind in cols.items()}


def run_batch(specs: list[RunSpec]) -> list[dict[str, Any]]:
    """:func:`run_one` over ``specs`` in order (one task of an executor: fewer round trips)."""
    return [run_one(s) for s in specs]
