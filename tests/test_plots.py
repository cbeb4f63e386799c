"""Plots people read (issue 12, item 7): the error in nm with the on-target band, the drive
as a band or a line (never a smear of sawtooth samples), a zoom per target, and the
sampling rate the trace really had in the title."""

from __future__ import annotations

import pytest

pytest.importorskip("matplotlib")

from host.analysis.plots import _envelope, _sampling_hz, _segments, trace_figure  # noqa: E402


def _trace() -> tuple[list[float], list[float], list[float], list[float]]:
    """1 kHz samples: a 100 nm hold, then a step to 1 um; a 100 Hz sawtooth of 80 V drives it."""
    t = [k * 1e-3 for k in range(400)]
    target = [100e-9 if k < 200 else 1e-6 for k in range(400)]
    x = [100e-9 + 1e-9 * ((-1) ** k) if k < 200 else 1e-6 - 900e-9 * 0.9 ** (k - 200) for k in range(400)]
    v = [10.0 if k < 200 else 80.0 * ((k % 10) / 10) for k in range(400)]  # DC, then a sawtooth
    return t, x, target, v


def test_the_drive_is_a_band_for_a_sawtooth_and_a_line_for_dc() -> None:
    t, _, _, v = _trace()
    centres, lows, highs = _envelope([s * 1e3 for s in t], v, bins=40)
    assert len(centres) == 40
    assert all(lo == hi == 10.0 for lo, hi in zip(lows[:20], highs[:20], strict=True))  # DC: a line
    assert all(lo == 0.0 and hi == pytest.approx(72.0) for lo, hi in zip(lows[20:], highs[20:], strict=True))
    assert _segments([1, 1, 2, 2, 2, 1]) == [(0, 2), (2, 5), (5, 6)]
    assert _sampling_hz(t) == pytest.approx(1000.0)


def test_the_trace_figure_shows_error_band_zooms_and_the_real_sampling_rate() -> None:
    import matplotlib.pyplot as plt

    t, x, target, v = _trace()
    fig = trace_figure(t, x, target, v, "a step", zoom_targets=True, window_m=2.48e-9)
    try:
        axes = fig.get_axes()
        assert len(axes) == 3 + 2  # position, error, drive, and one zoom per target
        title = fig._suptitle.get_text()
        assert "sampled at 1000 Hz" in title
        err = axes[1]
        assert err.get_ylabel() == "error (nm)" and err.get_yscale() == "symlog"
        band = [p for p in err.patches]  # the +-window band
        (y0, y1) = (band[0].get_y(), band[0].get_y() + band[0].get_height())
        assert (y0, y1) == pytest.approx((-2.48, 2.48))
        assert axes[0].get_ylabel() == "position (um)"
        for zoom in axes[3:]:
            lo, hi = zoom.get_ylim()
            assert hi <= 50 * 2.48 + 1e-9 and lo >= -50 * 2.48 - 1e-9  # nm-scale zooms
    finally:
        plt.close(fig)
