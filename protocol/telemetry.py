"""Join the two halves of a telemetry sample (TELEMETRY + TELEMETRY_AUX).

A sample does not fit one 8-byte frame, so the firmware sends TELEMETRY (time, position)
immediately followed by TELEMETRY_AUX (time tag, target, voltage, mode), where the tag is
``time_us mod 256`` of its TELEMETRY. Telemetry is unreliable: a lost half simply drops
that sample, counted in :attr:`TelemetryJoiner.unpaired`.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.enums import Mode
from protocol.messages import Message

__all__ = ["TelemetrySample", "TelemetryJoiner"]


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One telemetry sample: firmware time (us, wrapping at 2^32), position and target (m),
    commanded voltage (V), control mode."""

    time_us: int
    position_m: float
    target_m: float
    voltage_v: float
    mode: Mode


class TelemetryJoiner:
    """Feed it every received message; it returns a sample when a pair completes."""

    def __init__(self) -> None:
        self._head: Message | None = None
        self.samples = 0
        self.unpaired = 0  #: halves dropped because their partner was lost

    def feed(self, msg: Message) -> TelemetrySample | None:
        if msg.name == "TELEMETRY":
            if self._head is not None:
                self.unpaired += 1
            self._head = msg
            return None
        if msg.name != "TELEMETRY_AUX":
            return None
        head, self._head = self._head, None
        if head is None or head["time_us"] & 0xFF != msg["time_tag"]:
            self.unpaired += 1 + (head is not None)
            return None
        self.samples += 1
        return TelemetrySample(head["time_us"], head["position"], msg["target"], msg["voltage"], msg["mode"])
