"""Summaries of a study's results: success rates, quantiles, worst cases, plots.

Per point (one combination of the axes, all its seeds): the success rate with a Wilson
score interval (95 % by default: honest at 0 or n successes, unlike the normal
approximation), quantiles of the worst target's settle time (ms, over the runs that
reached every target) and of the longest move's efficiency. The worst cases are the
failed runs, then the slowest, each with its run id for ``stickslip sweep --rerun``.
The best point is the one with the highest success rate, then the lowest worst-case
(max over seeds) settle time: what a tuning study is for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["wilson", "quantile", "summarize", "format_summary", "plot_success_map", "plot_settle"]


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval (low, high) of a success rate, ``z`` standard normal
    quantile (1.96: 95 %). ``n`` = 0 gives (0, 1)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    # (exact at the ends: all or none successful bounds the interval at 1 or 0)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def quantile(values: Sequence[float], q: float) -> float | None:
    """Linear-interpolated quantile ``q`` in [0, 1] (numpy's default method); None if empty."""
    if not values:
        return None
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def axis_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The axis columns (``p.<key>``) of a results file, in file order."""
    return [c for c in (rows[0] if rows else {}) if c.startswith("p.")]


def _floats(rows: Sequence[dict[str, Any]], col: str) -> list[float]:
    return [float(r[col]) for r in rows if r.get(col) is not None]


def summarize(rows: Sequence[dict[str, Any]], *, worst: int = 5, settle: str = "settle_max_ms") -> dict[str, Any]:
    """The summary of a results file's rows (JSON-able). ``settle``: the settle-time column
    (ms) the quantiles, worst cases and best point use: the slowest target's by default, or
    one target's (``t1.settle_time_ms``)."""
    column = settle
    axes = axis_columns(rows)
    points: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        points.setdefault(r["point_id"], []).append(r)
    out_points = []
    for pid, group in points.items():
        ok = sum(1 for r in group if r.get("success"))
        lo, hi = wilson(ok, len(group))
        times = _floats(group, column)
        eff = _floats(group, "efficiency")
        out_points.append({
            "point_id": pid, **{a[2:]: group[0][a] for a in axes}, "runs": len(group), "successes": ok,
            "success_rate": ok / len(group), "ci_low": lo, "ci_high": hi,
            "settle_p50_ms": quantile(times, 0.5), "settle_p90_ms": quantile(times, 0.9),
            # a point whose runs did not all times has no finite worst case
            "settle_worst_ms": max(times) if times and len(times) == len(group) else None,
            "efficiency_p50": quantile(eff, 0.5), "efficiency_min": min(eff) if eff else None,
        })
    marginals: dict[str, list[dict[str, Any]]] = {}
    for a in axes:  # each axis alone, the others pooled: where does success drop?
        by_value: dict[Any, list[dict[str, Any]]] = {}
        for r in rows:
            by_value.setdefault(r[a], []).append(r)
        marginals[a[2:]] = []
        for value in sorted(by_value, key=_sort_key):
            group = by_value[value]
            ok = sum(1 for r in group if r.get("success"))
            lo, hi = wilson(ok, len(group))
            times = _floats(group, column)
            marginals[a[2:]].append({"value": value, "runs": len(group), "successes": ok,
                                     "success_rate": ok / len(group), "ci_low": lo, "ci_high": hi,
                                     "settle_p50_ms": quantile(times, 0.5), "settle_p90_ms": quantile(times, 0.9),
                                     "settle_max_ms": max(times) if times else None})
    total_ok = sum(1 for r in rows if r.get("success"))
    lo, hi = wilson(total_ok, len(rows))
    settle_all = _floats(rows, column)
    eff_all = _floats(rows, "efficiency")

    def badness(r: dict[str, Any]) -> tuple[int, float]:
        s = r.get(column)
        return (0 if not r.get("success") else 1, -(s if s is not None else math.inf))

    worst_rows = sorted(rows, key=badness)[:worst]
    ranked = sorted(out_points, key=lambda p: (-p["success_rate"], p["settle_worst_ms"]
                                               if p["settle_worst_ms"] is not None else math.inf))
    return {
        "runs": len(rows), "successes": total_ok, "success_rate": total_ok / len(rows) if rows else 0.0,
        "ci_low": lo, "ci_high": hi, "axes": [a[2:] for a in axes], "settle_column": column,
        "settle_ms": {q: quantile(settle_all, v) for q, v in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99),
                                                              ("max", 1.0))},
        "efficiency": {q: quantile(eff_all, v) for q, v in (("min", 0.0), ("p10", 0.1), ("p50", 0.5))},
        "marginals": marginals,
        "points": out_points,
        "best_point": ranked[0] if ranked else None,
        "worst": [{"run_id": r["run_id"], "seed": r["seed"], **{a[2:]: r[a] for a in axes},
                   "success": r.get("success"), "settle_max_ms": r.get(column),
                   "n_reached": r.get("n_reached"), "fine_slip_events": r.get("fine_slip_events"),
                   "faults": r.get("faults"), "failed": _failed(r), "error": r.get("error", "")}
                  for r in worst_rows],
    }


def _failed(r: dict[str, Any]) -> str:
    return ",".join(sorted({str(v) for k, v in r.items() if k.endswith(".failed") and v}))


def _g(v: Any, fmt: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, fmt)
    return str(v)


