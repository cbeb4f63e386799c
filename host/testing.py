"""The stickslip pytest plugin: simulated axes and real stacks as fixtures.

Registered through the ``pytest11`` entry point (``pyproject.toml``), so any project that
has stickslip installed gets these fixtures without a ``conftest.py``:

* ``stickslip_axis`` -- a :class:`~host.client.Positioner` on a lock-step simulated axis
  in this process (:class:`host.sim.axis.SimulatedAxis`): deterministic, no processes,
  waits run simulated time. Seed it with ``@pytest.mark.stickslip(seed=3)``.
* ``stickslip_sim`` -- that :class:`~host.sim.axis.SimulatedAxis` itself: ``.axis``,
  ``.true_position_m`` (ground truth relative to the power-up position),
  ``.true_position("mark")`` (relative to the reference mark: what a referenced axis'
  positions mean), ``.advance(seconds)``, ``.positioner()`` for more clients. The power-up
  position is random per seed (``board_config=BoardConfig(powerup_span_m=0)`` fixes it).
* ``stickslip_stack`` -- real board and firmware processes on the wall clock
  (:class:`host.stack.processes.Stack`, as ``stickslip up`` runs them): ``.positioner()``,
  ``.truth_url``, ``.client_env()``; stopped afterwards.

A test::

    def test_my_scan(stickslip_axis):
        stickslip_axis.move_to("100nm").wait(timeout=1)
        assert abs(stickslip_axis.position - 100e-9) < 5e-9
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:  # imported by the fixtures that use them: a pytest run that uses none of them
    # (any pytest run on a machine where stickslip is installed) does not load the stack
    from host.client import Positioner
    from host.sim.axis import SimulatedAxis

__all__ = ["stickslip_sim", "stickslip_axis", "stickslip_stack", "pytest_configure"]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "stickslip(seed=0, tick_hz=20000, params=None, noise_m=1e-9, "
                                       "board_config=None): the simulated axis' options")


def _options(request: pytest.FixtureRequest) -> dict[str, Any]:
    marker = request.node.get_closest_marker("stickslip")
    options = dict(marker.kwargs) if marker is not None else {}
    unknown = sorted(set(options) - {"seed", "tick_hz", "params", "noise_m", "board_config"})
    if unknown:
        raise pytest.UsageError(f"@pytest.mark.stickslip: unknown option(s) {', '.join(unknown)}")
    return options


@pytest.fixture
def stickslip_sim(request: pytest.FixtureRequest) -> Iterator[SimulatedAxis]:
    """A lock-step simulated axis (closed after the test)."""
    from host.sim.axis import SimulatedAxis

    with SimulatedAxis(**_options(request)) as sim:
        yield sim


@pytest.fixture
def stickslip_axis(stickslip_sim: SimulatedAxis) -> Positioner:
    """A :class:`~host.client.Positioner` on the simulated axis."""
    return stickslip_sim.axis


@pytest.fixture
def stickslip_stack() -> Iterator[Any]:
    """Board and firmware as OS processes (wall clock, 2 kHz), stopped after the test."""
    from host.stack.processes import Stack

    stack = Stack()
    stack.start()
    try:
        yield stack
    finally:
        stack.stop()
