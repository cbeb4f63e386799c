"""The machine's CPU time by kind, from /proc/stat: how much of its CPUs a run really had.

On a shared virtual machine the hypervisor runs other guests on the same cores; the share it
took (``steal``) is time a wall-clock figure or test lost that neither the load average nor
the process's own CPU time shows. :func:`cpu_ticks` reads the counters, :func:`cpu_shares`
turns two readings into shares. Used by ``stickslip bench`` (each part and the run) and by the
test suite's summary line. No numpy: the test session's controller imports it.
"""

from __future__ import annotations

__all__ = ["CPU_KINDS", "cpu_ticks", "cpu_shares"]

#: the kinds of CPU time of /proc/stat's first line, in its order
CPU_KINDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def cpu_ticks() -> list[int]:
    """The machine's CPU time so far by kind (:data:`CPU_KINDS`, clock ticks, all CPUs; [] where
    /proc/stat is not there)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:  # pragma: no cover - not on Linux
        return []
    if len(fields) <= len(CPU_KINDS) or fields[0] != "cpu":
        return []
    return [int(x) for x in fields[1:1 + len(CPU_KINDS)]]


def cpu_shares(start: list[int], end: list[int]) -> dict[str, float]:
    """Each kind's share (0..1) of the machine's CPU time between two :func:`cpu_ticks`
    readings ({} when either is missing or no time passed). ``steal`` is the share in which a
    virtual machine's CPUs had work but the hypervisor ran someone else's: a wall-clock figure
    taken at a steal of 40 % was taken on a machine with ~60 % of its CPUs, whatever the load
    average says (seen here on 2026-12-21: 15-52 % with two busy loops, ~0 % idle)."""
    if len(start) != len(CPU_KINDS) or len(end) != len(CPU_KINDS):
        return {}
    delta = [b - a for a, b in zip(start, end, strict=True)]
    total = sum(delta)
    if total <= 0:
        return {}
    return {kind: round(d / total, 4) for kind, d in zip(CPU_KINDS, delta, strict=True)}
