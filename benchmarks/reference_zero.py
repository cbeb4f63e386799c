"""How well REFERENCE zeroes on the mark, judged on the board's ground truth (lock-step).

For seeds 0..N-1 of the default board (power-up uniform in +-0.5 mm of the mark) and a
tick rate: reference both ways, then move to +20 um. Prints per seed the zero's error (the
firmware's offset minus the mark's true position in the power-up frame, counts of 1.24 nm),
where the search stopped past the mark (um, truth), the search's simulated time (s), and
the landing error of the move on truth in the mark frame (nm); then the worst of each.

    PYTHONPATH=. python benchmarks/reference_zero.py --seeds 20 [--tick-hz 2000]
"""

from __future__ import annotations

import argparse

from host.cli.stack import firmware_gains
from host.sim.axis import SimulatedAxis

COUNT_M = 1.24e-9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--tick-hz", type=float, default=20_000.0)
    args = ap.parse_args()
    rows = []
    for seed in range(args.seeds):
        with SimulatedAxis(seed=seed, tick_hz=args.tick_hz, params=firmware_gains(args.tick_hz)) as sim:
            board, fw = sim.stack.board, sim.stack.firmware
            t0 = sim.time_s()
            sim.axis.reference("both", timeout=20)
            took = sim.time_s() - t0
            zero = (fw.reference_offset_m - board.index.mark_m) / COUNT_M
            stopped = board.true_position("mark")
            sim.axis.move_to("20um").wait(timeout=2)
            landing = board.true_position("mark") - 20e-6
            rows.append((seed, board.index.powerup_m, zero, stopped, took, landing))
            print(f"seed {seed:2d}  power-up {board.index.powerup_m * 1e6:+8.1f} um  zero error {zero:+5.2f} counts  "
                  f"stopped {stopped * 1e6:+6.3f} um past the mark  search {took:.3f} s  "
                  f"landing {landing * 1e9:+6.2f} nm")
    print(f"worst: zero {max(abs(r[2]) for r in rows):.2f} counts, stop {max(abs(r[3]) for r in rows) * 1e6:.3f} um, "
          f"landing {max(abs(r[5]) for r in rows) * 1e9:.2f} nm (tick {args.tick_hz:g} Hz, {args.seeds} seeds)")


if __name__ == "__main__":
    main()
