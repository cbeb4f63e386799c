"""In-process, deterministic lock-step composition of firmware and virtual board.

The firmware and the board still meet only on a link: an in-process link pair with
synchronous delivery carries the same encoded protocol messages as a serial port
(DRIVE_*, ADVANCE -> BOARD_SAMPLE). The firmware's :class:`~firmware_py.clocks.VirtualClock`
drives the board's time, so a run is bit-for-bit reproducible for a seed.

The host also holds the board object itself, as a logic analyser would, to compute
SPEC §6 figures on the true body position and to measure what the wire does not carry
(the amplifier's steepest slope while the fine loop drives it).

:func:`run_moves` is the engine of ``stickslip sim move``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from firmware_py.board_link import LinkBoardPort
from firmware_py.board_port import BoardPort, BoardSample, Drive, DriveDC, DriveSawtooth, DriveStop
from firmware_py.clocks import VirtualClock
from firmware_py.executive import Executive
from firmware_py.firmware import Firmware, Phase
from host.analysis.gains import with_designed_gains
from host.sim.metrics import DEFAULT_DWELL_S, SegmentTracker, v_max_m_per_s
from protocol.enums import ErrorCode, Mode
from protocol.links.inprocess import InProcessLink
from protocol.messages import Role
from protocol.peer import Peer
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.board import DriveRefused
from virtual_board.server import BoardServer
from virtual_board.stage import stage_summary

__all__ = ["LockstepStack", "connect_board", "build_lockstep", "run_moves", "DirectBoardPort", "Trace", "apply_drive"]

#: Phase.FINE as a module constant: the monitor tests it every tick, and reading an Enum
#: member through its class costs ~65 ns on Python 3.11
_FINE = Phase.FINE


def apply_drive(board: VirtualBoard, drive: Drive | None) -> None:
    """Apply ``drive`` to ``board`` from its present instant, as a drive message would (no
    integration, no sample). A drive the board refuses (its watchdog latched) is dropped:
    the next sample's fault bits tell the firmware. For harnesses that wire a firmware to
    a board without the protocol (``benchmarks/``); :class:`DirectBoardPort` inlines it."""
    try:
        if isinstance(drive, DriveSawtooth):
            board.drive_sawtooth(drive.amplitude_v, drive.frequency_hz, drive.rise_fraction, drive.lease_end)
        elif isinstance(drive, DriveDC):
            board.drive_dc(drive.volts, drive.ramp_s)
    except DriveRefused:
        pass
    if isinstance(drive, DriveStop):
        board.drive_stop(drive.ramp_rate_v_per_s)


class DirectBoardPort(BoardPort):
    """The board called directly, without the protocol: the benchmark baseline only."""

    def __init__(self, board: VirtualBoard) -> None:
        self.board = board

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        b = self.board
        # apply_drive, inlined (the baseline's per-tick path)
        try:
            if isinstance(drive, DriveSawtooth):  # (the most frequent first: coarse ticks)
                b.drive_sawtooth(drive.amplitude_v, drive.frequency_hz, drive.rise_fraction, drive.lease_end)
            elif isinstance(drive, DriveDC):
                b.drive_dc(drive.volts, drive.ramp_s)
        except DriveRefused:
            pass  # the board's watchdog is latched: the sample's fault bits tell the firmware
        if isinstance(drive, DriveStop):
            b.drive_stop(drive.ramp_rate_v_per_s)
        b.advance_to(t_s)
        return BoardSample(t_s, *b.read(), b.contact.slip_events, b.index.crossings & 1)

    def clear_faults(self) -> None:
        self.board.clear_faults()

    def index_state(self) -> tuple[int, int] | None:
        return self.board.index_state()


@dataclass
class LockstepStack:
    """Firmware + board wired in one process. Close it (or use ``with``) when done."""

    board: VirtualBoard
    firmware: Firmware
    clock: VirtualClock
    executive: Executive
    port: BoardPort
    server: BoardServer | None = None

    def close(self) -> None:
        self.port.close()
        if self.server is not None:
            self.server.close()

    def __enter__(self) -> LockstepStack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect_board(board: VirtualBoard) -> tuple[Peer, BoardServer]:
    """``board`` served on an in-process link, and the firmware-side Peer of that link; both
    directions synchronous, so a request is answered before ``send`` returns (lock-step).
    Close both when done."""
    fw_end, board_end = InProcessLink.pair("board")
    server = BoardServer(board, board_end)
    fw_peer = Peer(fw_end, role=Role.FIRMWARE)
    board_end.set_handler(server.peer.handle)
    fw_end.set_handler(fw_peer.handle)
    return fw_peer, server


def build_lockstep(
    *,
    tick_hz: float = 20_000.0,
    seed: int = 0,
    noise_m: float = 1e-9,
    jitter: float = 0.0,
    params: Mapping[str | int, float] | None = None,
    board_config: BoardConfig | None = None,
    via_protocol: bool = True,
    drive_refresh_s: float = 1e-3,
    missed_tick_rate: float = 0.0,
    stalls: Sequence[tuple[float, float]] = (),
) -> LockstepStack:
    """A lock-step stack. ``via_protocol=False`` bypasses the link (benchmark baseline);
    ``drive_refresh_s``: how often the board port re-sends an unchanged drive (s, 0 = every tick);
    ``jitter``, ``missed_tick_rate`` and ``stalls`` ((t_s, duration_s) pairs, s) go to the
    :class:`~firmware_py.clocks.VirtualClock`. Below 10 kHz the firmware gets the fine gains
    designed for ``tick_hz`` (:func:`host.analysis.gains.with_designed_gains`, as ``stickslip up
    --lockstep --tick-hz`` gives it) unless ``params`` names them."""
    params = with_designed_gains(tick_hz, params)
    cfg = replace(board_config or BoardConfig(), noise_rms_m=noise_m)
    board = VirtualBoard(cfg, seed=seed)
    server: BoardServer | None = None
    port: BoardPort
    if via_protocol:
        fw_peer, server = connect_board(board)
        link_port = LinkBoardPort(fw_peer, refresh_s=drive_refresh_s)
        link_port.handshake()
        port = link_port
    else:
        port = DirectBoardPort(board)
    firmware = Firmware(port, tick_hz=tick_hz, params=params)
    clock = VirtualClock(tick_hz, jitter=jitter, seed=seed ^ 0x5EED, missed_rate=missed_tick_rate, stalls=stalls)
    executive = Executive(clock)
    firmware.use_executive(executive)
    executive.add_task("control", firmware.tick, period_ticks=1, priority=0)
    return LockstepStack(board, firmware, clock, executive, port, server)


@dataclass
class Trace:
    """Signals recorded every ``every`` ticks: time s, true position m, target m, board volts."""

    every: int = 1
    t_s: list[float] = field(default_factory=list)
    position_m: list[float] = field(default_factory=list)
    target_m: list[float] = field(default_factory=list)
    voltage_v: list[float] = field(default_factory=list)


class _Monitor:
    """The host's probe on the board, run after the control task every tick."""

    def __init__(self, stack: LockstepStack, trace: Trace | None) -> None:
        self.stack = stack
        self.trace = trace
        self.tracker: SegmentTracker | None = None
        self.target = math.nan
        self.max_fine_slew = 0.0
        self.fine_slips = 0
        self._fine_prev = False
        # the parts read every tick (the stack does not change them)
        board = stack.board
        self._board = board
        self._amplifier = board.amplifier
        self._contact = board.contact
        self._plant = board.plant
        self._firmware = stack.firmware
        self._slips_prev = board.contact.slip_events
        self._n = 0
        board.amplifier.take_max_rate()

    def __call__(self, t_s: float) -> None:
        contact = self._contact
        amp = self._amplifier  # amp.take_max_rate(), written out (a call fewer per tick)
        rate = amp.max_abs_rate
        amp.max_abs_rate = 0.0
        slips = contact.slip_events
        if self._fine_prev:  # what happened since the last tick was driven by the fine loop
            if rate > self.max_fine_slew:  # max(self.max_fine_slew, rate)
                self.max_fine_slew = rate
            self.fine_slips += slips - self._slips_prev
        self._slips_prev = slips
        self._fine_prev = self._firmware.phase is _FINE
        position = contact.w + self._plant.x_sub()
        tracker = self.tracker
        if tracker is not None:
            tracker.update(self._board.t_s, position)
        tr = self.trace
        if tr is not None:
            board = self._board
            self._n += 1
            if self._n % tr.every == 0:
                tr.t_s.append(board.t_s)
                tr.position_m.append(position)
                tr.target_m.append(self.target)
                tr.voltage_v.append(board.amplifier.v)


