"""The fine controller's own floor for the 100 nm settle: lock-step, no link, no OS, the
ground truth sampled finely (issue 11's 3 ms line against what the controller can do).

Runs the real firmware (:class:`firmware_py.firmware.Firmware`) on the real board
(:class:`virtual_board.VirtualBoard`) in lock-step at each ``--tick-hz``, alternating 0 /
100 nm setpoints (``--steps``, each given 15 ms), and records the board's true position
(SPEC §6: w + x_sub) every ``--sub-us`` between ticks as well as at them. For each step it
gives two settle times, both from the setpoint change until |e| stays within the on-target
window (2.48 nm) to the end of the step:

* ``tick grid``: judged on the truth at the tick instants only, as the lock-step judge
  (``stickslip sim move``) and, on its 0.5 ms grid, the process stack's judge see it;
* ``continuous``: judged on the fine record: the time the stage really stays in.

The gap between the two is the judge's resolution, up to one tick. ``--gains``:
``lockstep`` (the designed gains for no extra delay, what ``stickslip sim move`` runs) or
``wall`` (the gains the wall-clock stack runs at that rate, designed for its loop delay;
here without that delay, so the figure is that controller's floor).

    python benchmarks/settle_floor.py --tick-hz 2000,5000,10000 --fine pi,2dof
"""

from __future__ import annotations

import argparse
import statistics

from firmware_py.board_port import BoardPort, BoardSample, Drive
from firmware_py.clocks import VirtualClock
from firmware_py.executive import Executive
from firmware_py.firmware import Firmware
from host.analysis.gains import with_designed_gains
from host.cli.stack import wall_delay_ticks
from host.sim.lockstep import DirectBoardPort, apply_drive
from protocol.enums import ErrorCode, Mode
from virtual_board import BoardConfig, VirtualBoard

STEP_M = 100e-9
STEP_S = 15e-3


class RecordingPort(BoardPort):
    """:class:`DirectBoardPort` that also records the true position every ``sub_s``."""

    def __init__(self, board: VirtualBoard, sub_s: float) -> None:
        self.board = board
        self.sub_s = sub_s
        self._inner = DirectBoardPort(board)
        self.record: list[tuple[float, float]] = []

    def _truth(self) -> float:
        return self.board.contact.w + self.board.plant.x_sub()

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        b = self.board
        # the drive acts from the present instant, as in DirectBoardPort (without its read:
        # an extra noise draw would change the run); then the integration to t_s in pieces
        # of sub_s (exact piecewise: the same trajectory)
        apply_drive(b, drive)
        t = b.t_s
        while t + self.sub_s < t_s - 1e-12:
            t += self.sub_s
            b.advance_to(t)
            self.record.append((t, self._truth()))
        sample = self._inner.exchange(t_s, None)
        self.record.append((t_s, self._truth()))
        return sample

    def clear_faults(self) -> None:
        self.board.clear_faults()

    def index_state(self) -> tuple[int, int] | None:
        return self.board.index_state()


def _settle(record: list[tuple[float, float]], t0: float, target: float, window: float) -> float:
    """Time (s) from t0 until the record stays within the window: after the last sample
    outside it, the next sample's instant."""
    last_out = None
    for k, (_t, x) in enumerate(record):
        if abs(x - target) > window:
            last_out = k
    if last_out is None:
        return record[0][0] - t0 if record else 0.0
    if last_out + 1 >= len(record):
        return float("inf")
    return record[last_out + 1][0] - t0


def run(tick_hz: float, fine: str, gains: str, steps: int, sub_s: float, seed: int) -> tuple[list[float], list[float]]:
    delay = wall_delay_ticks(tick_hz) if gains == "wall" else None
    params = with_designed_gains(tick_hz, {"fine.controller": 0.0 if fine == "pi" else 1.0}, delay)
    board = VirtualBoard(BoardConfig(noise_rms_m=1e-9), seed=seed)
    port = RecordingPort(board, sub_s)
    fw = Firmware(port, tick_hz=tick_hz, params=params)
    ex = Executive(VirtualClock(tick_hz, seed=seed ^ 0x5EED))
    fw.use_executive(ex)
    ex.add_task("control", fw.tick, period_ticks=1, priority=0)
    assert fw.set_mode(Mode.AUTO) is ErrorCode.OK
    ex.advance(round(tick_hz * 1e-3))  # 1 ms at rest, as run_moves (the first step is its first target)
    window = fw.params["ontarget.window"]
    period = 1.0 / tick_hz
    fine_ms, grid_ms = [], []
    for k in range(steps):
        target = STEP_M if k % 2 == 0 else 0.0
        t0, n0 = board.t_s, len(port.record)
        assert fw.move_abs(target) is ErrorCode.OK
        ex.advance(round(tick_hz * STEP_S))
        seg = port.record[n0:]
        grid = [(t, x) for t, x in seg if abs((t - t0) / period - round((t - t0) / period)) < 1e-6]
        fine_ms.append(_settle(seg, t0, target, window) * 1e3)
        grid_ms.append(_settle(grid, t0, target, window) * 1e3)
    return fine_ms, grid_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tick-hz", default="2000,5000,10000", help="comma-separated rates (Hz)")
    ap.add_argument("--fine", default="pi", help="comma-separated fine controllers: pi, 2dof")
    ap.add_argument("--gains", choices=("lockstep", "wall"), default="lockstep")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--sub-us", type=float, default=10.0, help="truth record between ticks (us)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.steps < 1 or not 0.1 <= a.sub_us <= 1000.0:
        ap.error("--steps must be >= 1 and --sub-us in [0.1, 1000]")
    for fine in a.fine.split(","):
        if fine not in ("pi", "2dof"):
            ap.error(f"--fine {fine!r}: pi or 2dof")
        for hz in (float(x) for x in a.tick_hz.split(",")):
            f, g = run(hz, fine, a.gains, a.steps, a.sub_us * 1e-6, a.seed)
            print(f"{fine:4s} {hz:7.0f} Hz ({a.gains} gains): 100 nm settle continuous median "
                  f"{statistics.median(f):.3f} ms [{min(f):.3f}-{max(f):.3f}], on the tick grid "
                  f"{statistics.median(g):.3f} ms [{min(g):.3f}-{max(g):.3f}]", flush=True)


if __name__ == "__main__":
    main()
