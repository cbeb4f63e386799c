"""Who must handle which message: per-role receive sets derived from the message table.

Each endpoint registers its handlers by message name (a ``{name: handler}`` mapping given to
:class:`~protocol.peer.Peer`). What a role must handle follows from the table: every
message whose :class:`~protocol.messages.Direction` points at the role, except what the
protocol machinery of :class:`~protocol.peer.Peer` answers itself (the handshake, ACK/NACK,
and the replies it collects for the requests it sends). :func:`uncovered` names the
messages a handler table misses, so that adding a row to the table without a handler on
the receiving side fails a test instead of answering UNKNOWN_MESSAGE at run time.

The five receiving roles:

========================  =====================  ===============================================
role                      receives               handlers registered by
========================  =====================  ===============================================
``firmware-from-host``    ``HOST_TO_FW``         :class:`firmware_py.host_server.FirmwareServer`
``firmware-from-board``   ``BOARD_TO_FW``        :class:`firmware_py.board_link.LinkBoardPort`
``board``                 ``FW_TO_BOARD``        :class:`virtual_board.server.BoardServer`
``host``                  ``FW_TO_HOST``         :class:`host.client.Positioner`
``observer``              ``BOARD_TO_OBSERVER``  :class:`host.sim.truth.TruthClient`
========================  =====================  ===============================================

The observer exists only in simulation (:attr:`~protocol.messages.Direction.simulation_only`):
a judge on the host side that reads the virtual board's ground truth on a link of its own.
"""

from __future__ import annotations

from collections.abc import Iterable

from protocol.messages import MESSAGES, Direction, MessageSpec, Reliability

__all__ = ["RECEIVES", "PEER_HANDLED", "peer_handled", "required", "uncovered"]

#: the direction bit each receiving role listens to
RECEIVES: dict[str, Direction] = {
    "firmware-from-host": Direction.HOST_TO_FW,
    "firmware-from-board": Direction.BOARD_TO_FW,
    "board": Direction.FW_TO_BOARD,
    "host": Direction.FW_TO_HOST,
    "observer": Direction.BOARD_TO_OBSERVER,  # simulation only
}

#: answered by the Peer itself on every link: the handshake and the acknowledgements
PEER_HANDLED = frozenset({"IDENTIFY", "IDENTIFY_REPLY", "ACK", "NACK"})


def peer_handled(messages: Iterable[MessageSpec] = MESSAGES) -> frozenset[str]:
    """Names the Peer consumes without a handler: :data:`PEER_HANDLED` plus every reply a
    REQUEST names (collected by :meth:`~protocol.peer.Peer.request`)."""
    names = set(PEER_HANDLED)
    for m in messages:
        if m.reliability is Reliability.REQUEST:
            names.update(m.replies)
    return frozenset(names)


def required(direction: Direction, messages: Iterable[MessageSpec] = MESSAGES) -> frozenset[str]:
    """Names a role listening on ``direction`` must register a handler for."""
    table = list(messages)
    skip = peer_handled(table)
    return frozenset(m.name for m in table if m.direction & direction and m.name not in skip)


def uncovered(direction: Direction, handlers: Iterable[str],
              messages: Iterable[MessageSpec] = MESSAGES) -> list[str]:
    """Messages a role on ``direction`` must handle and ``handlers`` does not (sorted)."""
    return sorted(required(direction, messages) - set(handlers))