def format_summary(s: dict[str, Any], study_hint: str = "STUDY.toml", max_points: int = 40) -> list[str]:
    """``summarize``'s result as lines of text: the totals, each axis alone (the others
    pooled), the points (all of them up to ``max_points``, else the least successful
    ``max_points``), the best point and the worst cases."""
    lines = [f"runs {s['runs']}, success {s['successes']}/{s['runs']} = {s['success_rate']:.1%} "
             f"(95 % CI {s['ci_low']:.1%}..{s['ci_high']:.1%})",
             f"settle ({s.get('settle_column', 'settle_max_ms')}) ms: " + ", ".join(f"{k} {_g(v)}" for k, v in s["settle_ms"].items()),
             "efficiency (longest move): " + ", ".join(f"{k} {_g(v)}" for k, v in s["efficiency"].items()),
             ""]
    axes = s["axes"]
    for a, values in s.get("marginals", {}).items():
        if len(values) < 2:
            continue
        lines.append(f"by {a} (other axes pooled):")
        for m in values:
            lines.append(f"  {_g(m['value'], '.4g'):>10}  {m['runs']:5d} runs  {m['success_rate']:7.1%} "
                         f"({m['ci_low']:.1%}..{m['ci_high']:.1%})  settle p50 {_g(m['settle_p50_ms'])} "
                         f"p90 {_g(m['settle_p90_ms'])} max {_g(m['settle_max_ms'])} ms")
    lines.append("")
    head = [*axes, "runs", "success", "95% CI", "settle p50", "p90", "worst ms", "eff p50"]
    table = [head]
    points = s["points"]
    if len(points) > max_points:
        points = sorted(points, key=lambda p: (p["success_rate"], -(p["settle_worst_ms"] or math.inf)))[:max_points]
        lines.append(f"the {max_points} least successful of {len(s['points'])} points (--json for all):")
    for p in points:
        table.append([*(_g(p[a], ".4g") for a in axes), str(p["runs"]), f"{p['success_rate']:.1%}",
                      f"{p['ci_low']:.0%}..{p['ci_high']:.0%}", _g(p["settle_p50_ms"]), _g(p["settle_p90_ms"]),
                      _g(p["settle_worst_ms"]), _g(p["efficiency_p50"])])
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in table]
    best = s.get("best_point")
    if best is not None and axes:
        lines += ["", "best point (success, then worst-case settle): "
                  + ", ".join(f"{a} = {_g(best[a], '.4g')}" for a in axes)
                  + f": {best['success_rate']:.1%}, worst {_g(best['settle_worst_ms'])} ms"]
    lines += ["", "worst cases (re-run one alone: stickslip sweep --rerun RUN_ID --study " + study_hint + "):"]
    for w in s["worst"]:
        what = "ok" if w["success"] else "FAIL"
        detail = [f"settle {_g(w['settle_max_ms'])} ms", f"reached {w['n_reached']}"]
        if w["fine_slip_events"]:
            detail.append(f"fine slips {w['fine_slip_events']}")
        if w["faults"]:
            detail.append(f"faults {w['faults']}")
        if w["failed"]:
            detail.append(w["failed"])
        if w["error"]:
            detail.append(w["error"])
        where = ", ".join(f"{a}={_g(w[a], '.4g')}" for a in axes)
        lines.append(f"  {w['run_id']}  {what}  seed {w['seed']}  {where}  " + ", ".join(detail))
    return lines


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success_map(s: dict[str, Any], x: str, y: str, path: str) -> None:
    """Success rate over axes ``x`` and ``y`` (other axes pooled), as a colour map (PNG)."""
    plt = _pyplot()
    cells: dict[tuple[Any, Any], list[int]] = {}
    for p in s["points"]:
        c = cells.setdefault((p[x], p[y]), [0, 0])
        c[0] += p["successes"]
        c[1] += p["runs"]
    xs = sorted({k[0] for k in cells}, key=_sort_key)
    ys = sorted({k[1] for k in cells}, key=_sort_key)
    grid = [[cells[(a, b)][0] / cells[(a, b)][1] if (a, b) in cells else math.nan for a in xs] for b in ys]
    fig, ax = plt.subplots(figsize=(1.2 + 0.8 * len(xs), 1.2 + 0.6 * len(ys)))
    try:
        im = ax.imshow(grid, origin="lower", vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
        for j, row in enumerate(grid):
            for i, v in enumerate(row):
                if not math.isnan(v):
                    ax.text(i, j, f"{v:.0%}", ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(xs)), [_g(v, ".3g") for v in xs], rotation=45)
        ax.set_yticks(range(len(ys)), [_g(v, ".3g") for v in ys])
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title("success rate (on truth)")
        fig.colorbar(im, ax=ax)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)


def plot_settle(rows: Sequence[dict[str, Any]], axis: str | None, path: str,
                column: str = "settle_max_ms") -> None:
    """Distributions of a settle-time column (ms; default the slowest target's), one box per
    value of ``axis`` (None: all runs in one), PNG."""
    plt = _pyplot()
    groups: dict[Any, list[float]] = {}
    for r in rows:
        if r.get(column) is not None:
            groups.setdefault(r[f"p.{axis}"] if axis else "all", []).append(float(r[column]))
    keys = sorted(groups, key=_sort_key)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.7 * len(keys) + 2), 3.5))
    try:
        if keys:
            ax.boxplot([groups[k] for k in keys], whis=(0, 100))
            ax.set_xticks(range(1, len(keys) + 1), [_g(k, ".3g") for k in keys], rotation=45)
        ax.set_xlabel(axis or "")
        ax.set_ylabel(f"{column} (ms)")
        ax.set_title("settle-time distribution (reached runs; whiskers min..max)")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)


def _sort_key(v: Any) -> tuple[int, Any]:
    return (0, v) if isinstance(v, int | float) else (1, str(v))
