"""Which condition of a streamed process stack makes a fine step overshoot? The real
firmware and the real board in one process, on an emulated stream with the stack's timing.

The process stack and the design's model disagree: compensated, the model's 100 nm step at
2 kHz never overshoots, and the stack's does (PI: > 20 nm in ~2 % of steps; 2-DOF: a median
of 7-10 nm; BENCHMARKS.md). This harness puts the conditions of a stack one at a time
between :class:`firmware_py.firmware.Firmware` and :class:`virtual_board.VirtualBoard`,
seeded, in simulated time, and judges each step on the board's true position (SPEC §6):

* ``phase``: the board samples on its own clock (the tick's rate, a random phase), so a
  sample is 0..T old when the tick reads it, taken in the middle of a drive's ramp
  (``ideal``: taken at the tick instant; ``old``: at the previous tick instant, a constant
  age of one tick);
* ``slat``: each sample reaches the firmware ``--sample-latency-us`` (uniform 0..max) after
  the board took it; a tick with nothing new holds (``stale``, as the firmware does);
* ``dlat``: each drive reaches the board ``--drive-latency-us`` (uniform 0..max) after the
  firmware computed it (plus ``--compute-us`` of the control task), applied from that
  instant (a later drive cuts the ramp of an earlier one short);
* ``jitter``: each tick starts late by an exponential lateness of mean ``--lateness-us``,
  with a ``--spike-rate`` share of ticks late by up to one more period;
* ``sync``: a synchronous DAC: a drive that has arrived acts from the board's next sample
  instant (latest wins), so every ramp starts where a sample is taken (not the board's
  model: a design question it answers).

``--phase-us`` fixes the board's sampling phase (us after the tick) instead of a random one.
``--judge-us`` feeds the judge the truth between ticks as well (e.g. 50: the settle to 50 us,
not to the tick).

A condition list is cumulative, left to right: ``ideal``, ``phase``, ``phase+slat``, ...

    python benchmarks/stream_conditions.py --steps 40 --seeds 3
"""

from __future__ import annotations

import argparse
import heapq
import random
import statistics
from collections.abc import Callable
from typing import Any

from firmware_py.board_port import BoardPort, BoardSample, Drive
from firmware_py.firmware import Firmware
from host.cli.stack import DESIGNED_GAINS, WALL_TICK_HZ, wall_delay_ticks
from host.sim.lockstep import apply_drive
from host.sim.metrics import SegmentTracker
from protocol.enums import ErrorCode, Mode
from protocol.params import param
from virtual_board import BoardConfig, VirtualBoard

#: board time is its own clock: the firmware must not mix it with its tick time
BOARD_EPOCH_S = 123.456


class EmulatedStreamPort(BoardPort):
    """A streaming board port (like :class:`firmware_py.board_link.StreamBoardPort`) on an
    event queue in simulated time: sample captures on the board's clock, their arrivals,
    and drive arrivals, each at its own instant."""

    def __init__(self, board: VirtualBoard, *, sample_period_s: float, phase_s: float,
                 sample_latency: Callable[[], float], drive_latency: Callable[[], float], compute_s: float) -> None:
        self.board = board
        self.period = sample_period_s
        self.phase = phase_s
        self.captures = 0
        self.next_capture = phase_s
        self.sample_latency = sample_latency
        self.drive_latency = drive_latency
        self.compute_s = compute_s
        self.events: list[tuple[float, int, str, Any]] = []
        self.order = 0
        self.newest: BoardSample | None = None
        self.last_sent: Drive | None = None
        self.stale = 0
        self.sync = False
        self.held: Drive | None = None

    def _push(self, t: float, kind: str, payload: Any) -> None:
        self.order += 1
        heapq.heappush(self.events, (t, self.order, kind, payload))

    def run_until(self, t: float) -> None:
        b = self.board
        while True:
            top = self.events[0][0] if self.events else float("inf")
            if min(self.next_capture, top) > t:
                return
            if self.next_capture <= top:
                tc = self.next_capture
                self.captures += 1
                self.next_capture = self.phase + self.captures * self.period  # not a running sum: no drift
                b.advance_to(tc)
                s = BoardSample(tc + BOARD_EPOCH_S, *b.read(), b.contact.slip_events, b.index.crossings & 1)
                self._push(tc + self.sample_latency(), "sample", s)
                if self.held is not None:  # a synchronous DAC: the drive acts from this sample instant
                    self._apply(self.held)
                    self.held = None
                continue
            ta, _, kind, payload = heapq.heappop(self.events)
            if kind == "sample":
                self.newest = payload
            elif self.sync:
                self.held = payload  # latest wins
            else:
                b.advance_to(ta)
                self._apply(payload)

    def _apply(self, payload: Drive) -> None:
        apply_drive(self.board, payload)

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        self.run_until(t_s)
        if self.newest is None:
            raise TimeoutError("no sample yet")
        return self.newest

    def post(self, t_s: float, drive: Drive | None) -> None:
        if drive is not None and drive is not self.last_sent:
            self.last_sent = drive
            self._push(t_s + self.compute_s + self.drive_latency(), "drive", drive)

    def clear_faults(self) -> None:
        self.board.clear_faults()


