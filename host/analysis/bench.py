"""``stickslip bench``: speed of each layer, each measured against a baseline in the same run.

Timed tests are never used for speed (they would be flaky on a shared machine); these
numbers go into BENCHMARKS.md with the command that produced them.

* codec: frames encoded+decoded per second, the framed codec path (one function,
  :func:`host.analysis.bench_codec.framed_roundtrip`) vs bare struct + CRC.
* plant: linear voltage pieces integrated per second by the modal exact update
  (``SubStepPlant.advance``) vs two baselines on the same pieces: a fresh
  ``scipy.linalg.expm`` of the augmented matrix per piece (with ONE BLAS thread: with
  OpenBLAS's default threads the 6x6 ``expm`` swings by two orders of magnitude on a
  loaded 2-core machine), and ``scipy.integrate.solve_ivp`` at the modal update's own
  accuracy (tolerances chosen in the run, see :func:`plant_part`). Every method's max
  position error against an exact reference (``mpmath.expm`` of the augmented matrix at
  40 digits, chained over the same pieces) is in the output.
* lock-step: a closed-loop 1 mm move at 20 kHz through the in-process protocol link vs
  the same run calling the board directly: wall and CPU microseconds per tick, real-time
  factor (simulated s per wall s) and CPU real-time factor (simulated s per CPU s; a
  loaded machine stretches the wall figure but hardly the CPU one).
* wall clock: the firmware process (board streaming its samples over a pty) at 2, 5 and
  10 kHz while moving, vs the firmware's tick source running an empty task and a naive
  ``time.sleep`` loop at the default rate: missed ticks, lateness, the 100 nm fine step's
  settle time on truth (:mod:`host.analysis.bench_realtime`).

Method (every part): the candidate and its baselines run interleaved, A B A B ..., never
A A A B B B, ``repeats`` times (5 by default, 3 for the wall clock to stay under ~40 s,
fewer with ``quick``, any number with ``repeats=``); each figure is reported as the
median, min, max and the samples, and each ratio as the median (min, max) of the
per-repeat ratios. The load average is recorded at the start and end of each part, and the
machine's CPU time by kind over it (``cpu_shares``: on a virtual machine ``steal``, the share the
hypervisor gave to others, is what a load average does not show).

(Longer than ~400 lines on purpose: one harness, interleaving and statistics, shared by
the four parts that follow it; splitting them would scatter what one reader checks.)
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from host.analysis.cpu_time import cpu_shares, cpu_ticks

__all__ = [
    "PARTS", "MIN_REPEATS", "Workload", "Timing", "run_bench", "interleave", "summary", "ratio_summary",
    "calibrate", "blas_info", "codec_part", "plant_part", "lockstep_part", "wallclock_part",
]

PARTS = ("codec", "plant", "lockstep", "wallclock")
#: BENCHMARKS.md figures are medians of at least this many interleaved repeats
MIN_REPEATS = 5


@dataclass(frozen=True)
class Workload:
    """How much each part does; :meth:`default` is the real benchmark, tests pass tiny ones."""

    repeats: dict[str, int]
    sample_s: float  # target wall time of one timed sample (codec and plant paths)
    ivp_pieces: int  # pieces of the plant comparison (solve_ivp is slow: it sets the size)
    ivp_method: str = "DOP853"
    lockstep_targets_m: tuple[float, ...] = (1e-3,)
    wallclock_s: float = 4.0
    quick: bool = False

    @classmethod
    def default(cls, quick: bool = False) -> Workload:
        if quick:
            return cls(repeats={"codec": 3, "plant": 3, "lockstep": 3, "wallclock": 1}, sample_s=0.15,
                       ivp_pieces=12, wallclock_s=2.0, quick=True)
        return cls(repeats={"codec": 5, "plant": 5, "lockstep": 5, "wallclock": 5}, sample_s=0.4,
                   ivp_pieces=32, wallclock_s=4.0)


# ---------------------------------------------------------------------------- machinery
@dataclass(frozen=True, slots=True)
class Timing:
    """One timed sample: work ``units`` done in ``wall_s`` (perf_counter), ``cpu_s``
    (process CPU time, all threads) and ``thread_s`` (this thread's CPU time)."""

    units: float
    wall_s: float
    cpu_s: float
    thread_s: float

    @property
    def rate(self) -> float:
        return self.units / max(self.wall_s, 1e-12)

    @property
    def cpu_rate(self) -> float:
        return self.units / max(self.cpu_s, 1e-12)


def timed(fn: Callable[[], float]) -> Timing:
    """Run ``fn`` (which returns its work units) once and time it on three clocks."""
    c0, t0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
    units = fn()
    w1, t1, c1 = time.perf_counter(), time.thread_time(), time.process_time()
    return Timing(float(units), w1 - w0, c1 - c0, t1 - t0)


def interleave(paths: Sequence[tuple[str, Callable[[], float]]], repeats: int) -> dict[str, list[Timing]]:
    """Time every path once per round, in the given order, for ``repeats`` rounds."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    out: dict[str, list[Timing]] = {name: [] for name, _ in paths}
    for _ in range(repeats):
        for name, fn in paths:
            out[name].append(timed(fn))
    return out


def summary(values: Sequence[float]) -> dict[str, Any]:
    """Median, min, max, count and the samples themselves (in run order)."""
    vals = [float(v) for v in values]
    if not vals:
        raise ValueError("no samples")
    return {"median": statistics.median(vals), "min": min(vals), "max": max(vals), "n": len(vals),
            "samples": vals}


def ratio_summary(num: Sequence[float], den: Sequence[float]) -> dict[str, Any]:
    """Summary of the per-repeat ratios num[i] / den[i] (not the ratio of the medians)."""
    return summary([a / b for a, b in zip(num, den, strict=True)])


def calibrate(fn: Callable[[int], object], target_s: float, n0: int = 1) -> int:
    """A loop count for ``fn(n)`` that takes about ``target_s`` (doubles as the warm-up)."""
    n = max(1, n0)
    while True:
        t0 = time.perf_counter()
        fn(n)
        dt = time.perf_counter() - t0
        if dt >= target_s / 4 or n >= 1 << 30:
            break
        n *= 2 if dt > target_s / 16 else 8
    return max(1, round(n * target_s / max(dt, 1e-9)))


def _loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return []


def blas_info() -> list[dict[str, Any]]:
    """The BLAS/OpenMP libraries loaded in this process and their thread counts (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    keys = ("user_api", "internal_api", "version", "num_threads", "threading_layer", "filepath")
    return [{k: lib.get(k) for k in keys} for lib in threadpool_info()]


def _repeat_note(repeats: int, quick: bool, overridden: bool) -> str:
    if repeats >= MIN_REPEATS:
        return f"median of {repeats} interleaved repeats"
    why = "--repeats" if overridden else ("--quick" if quick else "this part's default")
    return (f"only {repeats} interleaved repeat{'s' if repeats != 1 else ''} ({why}): fewer than the "
            f"{MIN_REPEATS} a BENCHMARKS.md figure needs")


def _part_start(repeats: int, quick: bool, overridden: bool) -> dict[str, Any]:
    """The keys every part has: repeats, the note about them, the load average at the start."""
    return {"repeats": repeats, "order": "interleaved", "enough_repeats": repeats >= MIN_REPEATS,
            "note": _repeat_note(repeats, quick, overridden), "loadavg_start": _loadavg()}


# ---------------------------------------------------------------------------- codec
def codec_part(repeats: int, sample_s: float) -> dict[str, Any]:
    from host.analysis.bench_codec import measure

    return measure(sample_s, repeats)


# ---------------------------------------------------------------------------- plant
#: solve_ivp tolerance ladders, loosest first: (rtol, atol factor); atol_i = rtol * factor *
#: max |x_i| over the reference. 3e-14 is just above the 100 eps floor solve_ivp accepts.
IVP_LADDERS: dict[str, tuple[tuple[float, float], ...]] = {
    "DOP853": ((1e-10, 1.0), (1e-11, 1.0), (1e-12, 1.0), (1e-13, 1.0), (3e-14, 1.0), (3e-14, 0.1), (3e-14, 1e-2),
               (3e-14, 1e-3), (3e-14, 1e-6)),
    "Radau": ((1e-9, 1.0), (1e-10, 1.0), (1e-11, 1.0), (1e-12, 1.0), (1e-12, 1e-4), (1e-13, 1e-4)),
    "LSODA": ((1e-10, 1.0), (1e-11, 1.0), (1e-12, 1.0), (1e-13, 1.0), (3e-14, 1.0), (3e-14, 1e-3)),
    "BDF": ((1e-10, 1.0), (1e-11, 1.0), (1e-12, 1.0), (1e-13, 1.0), (3e-14, 1.0), (3e-14, 1e-3)),
}
#: solve_ivp is "as accurate as the modal update" when its max position error against the
#: reference is at most this factor times the modal update's, or ``ULP_FLOOR`` units in the
#: last place of the largest position (below that an error is the rounding of the result to
#: a double). Both are at round-off, 10-30 ulp; no solve_ivp method gets closer than this
#: factor at a sane cost: DOP853 at its tightest is 1.4-2.5x the modal error, Radau 1-2x
#: at ~100x DOP853's time. Erring towards the baseline keeps the ratio conservative.
EQUAL_ACCURACY_FACTOR = 3.0
ULP_FLOOR = 4.0
REFERENCE_DPS = 40


def plant_pieces(n: int, seed: int = 1) -> list[tuple[float, float, float]]:
    """``n`` random linear voltage pieces (h in 1-50 us, u0 in +-150 V, rate in +-1e6 V/s)."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(1e-6, 5e-5)), float(rng.uniform(-150, 150)), float(rng.uniform(-1e6, 1e6)))
            for _ in range(n)]


def _augmented() -> np.ndarray:
    from virtual_board.plant import state_space

    a, b, _, _ = state_space()
    m = np.zeros((6, 6))
    m[:4, :4] = a
    m[:4, 4] = b[:, 0]
    m[4, 5] = 1.0
    return m


def exact_reference(pieces: Sequence[tuple[float, float, float]]) -> tuple[list[float], list[float]]:
    """x_sub after each piece from rest, and max |x_i| of each state, by ``mpmath.expm`` of the
    augmented matrix at ``REFERENCE_DPS`` digits (the float inputs are taken exactly)."""
    import mpmath

    with mpmath.workdps(REFERENCE_DPS):
        m = mpmath.matrix(_augmented().tolist())
        x = mpmath.matrix([0] * 6)
        xs: list[float] = []
        peak = [0.0] * 4
        for h, u0, r in pieces:
            x[4], x[5] = mpmath.mpf(u0), mpmath.mpf(r)
            x = mpmath.expm(m * mpmath.mpf(h)) * x
            xs.append(float(x[0] + x[2]))
            peak = [max(p, abs(float(x[i]))) for i, p in enumerate(peak)]
    return xs, peak


def _max_err(got: Sequence[float], ref: Sequence[float]) -> float:
    return max(abs(g - r) for g, r in zip(got, ref, strict=True))


def _ivp_rhs(t: float, y: np.ndarray, a: np.ndarray, b: np.ndarray, u0: float, r: float) -> np.ndarray:
    return a @ y + b * (u0 + r * t)


def _ivp_run(pieces: Sequence[tuple[float, float, float]], method: str, rtol: float, atol: np.ndarray,
             a: np.ndarray, b: np.ndarray, c: np.ndarray) -> list[float]:
    from scipy.integrate import solve_ivp

    jac: dict[str, Any] = {}
    if method in ("Radau", "BDF"):
        jac = {"jac": a}
    elif method == "LSODA":
        jac = {"jac": lambda t, y: a}
    x = np.zeros(4)
    out: list[float] = []
    for h, u0, r in pieces:
        sol = solve_ivp(_ivp_rhs, (0.0, h), x, method=method, rtol=rtol, atol=atol, args=(a, b, u0, r), **jac)
        if not sol.success:
            raise RuntimeError(f"solve_ivp {method} rtol={rtol:g} failed: {sol.message}")
        x = sol.y[:, -1]
        out.append(float(c @ x))
    return out


def plant_part(repeats: int, sample_s: float, n_pieces: int, ivp_method: str = "DOP853") -> dict[str, Any]:
    """Modal update vs ``expm`` per piece vs ``solve_ivp`` at equal accuracy, same pieces.

    The tolerance of ``solve_ivp`` is the loosest rung of ``IVP_LADDERS[ivp_method]`` whose
    max position error over the pieces (chained from rest) is within the modal update's
    own (see ``EQUAL_ACCURACY_FACTOR``), measured in this run, so a faster or less
    accurate ``SubStepPlant`` moves the bar with it. If no rung gets there, the tightest
    is timed and ``equal_accuracy`` is false. DOP853 is the default because it is the
    fastest ``solve_ivp`` method that reaches round-off accuracy here: at that accuracy
    the step is bounded by resolving the 203 kHz resonance, not by stiffness, and Radau
    needs ~100x longer for the same error while LSODA and BDF stall near 1e-21 m.
    All of it runs with one BLAS thread (``threadpool_limits(1)``).
    """
    import scipy.integrate  # noqa: F401 - load scipy's BLAS before limiting it
    from scipy.linalg import expm
    from threadpoolctl import threadpool_limits

    from virtual_board.plant import SubStepPlant, state_space

    if ivp_method not in IVP_LADDERS:
        raise ValueError(f"ivp method {ivp_method!r} is not one of {sorted(IVP_LADDERS)}")
    if n_pieces < 1:
        raise ValueError("n_pieces must be >= 1")
    pieces = plant_pieces(n_pieces)
    ref, peak = exact_reference(pieces)
    a, b2, c2, _ = state_space()
    b, c = b2[:, 0], c2[0]
    m = _augmented()
    out: dict[str, Any] = {
        "unit": "pieces integrated per second",
        "pieces": {"count": n_pieces, "seed": 1, "h_s": [1e-6, 5e-5], "u0_v": [-150.0, 150.0],
                   "rate_v_per_s": [-1e6, 1e6], "mean_h_s": statistics.fmean(p[0] for p in pieces),
                   "chained": "each run starts at rest and carries the state from piece to piece"},
        "reference": f"mpmath.expm of the 6x6 augmented matrix [[A, B, 0], [0, 0, 1], [0, 0, 0]] at "
                     f"{REFERENCE_DPS} digits, chained over the same pieces",
        "max_abs_x_sub_m": max(abs(v) for v in ref),
    }
    with threadpool_limits(limits=1):
        libs = blas_info()
        out["blas"] = libs
        out["blas_threads"] = max((lib["num_threads"] for lib in libs if lib["user_api"] == "blas"), default=None)

        plant = SubStepPlant()

        def modal_outputs() -> list[float]:
            plant.reset()
            xs = []
            for h, u0, r in pieces:
                plant.advance(h, u0, r)
                xs.append(plant.x_sub())
            return xs

        def expm_outputs() -> list[float]:
            x = np.zeros(6)
            xs = []
            for h, u0, r in pieces:
                x[4], x[5] = u0, r
                x = expm(m * h) @ x
                xs.append(float(c @ x[:4]))
            return xs

        modal_err = _max_err(modal_outputs(), ref)
        expm_err = _max_err(expm_outputs(), ref)
        ulp_floor = ULP_FLOOR * math.ulp(out["max_abs_x_sub_m"])
        bound = EQUAL_ACCURACY_FACTOR * max(modal_err, ulp_floor)

        # the loosest tolerance that is as accurate as the modal update
        tried: list[dict[str, Any]] = []
        chosen: tuple[float, np.ndarray] | None = None
        for rtol, factor in IVP_LADDERS[ivp_method]:
            atol = np.array([rtol * factor * max(p, 1e-300) for p in peak])
            err = _max_err(_ivp_run(pieces, ivp_method, rtol, atol, a, b, c), ref)
            tried.append({"rtol": rtol, "atol": atol.tolist(), "max_error_m": err, "within_bound": err <= bound})
            chosen = (rtol, atol)
            if err <= bound:
                break
        assert chosen is not None
        rtol, atol = chosen
        ivp_err = tried[-1]["max_error_m"]

        def modal_loops(n: int) -> float:
            adv = plant.advance
            for _ in range(n):
                plant.reset()
                for h, u0, r in pieces:
                    adv(h, u0, r)
            return n * n_pieces

        def expm_loops(n: int) -> float:
            for _ in range(n):
                x = np.zeros(6)
                for h, u0, r in pieces:
                    x[4], x[5] = u0, r
                    x = expm(m * h) @ x
            return n * n_pieces

        def ivp_loops(n: int) -> float:
            for _ in range(n):
                _ivp_run(pieces, ivp_method, rtol, atol, a, b, c)
            return n * n_pieces

        counts = {"modal": calibrate(modal_loops, sample_s, 1), "expm": calibrate(expm_loops, sample_s, 1)}
        # the ladder's last rung was the ivp warm-up; one run of the pieces is at least one loop
        t0 = time.perf_counter()
        ivp_loops(1)
        counts["ivp"] = max(1, round(sample_s / max(time.perf_counter() - t0, 1e-9)))
        runs = interleave([("modal", lambda: modal_loops(counts["modal"])),
                           ("expm", lambda: expm_loops(counts["expm"])),
                           ("ivp", lambda: ivp_loops(counts["ivp"]))], repeats)
        out["blas_threads_after"] = max((lib["num_threads"] for lib in blas_info() if lib["user_api"] == "blas"),
                                        default=None)

    def path(name: str, err: float, what: str) -> dict[str, Any]:
        ts = runs[name]
        return {"what": what, "pieces_per_s": summary([t.rate for t in ts]),
                "cpu_pieces_per_s": summary([t.cpu_rate for t in ts]),
                "pieces_per_sample": counts[name] * n_pieces, "max_error_m": err}

    out["paths"] = {
        "modal": path("modal", modal_err, "SubStepPlant.advance: modal exact update"),
        "expm": path("expm", expm_err, "scipy.linalg.expm of the augmented matrix per piece, 1 BLAS thread"),
        "ivp": {**path("ivp", ivp_err, f"scipy.integrate.solve_ivp {ivp_method} per piece, 1 BLAS thread"),
                "method": ivp_method, "rtol": rtol, "atol": atol.tolist(), "error_bound_m": bound,
                "equal_accuracy": ivp_err <= bound, "error_over_modal": ivp_err / max(modal_err, 1e-300),
                "tolerances_tried": tried},
    }
    out["equal_accuracy_rule"] = (
        f"solve_ivp's max |x_sub| error against the reference must be <= {EQUAL_ACCURACY_FACTOR:g} x "
        f"max(modal update's error, {ULP_FLOOR:g} ulp of max |x_sub|); the loosest tolerance of the ladder "
        f"that meets it is timed")
    for base in ("expm", "ivp"):
        out[f"modal_over_{base}"] = ratio_summary([t.rate for t in runs["modal"]], [t.rate for t in runs[base]])
        out[f"modal_over_{base}_cpu"] = ratio_summary([t.cpu_rate for t in runs["modal"]],
                                                      [t.cpu_rate for t in runs[base]])
    return out


# ---------------------------------------------------------------------------- lock-step
LOCKSTEP_RTF_TARGET = 2.0


# the pure-Python baseline of a compiled build: the same move in a child process that loads
# no build (STICKSLIP_NATIVE=0), one unmeasured warm-up move, then the move timed there as
# timed() times it here (its start-up is not in the figure)
_PURE_CHILD = """
import json, sys
from host.analysis.bench import timed
from host.sim.lockstep import run_moves
from protocol import native
assert not native.status().active
args = json.loads(sys.argv[1])
run_moves(args["targets"], seed=args["seed"], via_protocol=True)
box = []
def run():
    report, _ = run_moves(args["targets"], seed=args["seed"], via_protocol=True)
    box.append(report)
    return float(report["ticks"])
t = timed(run)
print(json.dumps({"timing": [t.units, t.wall_s, t.cpu_s, t.thread_s], "report": box[0]}))
"""


def _pure_python_run(targets_m: Sequence[float], seed: int) -> tuple[Timing, dict[str, Any]]:
    import json
    import subprocess
    import sys

    env = dict(os.environ, STICKSLIP_NATIVE="0")
    proc = subprocess.run([sys.executable, "-c", _PURE_CHILD, json.dumps({"targets": list(targets_m), "seed": seed})],
                          env=env, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise RuntimeError(f"the pure-Python lock-step child failed: {proc.stderr.strip().splitlines()[-1:]}")
    out = json.loads(proc.stdout)
    return Timing(*out["timing"]), out["report"]


def lockstep_part(repeats: int, targets_m: Sequence[float] = (1e-3,), seed: int = 1) -> dict[str, Any]:
    """``run_moves(targets, seed, via_protocol=True)`` vs ``via_protocol=False``, interleaved;
    with a compiled build loaded (``protocol.native``) also the protocol path as pure Python
    in a child process, in the same rounds, and whether its reports are identical."""
    from host.sim.lockstep import run_moves
    from protocol import native

    compiled = native.status()
    reports: dict[str, list[dict[str, Any]]] = {"protocol": [], "direct": []}

    def path(name: str, via: bool) -> Callable[[], float]:
        def run() -> float:
            report, _ = run_moves(list(targets_m), seed=seed, via_protocol=via)
            reports[name].append(report)
            return float(report["ticks"])
        return run

    runs: dict[str, list[Timing]] = {"protocol": [], "direct": []}
    pure: list[Timing] = []
    pure_reports: list[dict[str, Any]] = []
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(repeats):  # interleave(), with the child's round in between when compiled
        for name, fn in (("protocol", path("protocol", True)), ("direct", path("direct", False))):
            runs[name].append(timed(fn))
        if compiled.active:
            t, r = _pure_python_run(targets_m, seed)
            pure.append(t)
            pure_reports.append(r)
    first = reports["protocol"][0]
    out: dict[str, Any] = {
        "targets_m": list(targets_m), "seed": seed, "tick_hz": first["config"]["tick_hz"],
        "sim_time_s": first["sim_time_s"], "ticks": first["ticks"],
        "native": {"active": compiled.active, "reason": compiled.reason, "modules": list(compiled.modules)},
        # identical arguments give identical reports (each path against its own first run)
        "deterministic": all(r == rs[0] for rs in reports.values() for r in rs),
        "targets_reached": all(t.get("reached", False) for rs in reports.values() for r in rs
                               for t in r["targets"]),
        "paths": {},
    }

    def figures(ts: Sequence[Timing], sim: Sequence[float], ticks: int) -> dict[str, Any]:
        return {
            "sim_time_s": sim[0], "ticks": ticks,
            "wall_us_per_tick": summary([t.wall_s / t.units * 1e6 for t in ts]),
            "cpu_us_per_tick": summary([t.cpu_s / t.units * 1e6 for t in ts]),
            "thread_cpu_us_per_tick": summary([t.thread_s / t.units * 1e6 for t in ts]),
            "rtf": summary([s / t.wall_s for s, t in zip(sim, ts, strict=True)]),
            "cpu_rtf": summary([s / max(t.cpu_s, 1e-12) for s, t in zip(sim, ts, strict=True)]),
        }

    for name, ts in runs.items():
        out["paths"][name] = figures(ts, [r["sim_time_s"] for r in reports[name]], reports[name][0]["ticks"])
    p, d = out["paths"]["protocol"], out["paths"]["direct"]
    out["direct_over_protocol"] = ratio_summary(d["rtf"]["samples"], p["rtf"]["samples"])
    out["direct_over_protocol_cpu"] = ratio_summary(d["cpu_rtf"]["samples"], p["cpu_rtf"]["samples"])
    if pure:
        q = out["paths"]["protocol_pure_python"] = figures(pure, [r["sim_time_s"] for r in pure_reports],
                                                           pure_reports[0]["ticks"])
        out["native_over_pure_python_cpu"] = ratio_summary(p["cpu_rtf"]["samples"], q["cpu_rtf"]["samples"])
        # the compiled build's promise: the same numbers (the JSON report of every run)
        out["pure_python_identical"] = all(r == first for r in pure_reports)
    out["acceptance"] = {"protocol_rtf_min": LOCKSTEP_RTF_TARGET,
                         "met_wall": p["rtf"]["median"] >= LOCKSTEP_RTF_TARGET,
                         "met_cpu": p["cpu_rtf"]["median"] >= LOCKSTEP_RTF_TARGET}
    return out


# ---------------------------------------------------------------------------- wall clock
def wallclock_part(repeats: int, seconds: float, rates: Sequence[float] | None = None,
                   extra_firmware: tuple[str, ...] = (), isolate: bool = False) -> dict[str, Any]:
    """The real-time firmware process against the empty task and a naive sleep loop
    (:mod:`host.analysis.bench_realtime`), at ``rates`` (default 2, 5 and 10 kHz)."""
    from host.analysis import bench_realtime
    from host.cli.stack import WALL_TICK_HZ

    return bench_realtime.wallclock_part(repeats, seconds, tuple(rates or (2_000.0, 5_000.0, 10_000.0)),
                                         WALL_TICK_HZ, interleave=interleave, summary=summary,
                                         ratio_summary=ratio_summary, extra_firmware=extra_firmware,
                                         isolate=isolate)


# ---------------------------------------------------------------------------- all of it
def run_bench(*, quick: bool = False, parts: Sequence[str] = PARTS, repeats: int | None = None,
              workload: Workload | None = None, command: str | None = None,
              rates: Sequence[float] | None = None, extra_firmware: tuple[str, ...] = (),
              isolate: bool = False) -> dict[str, Any]:
    """Run the selected parts; ``quick`` shortens each (less precise, fewer repeats);
    ``repeats`` overrides every part's repeat count; ``workload`` replaces the sizes;
    ``rates``: the wall-clock part's tick rates (Hz); ``extra_firmware``: more firmware
    arguments there (e.g. ``--fifo 10``); ``isolate``: the firmware there on a CPU of its own
    (:func:`host.stack.processes.isolation_cpus`; ValueError on fewer than 2 CPUs)."""
    if isolate and "wallclock" in parts:
        from host.stack.processes import isolation_cpus

        isolation_cpus()  # fewer than 2 CPUs: refused before any part runs
    if repeats is not None and (isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1):
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise ValueError(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
    wl = workload or Workload.default(quick)
    quick = quick or wl.quick
    import scipy.linalg  # noqa: F401 - so that the BLAS libraries show in blas_default

    out: dict[str, Any] = {
        "schema": "stickslip-bench/2",
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": command,
        "python": platform.python_version(), "implementation": platform.python_implementation(),
        "machine": platform.machine(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "quick": quick, "repeats_override": repeats, "parts": [p for p in PARTS if p in parts],
        "blas_default": blas_info(), "loadavg_start": _loadavg(),
    }
    run_ticks = cpu_ticks()
    t0 = time.perf_counter()
    for name in out["parts"]:
        n = repeats if repeats is not None else wl.repeats[name]
        rec = _part_start(n, quick, repeats is not None)
        part_ticks = cpu_ticks()
        t_part = time.perf_counter()
        if name == "codec":
            rec.update(codec_part(n, wl.sample_s))
        elif name == "plant":
            rec.update(plant_part(n, wl.sample_s, wl.ivp_pieces, wl.ivp_method))
        elif name == "lockstep":
            rec.update(lockstep_part(n, wl.lockstep_targets_m))
        else:
            rec.update(wallclock_part(n, wl.wallclock_s, rates, extra_firmware, isolate))
        rec["loadavg_end"] = _loadavg()
        rec["cpu_shares"] = cpu_shares(part_ticks, cpu_ticks())
        rec["elapsed_s"] = round(time.perf_counter() - t_part, 3)
        out[name] = rec
    out["loadavg_end"] = _loadavg()
    out["cpu_shares"] = cpu_shares(run_ticks, cpu_ticks())
    out["elapsed_s"] = round(time.perf_counter() - t0, 3)
    return out
