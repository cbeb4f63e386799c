"""The fine loop's gains for a tick rate: one rule for every place a firmware is built.

The chapter's PI gains (the firmware's defaults) are tuned for its 20 kHz loop; below
:data:`CHAPTER_GAINS_MIN_HZ`, or with a wall-clock loop's extra delay, they overshoot (a
100 nm step at 2 kHz in lock-step: 31 nm over, 10 ms to settle) and go unstable at 1 kHz.
There the firmware gets the gains ``stickslip design`` proposes for that rate and delay.
The process stack (``stickslip firmware``/``up``), the CAN stack and the in-process
lock-step stack (:func:`host.sim.lockstep.build_lockstep`, ``stickslip sim move``) all take
them from :func:`firmware_gains`, so one tick rate means one controller everywhere.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

__all__ = ["CHAPTER_GAINS_MIN_HZ", "DESIGNED_GAINS", "firmware_gains", "with_designed_gains"]

#: at and above this tick rate (Hz), with no extra loop delay, the chapter's gains are kept
CHAPTER_GAINS_MIN_HZ = 10_000.0

#: ``propose_fine_gains(tick_hz, delay_ticks=D)`` for the wall-clock rates the firmware is
#: measured at, with their ``host.cli.stack.wall_delay_ticks`` (streamed samples), and with
#: D = 0 (lock-step, the round trip of ``--board-io advance`` and the in-process links of a
#: wall-clock CanStack): (Kp V/m, Ki 1/s), with the firmware's delay compensation
#: (``fine.delay_comp``, on). Computing one takes 2-5 s, which every firmware start would
#: pay; tests/test_timing.py recomputes every entry
DESIGNED_GAINS: dict[tuple[float, int], tuple[float, float]] = {
    (1_000.0, 0): (371660868.15023386, 1668.080843529587),
    (2_000.0, 0): (372931354.674489, 2850.2812477267244),
    (5_000.0, 0): (522514153.22816736, 4134.084900093231),
    (2_000.0, 1): (373905611.2062579, 2853.487647103353),
    (5_000.0, 2): (706205265.7367132, 3464.1022077031944),
    (10_000.0, 3): (556949180.8900156, 5841.582044957223),
}


def firmware_gains(tick_hz: float, delay_ticks: int | None = None) -> dict[str, float]:
    """Fine-loop parameter overrides for a tick rate (Hz): none (the chapter's gains) at
    >= :data:`CHAPTER_GAINS_MIN_HZ` without extra delay, else ``{"fine.kp": V/m, "fine.ki":
    1/s}`` designed for the rate (``stickslip design --tick-hz N [--delay-ticks D]``), from
    :data:`DESIGNED_GAINS` when stored, else computed (seconds). ``delay_ticks``: the
    wall-clock loop's extra delay on streamed samples, None or 0 in lock-step."""
    if tick_hz >= CHAPTER_GAINS_MIN_HZ and not delay_ticks:
        return {}
    known = DESIGNED_GAINS.get((float(tick_hz), delay_ticks or 0))
    if known is not None:  # the design's answer, stored: it takes seconds (tests compare them)
        return {"fine.kp": known[0], "fine.ki": known[1]}
    return dict(_proposed(float(tick_hz), delay_ticks or 0))


def with_designed_gains(tick_hz: float, params: Mapping[str | int, float] | None,
                        delay_ticks: int | None = None) -> dict[str | int, float]:
    """``params`` (parameter overrides by name or id) over :func:`firmware_gains` for
    ``tick_hz`` (Hz) and ``delay_ticks``: a gain the caller names, by either key, wins, and
    no parameter ends up under two keys."""
    from protocol.params import param

    given = {param(k).name for k in (params or {})}
    merged: dict[str | int, float] = {k: v for k, v in firmware_gains(tick_hz, delay_ticks).items()
                                      if k not in given}
    merged.update(params or {})
    return merged


@lru_cache(maxsize=64)
def _proposed(tick_hz: float, delay_ticks: int) -> tuple[tuple[str, float], ...]:
    """The design's proposal for a rate not stored, once per process (a sweep over rates
    builds many stacks at each)."""
    from host.analysis.design import propose_fine_gains

    kp, ki, _ = propose_fine_gains(tick_hz, delay_ticks=delay_ticks)
    return (("fine.kp", float(kp)), ("fine.ki", float(ki)))
