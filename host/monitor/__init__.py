"""Traffic tools: decode live frames as a table (``stickslip monitor``), log them, replay logs.

* :mod:`host.monitor.rows`: :class:`Row`, the stream and CAN decoders, the table printer;
* :mod:`host.monitor.tap`: :class:`Tap`, a transparent TCP relay that decodes both directions;
* :mod:`host.monitor.canbus`: :class:`CanMonitor`, a passive listener on a python-can bus;
* :mod:`host.monitor.logs`: the tap CSV format and :func:`replay` of CAN and tap logs.

See ``docs/monitor.md``.
"""

from __future__ import annotations

from host.monitor.canbus import CanMonitor
from host.monitor.logs import TapCsvWriter, replay
from host.monitor.rows import CanDecoder, Row, SeqTracker, StreamDecoder, TablePrinter
from host.monitor.tap import Tap

__all__ = ["Row", "SeqTracker", "StreamDecoder", "CanDecoder", "TablePrinter", "Tap", "CanMonitor",
           "TapCsvWriter", "replay"]
