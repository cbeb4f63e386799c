"""Monitor logs: the serial tap's CSV, and replaying any monitor log as rows.

**Tap CSV** (``stickslip monitor --tap ... --log FILE.csv``), UTF-8, one row per table
row, written as the monitor decodes::

    # stickslip tap log v1: time,connection,direction,frame,message,seq,fields,problem
    time,connection,direction,frame,message,seq,fields,problem
    1766030000.123456,1,host>fw,7e04020de8030000....,MOVE_ABS,2,position=1e-07 m,
    1766030000.124001,1,fw>host,7e020202020d....,ACK,2,"ref_seq=2, ref_id=13",

* ``time``: Unix time in s, 6 decimals, when the tap forwarded the bytes;
* ``connection``: the tap's client connection, 1, 2, ... (``tcp#N`` in the table);
* ``direction``: ``host>fw`` (client to firmware) or ``fw>host``;
* ``frame``: the frame's bytes in hex, SOF to CRC (for a problem row: the bytes dropped);
* ``message``, ``seq``, ``fields``: decoded (``?``, empty, empty when nothing decodes);
* ``problem``: empty, or what is wrong (see :mod:`host.monitor.rows`).

``stickslip protocol decode --file FILE.csv`` decodes the ``frame`` column afresh (the
``message``/``fields`` columns are for people and spreadsheets) and re-checks sequence
numbers, so the replayed table equals the live one; only dropped bytes keep their recorded
problem. **CAN logs** are python-can's (``.asc``, ``.blf``, ``.log`` = candump) and are
read with :func:`can.LogReader`.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from host.monitor.rows import FROM_DEVICE, TO_DEVICE, CanDecoder, Row, SeqTracker, StreamDecoder

__all__ = ["TapCsvWriter", "read_tap_csv", "replay", "COLUMNS", "MAGIC"]

COLUMNS = ("time", "connection", "direction", "frame", "message", "seq", "fields", "problem")
MAGIC = "# stickslip tap log v1: " + ",".join(COLUMNS)
_CAN_SUFFIXES = (".asc", ".blf", ".log")


class TapCsvWriter:
    """A row sink writing the tap CSV to ``path`` (flushes every ``flush_every`` rows and on close)."""

    def __init__(self, path: str | Path, flush_every: int = 256) -> None:
        if Path(path).suffix.lower() != ".csv":
            raise ValueError(f"tap log {str(path)!r}: the serial tap writes CSV (a .csv file)")
        self._file: IO[str] = open(path, "w", newline="", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._file.write(MAGIC + "\n")
        self._csv = csv.writer(self._file)
        self._csv.writerow(COLUMNS)
        self._n = 0
        self._every = flush_every

    def __call__(self, row: Row) -> None:
        if not row.link.startswith("tcp#"):  # the monitor's own note (an overrun): nothing was on the wire
            return
        self._csv.writerow((f"{row.time:.6f}", row.link[4:], row.direction, row.data.hex(), row.name,
                            "" if row.seq is None else row.seq, row.fields, row.problem))
        self._n += 1
        if self._n % self._every == 0:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> TapCsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_tap_csv(path: str | Path) -> Iterator[Row]:
    """Rows of a tap CSV (``ValueError`` names the line of anything malformed)."""
    with open(path, newline="", encoding="utf-8") as f:
        first = f.readline().rstrip("\r\n")
        if first != MAGIC:
            raise ValueError(f"{path}: not a stickslip tap log (first line {first[:60]!r})")
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise ValueError(f"{path}: line 2 must be the header {','.join(COLUMNS)}")
        decoders: dict[tuple[int, str], StreamDecoder] = {}
        trackers: dict[int, SeqTracker] = {}
        for line_no, rec in enumerate(reader, start=3):
            try:
                t_text, conn_text, direction, frame, _name, _seq, _fields, problem = rec
                t = float(t_text)
                conn = int(conn_text)
                data = bytes.fromhex(frame)
                if direction not in (TO_DEVICE, FROM_DEVICE):
                    raise ValueError(f"direction {direction!r}")
            except ValueError as exc:
                raise ValueError(f"{path}:{line_no}: malformed record ({exc})") from None
            dec = decoders.get((conn, direction))
            if dec is None:
                tracker = trackers.setdefault(conn, SeqTracker()) if direction == TO_DEVICE else None
                dec = decoders[(conn, direction)] = StreamDecoder(direction, tracker, f"tcp#{conn}")
            yield dec.decode_whole(data, t, problem)


def _read_can(path: Path) -> Iterator[Row]:
    import can

    decoder = CanDecoder()
    reader = can.LogReader(str(path))
    try:
        for m in reader:
            yield decoder.message_row(m)
    finally:
        reader.stop()


def replay(path: str | Path) -> Iterator[Row]:
    """Rows of a monitor log: a CAN log (by extension) or a tap CSV."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{path}: no such log file")
    suffix = p.suffix.lower()
    if suffix in _CAN_SUFFIXES:
        return _read_can(p)
    if suffix == ".csv":
        return read_tap_csv(p)
    raise ValueError(f"{path}: unknown log format {suffix or '(no extension)'!r} "
                     "(.asc, .blf, .log: CAN; .csv: serial tap)")