def run(conditions: set[str], controller: str, seed: int, steps: int, args: argparse.Namespace) -> list[tuple[float, float, bool]]:
    """(overshoot nm, settle ms, reached) per step of alternating 0 / 100 nm setpoints."""
    rng = random.Random(seed)
    T = 1.0 / WALL_TICK_HZ
    board = VirtualBoard(BoardConfig(noise_rms_m=1e-9), seed=seed)
    slat_max = args.sample_latency_us * 1e-6 if "slat" in conditions else 0.0
    slat_min = 0.0
    if "old" in conditions:  # every sample exactly one tick old (a constant age)
        slat_min = slat_max = T * 0.999
    dlat_max = args.drive_latency_us * 1e-6 if "dlat" in conditions else 0.0
    port = EmulatedStreamPort(
        board, sample_period_s=T,
        phase_s=(rng.uniform(0.0, T) if args.phase_us is None else args.phase_us * 1e-6) if "phase" in conditions else 0.0,
        sample_latency=lambda: rng.uniform(slat_min, slat_max), drive_latency=lambda: rng.uniform(0.0, dlat_max),
        compute_s=args.compute_us * 1e-6 if "dlat" in conditions else 0.0)
    port.sync = "sync" in conditions
    fw = Firmware(port, tick_hz=WALL_TICK_HZ)
    kp, ki = args.gains if args.gains else DESIGNED_GAINS[(WALL_TICK_HZ, wall_delay_ticks(WALL_TICK_HZ))]
    for name, value in (("fine.kp", kp), ("fine.ki", ki), ("fine.controller", 1 if controller == "2dof" else 0)):
        assert fw.set_param(param(name).id, value) is ErrorCode.OK, name
    assert fw.set_mode(Mode.FINE) is ErrorCode.OK

    k = 0

    def tick() -> float:
        nonlocal k
        k += 1
        late = 0.0
        if "jitter" in conditions:
            late = rng.expovariate(1.0 / (args.lateness_us * 1e-6))
            if rng.random() < args.spike_rate:
                late += rng.uniform(0.0, T)
        t = k * T + min(late, 0.95 * T)
        fw.tick(t)
        port.post(t, fw.drive)
        return t

    subs = max(1, round(T / (args.judge_us * 1e-6))) if args.judge_us else 1

    def truth() -> float:
        return board.contact.w + board.plant.x_sub()

    for _ in range(40):
        tick()
    x0 = truth()
    out = []
    for j in range(steps):
        rel = 100e-9 if j % 2 == 0 else 0.0
        target = x0 + rel
        t_cmd = tick()
        tr = SegmentTracker(t_cmd, truth(), target)
        assert fw.move_abs(target) is ErrorCode.OK  # the firmware's frame is the power-up one, as truth's
        done = False
        while not done:
            t = tick()
            if tr.update(t, truth()):
                break
            for j in range(1, subs):  # the judge's truth between ticks (--judge-us)
                ts = t + j * T / subs
                if ts >= (k + 1) * T:  # a late tick: never past the next tick's earliest start
                    break
                port.run_until(ts)
                if board.t_s < ts:
                    board.advance_to(ts)
                if tr.update(ts, truth()):
                    done = True
                    break
        r = tr.result()
        out.append((r.overshoot_nm, r.settle_time_ms if r.reached and r.settle_time_ms is not None else float("inf"),
                    r.reached))
        for _ in range(20):  # 10 ms between steps, as the bench's client
            tick()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="ideal,phase,phase+slat,phase+slat+dlat,phase+slat+dlat+jitter")
    ap.add_argument("--controllers", default="pi,2dof")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--sample-latency-us", type=float, default=300.0)
    ap.add_argument("--drive-latency-us", type=float, default=300.0)
    ap.add_argument("--compute-us", type=float, default=80.0)
    ap.add_argument("--lateness-us", type=float, default=30.0)
    ap.add_argument("--spike-rate", type=float, default=0.02)
    ap.add_argument("--judge-us", type=float, default=0.0,
                    help="feed the judge the truth every this many us between ticks too (0: at the ticks only)")
    ap.add_argument("--phase-us", type=float, default=None, help="phase: this one (us after the tick), not a random one")
    ap.add_argument("--gains", type=lambda t: tuple(float(x) for x in t.split(",")), default=None, metavar="KP,KI",
                    help="fine.kp (V/m), fine.ki (1/s) (default: the stored 2 kHz wall-clock gains)")
    args = ap.parse_args()
    for controller in args.controllers.split(","):
        for cond in args.conditions.split(","):
            conditions = set(cond.split("+"))
            rows = [r for seed in range(1, args.seeds + 1) for r in run(conditions, controller, seed, args.steps, args)]
            over = sorted(r[0] for r in rows)
            settle = sorted(r[1] for r in rows)
            n = len(rows)
            print(f"{controller:5s} {cond:28s} reached {sum(r[2] for r in rows)}/{n}  > 20 nm {sum(o > 20 for o in over):3d}  "
                  f"overshoot median {statistics.median(over):5.1f} p90 {over[int(0.9 * n)]:5.1f} nm  "
                  f"settle median {statistics.median(settle):5.2f} p90 {settle[int(0.9 * n)]:5.2f} ms", flush=True)


if __name__ == "__main__":
    main()
