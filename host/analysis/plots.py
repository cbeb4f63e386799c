"""Matplotlib figures in the chapter's style: Bode against (1.10) (Fig. 1.9), speed map
against (1.18) (Fig. 1.14) and step/move responses (Fig. 1.12a). matplotlib is an
optional extra (``pip install stickslip[plot]``); a missing install is one clear error."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["plot_freqresp", "plot_speedmap", "plot_trace", "PlotUnavailable"]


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


def plot_trace(
    t_s: Sequence[float],
    position_m: Sequence[float],
    target_m: Sequence[float],
    voltage_v: Sequence[float],
    path: str,
    title: str = "closed-loop response",
    position_label: str = "position (true)",
) -> None:
    """Position and target (top) and piezo voltage (bottom) against time (Fig. 1.12a)."""
    plt = _pyplot()
    span = max((abs(x) for x in list(position_m) + list(target_m)), default=0.0)
    scale, unit = (1e3, "mm") if span >= 1e-4 else (1e6, "um") if span >= 1e-6 else (1e9, "nm")
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    t_ms = [t * 1e3 for t in t_s]
    ax1.plot(t_ms, [x * scale for x in position_m], label=position_label)
    ax1.plot(t_ms, [x * scale for x in target_m], "k--", label="target")
    ax1.set_ylabel(f"position ({unit})")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ax2.plot(t_ms, list(voltage_v), color="tab:red")
    ax2.set_ylabel("piezo voltage (V)")
    ax2.set_xlabel("time (ms)")
    ax2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
