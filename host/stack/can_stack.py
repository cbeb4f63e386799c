"""The stack over CAN: virtual boards and firmware axes as nodes on one python-can channel.

:class:`CanStack` runs, in one process, for each axis a :class:`~virtual_board.server.BoardServer`
(one thread) on the axis' board node and a :class:`~firmware_py.runtime.FirmwareRuntime`
(one thread) whose board link is that board node and whose host link is its own firmware
node, all on one python-can channel. Hosts connect as a third node per axis
(:meth:`CanStack.host_url`, :meth:`CanStack.positioner`)::

    with CanStack("virtual:bus0", axes=2, lockstep=True) as stack, \\
            stack.positioner(0) as x, stack.positioner(1) as y:
        x.move_to("200nm").wait(5)
        y.move_to("-30um").wait(5)

Node ids (PROTOCOL.md §3: ``CAN id = node << 5 | msg_id``, always the *device's* node):
axis *i* has firmware node ``1 + i`` (hosts address it; host <-> firmware frames) and
board node ``33 + i`` (firmware <-> board frames, in both directions), so axis 0 uses ids
0x020-0x03F and 0x420-0x43F, axis 1 0x040-0x05F and 0x440-0x45F.

Node 0 is left free (ids 0x000-0x01F: the CANopen NMT / ODrive reserved range), as is
63 (its ids reach 0x7F0-0x7FF, which CAN 2.0A forbids). Other assignments: ``nodes=``.

Time base. ``lockstep=True`` (what the tests use): each firmware's
:class:`~firmware_py.clocks.VirtualClock` (default :data:`LOCKSTEP_TICK_HZ` = 20 kHz, the
chapter's gains) drives its board's time through ADVANCE; the firmware thread runs as fast
as the CAN exchanges allow (it blocks on every BOARD_SAMPLE, which hands the GIL to the
board, the other axis and the host), paced to at most ``pace`` x real time. Results do not
depend on thread scheduling, only the wall time does. ``lockstep=False``: the firmware
runs on the wall clock at :data:`WALL_TICK_HZ` = 500 Hz with the fine gains
:func:`host.analysis.gains.firmware_gains` designs for that rate, the boards integrate to wall
time, and the clock sleeps rather than spins (a spinning thread holds the GIL for the
interpreter's whole 5 ms switch interval). 500 Hz because every axis' board and firmware
share one GIL here; as separate processes on a real bus (:func:`command_lines`) the
firmware holds the CLI's 2 kHz.

Measured (2 cores shared with other sessions' stacks and tests, load average 2.5-4;
python-can 4.6.1; 3 s runs with a host polling GET_STATUS every 20-50 ms):

=====================================  ==========  ==========  =========  ========
wall clock, missed ticks               2 kHz       1 kHz       500 Hz     note
=====================================  ==========  ==========  =========  ========
1 axis                                 15-24 %     9-19 %      7-9 %
2 axes, plain ``virtual`` buses        64 %        28 %        12-25 %
2 axes, :class:`AcceptingVirtualBus`   19 %        21 %        9 %        default
=====================================  ==========  ==========  =========  ========

Lock-step at 20 kHz, free running: 1 axis about 2400-2650 ticks per wall second (0.13 x
real time; a 1 mm move takes about 6 s), 2 axes 710-740 ticks/s each on plain ``virtual``
buses and 1310-1360 each with :class:`AcceptingVirtualBus`; host GET_STATUS round trip p50
0.8-2.3 ms, max 14-54 ms. Pacing (``pace=1.0``) only matters at low lock-step rates.
Missed wall-clock ticks come mostly from the other processes on the two cores; the moves
still end on target (the firmware counts the misses, tests/test_can_stack.py checks it).

One process, one python-can ``virtual`` channel for the tests; for any other python-can
interface (``socketcan:vcan0``, ``pcan:PCAN_USBBUS1``, ...) the same nodes run as separate
processes: :func:`command_lines` returns the ``stickslip board`` / ``stickslip firmware``
command lines, e.g. for ``socketcan:vcan0`` and one axis (start in this order)::

    stickslip board --listen 'can:socketcan:vcan0?node=33' --node-id 33 --seed 0
    stickslip firmware --board 'can:socketcan:vcan0?node=33' --listen 'can:socketcan:vcan0?node=1' --node-id 1
    stickslip status --port 'can:socketcan:vcan0?node=1'

(``sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`` makes a virtual
SocketCAN bus shared by processes; add ``--lockstep`` to both for lock-step across
processes.) Never python-can's ``udp_multicast``: its frames leave the loopback interface
(refused here). :func:`run_up_can` is ``stickslip up --can INTERFACE:CHANNEL``.

Filtering. python-can's ``virtual`` bus (like ``slcan``, ``serial`` and other interfaces
without hardware filters) copies every frame into every bus on the channel and filters in
``BusABC.recv``, whose zero-timeout poll returns None after the first frame of *another*
node even when frames of ours wait behind it: the firmware's non-blocking host poll would
then fall further behind every tick. The links made here are :class:`DrainingCanLink`
(a zero-timeout receive skips foreign frames until the queue is empty or one of ours
arrives), and on ``virtual`` channels their buses are :class:`AcceptingVirtualBus`
(frames are queued only for buses whose filters accept them, like a controller's
acceptance filter), which halves the cost of a second axis.

(Longer than ~400 lines on purpose: the node layout, the filtering virtual bus and the per-axis
threads only make sense side by side.)
"""

