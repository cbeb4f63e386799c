"""Results on disk: one row per run, streamed as runs finish, safe against a kill.

While a study runs, finished rows go to ``<OUT>.parts/part-NNNNNN.<ext>``, each part
written to a temporary name and renamed into place, so a part on disk is always whole
(a study killed with SIGKILL loses at most the rows not yet flushed). When the study ends,
finished or stopped, every known row (those of ``OUT`` from before, and the parts) is
written to ``OUT`` in the study's run order and the parts are removed. ``--resume`` reads
the same two places and skips their run ids, so an interrupted-then-resumed study writes
the same ``OUT`` as an uninterrupted one.

``OUT`` ending in ``.parquet`` needs pyarrow; ``.csv`` is the fallback (floats written as
``repr``, so they read back bit for bit; an empty cell is None, or "" in a text column).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["ResultsError", "have_pyarrow", "default_out", "read_rows", "ResultStore"]


class ResultsError(ValueError):
    """A results file that cannot be read or written; one line naming it."""


def have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def default_out(study_path: str | Path) -> Path:
    """``<study stem>.parquet`` beside the working directory, ``.csv`` without pyarrow."""
    return Path(Path(study_path).stem + (".parquet" if have_pyarrow() else ".csv"))


def _fmt(path: Path) -> str:
    if path.suffix == ".parquet":
        if not have_pyarrow():
            raise ResultsError(f"{path}: Parquet needs pyarrow (pip install 'stickslip[sweep]'), or give a .csv path")
        return "parquet"
    if path.suffix == ".csv":
        return "csv"
    raise ResultsError(f"{path}: results must end in .parquet or .csv")


_ARROW_TYPES = {"bool": "bool_", "int": "int64", "float": "float64", "str": "string"}


def _write(path: Path, rows: list[dict[str, Any]], columns: Mapping[str, str]) -> None:
    """Write ``rows`` whole to ``path`` (temporary name, then rename)."""
    try:
        _write_file(path, rows, columns)
    except OSError as exc:  # (disk full, no permission: one line, not a traceback)
        raise ResultsError(f"{path}: cannot be written ({exc.strerror or exc})") from None


def _write_file(path: Path, rows: list[dict[str, Any]], columns: Mapping[str, str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if _fmt(path) == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        schema = pa.schema([(c, getattr(pa, _ARROW_TYPES[k])()) for c, k in columns.items()])
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows], schema=schema)
        table = table.replace_schema_metadata({"stickslip.columns": json.dumps(dict(columns))})
        pq.write_table(table, tmp)
    else:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow([f"{c}:{k}" for c, k in columns.items()])
            for r in rows:
                w.writerow(["" if r.get(c) is None else repr(r[c]) if k == "float" else r[c]
                            for c, k in columns.items()])
    os.replace(tmp, path)


def _cell(text: str, kind: str) -> Any:
    if kind == "str":
        return text
    if text == "":
        return None
    if kind == "bool":
        return text == "True"
    return int(text) if kind == "int" else float(text)


def read_rows(path: str | Path) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """(rows, column kinds) of a results file or part."""
    p = Path(path)
    fmt = _fmt(p)
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(p)
            meta = (table.schema.metadata or {}).get(b"stickslip.columns")
            kinds = json.loads(meta) if meta else {c: "float" for c in table.column_names}
            return table.to_pylist(), kinds
        with open(p, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader)
            kinds = dict(h.rsplit(":", 1) for h in header)
            names = list(kinds)
            return [{c: _cell(t, kinds[c]) for c, t in zip(names, line, strict=True)} for line in reader], kinds
    except FileNotFoundError:
        raise ResultsError(f"{p}: not found") from None
    except (OSError, ValueError, StopIteration) as exc:
        raise ResultsError(f"{p}: not a results file ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # pyarrow's own errors (ArrowInvalid, ...) are not builtins
        raise ResultsError(f"{p}: not a results file ({type(exc).__name__}: {exc})") from None


class ResultStore:
    """The results of one study at ``path``: :meth:`known` rows, :meth:`add` as they come,
    :meth:`close` to write ``path`` in run order. A part is written once ``flush_every``
    rows are waiting or ``flush_s`` seconds (wall clock) have passed since the last one."""

    def __init__(self, path: str | Path, columns: Mapping[str, str], *, resume: bool,
                 flush_every: int = 64, flush_s: float = 2.0) -> None:
        self.path = Path(path)
        self.fmt = _fmt(self.path)
        self.columns = dict(columns)
        self.parts = self.path.with_name(self.path.name + ".parts")
        if not self.path.parent.is_dir():
            raise ResultsError(f"{self.path}: directory {str(self.path.parent)!r} does not exist")
        self.flush_every = flush_every
        self.flush_s = flush_s
        self._last_flush = time.monotonic()
        self._known: dict[str, dict[str, Any]] = {}
        self._pending: list[dict[str, Any]] = []
        self._closed = False
        if not resume and (self.path.exists() or self.parts.exists()):
            raise ResultsError(f"{self.path}: exists (from an earlier study); --resume to continue it, "
                               "or remove it")
        if self.path.exists():
            self._take(read_rows(self.path)[0])
        if self.parts.is_dir():
            for part in sorted(self.parts.glob(f"part-*.{self.fmt}")):
                self._take(read_rows(part)[0])
        self._n_parts = len(list(self.parts.glob("part-*"))) if self.parts.is_dir() else 0

    def _take(self, rows: Iterable[dict[str, Any]]) -> None:
        for r in rows:
            self._known[str(r["run_id"])] = r

    def known(self) -> dict[str, dict[str, Any]]:
        """Rows already on disk (resume), by run id."""
        return self._known

    def add(self, row: dict[str, Any]) -> None:
        self._known[row["run_id"]] = row
        self._pending.append(row)
        if len(self._pending) >= self.flush_every or time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the rows not yet on disk as one more part."""
        if not self._pending:
            return
        try:
            self.parts.mkdir(exist_ok=True)
        except OSError as exc:
            raise ResultsError(f"{self.parts}: cannot be made ({exc.strerror or exc})") from None
        _write(self.parts / f"part-{self._n_parts:06d}.{self.fmt}", self._pending, self.columns)
        self._n_parts += 1
        self._pending = []
        self._last_flush = time.monotonic()

    def close(self, order: Mapping[str, int] | None = None) -> int:
        """Write every known row to ``path`` (by ``order``: run id -> index; else by the rows'
        ``index``), remove the parts; returns the number of rows. Safe to call twice."""
        if self._closed:
            return len(self._known)
        self.flush()
        rows = sorted(self._known.values(), key=lambda r: order.get(r["run_id"], -1) if order else r["index"])
        _write(self.path, rows, self.columns)
        if self.parts.is_dir():
            shutil.rmtree(self.parts)
        self._closed = True
        return len(rows)

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
