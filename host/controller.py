"""Several axes as one controller: PI's ``MOV("1 2", ...)`` and SmarAct's channels.

Each axis is its own firmware (a :class:`~host.client.Positioner`); the controller sends
the moves of all axes first and then waits for all of them, so they run at the same time::

    with Controller(["can:socketcan:can0?node=1", "can:socketcan:can0?node=2"]) as xy:
        xy.move_to({0: "1mm", 1: "-200um"})
        xy.wait_all(timeout=5)
        print(xy.positions)

``axes[i]`` is the i-th :class:`Positioner`, with everything it offers.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from host.client import InvalidArgument, MoveStatus, MoveTimeout, Positioner, PositionerError, Status
from host.units import UnitError, parse_quantity

__all__ = ["Controller"]


class Controller:
    """Axes by index. ``axes``: URLs (each opened as a :class:`Positioner` with
    ``**kwargs``) or open positioners (closed with the controller)."""

    def __init__(self, axes: Sequence[str | Positioner], **kwargs: Any) -> None:
        if not axes:
            raise InvalidArgument("a controller needs at least one axis")
        self.axes: list[Positioner] = []
        try:
            for a in axes:
                self.axes.append(a if isinstance(a, Positioner) else Positioner(a, **kwargs))
        except BaseException:
            self.close()
            raise
        self._moves: dict[int, MoveStatus] = {}

    def __getitem__(self, index: int) -> Positioner:
        return self.axes[index]

    def __len__(self) -> int:
        return len(self.axes)

    def __iter__(self) -> Iterator[Positioner]:
        return iter(self.axes)

    def _targets(self, targets: Mapping[int, float | str] | Sequence[float | str]) -> dict[int, float | str]:
        items = dict(targets) if isinstance(targets, Mapping) else dict(enumerate(targets))
        bad = sorted(i for i in items if not (isinstance(i, int) and 0 <= i < len(self.axes)))
        if bad:
            raise InvalidArgument(f"no axis {bad[0]!r} (axes 0..{len(self.axes) - 1})")
        return items

    # ------------------------------------------------------------------ motion
    def move_to(self, targets: Mapping[int, float | str] | Sequence[float | str]) -> dict[int, MoveStatus]:
        """Start absolute moves on several axes at once (``{axis: target}`` or a list in
        axis order); returns at once. Every target is checked before any move is sent."""
        items = self._targets(targets)
        for i, value in items.items():  # refuse a bad unit before anything moves
            try:
                parse_quantity(value, "length", name=f"axis {i} target")
            except UnitError as exc:
                raise InvalidArgument(str(exc)) from None
        moves = {i: self.axes[i].move_to(t) for i, t in items.items()}
        self._moves.update(moves)
        return moves

    def move_by(self, distances: Mapping[int, float | str] | Sequence[float | str]) -> dict[int, MoveStatus]:
        """Start relative moves on several axes at once; returns at once."""
        items = self._targets(distances)
        moves = {i: self.axes[i].move_by(d) for i, d in items.items()}
        self._moves.update(moves)
        return moves

    def reference(self, axes: Sequence[int] | None = None, direction: int | str = "both",
                  search_range: float | str | None = None) -> dict[int, MoveStatus]:
        """Start the reference search on several axes at once (default all; PI's ``FRF "1 2"``);
        returns at once: :meth:`wait_all` waits for them (a search that does not find its mark
        raises its :class:`~host.client.MoveFailed` there). Each is
        :meth:`Positioner.reference <host.client.Positioner.reference>` with ``wait=False``."""
        chosen = list(range(len(self.axes))) if axes is None else list(axes)
        bad = [i for i in chosen if not (isinstance(i, int) and 0 <= i < len(self.axes))]
        if bad:
            raise InvalidArgument(f"no axis {bad[0]!r} (axes 0..{len(self.axes) - 1})")
        searches: dict[int, MoveStatus] = {}
        for i in chosen:
            rs = self.axes[i].reference(direction, search_range, wait=False)
            assert isinstance(rs, MoveStatus)
            searches[i] = rs
        self._moves.update(searches)
        return searches

    def wait_all(self, timeout: float | None = None, *, poll_s: float = 0.01,
                 stop_on_failure: bool = True) -> dict[int, Status]:
        """Wait until every started move has ended; their final statuses by axis.

        ``timeout`` (s, default: the longest move's default) applies to all together; on a
        timeout every axis still moving is stopped and :class:`MoveTimeout` raised. A failed
        move raises its :class:`MoveFailed` once the others are stopped too (unless
        ``stop_on_failure=False``: then they finish first)."""
        moves = dict(self._moves)
        if not moves:
            return {}
        first = self.axes[next(iter(moves))]
        limit = timeout if timeout is not None else max(2.0 * m.expected_time_s + 2.0 for m in moves.values())
        deadline = first.clock() + limit
        failure: PositionerError | None = None
        try:
            while True:
                pending = [i for i, m in moves.items() if not m.done]
                for m in moves.values():
                    if m.error is not None and failure is None:
                        failure = m.error
                        if stop_on_failure:
                            self.stop_all()
                if not pending:
                    break
                if first.clock() >= deadline:
                    self.stop_all()
                    raise MoveTimeout(f"axes {pending} not done within {limit:.3g} s; all axes were stopped")
                first.sleep(poll_s)
        finally:
            self._moves.clear()
        if failure is not None:
            raise failure
        return {i: m.final for i, m in moves.items() if m.final is not None}

    def stop_all(self) -> None:
        """Stop every axis (each holds where it is)."""
        for p in self.axes:
            with contextlib.suppress(PositionerError):
                p.stop()

    @property
    def positions(self) -> list[float]:
        """Measured positions of all axes (m)."""
        return [p.position for p in self.axes]

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        for p in self.axes:
            p.close()

    def __enter__(self) -> Controller:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