from __future__ import annotations

import copy
import logging
import queue
import shlex
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import can
from can.interfaces.virtual import VirtualBus

from firmware_py.board_link import LinkBoardPort
from firmware_py.clocks import TickSource, VirtualClock, WallClock
from firmware_py.executive import ExecutiveStats
from firmware_py.firmware import Firmware
from firmware_py.runtime import FirmwareRuntime, HostListener
from protocol.can import EXT_MSG_BITS, MAX_NODE, MSG_BITS
from protocol.links import open_can, parse_can_url
from protocol.links.can_link import CanLink
from protocol.messages import Role
from protocol.peer import Peer
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.server import BoardServer, wall_clock

__all__ = [
    "CanStack", "AxisNodes", "DrainingCanLink", "AcceptingVirtualBus", "default_nodes", "can_url",
    "open_can_link", "command_lines", "run_up_can", "FIRMWARE_NODE_BASE", "BOARD_NODE_BASE",
    "WALL_TICK_HZ", "LOCKSTEP_TICK_HZ", "LOCKSTEP_PACE",
]

log = logging.getLogger("host.stack.can_stack")

#: firmware (host-facing) node of axis 0; axis i uses ``FIRMWARE_NODE_BASE + i``
FIRMWARE_NODE_BASE = 1
#: board node of axis 0; axis i uses ``BOARD_NODE_BASE + i``
BOARD_NODE_BASE = 33
#: wall-clock firmware tick when boards and firmwares share one process (see the module doc)
WALL_TICK_HZ = 500.0
#: lock-step firmware tick (the chapter's rate and gains)
LOCKSTEP_TICK_HZ = 20_000.0
#: lock-step: virtual time may run at most this many times faster than real time
LOCKSTEP_PACE = 1.0


@dataclass(frozen=True)
class AxisNodes:
    """The CAN node ids of one axis: ``firmware`` (hosts address it), ``board``."""

    firmware: int
    board: int


def default_nodes(axes: int) -> tuple[AxisNodes, ...]:
    """``AxisNodes(1 + i, 33 + i)`` for axes ``i = 0 .. axes-1`` (at most 30)."""
    if not 1 <= axes <= 30:
        raise ValueError(f"axes {axes!r} outside [1, 30]")
    return tuple(AxisNodes(FIRMWARE_NODE_BASE + i, BOARD_NODE_BASE + i) for i in range(axes))


def _check_nodes(nodes: Sequence[AxisNodes]) -> None:
    seen: set[int] = set()
    for n in nodes:
        for node in (n.firmware, n.board):
            if not 0 <= node <= MAX_NODE:
                raise ValueError(f"CAN node id {node!r} outside [0, {MAX_NODE}]")
            if node in seen:
                raise ValueError(f"CAN node id {node} used twice: every device needs its own node")
            seen.add(node)


def can_url(interface_channel: str, node: int) -> str:
    """``"virtual:bus0", 1`` -> ``"can:virtual:bus0?node=1"`` (validated)."""
    url = f"can:{interface_channel}?node={node}"
    parse_can_url(url)
    if not 0 <= node <= MAX_NODE:
        raise ValueError(f"CAN node id {node!r} outside [0, {MAX_NODE}]")
    return url


