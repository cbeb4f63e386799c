"""``stickslip sim ...``: open-loop characterisation of the virtual board (in-process).

Each command prints one JSON object with ``--json`` and a readable table without it.
Values take unit suffixes (``150V``, ``500Hz``, ``20ms``, ``1nm``); a bad value exits 2
with a one-line message naming the option.
"""

from __future__ import annotations

import argparse
from typing import Any

from host.cli.common import CliError, emit, seed_type
from host.units import parse_quantity

__all__ = ["register"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=seed_type, default=0, help="seed of friction map and noise (default 0)")
    p.add_argument("--noise-nm", default="1nm", help="interferometer noise RMS (default 1nm; 0 allowed)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _noise(args: argparse.Namespace) -> float:
    value = parse_quantity(args.noise_nm if any(c.isalpha() for c in args.noise_nm) else args.noise_nm + "nm",
                           "length", name="--noise-nm")
    if not 0.0 <= value <= 1e-6:
        raise CliError(f"--noise-nm: {args.noise_nm!r} outside [0, 1000] nm")
    return value


def _result_table(r: Any) -> list[tuple[str, str]]:
    rows = [
        ("displacement", f"{r.displacement_nm:.2f} nm (true, at rest)"),
        ("measured", f"{r.measured_displacement_nm:.2f} nm (interferometer)"),
        ("slip", f"{r.slip_nm:.2f} nm"),
        ("slip events", str(r.slip_events)),
        ("max |U|", f"{r.max_abs_voltage_v:.3f} V"),
    ]
    if r.periods:
        rows[1:1] = [
            ("periods", str(r.periods)),
            ("step", f"{r.step_nm:.2f} nm/period ((1.18): {r.predicted_step_nm:.2f})"),
        ]
    return rows


def _cmd_sawtooth(args: argparse.Namespace) -> int:
    from host.sim import openloop

    amp = parse_quantity(args.amplitude, "voltage", name="--amplitude")
    freq = parse_quantity(args.frequency, "frequency", name="--frequency")
    dur = parse_quantity(args.duration, "time", name="--duration")
    if not 0.0 < freq <= 50e3:
        raise CliError(f"--frequency: {args.frequency!r} outside (0, 50 kHz]")
    if not 0.0 < dur <= 10.0:
        raise CliError(f"--duration: {args.duration!r} outside (0, 10 s]")
    if args.rise_fraction is not None and not 0.0 <= args.rise_fraction <= 1.0:
        raise CliError(f"--rise-fraction: {args.rise_fraction!r} outside [0, 1]")
    r = openloop.run_sawtooth(amp, freq, dur, rise_fraction=args.rise_fraction, seed=args.seed,
                              noise_m=_noise(args))
    data = r.as_dict() | {"amplitude_v": amp, "frequency_hz": freq, "seed": args.seed}
    return emit(args, data, _result_table(r))


def _cmd_ramp(args: argparse.Namespace) -> int:
    from host.sim import openloop

    to = parse_quantity(args.to, "voltage", name="--to")
    rate = parse_quantity(args.rate, "rate", name="--rate")
    if not rate > 0.0:
        raise CliError(f"--rate: {args.rate!r} must be > 0 V/s")
    r = openloop.run_ramp(to, rate, seed=args.seed, noise_m=_noise(args))
    return emit(args, r.as_dict() | {"to_v": to, "rate_v_per_s": rate}, _result_table(r))


def _cmd_vstep(args: argparse.Namespace) -> int:
    from host.sim import openloop

    to = parse_quantity(args.to, "voltage", name="--to")
    r = openloop.run_vstep(to, seed=args.seed, noise_m=_noise(args))
    return emit(args, r.as_dict() | {"to_v": to}, _result_table(r))


def _cmd_speedmap(args: argparse.Namespace) -> int:
    from host.sim import openloop

    data = openloop.speedmap(seed=args.seed)
    if args.plot:
        from host.analysis.plots import plot_speedmap

        plot_speedmap(data, args.plot)
    rows = [(f"{p['amplitude_v']:5.0f} V {p['frequency_hz']:7.0f} Hz",
             f"{p['speed_mm_s']:.4f} mm/s  (1.18): {p['predicted_mm_s']:.4f}")
            for p in data["vs_amplitude"] + data["vs_frequency"]]
    return emit(args, data, rows)


def _cmd_freqresp(args: argparse.Namespace) -> int:
    from host.sim import openloop

    data = openloop.freqresp(seed=args.seed)
    if args.plot:
        from host.analysis.plots import plot_freqresp

        plot_freqresp(data, args.plot)
    rows = [(f"{p['frequency_hz']:9.1f} Hz",
             f"{p['gain_nm_per_v']:.4f} nm/V {p['phase_deg']:8.2f} deg   (1.10): "
             f"{p['gain_110_nm_per_v']:.4f} nm/V {p['phase_110_deg']:8.2f} deg")
            for p in data["points"]]
    return emit(args, data, rows)


def _stage(args: argparse.Namespace) -> Any:
    """The stage ``sim move`` drives: ``--stage`` file (default nominal), then a
    ``--mismatch`` draw around it chosen by ``--seed``; None for the nominal stage. Only
    the board is built from it (the firmware keeps its nominal parameters)."""
    from virtual_board.stage import draw_mismatch, load_stage

    config = None
    if args.stage is not None:
        try:
            config = load_stage(args.stage)
        except ValueError as exc:
            raise CliError(f"--stage: {exc}") from None
    if args.mismatch is not None:
        try:
            config = draw_mismatch(args.mismatch, args.seed, config)
        except ValueError as exc:
            raise CliError(f"--mismatch: {exc}") from None
    return config


def _cmd_move(args: argparse.Namespace) -> int:
    from host.sim.lockstep import run_moves

    targets = [parse_quantity(t, "length", name="--target") for t in args.target]
    for text, value in zip(args.target, targets, strict=True):
        if abs(value) > 0.2:
            raise CliError(f"--target: {text!r} outside +-200 mm (the protocol's position range)")
    tick = parse_quantity(args.tick_hz, "frequency", name="--tick-hz")
    if not 1_000.0 <= tick <= 200_000.0:
        raise CliError(f"--tick-hz: {args.tick_hz!r} outside [1 kHz, 200 kHz]")
    if not 0.0 <= args.jitter < 1.0:
        raise CliError(f"--jitter: {args.jitter!r} outside [0, 1) of a tick period")
    dwell = parse_quantity(args.dwell, "time", name="--dwell")
    if not 0.0 < dwell <= 1.0:
        raise CliError(f"--dwell: {args.dwell!r} outside (0, 1 s]")
    stage = _stage(args)
    total = 0.0
    position = 0.0
    for t in targets:
        total += abs(t - position)
        position = t
    trace_every = None
    if args.plot:
        # about 20k points per plot whatever the run's length
        trace_every = max(1, int(total / 1.8e-3 * tick / 20_000) + 1)
    report, trace = run_moves(
        targets, controller=args.controller, fine_controller=args.fine, tick_hz=tick, noise_m=_noise(args),
        jitter=args.jitter, rate_limit=not args.no_rate_limit, seed=args.seed, dwell_s=dwell,
        trace_every=trace_every, board_config=stage,
    )
    if args.plot and trace is not None:
        from host.analysis.plots import plot_trace

        plot_trace(trace.t_s, trace.position_m, trace.target_m, trace.voltage_v, args.plot,
                   title=f"stickslip sim move ({args.controller}, fine {args.fine}, {tick / 1e3:g} kHz)")
    rows = []
    for r in report["targets"]:
        if "refused" in r:
            rows.append((f"{r['target_nm']:.1f} nm", f"refused: {r['refused']}"))
            continue
        settle = "not reached" if not r["reached"] else f"settled {r['settle_time_ms']:.3f} ms"
        if r.get("failed"):
            settle = f"failed: {r['failed']}"
        elif r.get("handovers"):
            settle += f", {r['handovers']} hand-over{'s' if r['handovers'] > 1 else ''}"
        eff = "" if r["efficiency"] is None else f", efficiency {r['efficiency']:.3f}"
        rows.append((f"{r['target_nm']:.1f} nm", f"{settle}, overshoot {r['overshoot_nm']:.2f} nm, "
                     f"final error {r['final_error_nm']:.2f} nm{eff}"))
    rows += [
        ("max |U|", f"{report['max_abs_voltage_v']:.2f} V"),
        ("max fine slew", f"{report['max_fine_slew_v_per_s']:.3g} V/s"),
        ("fine slip events", str(report["fine_slip_events"])),
        ("faults", str(report["faults"])),
    ]
    emit(args, report, rows)
    return 0 if all(r.get("reached") for r in report["targets"]) else 1


def register(sub: Any) -> None:
    """Add the ``sim`` command group."""
    sim = sub.add_parser("sim", help="in-process simulations (open loop and closed loop)")
    simsub = sim.add_subparsers(dest="sim_command", required=True, parser_class=type(sim))

    p = simsub.add_parser("sawtooth", help="open-loop sawtooth stepping")
    p.add_argument("--amplitude", required=True, help="signed amplitude, e.g. 150V (negative steps backwards)")
    p.add_argument("--frequency", required=True, help="sawtooth frequency, e.g. 500Hz")
    p.add_argument("--duration", required=True, help="run time, e.g. 20ms")
    p.add_argument("--rise-fraction", type=float, default=None,
                   help="share of each period spent rising (default 1.0: the fall runs at the amplifier slew)")
    _common(p)
    p.set_defaults(func=_cmd_sawtooth)

    p = simsub.add_parser("ramp", help="slow DC ramp from 0 V (stick regime below the stick limit)")
    p.add_argument("--to", required=True, help="final voltage, e.g. 100V")
    p.add_argument("--rate", required=True, help="ramp rate in V/s (e.g. 1e6 or 1V/us)")
    _common(p)
    p.set_defaults(func=_cmd_ramp)

    p = simsub.add_parser("vstep", help="instantaneous voltage jump from 0 V (arrives at the slew limit)")
    p.add_argument("--to", required=True, help="final voltage, e.g. 38V")
    _common(p)
    p.set_defaults(func=_cmd_vstep)

    p = simsub.add_parser("move", help="closed loop: firmware + board in deterministic lock-step")
    p.add_argument("--target", action="append", required=True,
                   help="absolute target, e.g. 100nm or -3mm; repeat for a sequence")
    p.add_argument("--controller", choices=("uf", "bc"), default="uf",
                   help="coarse law: uf (U/f, default) or bc (Breguet-Clavel)")
    p.add_argument("--fine", choices=("pi", "2dof"), default="pi",
                   help="fine controller: pi (chapter's PI, default) or 2dof (feedforward + PI)")
    p.add_argument("--tick-hz", default="20000", help="firmware tick rate (default 20 kHz)")
    p.add_argument("--jitter", type=float, default=0.0,
                   help="tick-instant jitter as a fraction of the period, uniform and seeded (default 0)")
    p.add_argument("--no-rate-limit", action="store_true", help="disable the fine-mode rate limiter (slips)")
    p.add_argument("--dwell", default="5ms", help="time on target that ends a segment (default 5 ms)")
    p.add_argument("--plot", metavar="PNG", help="draw position, target and voltage (Fig. 1.12a)")
    p.add_argument("--stage", metavar="FILE.toml",
                   help="the stage the board emulates: a [board] table of BoardConfig fields "
                        "(the firmware keeps its nominal model; --noise-nm overrides the file's noise)")
    p.add_argument("--mismatch", type=float, metavar="X",
                   help="draw alpha, U0, plant gain and poles, friction variation uniformly within "
                        "+-X (relative, 0..0.9) of nominal (or of --stage), the draw chosen by --seed")
    _common(p)
    p.set_defaults(func=_cmd_move)

    p = simsub.add_parser("speedmap", help="speed vs amplitude and frequency beside (1.18) (Fig. 1.14)")
    p.add_argument("--plot", metavar="PNG", help="also draw the map (needs matplotlib)")
    _common(p)
    p.set_defaults(func=_cmd_speedmap)

    p = simsub.add_parser("freqresp", help="gain and phase of x_sub/U beside (1.10) (Fig. 1.9)")
    p.add_argument("--plot", metavar="PNG", help="also draw the Bode plot (needs matplotlib)")
    _common(p)
    p.set_defaults(func=_cmd_freqresp)