def run_moves(
    targets_m: Sequence[float],
    *,
    controller: str = "uf",
    fine_controller: str = "pi",
    tick_hz: float = 20_000.0,
    noise_m: float = 1e-9,
    jitter: float = 0.0,
    rate_limit: bool = True,
    seed: int = 0,
    dwell_s: float = DEFAULT_DWELL_S,
    params: Mapping[str, float] | None = None,
    trace_every: int | None = None,
    via_protocol: bool = True,
    board_config: BoardConfig | None = None,
    missed_tick_rate: float = 0.0,
    stalls: Sequence[tuple[float, float]] = (),
) -> tuple[dict[str, Any], Trace | None]:
    """Run absolute targets in sequence in AUTO mode; return (report, trace).

    The report is what ``stickslip sim move --json`` prints (SPEC §6 figures per target,
    run-wide voltage, fine-mode slew and slips, faults), and is identical for identical
    arguments. ``via_protocol=False`` calls the board directly (benchmark baseline only).
    ``board_config``: the stage the board emulates (default nominal; e.g. from
    :func:`virtual_board.stage.load_stage` or :func:`~virtual_board.stage.draw_mismatch`);
    ``noise_m`` replaces its noise. Only the board gets it: the firmware keeps its own
    nominal parameters (SPEC §3.3, mismatch). The report's ``config.stage`` lists the
    stage's values that may differ from the model. ``stalls``: (t_s, duration_s) pairs (s of
    board time) during which the firmware gets no CPU (:class:`~firmware_py.clocks.VirtualClock`);
    their total length is added to every segment's timeout (settle times may grow by a stall,
    the judge's other figures do not change).
    """
    if controller not in ("uf", "bc"):
        raise ValueError(f"controller {controller!r} is not 'uf' or 'bc'")
    if fine_controller not in ("pi", "2dof"):
        raise ValueError(f"fine controller {fine_controller!r} is not 'pi' or '2dof'")
    merged: dict[str | int, float] = {
        "coarse.law": 0.0 if controller == "uf" else 1.0,
        "fine.controller": 0.0 if fine_controller == "pi" else 1.0,
        "fine.rate_limit_enabled": 1.0 if rate_limit else 0.0,
    }
    merged.update(params or {})
    trace = Trace(every=trace_every) if trace_every else None
    with build_lockstep(tick_hz=tick_hz, seed=seed, noise_m=noise_m, jitter=jitter, params=merged,
                        board_config=board_config, via_protocol=via_protocol,
                        missed_tick_rate=missed_tick_rate, stalls=stalls) as stack:
        fw, board = stack.firmware, stack.board
        monitor = _Monitor(stack, trace)
        stack.executive.add_task("host-monitor", monitor, period_ticks=1, priority=100)
        code = fw.set_mode(Mode.AUTO)
        if code is not ErrorCode.OK:
            raise RuntimeError(f"firmware refused AUTO mode: {code.name}")
        stack.executive.advance(int(round(tick_hz * 1e-3)))  # 1 ms at rest: first samples, filters primed
        window = fw.params["ontarget.window"]
        stall_s = sum(float(d) for _, d in stalls)
        # the judge's speed limit is the stage's (SPEC §6), not the firmware's model
        v_max = v_max_m_per_s(board.config.alpha_m_per_v, board.config.u0_v, board.config.v_limit_v)
        results: list[dict[str, Any]] = []
        for target in targets_m:
            position = board.contact.w + board.plant.x_sub()
            code = fw.move_abs(target)
            if code is not ErrorCode.OK:
                results.append({"target_nm": target * 1e9, "reached": False, "refused": code.name})
                continue
            monitor.target = target
            tracker = SegmentTracker(board.t_s, position, target, window_m=window, dwell_s=dwell_s, v_max=v_max)
            tracker.timeout += stall_s
            monitor.tracker = tracker
            chunk = max(1, int(tick_hz * 1e-3))
            before, fine_slips = fw.status().counters, monitor.fine_slips
            failed = ""
            while not tracker.done:
                stack.executive.advance(chunk)
                failure = fw.move_failure
                if failure is not None:  # the firmware gave up, with a reason
                    failed = failure.name
                    break
            after = fw.status().counters
            # the judge's figures (truth, SPEC §6) and what the supervisor did for this target
            row = tracker.result().as_dict()
            row.update({
                "handovers": (after.handovers_to_fine - before.handovers_to_fine
                              + after.handovers_to_coarse - before.handovers_to_coarse),
                "arrival_resteps": after.arrival_resteps - before.arrival_resteps,
                "fine_slip_events": monitor.fine_slips - fine_slips,
                "failed": failed,
            })
            if failed:
                row["reached"] = False
            results.append(row)
            monitor.tracker = None
        status = fw.status()
        bstatus = board.status()
        report: dict[str, Any] = {
            "targets": results,
            "max_abs_voltage_v": bstatus.max_abs_voltage_v,
            "max_fine_slew_v_per_s": monitor.max_fine_slew,
            "fine_slip_events": monitor.fine_slips,
            "slip_events": bstatus.slip_events,
            "faults": status.counters.faults,
            "fault_reason": status.fault_reason,
            "handovers_to_fine": status.counters.handovers_to_fine,
            "handovers_to_coarse": status.counters.handovers_to_coarse,
            "arrival_resteps": status.counters.arrival_resteps,
            "board_clamp_count": bstatus.clamp_count,
            "board_lease_pauses": board.amplifier.lease_pauses,
            "sim_time_s": board.t_s,
            "ticks": status.counters.ticks,
            "missed_ticks": status.counters.missed_ticks,
            "config": {
                "controller": controller, "fine_controller": fine_controller, "tick_hz": tick_hz,
                "noise_nm": noise_m * 1e9, "jitter": jitter, "rate_limit": rate_limit, "seed": seed,
                "dwell_ms": dwell_s * 1e3, "missed_tick_rate": missed_tick_rate,
                "stalls_ms": [[float(t) * 1e3, float(d) * 1e3] for t, d in stalls],
                "stage": stage_summary(board.config),
            },
        }
    return report, trace