class DrainingCanLink(CanLink):
    """A :class:`CanLink` that also counts the node ids of the frames it hands on (the
    isolation tests check they are only ever its own)."""

    def __init__(self, bus: Any, node: int, *, own_bus: bool = True, name: str | None = None) -> None:
        super().__init__(bus, node, own_bus=own_bus, name=name)
        #: node ids of the frames handed on (only ever this link's node)
        self.rx_nodes: Counter[int] = Counter()

    def _recv_internal(self, timeout: float | None) -> list[Any]:
        frames = super()._recv_internal(timeout)
        for frame in frames:
            shift = EXT_MSG_BITS if frame.is_extended_id else MSG_BITS
            self.rx_nodes[frame.arbitration_id >> shift & MAX_NODE] += 1
        return frames


class AcceptingVirtualBus(VirtualBus):
    """A python-can ``virtual`` bus whose frames reach other buses of this class only if
    their filters accept them, as a CAN controller's acceptance filter does.

    python-can's virtual bus deep-copies every frame into every bus' queue and wakes every
    thread waiting on one: with 2 axes that is 7 copies and up to 5 GIL-contending wake-ups
    per frame, and the stack ran half as fast (measured, module doc). Plain ``virtual``
    buses on the same channel (observers, ``Positioner(url)``) still receive every frame,
    and frames they send still reach these buses (filtered on receive as usual).
    """

    _owners: ClassVar[dict[queue.Queue[Any], AcceptingVirtualBus]] = {}
    _owners_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, channel: Any = None, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        with self._owners_lock:
            self._owners[self.queue] = self

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in list(self.channel):
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            owner = self._owners.get(bus_queue)
            if owner is not None and owner is not self and not owner._matches_filters(msg):
                continue  # that bus' acceptance filter rejects it: never queued, nobody woken
            msg_copy = copy.deepcopy(msg)
            msg_copy.timestamp = timestamp
            msg_copy.channel = self.channel_id
            msg_copy.is_rx = bus_queue is not self.queue
            try:
                bus_queue.put(msg_copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def shutdown(self) -> None:
        with self._owners_lock:
            self._owners.pop(self.queue, None)
        super().shutdown()


def open_can_link(interface_channel: str, node: int, **bus_options: Any) -> DrainingCanLink:
    """A :class:`DrainingCanLink` for ``node`` on a new python-can bus (shut down on close).
    On ``virtual`` channels the bus filters at delivery (:class:`AcceptingVirtualBus`)."""
    url = can_url(interface_channel, node)
    interface, _, _ = parse_can_url(url)
    if interface == "udp_multicast":
        raise ValueError("udp_multicast is refused: its frames leave the loopback interface")
    link = open_can(url, link_class=DrainingCanLink,
                    bus_class=AcceptingVirtualBus if interface == "virtual" else None, **bus_options)
    assert isinstance(link, DrainingCanLink)
    return link


class _PacedVirtualClock(VirtualClock):
    """Lock-step time that runs at most ``pace`` x real time (None or 0: free running).

    Ticks still land exactly on their deadlines (the schedule is that of a free-running
    clock); only the wall time a run takes is bounded below, by sleeping.
    """

    def __init__(self, tick_hz: float, pace: float | None, seed: int = 0) -> None:
        super().__init__(tick_hz, seed=seed)
        self.pace = pace
        self._wall0 = time.perf_counter_ns()

    def wait_until(self, deadline_ns: int) -> int:
        t = super().wait_until(deadline_ns)
        if self.pace is not None and self.pace > 0.0:
            ahead_ns = t / self.pace - (time.perf_counter_ns() - self._wall0)
            if ahead_ns > 200_000:
                time.sleep(ahead_ns * 1e-9)
        return t


@dataclass
class _Axis:
    index: int
    nodes: AxisNodes
    board: VirtualBoard
    server: BoardServer
    links: list[DrainingCanLink] = field(default_factory=list)
    port: LinkBoardPort | None = None
    listener: HostListener | None = None
    firmware: Firmware | None = None
    runtime: FirmwareRuntime | None = None
    board_thread: threading.Thread | None = None
    firmware_thread: threading.Thread | None = None
    stats: ExecutiveStats | None = None
    errors: list[BaseException] = field(default_factory=list)


class CanStack:
    """Boards and firmwares of ``axes`` axes as CAN nodes on one python-can channel.

    ``interface_channel``: python-can ``INTERFACE:CHANNEL`` (``virtual:bus0``: in this
    process only). ``axes``: how many (node ids :func:`default_nodes`, or ``nodes``).
    ``lockstep``: virtual clocks driving the boards (else wall clock). ``tick_hz``:
    firmware rate (default :data:`WALL_TICK_HZ` / :data:`LOCKSTEP_TICK_HZ`). ``seed``:
    board seed of axis 0 (axis i: ``seed + i``). ``noise_m``: interferometer noise RMS
    (default the board's). ``params``: firmware parameter overrides (on top of the fine
    gains designed for the tick rate). ``pace``: lock-step pacing (module doc; None =
    free running). Starts at once; :meth:`stop` (or leaving ``with``) ends it.
    """

    def __init__(
        self,
        interface_channel: str = "virtual:bus0",
        *,
        axes: int = 1,
        nodes: Sequence[AxisNodes] | None = None,
        lockstep: bool = False,
        tick_hz: float | None = None,
        seed: int = 0,
        noise_m: float | None = None,
        params: Mapping[str | int, float] | None = None,
        pace: float | None = LOCKSTEP_PACE,
        board_config: BoardConfig | None = None,
    ) -> None:
        from host.analysis.gains import with_designed_gains

        self.interface_channel = interface_channel
        if nodes is not None:
            self.nodes = tuple(nodes)
            if axes not in (1, len(self.nodes)):
                raise ValueError(f"axes={axes} but {len(self.nodes)} node pairs given")
        else:
            self.nodes = default_nodes(axes)
        _check_nodes(self.nodes)
        interface, _, _ = parse_can_url(can_url(interface_channel, 0))
        if interface == "udp_multicast":
            raise ValueError("udp_multicast is refused: its frames leave the loopback interface")
        self.lockstep = lockstep
        self.tick_hz = float(tick_hz) if tick_hz is not None else (LOCKSTEP_TICK_HZ if lockstep else WALL_TICK_HZ)
        self.seed = seed
        self.pace = pace
        self._params = with_designed_gains(self.tick_hz, params)
        cfg = board_config or BoardConfig()
        if noise_m is not None:
            cfg = replace(cfg, noise_rms_m=noise_m)
        self._board_config = cfg
        self._board_stop = threading.Event()
        self._firmware_stop = threading.Event()
        self._axes: list[_Axis] = []
        self._positioners: list[Any] = []
        self._lock = threading.Lock()
        self._stopped = False
        try:
            for i, n in enumerate(self.nodes):
                self._start_axis(i, n)
        except BaseException:
            self.stop()
            raise

    # ------------------------------------------------------------------ lifecycle
    def _start_axis(self, index: int, nodes: AxisNodes) -> None:
        board = VirtualBoard(self._board_config, seed=self.seed + index)
        board_link = open_can_link(self.interface_channel, nodes.board)
        server = BoardServer(board, board_link, clock=None if self.lockstep else wall_clock(), node_id=nodes.board)
        axis = _Axis(index, nodes, board, server, links=[board_link])
        self._axes.append(axis)
        axis.board_thread = threading.Thread(target=self._serve_board, args=(axis,),
                                             name=f"can-board-{nodes.board}", daemon=True)
        axis.board_thread.start()
        # the firmware's board side: the commander on the board's node (both directions);
        # the identity it announces carries the node it talks on, as every frame does
        fw_board_link = open_can_link(self.interface_channel, nodes.board)
        axis.links.append(fw_board_link)
        axis.port = LinkBoardPort(Peer(fw_board_link, role=Role.FIRMWARE, node_id=nodes.board),
                                  timeout_s=0.25 if self.lockstep else 0.05, retries=2)
        axis.port.handshake(timeout_s=0.5)
        host_link = open_can_link(self.interface_channel, nodes.firmware)
        axis.links.append(host_link)
        axis.listener = HostListener(link=host_link)
        axis.firmware = Firmware(axis.port, tick_hz=self.tick_hz, params=self._params)
        tick: TickSource
        if self.lockstep:
            tick = _PacedVirtualClock(self.tick_hz, self.pace, seed=self.seed + index)
        else:
            tick = WallClock(self.tick_hz, spin_ns=0)  # no spinning: a spinning thread holds the GIL
        axis.runtime = FirmwareRuntime(axis.firmware, tick, axis.listener, node_id=nodes.firmware)
        axis.firmware_thread = threading.Thread(target=self._run_firmware, args=(axis,),
                                                name=f"can-firmware-{nodes.firmware}", daemon=True)
        axis.firmware_thread.start()

    def _serve_board(self, axis: _Axis) -> None:
        try:
            axis.server.serve(self._board_stop.is_set)
        except BaseException as exc:  # noqa: BLE001 - reported by errors()
            log.exception("board node %d failed", axis.nodes.board)
            axis.errors.append(exc)

    def _run_firmware(self, axis: _Axis) -> None:
        assert axis.runtime is not None
        try:
            axis.stats = axis.runtime.run(self._firmware_stop.is_set, chunk_slots=20)
        except BaseException as exc:  # noqa: BLE001 - reported by errors()
            log.exception("firmware node %d failed", axis.nodes.firmware)
            axis.errors.append(exc)
        finally:
            try:
                # ramp to 0 V (the board still serves): 150 V at the stop ramp takes 0.15 ms and
                # a running sawtooth ends its period (<= 5 ms at f_min); then close the links
                axis.runtime.shutdown(ramp_slots=int(0.01 * self.tick_hz) + 50)
            except BaseException as exc:  # noqa: BLE001
                axis.errors.append(exc)

    def stop(self, timeout: float = 10.0) -> None:
        """Close the positioners made here, stop every firmware (it ramps to 0 V), then the
        boards; join all threads and shut every bus down. Idempotent."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        for p in self._positioners:
            p.close()
        self._positioners.clear()
        self._firmware_stop.set()
        for axis in self._axes:
            if axis.firmware_thread is not None:
                axis.firmware_thread.join(timeout)
            else:  # failed while starting: close what was opened
                if axis.listener is not None:
                    axis.listener.close()
                if axis.port is not None:
                    axis.port.close()
        self._board_stop.set()
        for axis in self._axes:
            if axis.board_thread is not None:
                axis.board_thread.join(timeout)
            axis.server.close()
        stuck = [t.name for a in self._axes for t in (a.firmware_thread, a.board_thread)
                 if t is not None and t.is_alive()]
        if stuck:
            raise RuntimeError(f"CanStack: threads did not stop within {timeout:g} s: {', '.join(stuck)}")

    def __enter__(self) -> CanStack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ access
    @property
    def axes(self) -> int:
        return len(self.nodes)

    def host_url(self, axis: int = 0) -> str:
        """Where a host reaches ``axis``: ``can:INTERFACE:CHANNEL?node=F``."""
        return can_url(self.interface_channel, self.nodes[axis].firmware)

    def positioner(self, axis: int = 0, *, timeout: float = 2.0) -> Any:
        """A connected :class:`host.client.Positioner` for ``axis`` (closed by :meth:`stop`
        if the caller has not closed it)."""
        from host.client import Positioner

        if self._stopped:
            raise RuntimeError("CanStack is stopped")
        node = self.nodes[axis].firmware
        p = Positioner(link=open_can_link(self.interface_channel, node), node_id=node, timeout=timeout)
        self._positioners.append(p)
        return p

    def firmware(self, axis: int = 0) -> Firmware:
        """The firmware object of ``axis`` (for inspection; it runs in its own thread)."""
        fw = self._axes[axis].firmware
        assert fw is not None
        return fw

    def board(self, axis: int = 0) -> VirtualBoard:
        """The virtual board of ``axis`` (for inspection, like a logic analyser)."""
        return self._axes[axis].board

    def links(self, axis: int = 0) -> list[DrainingCanLink]:
        """The stack's own CAN links of ``axis``: board, firmware->board, firmware host side."""
        return list(self._axes[axis].links)

    def errors(self) -> list[BaseException]:
        """Exceptions raised in the stack's threads so far."""
        return [e for a in self._axes for e in a.errors]

    def alive(self) -> bool:
        return not self._stopped and all(
            t is not None and t.is_alive() for a in self._axes for t in (a.board_thread, a.firmware_thread))

    def stats(self, axis: int = 0) -> ExecutiveStats:
        """The executive's counters of ``axis`` (live while running; final after stop)."""
        a = self._axes[axis]
        if a.stats is not None:
            return a.stats
        assert a.runtime is not None
        return a.runtime.executive.stats()

    def info(self) -> dict[str, Any]:
        return {
            "interface": self.interface_channel,
            "lockstep": self.lockstep,
            "tick_hz": self.tick_hz,
            "axes": [{"axis": i, "host": self.host_url(i), "firmware_node": n.firmware, "board_node": n.board}
                     for i, n in enumerate(self.nodes)],
        }


# ---------------------------------------------------------------------- processes
def command_lines(
    interface_channel: str,
    nodes: Sequence[AxisNodes] | int = 1,
    *,
    lockstep: bool = False,
    tick_hz: float | None = None,
    seed: int = 0,
    program: str = "stickslip",
) -> list[list[str]]:
    """The ``stickslip board`` and ``stickslip firmware`` command lines (argv lists) that
    run the stack over ``interface_channel`` as separate processes: for each axis the
    board, then the firmware (start in this order). ``nodes``: node pairs, or a number
    of axes for :func:`default_nodes`. Use :func:`shlex.join` to print them."""
    pairs = default_nodes(nodes) if isinstance(nodes, int) else tuple(nodes)
    _check_nodes(pairs)
    interface, _, _ = parse_can_url(can_url(interface_channel, 0))
    if interface == "virtual":
        log.warning("python-can virtual channels exist inside one process only: use CanStack, "
                    "or a shared bus such as socketcan:vcan0 for processes")
    lines: list[list[str]] = []
    for i, n in enumerate(pairs):
        board_url = can_url(interface_channel, n.board)
        board = [program, "board", "--listen", board_url, "--node-id", str(n.board), "--seed", str(seed + i)]
        fw = [program, "firmware", "--board", board_url, "--listen", can_url(interface_channel, n.firmware),
              "--node-id", str(n.firmware)]
        if lockstep:
            board.append("--lockstep")
            fw.append("--lockstep")
        if tick_hz is not None:
            fw += ["--tick-hz", f"{tick_hz:g}"]
        lines += [board, fw]
    return lines


def run_up_can(
    interface_channel: str,
    *,
    axes: int = 1,
    lockstep: bool = False,
    tick_hz: float | None = None,
    seed: int = 0,
    stop: Callable[[], bool],
    out: Callable[[str], None] = print,
    on_ready: Callable[[dict[str, Any]], None] | None = None,
    poll_s: float = 0.1,
) -> int:
    """``stickslip up --can INTERFACE:CHANNEL``: run a :class:`CanStack` in this process
    until ``stop()`` is true (the caller's SIGINT/SIGTERM flag) or one of its threads dies.

    Prints (through ``out``) one ``CAN_READY axis=I host=URL firmware_node=F board_node=B``
    line per axis and a summary line; ``on_ready(info)`` gets :meth:`CanStack.info` plus
    ``host`` (axis 0's URL) once the stack serves, e.g. to advertise it with
    :func:`host.stack.state.write_state`. Returns the exit status: 0, or 1 if a thread failed.
    Raises ``ValueError`` (bad interface string or node ids) or
    :class:`~protocol.errors.ProtocolError` / ``OSError`` (bus not available, a board did
    not answer) before anything runs."""
    interface, _, _ = parse_can_url(can_url(interface_channel, 0))
    if interface == "virtual":
        out(f"stickslip up: note: {interface_channel} is a python-can virtual channel, reachable only "
            "from this process; use e.g. socketcan:vcan0 for host commands from other processes")
    failed = False
    with CanStack(interface_channel, axes=axes, lockstep=lockstep, tick_hz=tick_hz, seed=seed) as stack:
        for i, n in enumerate(stack.nodes):
            out(f"CAN_READY axis={i} host={stack.host_url(i)} firmware_node={n.firmware} board_node={n.board}")
        # a virtual channel exists only in this process: no command of another one can reach
        # it, so suggest one only for a real bus (it once suggested one that could not work)
        hint = ("" if interface == "virtual" else
                f"; e.g. stickslip status --port {shlex.quote(stack.host_url(0))}")
        out(f"stickslip up: {stack.axes} axis/axes on {interface_channel}, tick {stack.tick_hz:g} Hz "
            f"({'lock-step' if lockstep else 'wall clock'}){hint}; Ctrl-C stops")
        if on_ready is not None:
            on_ready(stack.info() | {"host": stack.host_url(0)})
        while not stop():
            if not stack.alive():
                failed = True
                break
            time.sleep(poll_s)
    if failed:
        out("stickslip up: a board or firmware thread stopped: " + "; ".join(map(str, stack.errors())))
        return 1
    return 0
