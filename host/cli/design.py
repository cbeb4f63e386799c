"""``stickslip design``: margins of the fine PI loop, continuous and sampled, beside the
chapter's claim; gains proposed for a tick rate; the 2-DOF controller's loop and step.
Every step shown is the firmware's own fine loop on the virtual board
(:mod:`host.analysis.step_sim`).

``--json`` prints one JSON object (keys documented in ``docs/design.md``); without it a
readable table. ``--tick-hz`` takes a unit suffix (``2kHz``); a bad value exits 2 with a
one-line message.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from host.units import parse_quantity

__all__ = ["register"]

#: tick rates the gain proposal is documented for (Hz)
TICK_MIN_HZ = 500.0
TICK_MAX_HZ = 50_000.0


def _cli_error(message: str) -> Exception:
    from host.cli.common import CliError

    return CliError(message)


def _fmt(x: float | None, spec: str, unit: str = "") -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:{spec}}{unit}"


def _margin_row(m: dict[str, Any]) -> str:
    text = (
        f"PM {_fmt(m['phase_margin_deg'], '6.1f', ' deg')}  GM {_fmt(m['gain_margin_db'], '5.1f', ' dB')}  "
        f"crossover {_fmt(m['crossover_hz'], '7.1f', ' Hz')}  phase crossover {_fmt(m['phase_crossover_hz'], '9.1f', ' Hz')}"
    )
    return text + ("" if m["stable"] else "  UNSTABLE")


def _step_row(s: dict[str, Any]) -> str:
    settle = "not settled" if s["settle_time_ms"] is None else f"{s['settle_time_ms']:.3f} ms"
    return f"settle {settle}, overshoot {s['overshoot_nm']:.2f} nm, max |U| {s['max_abs_voltage_v']:.1f} V, " \
           f"max slew {s['max_slew_v_per_s']:.3g} V/s"


def _table(r: dict[str, Any]) -> list[tuple[str, str]]:
    ch, pr, tw = r["chapter"], r["proposed"], r["two_dof"]
    tick = f"{r['tick_hz']:g} Hz"
    rows = [
        ("tick", f"{tick} (PI {r['pi_discretisation']}; DAC {r['reconstruction']}; loop delay {r['loop_delay_ticks']} "
                 f"tick(s) more, delay compensation {'on' if r['delay_comp'] else 'off'})"),
        ("chapter gains", f"Kp {ch['kp_v_per_m']:.6g} V/m, Ki {ch['ki_per_s']:.6g} 1/s"),
        ("  claimed", f"PM {ch['claimed']['phase_margin_deg']:.0f} deg  GM {ch['claimed']['gain_margin_db']:.0f} dB"),
        ("  continuous", _margin_row(ch["continuous"])),
        (f"  discrete {tick}", _margin_row(ch["discrete"])),
        ("  100 nm step", _step_row(ch["step_100nm"])),
    ]
    rows += [("  why", text) for text in ch["why_different"]]
    rows += [
        (f"proposed @ {tick}", f"Kp {pr['kp_v_per_m']:.4g} V/m, Ki {pr['ki_per_s']:.4g} 1/s"),
        ("  discrete", _margin_row(pr["discrete"])),
        ("  continuous", _margin_row(pr["continuous"])),
        ("  100 nm step", _step_row(pr["step_100nm"])),
        ("  rule", pr["rule"]),
        ("2-DOF", f"feedforward {tw['feedforward']['model']}; peak {tw['feedforward']['u_peak_v']:.1f} V, "
                  f"model arrives {tw['feedforward']['arrive_ms']:.3f} ms"),
    ]
    for key, label in (("chapter_gains", "chapter PI"), ("proposed_gains", "proposed PI")):
        e = tw[key]
        rows += [
            (f"  {label} loop", _margin_row(e["feedback_margins"])),
            (f"  {label} step", _step_row(e["step_100nm"])),
        ]
    rows.append(("note", r["limits"]["note"]))
    return rows


def _cmd_design(args: argparse.Namespace) -> int:
    from host.analysis import design

    tick = parse_quantity(args.tick_hz, "frequency", name="--tick-hz")
    if not TICK_MIN_HZ <= tick <= TICK_MAX_HZ:
        raise _cli_error(f"--tick-hz: {args.tick_hz!r} outside [{TICK_MIN_HZ:g} Hz, {TICK_MAX_HZ / 1e3:g} kHz]")
    try:
        report = design.design_report(tick, method=args.pi, delay_ticks=args.delay_ticks,
                                      delay_comp=not args.no_delay_comp)
    except ValueError as exc:
        raise _cli_error(str(exc)) from None
    if args.json:
        json.dump(report, sys.stdout, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    rows = _table(report)
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return 0


def register(sub: Any) -> None:
    """Add the ``design`` command."""
    p = sub.add_parser("design", help="fine-loop margins (continuous and at the tick rate) and proposed gains")
    p.add_argument("--tick-hz", default="20kHz", help="firmware tick rate, e.g. 2kHz (default 20kHz; 500 Hz..50 kHz)")
    p.add_argument("--pi", choices=("tustin", "backward", "forward"), default="tustin",
                   help="PI integrator discretisation (default tustin, as firmware_py/fine.py)")
    p.add_argument("--delay-ticks", type=int, default=0, metavar="D",
                   help="whole ticks of loop delay beyond the one-tick ramp (0..8; the wall-clock firmware "
                        "on streamed samples: 1 at 2 kHz, 2 at 5 kHz, 3 at 10 kHz)")
    p.add_argument("--no-delay-comp", action="store_true",
                   help="design for the plain PI (fine.delay_comp 0); by default the firmware's delay "
                        "compensation is in the loop (it matters for --delay-ticks >= 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_design)
