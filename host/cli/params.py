"""Parameter commands against a running stack: ``param get``, ``param set`` and ``param
list`` (the table is :data:`protocol.params.PARAMS`), and the formatting of parameter
values and ranges. Connection, options and exit codes: :mod:`host.cli.connect`.
"""

from __future__ import annotations

import argparse
import difflib
from typing import Any

from host.cli.common import CliError, emit
from host.cli.connect import (
    EXIT_BAD_INPUT,
    _connect,
    _errors,
    _link_opts,
    _one_line,
    _print_json,
    _refusal,
)
from host.client import CommandRefused
from host.units import UnitError, parse_quantity
from protocol.params import PARAMS, PARAMS_BY_NAME, Param

__all__ = ["register"]


# ---------------------------------------------------------------------- formatting
def _length_unit(value: float) -> tuple[float, str]:
    a = abs(value)
    return (1e3, "mm") if a >= 1e-3 else (1e6, "um") if a >= 1e-6 else (1e9, "nm")


def _fmt_param(p: Param, value: float) -> str:
    if p.kind == "enum" and p.choices and 0 <= int(value) < len(p.choices) and value == int(value):
        return f"{p.choices[int(value)]} ({int(value)})"
    if p.kind in ("bool", "int"):
        return str(int(value))
    if p.unit == "m":  # float32 on the wire: 6 significant digits, in a readable unit
        scale, unit = _length_unit(value)
        return f"{value * scale:.6g} {unit}"
    return f"{value:.6g} {p.unit}".rstrip()


def _fmt_range(p: Param, value: float | None = None) -> str:
    """The range in the unit the value is shown in (lengths: the value's mm, um or nm, so
    that ``param list`` never shows a value in mm beside a range in m)."""
    if p.kind == "enum" and p.choices:
        return "|".join(p.choices)
    if p.unit == "m":
        scale, unit = _length_unit(value if value is not None and value != 0.0 else max(abs(p.minimum),
                                                                                         abs(p.maximum)))
        return f"[{p.minimum * scale:g}, {p.maximum * scale:g}] {unit}"
    unit = f" {p.unit}" if p.unit else ""
    return f"[{p.minimum:g}, {p.maximum:g}]{unit}"


# ---------------------------------------------------------------------- param
def _param(name: str) -> Param:
    p = PARAMS_BY_NAME.get(name)
    if p is None:
        close = difflib.get_close_matches(name, list(PARAMS_BY_NAME), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `stickslip param list` shows them all"
        raise CliError(f"unknown parameter {name!r}{hint}", EXIT_BAD_INPUT)
    return p


def _param_data(p: Param, value: float) -> dict[str, Any]:
    data: dict[str, Any] = {"name": p.name, "value": value, "unit": p.unit, "kind": p.kind, "min": p.minimum,
                            "max": p.maximum, "writable": p.writable, "doc": p.doc}
    if p.choices:
        data["choices"] = list(p.choices)
    return data


def _cmd_param_get(args: argparse.Namespace) -> int:
    p = _param(args.name)
    with _errors(f"param get {p.name}"), _connect(args) as pos:
        value = pos.get_param(p.name)
    return emit(args, _param_data(p, value), [(p.name, _fmt_param(p, value))])


def _cmd_param_set(args: argparse.Namespace) -> int:
    p = _param(args.name)
    if not p.writable:
        raise CliError(f"{p.name} is read-only", EXIT_BAD_INPUT)
    what = f"param set {p.name}"
    # check the value offline first, so a bad one fails before any connection
    if p.kind != "enum" or args.value not in p.choices:
        from host.config import UNIT_DIMENSIONS
        from protocol.params import validate_value

        try:
            number = (parse_quantity(args.value, UNIT_DIMENSIONS[p.unit], name=p.name)
                      if p.unit in UNIT_DIMENSIONS else float(args.value))
        except UnitError as exc:
            raise CliError(_one_line(exc), EXIT_BAD_INPUT) from None
        except ValueError:
            choices = f" or one of {', '.join(p.choices)}" if p.choices else ""
            raise CliError(f"{p.name}: cannot read {args.value!r} as a number{choices}", EXIT_BAD_INPUT) from None
        try:
            validate_value(p, number)
        except ValueError as exc:
            raise CliError(_one_line(exc), EXIT_BAD_INPUT) from None
    with _errors(what), _connect(args) as pos:
        try:
            if args.unlock:
                pos.unlock()  # the engineering level, for this connection only (the firmware logs it)
            value = pos.set_param(p.name, args.value)
        except CommandRefused as exc:
            raise _refusal(what, exc, f"range {_fmt_range(p)}") from None
    return emit(args, _param_data(p, value), [(p.name, _fmt_param(p, value))])


def _cmd_param_list(args: argparse.Namespace) -> int:
    with _errors("param list"), _connect(args) as pos:
        values = {p.name: pos.get_param(p.name) for p in PARAMS.values()}
    items = sorted(PARAMS.values(), key=lambda q: q.name)
    if args.json:
        _print_json({"params": [_param_data(p, values[p.name]) for p in items]})
        return 0
    rows = [(p.name, _fmt_param(p, values[p.name]), _fmt_range(p, values[p.name]) + ("" if p.writable else "  read-only"))
            for p in items]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    for name, value, rng in rows:
        print(f"{name:<{w0}}  {value:<{w1}}  {rng}")
    return 0


# ---------------------------------------------------------------------- registration
def register(sub: Any) -> None:
    p = sub.add_parser("param", help="read and write firmware parameters (gains, limits, on-target, watchdogs)")
    psub = p.add_subparsers(dest="param_command", required=True)
    q = psub.add_parser("get", help="read one parameter")
    q.add_argument("name", metavar="NAME", help="parameter name, e.g. fine.kp (see `param list`)")
    _link_opts(q)
    q.set_defaults(func=_cmd_param_get)
    q = psub.add_parser("set", help="write one parameter (unit suffixes accepted) and print the value read back")
    q.add_argument("name", metavar="NAME", help="parameter name, e.g. ontarget.window")
    q.add_argument("value", metavar="VALUE", help="new value, e.g. 5nm, 20ms, 1e8, or an enum name")
    q.add_argument("--unlock", action="store_true",
                   help="enter the engineering level first: a safety parameter (limiter, watchdogs, stop ramp) "
                        "may then leave its safe range (logged; `status` shows safety_unlocked)")
    _link_opts(q, control=True)
    q.set_defaults(func=_cmd_param_set)
    q = psub.add_parser("list", help="all parameters with values, units and ranges")
    _link_opts(q, json_help="print {'params': [...]} as one JSON object")
    q.set_defaults(func=_cmd_param_list)
