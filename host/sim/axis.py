"""A simulated axis in this process: the firmware and the virtual board in deterministic
lock-step, served to :class:`~host.client.Positioner` clients over in-process links.

What a lab engineer's automation tests need before they touch a stage: the real client
API, the real firmware and protocol, and a stage model, without processes, ports or wall
time::

    with SimulatedAxis(seed=3) as sim:
        axis = sim.axis                      # a Positioner
        axis.move_to("1mm").wait(timeout=2)  # 2 s of *simulated* time
        print(sim.true_position_m)           # the board's ground truth (SPEC §6)

Time is simulated: the clients' waits (``MoveStatus.wait``, ``done``, timeouts) run the
firmware's executive instead of sleeping, so a 1 mm move takes its ~0.6 s of simulated
time and about as long of wall time at the lock-step speed (BENCHMARKS.md), and the same
seed gives the same numbers. Every request is answered at once (synchronous in-process
links), so the firmware only moves on when a client waits: what happens "meanwhile" is
what the waits let happen. ``stickslip_axis`` / ``stickslip_sim`` in :mod:`host.testing`
are this class as pytest fixtures.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from firmware_py.host_server import FirmwareServer
from host.client import Positioner
from host.sim.lockstep import LockstepStack, build_lockstep
from protocol.links.inprocess import InProcessLink
from virtual_board import BoardConfig

__all__ = ["SimulatedAxis"]


class SimulatedAxis:
    """One lock-step axis. ``seed``: the board's (friction map, noise); ``tick_hz``: the
    firmware rate (20 kHz: the chapter's gains); ``params``: firmware parameters to start
    with (by name or id); ``board_config``: the stage (default: the chapter's). Close it."""

    def __init__(self, *, seed: int = 0, tick_hz: float = 20_000.0, noise_m: float = 1e-9,
                 params: Mapping[str | int, float] | None = None, board_config: BoardConfig | None = None) -> None:
        self.tick_hz = tick_hz
        self.stack: LockstepStack = build_lockstep(seed=seed, tick_hz=tick_hz, noise_m=noise_m, params=params,
                                                   board_config=board_config)
        self.server = FirmwareServer(self.stack.firmware)
        self.server.add_tasks(self.stack.executive)  # as the firmware process (firmware_py/runtime.py)
        self._clients: list[Positioner] = []
        self._axis: Positioner | None = None
        self.advance(1e-3)  # powered up: the firmware has its first samples before a client speaks

    # ------------------------------------------------------------------ time
    def time_s(self) -> float:
        """Simulated time (s): the firmware's executive slot / tick rate."""
        return self.stack.executive.slot / self.tick_hz

    def advance(self, seconds: float) -> None:
        """Run the firmware and the board for ``seconds`` of simulated time (at least one tick)."""
        self.stack.executive.run(max(1, int(round(max(0.0, seconds) * self.tick_hz))))

    # ------------------------------------------------------------------ clients and truth
    def positioner(self, **kwargs: Any) -> Positioner:
        """A new client of this axis (closed with the axis)."""
        host_end, fw_end = InProcessLink.pair("sim-host")
        self.server.attach(fw_end)
        fw_end.set_handler(self.server.sessions[-1].peer.handle)  # frames reach the firmware at once
        p = Positioner(link=host_end, clock=self.time_s, sleep=self.advance, **kwargs)
        self._clients.append(p)
        return p

    @property
    def axis(self) -> Positioner:
        """The first client (made on first use)."""
        if self._axis is None:
            self._axis = self.positioner()
        return self._axis

    @property
    def true_position_m(self) -> float:
        """The stage's true body position (m): what SPEC §6 judges on, relative to the
        power-up position (the frame of a firmware that has not referenced)."""
        board = self.stack.board
        return board.contact.w + board.plant.x_sub()

    def true_position(self, frame: str = "powerup") -> float:
        """The true body position (m) in a named frame: ``powerup`` (as
        :attr:`true_position_m`), ``stage``, or ``mark`` (relative to the reference mark: the
        frame of a firmware that has referenced, ``Positioner.reference``)."""
        return self.stack.board.true_position(frame)

    def close(self) -> None:
        for p in self._clients:
            p.close()
        self._clients.clear()
        self.server.detach()
        self.stack.close()

    def __enter__(self) -> SimulatedAxis:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
