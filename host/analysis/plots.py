"""Matplotlib figures in the chapter's style: Bode against (1.10) (Fig. 1.9), speed map
against (1.18) (Fig. 1.14) and step/move responses (Fig. 1.12a). matplotlib is an
optional extra (``pip install stickslip[plot]``); a missing install is one clear error."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["plot_freqresp", "plot_speedmap", "plot_trace", "trace_figure", "PlotUnavailable"]


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise PlotUnavailable("plotting needs matplotlib: pip install 'stickslip[plot]'") from exc
    return plt


def plot_freqresp(data: dict[str, Any], path: str) -> None:
    """Gain and phase of x_sub/U from the board's harmonic experiment beside (1.10)."""
    plt = _pyplot()
    pts = data["points"]
    f = [p["frequency_hz"] for p in pts]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax1.loglog(f, [p["gain_nm_per_v"] for p in pts], "o-", label="virtual board (harmonic test)")
    ax1.loglog(f, [p["gain_110_nm_per_v"] for p in pts], "k--", label="chapter (1.10)")
    ax1.set_ylabel("|x_sub/U| (nm/V)")
    ax1.legend()
    ax1.grid(True, which="both", alpha=0.3)
    ax2.semilogx(f, [p["phase_deg"] for p in pts], "o-")
    ax2.semilogx(f, [p["phase_110_deg"] for p in pts], "k--")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    ax2.grid(True, which="both", alpha=0.3)
    fig.suptitle("TRING-module sub-step model (Fig. 1.9)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_speedmap(data: dict[str, Any], path: str) -> None:
    """Speed against amplitude and frequency, simulated and (1.18) (Fig. 1.14)."""
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for f in sorted({p["frequency_hz"] for p in data["vs_amplitude"]}):
        pts = [p for p in data["vs_amplitude"] if p["frequency_hz"] == f]
        line = ax1.plot([p["amplitude_v"] for p in pts], [p["speed_mm_s"] for p in pts], "o-",
                        label=f"{f / 1e3:g} kHz")[0]
        ax1.plot([p["amplitude_v"] for p in pts], [p["predicted_mm_s"] for p in pts], "--",
                 color=line.get_color())
    ax1.set_xlabel("amplitude U (V)")
    ax1.set_ylabel("speed (mm/s)")
    ax1.set_title("(a) speed vs amplitude; dashed: (1.18)")
    ax1.legend()
    ax1.grid(alpha=0.3)
    for u in sorted({p["amplitude_v"] for p in data["vs_frequency"]}):
        pts = [p for p in data["vs_frequency"] if p["amplitude_v"] == u]
        line = ax2.plot([p["frequency_hz"] / 1e3 for p in pts], [p["speed_mm_s"] for p in pts], "o-",
                        label=f"{u:g} V")[0]
        ax2.plot([p["frequency_hz"] / 1e3 for p in pts], [p["predicted_mm_s"] for p in pts], "--",
                 color=line.get_color())
    ax2.set_xlabel("frequency f (kHz)")
    ax2.set_title("(b) speed vs frequency; dashed: (1.18)")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sampling_hz(t_s: Sequence[float]) -> float:
    """The rate the trace really has: 1 / the median interval between samples (Hz; 0 if unknown)."""
    dts = sorted(b - a for a, b in zip(t_s, t_s[1:], strict=False) if b > a)
    return 1.0 / dts[len(dts) // 2] if dts else 0.0


def _envelope(t_ms: list[float], v: Sequence[float], bins: int = 600) -> tuple[list[float], list[float], list[float]]:
    """Per time bin: centre (ms), lowest and highest voltage. A DC level stays a line; a
    sawtooth becomes the band from its foot to its amplitude, not a smear of samples."""
    if not t_ms:
        return [], [], []
    t0, t1 = t_ms[0], t_ms[-1]
    width = (t1 - t0) / bins if t1 > t0 else 1.0
    centres: list[float] = []
    lows: list[float] = []
    highs: list[float] = []
    k = 0
    n = len(t_ms)
    while k < n:
        index = min(bins - 1, int((t_ms[k] - t0) / width))  # the last sample closes the last bin
        edge = t0 + (index + 1) * width if index < bins - 1 else math.inf
        lo = hi = float(v[k])
        j = k
        while j < n and t_ms[j] < edge:
            lo, hi = min(lo, v[j]), max(hi, v[j])
            j += 1
        j = max(j, k + 1)
        centres.append(0.5 * (t_ms[k] + t_ms[j - 1]))
        lows.append(lo)
        highs.append(hi)
        k = j
    return centres, lows, highs


def _segments(target_m: Sequence[float]) -> list[tuple[int, int]]:
    """Index ranges [start, end) over which the target is constant."""
    out: list[tuple[int, int]] = []
    start = 0
    for i in range(1, len(target_m) + 1):
        if i == len(target_m) or target_m[i] != target_m[start]:
            out.append((start, i))
            start = i
    return out


def plot_trace(t_s: Sequence[float], position_m: Sequence[float], target_m: Sequence[float],
               voltage_v: Sequence[float], path: str, title: str = "closed-loop response",
               position_label: str = "position (true)", **options: Any) -> None:
    """:func:`trace_figure` saved to ``path`` (PNG, 110 dpi)."""
    plt = _pyplot()
    fig = trace_figure(t_s, position_m, target_m, voltage_v, title, position_label, **options)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trace_figure(
    t_s: Sequence[float],
    position_m: Sequence[float],
    target_m: Sequence[float],
    voltage_v: Sequence[float],
    title: str = "closed-loop response",
    position_label: str = "position (true)",
    *,
    window_m: float = 2.48e-9,
    zoom_targets: bool = False,
    drive_label: str = "board output: range of its samples per time bin (a sawtooth is a band)",
) -> Any:
    """A move or hold as people read it (Fig. 1.12a and more):

    * position and target, in the unit the span needs;
    * the error in nm on a symmetric-log axis (nm near the target, mm far from it), with the
      on-target window +-``window_m`` shaded;
    * the drive as commanded: a DC level is a line, a sawtooth the band from its foot to its
      amplitude per time bin (a sampled sawtooth is an unreadable smear);
    * ``zoom_targets``: one more panel per target, the error around its arrival in nm;
    * the title names the sampling rate the trace really has.
    """
    plt = _pyplot()
    t_ms = [t * 1e3 for t in t_s]
    span = max((abs(x) for x in list(position_m) + list(target_m)), default=0.0)
    scale, unit = (1e3, "mm") if span >= 1e-4 else (1e6, "um") if span >= 1e-6 else (1e9, "nm")
    err_nm = [(x - g) * 1e9 for x, g in zip(position_m, target_m, strict=True)]
    w_nm = window_m * 1e9
    segs = _segments(target_m) if zoom_targets else []
    rows = 4 if segs else 3
    fig = plt.figure(figsize=(9, 2.3 * rows + 0.6))
    grid = fig.add_gridspec(rows, max(1, len(segs)), height_ratios=[1.2, 1.0, 0.8] + ([0.9] if segs else []))
    ax1 = fig.add_subplot(grid[0, :])
    ax2 = fig.add_subplot(grid[1, :], sharex=ax1)
    ax3 = fig.add_subplot(grid[2, :], sharex=ax1)
    ax1.plot(t_ms, [x * scale for x in position_m], label=position_label)
    ax1.plot(t_ms, [x * scale for x in target_m], "k--", lw=1, label="target")
    ax1.set_ylabel(f"position ({unit})")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.axhspan(-w_nm, w_nm, color="tab:green", alpha=0.2, label=f"on-target window +-{w_nm:g} nm")
    ax2.plot(t_ms, err_nm, color="tab:blue", lw=0.8)
    ax2.set_yscale("symlog", linthresh=10.0 if w_nm <= 5.0 else 2 * w_nm, linscale=1.5)
    ax2.set_ylabel("error (nm)")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    centres, lows, highs = _envelope(t_ms, voltage_v)
    ax3.fill_between(centres, lows, highs, color="tab:red", alpha=0.35, step="mid", lw=0, label=drive_label)
    ax3.plot(centres, highs, color="tab:red", lw=0.6)
    ax3.set_ylabel("piezo voltage (V)")
    ax3.set_xlabel("time (ms)")
    ax3.legend(loc="upper right", fontsize=8)
    ax3.grid(alpha=0.3)
    for k, (a, b) in enumerate(segs):
        ax = fig.add_subplot(grid[3, k])
        # the arrival: the segment's last 40 ms (or its last third, if shorter)
        t_end = t_ms[b - 1]
        lo = a
        while lo < b - 1 and t_ms[lo] < t_end - min(40.0, (t_end - t_ms[a]) / 3):
            lo += 1
        ax.axhspan(-w_nm, w_nm, color="tab:green", alpha=0.2)
        ax.plot(t_ms[lo:b], err_nm[lo:b], lw=0.8)
        ax.set_title(f"{target_m[a] * scale:.4g} {unit}", fontsize=8)
        ax.tick_params(labelsize=7)
        limit = max(3 * w_nm, max((abs(e) for e in err_nm[lo:b]), default=w_nm))
        ax.set_ylim(-min(limit, 50 * w_nm), min(limit, 50 * w_nm))
        if k == 0:
            ax.set_ylabel("error (nm)", fontsize=8)
    rate = _sampling_hz(t_s)
    rate_text = (f"sampled at {rate:.0f} Hz" if rate >= 10 else f"sampled at {rate:.3g} Hz") if rate else \
        "sampling rate unknown"
    fig.suptitle(f"{title}\n{rate_text}", fontsize=10)
    fig.tight_layout()
    return fig
