"""The firmware's host-facing protocol server: host messages in, status and telemetry out.

Maps every host->firmware message of PROTOCOL.md onto the :class:`Firmware` command API
(each returns the ErrorCode that becomes ACK or NACK; every command feeds the host-link
watchdog) and answers GET_STATUS and GET_PARAM. Telemetry
(TELEMETRY + TELEMETRY_AUX) goes out at ``telemetry.rate_hz`` and HEARTBEAT at
``telemetry.heartbeat_hz``, both unreliable (latest wins).

The server runs as an executive task (:meth:`FirmwareServer.tick`), so it takes time as
an argument and never blocks: it processes what has arrived and returns. One host
connection at a time; :meth:`attach` swaps in a new one.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from firmware_py.firmware import Firmware
from protocol.enums import ErrorCode, Mode
from protocol.errors import LinkClosed, LinkError, NackError
from protocol.links.base import Link
from protocol.messages import Message, Role, make
from protocol.peer import Handler, HandlerResult, Peer

__all__ = ["FirmwareServer", "HOST_MESSAGES_PER_TICK"]

#: host messages processed per tick at most; the rest waits for the next tick (at 2 kHz
#: that is 16,000 a second, far above any client's need, and bounded work per tick)
HOST_MESSAGES_PER_TICK = 8

log = logging.getLogger("firmware_py.host_server")

_POS_LIMIT = 0.2 - 1e-10  # the wire's position range (m)


def _pos(x: float, fallback: float = 0.0) -> float:
    if not math.isfinite(x):
        x = fallback if math.isfinite(fallback) else 0.0
    return max(-_POS_LIMIT, min(_POS_LIMIT, x))


def _volts(v: float) -> float:
    return max(-160.0, min(160.0, v)) if math.isfinite(v) else 0.0


class FirmwareServer:
    """Serve ``firmware`` to one host link at a time."""

    def __init__(self, firmware: Firmware, *, node_id: int = 0) -> None:
        self.firmware = firmware
        self.node_id = node_id
        self.peer: Peer | None = None
        self._next_telemetry = 0.0
        self._next_heartbeat = 0.0
        self.disconnects = 0
        fw = firmware
        #: one handler per host->firmware message (protocol.dispatch checks the coverage);
        #: each returns the firmware command's ErrorCode (ACK or NACK) or the replies
        self.handlers: dict[str, Handler] = {
            "MOVE_ABS": lambda m: fw.move_abs(m.values["position"]),
            "MOVE_REL": lambda m: fw.move_rel(m.values["distance"]),
            "STOP": lambda m: fw.stop(),
            "ESTOP": lambda m: fw.estop(),
            "CLEAR_FAULT": lambda m: fw.clear_fault(),
            "SET_MODE": lambda m: fw.set_mode(Mode(m.values["mode"])),
            "OPEN_LOOP_DC": lambda m: fw.open_loop_dc(m.values["volts"], m.values["ramp_time"]),
            "OPEN_LOOP_SAWTOOTH": lambda m: fw.open_loop_sawtooth(
                m.values["amplitude"], m.values["frequency"], m.values["rise_fraction"]),
            "SET_PARAM": lambda m: fw.set_param(m.values["param_id"], m.values["value"]),
            "GET_PARAM": self._get_param,
            "GET_STATUS": self._get_status,
        }

    # ------------------------------------------------------------------ links
    def attach(self, link: Link[Any]) -> None:
        """Serve ``link`` (closing any previous one)."""
        self.detach()
        self.peer = Peer(link, role=Role.FIRMWARE, node_id=self.node_id, handlers=self.handlers)

    def detach(self) -> None:
        if self.peer is not None:
            self.peer.close()
            self.peer = None

    @property
    def connected(self) -> bool:
        return self.peer is not None

    # ------------------------------------------------------------------ task
    def tick(self, t_s: float) -> None:
        """Process arrived host messages and send due telemetry (an executive task)."""
        peer = self.peer
        if peer is None:
            return
        try:
            peer.pump(max_messages=HOST_MESSAGES_PER_TICK)  # a budget: a flooder cannot starve control
            self._stream(peer, t_s)
        except (LinkClosed, LinkError) as exc:
            log.warning("host link %s closed: %s", peer.link.name, exc)
            self.disconnects += 1
            self.detach()

    def _stream(self, peer: Peer, t_s: float) -> None:
        fw = self.firmware
        rate = fw.params["telemetry.rate_hz"]
        if rate > 0.0 and t_s >= self._next_telemetry:
            self._next_telemetry = max(self._next_telemetry + 1.0 / rate, t_s) if self._next_telemetry else t_s
            tel = fw.telemetry()
            t_us = int(round(t_s * 1e6)) & 0xFFFFFFFF
            position = _pos(tel.position_m)
            peer.send("TELEMETRY", time_us=t_us, position=position)
            peer.send("TELEMETRY_AUX", time_tag=t_us & 0xFF, target=_pos(tel.target_m, position),
                      voltage=_volts(tel.board_voltage_v), mode=tel.mode)
        hb = fw.params["telemetry.heartbeat_hz"]
        if hb > 0.0 and t_s >= self._next_heartbeat:
            self._next_heartbeat = t_s + 1.0 / hb
            st = fw.status()
            peer.send("HEARTBEAT", uptime=min(t_s, 4294967.295), mode=st.mode, flags=int(st.flags) & 0xFFFF)

    # ------------------------------------------------------------------ handlers
    def _get_status(self, msg: Message) -> HandlerResult:
        self.firmware.host_heartbeat()  # every valid host message feeds the host watchdog
        return self.status_messages()

    def _get_param(self, msg: Message) -> HandlerResult:
        pid = msg.values["param_id"]
        code, value = self.firmware.get_param(pid)
        if code is not ErrorCode.OK:
            raise NackError(f"GET_PARAM {pid}: {code.name}", code, 0)
        return make("PARAM_VALUE", param_id=pid, value=value)

    def status_messages(self) -> list[Message]:
        """STATUS, STATUS_TARGET, STATUS_COUNTERS for the present state."""
        fw = self.firmware
        st = fw.status()
        tel = fw.telemetry()
        position = _pos(st.position_m)
        c = st.counters
        return [
            make("STATUS", position=position, mode=st.mode, flags=int(st.flags), last_error=st.last_error),
            make("STATUS_TARGET", target=_pos(st.target_m, position), voltage=_volts(tel.voltage_v),
                 frequency=min(65535, max(0, int(round(tel.frequency_hz))))),
            make("STATUS_COUNTERS", slip_events=c.slip_events & 0xFFFF, faults=c.faults & 0xFFFF,
                 tick_overruns=(c.overruns + c.missed_ticks) & 0xFFFF, moves_done=c.moves_completed & 0xFFFF),
        ]
