"""``stickslip native build|status|clean``: the optional compiled build of the lock-step
hot path (``protocol.native``, ``host.native``).

``build`` compiles it for the present sources (about a minute; nothing to do when it
exists), ``status`` says whether this process would load it and why, ``clean`` removes
builds from the cache. Exit 1 when a build fails, with the compiler's first error line.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from typing import Any

from host.cli.common import CliError, emit

__all__ = ["register"]


def _cmd_build(args: argparse.Namespace) -> int:
    from host import native as builder

    try:
        r = builder.build(force=args.force, verbose=args.verbose)
    except builder.BuildError as exc:
        raise CliError(f"native build: {exc}", code=1) from exc
    return emit(args, asdict(r), [
        ("build", ("compiled" if r.built else "up to date") + (f" in {r.seconds:.0f} s" if r.built else "")),
        ("directory", r.directory),
        ("modules", f"{len(r.modules)} ({', '.join(r.modules)})"),
        ("note", "loaded by every stickslip process started from now on, until a source changes"),
    ])


def _cmd_status(args: argparse.Namespace) -> int:
    from protocol import native

    st = native.status()
    return emit(args, asdict(st), [
        ("native", "active" if st.active else "not active"),
        ("reason", st.reason),
        ("directory", st.directory or str(native.cache_root())),
        ("modules", ", ".join(st.modules) or "-"),
    ])


def _cmd_clean(args: argparse.Namespace) -> int:
    from host import native as builder

    removed = builder.clean(keep_current=args.keep_current)
    return emit(args, {"removed": removed}, [("removed", "\n".join(removed) or "nothing")])


def register(sub: Any) -> None:
    p = sub.add_parser("native", help="the optional compiled build of the lock-step hot path (mypyc)",
                       description=__doc__)
    nsub = p.add_subparsers(dest="native_command", required=True, parser_class=type(p))
    b = nsub.add_parser("build", help="compile the hot path for the present sources (~1 min, cached)")
    b.add_argument("--force", action="store_true", help="compile again even if the build exists")
    b.add_argument("--verbose", action="store_true", help="show the compiler's output")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_build)
    s = nsub.add_parser("status", help="whether this process loads the compiled build, and why")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=_cmd_status)
    c = nsub.add_parser("clean", help="remove compiled builds from the cache")
    c.add_argument("--keep-current", action="store_true", help="keep the build of the present sources")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=_cmd_clean)
