"""Sweeps: many independent, seeded experiments ("cells") run on Dask, streamed into one CSV.

A cell is a pure function call: ``Cell(id, "module:function", kwargs)`` stands for

    row(cell) = {id, status, error, spec, time_cell} + function(**kwargs)

where the function returns a flat dict of scalars (numbers, strings, booleans,
None) that depends on its keyword arguments alone (seeds are arguments; no
global random state). Cells share nothing, so a sweep is an embarrassingly
parallel map and its table is the same whatever the number of workers, the
order the cells finish in, or how often the run was interrupted:

- ``run`` submits the cells still missing from ``OUT/results.csv`` to a
  ``dask.distributed`` cluster (a LocalCluster of single-threaded worker
  processes by default, an existing scheduler when given an address, or a
  serial in-process loop), appends each row as it completes (flushed), and at
  the end rewrites the CSV sorted by cell id and writes ``summary.md``;
- a cell that raises is a row with ``status = "error"`` and the exception in
  ``error``; the other cells go on;
- ``spec`` is a digest of the function name and arguments: resuming into a
  directory whose rows were computed with other arguments is refused;
- columns whose names start with ``time_`` are wall times (``time_cell`` is
  added by the runner): they are the only columns that differ between runs,
  and :meth:`Table.without_timing` drops them.

PyBullet is not thread-safe and BLAS threads would oversubscribe the cores,
so local workers are processes with one thread each and OMP / BLAS / numba
threads set to 1 before they start. Workers of an external scheduler must be
started the same way (Dask's nanny does it for OMP, MKL and OpenBLAS).

Command line (hooked into ``i2c-fg sweep``)::

    i2c-fg sweep NAME [--quick] [--scheduler ADDRESS] [--workers N] --out DIR [--retry-errors] [--no-progress]
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import importlib
import io
import json
import math
import os
import re
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .sweeps import SWEEPS

#: Columns the runner writes in front of a cell's own results.
RESERVED = ("id", "status", "error", "spec", "time_cell")
#: Prefix of the columns that hold wall times (the only non-reproducible values).
TIMING_PREFIX = "time_"
#: Environment of local worker processes, set before they import numpy.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
#: Runner columns read back as text, whatever they look like.
_TEXT_COLUMNS = ("id", "status", "error", "spec")
RESULTS, SUMMARY = "results.csv", "summary.md"
_FUNCTION_NAME = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")

Scalar = int | float | str | bool | None


def resolve(name: str) -> Callable[..., Any]:
    """The object an importable ``"module:attribute"`` name refers to."""
    module, _, attribute = name.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class Cell:
    """One experiment: ``resolve(function)(**kwargs)`` -> flat dict of scalars.

    id: stable, unique within a sweep (the table is sorted by it); function:
    ``"module:function"``, importable in the workers; kwargs: JSON-able values
    (the seed among them), stored as their JSON round trip.
    """

    id: str
    function: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id or self.id != self.id.strip() or "\n" in self.id:
            raise ValueError(f"Cell id must be a non-empty single-line string without surrounding spaces, "
                             f"got {self.id!r}")
        if not isinstance(self.function, str) or not _FUNCTION_NAME.match(self.function):
            raise ValueError(f"Cell function must be an importable 'module:function' name, got {self.function!r}")
        if not isinstance(self.kwargs, Mapping):
            raise ValueError(f"Cell kwargs must be a mapping, got {type(self.kwargs).__name__}")
        try:
            kwargs = json.loads(json.dumps(dict(self.kwargs), allow_nan=False))
        except (TypeError, ValueError) as error:
            raise ValueError(f"Cell kwargs must be JSON-able (numbers, strings, lists, dicts), got {error}") from None
        object.__setattr__(self, "kwargs", kwargs)

    @property
    def spec(self) -> str:
        """A digest of function and arguments: equal specs compute equal rows."""
        text = json.dumps({"function": self.function, "kwargs": self.kwargs}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def __hash__(self) -> int:
        return hash((self.id, self.spec))


def run_cell(cell: Cell) -> dict[str, Scalar]:
    """Run one cell and return its row (never raises for an error of the cell itself)."""
    start = time.perf_counter()
    head = {"id": cell.id, "status": "ok", "error": "", "spec": cell.spec}
    try:
        result = resolve(cell.function)(**cell.kwargs)
        values = _flat_scalars(result)
    except Exception as error:  # a failing cell is data: record it and carry on
        return {**head, "status": "error", "error": _one_line(error), "time_cell": time.perf_counter() - start}
    return {**head, "time_cell": time.perf_counter() - start, **values}


def _flat_scalars(result: Any) -> dict[str, Scalar]:
    if not isinstance(result, Mapping):
        raise TypeError(f"a cell function must return a dict of scalars, got {type(result).__name__}")
    values = {}
    for key, value in result.items():
        if not isinstance(key, str) or key in RESERVED:
            raise TypeError(f"result keys must be strings other than {RESERVED}, got {key!r}")
        if isinstance(value, np.generic):
            value = value.item()
        if value is not None and not isinstance(value, (int, float, str, bool)):
            raise TypeError(f"result {key!r} must be a scalar, got {type(value).__name__}")
        values[key] = value
    return values


def _one_line(error: BaseException) -> str:
    frame = traceback.extract_tb(error.__traceback__)[-1] if error.__traceback__ else None
    where = f" (at {Path(frame.filename).name}:{frame.lineno})" if frame else ""
    return " ".join(f"{type(error).__name__}: {error}{where}".split())


# ---- the table ---------------------------------------------------------------------------------

def _format(value: Scalar) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    return str(value)


def _parse(text: str) -> Scalar:
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


class Table(NamedTuple):
    """Rows of a sweep, sorted by cell id; columns: the runner's, then results in order of appearance.

    Values are typed from their CSV text (int, float, bool, str, None for empty), except the runner's
    id, status, error and spec, which stay text.
    """

    columns: tuple[str, ...]
    rows: tuple[dict[str, Scalar], ...]

    @classmethod
    def from_rows(cls, rows: Iterable[Mapping[str, Scalar]]) -> Table:
        rows = sorted((dict(r) for r in rows), key=lambda r: r["id"])
        columns = list(RESERVED)
        for row in rows:
            columns += [key for key in row if key not in columns]
        return cls(tuple(columns), tuple({c: row.get(c) for c in columns} for row in rows))

    @classmethod
    def read_csv(cls, path: Path) -> Table:
        return cls.from_rows(_read_rows(Path(path)))

    def to_csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.columns)
        for row in self.rows:
            writer.writerow([_format(row[c]) for c in self.columns])
        return buffer.getvalue()

    def write_csv(self, path: Path) -> None:
        """Write atomically (a temporary file renamed over ``path``)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.to_csv())
        os.replace(tmp, path)

    def without_timing(self) -> Table:
        """The reproducible part: every column except the ``time_`` ones."""
        keep = tuple(c for c in self.columns if not c.startswith(TIMING_PREFIX))
        return Table(keep, tuple({c: row[c] for c in keep} for row in self.rows))

    def row(self, id: str) -> dict[str, Scalar]:
        for row in self.rows:
            if row["id"] == id:
                return row
        raise KeyError(f"no row with id {id!r}")

    @property
    def failed(self) -> tuple[dict[str, Scalar], ...]:
        return tuple(row for row in self.rows if row["status"] != "ok")

    def markdown(self, columns: Sequence[str] | None = None, digits: int = 4) -> str:
        """A markdown table of ``columns`` (default: all but spec), floats to ``digits`` significant digits."""
        columns = [c for c in self.columns if c != "spec"] if columns is None else list(columns)

        def cell(value: Scalar) -> str:
            if isinstance(value, float) and math.isfinite(value):
                return f"{value:.{digits}g}"
            return "" if value is None else str(value).replace("|", "\\|")

        lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        lines += ["| " + " | ".join(cell(row.get(c)) for c in columns) + " |" for row in self.rows]
        return "\n".join(lines) + "\n"


def _read_rows(path: Path) -> list[dict[str, Scalar]]:
    """Rows of a results CSV; a row cut short by a kill (no valid status) is dropped, to be recomputed."""
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        rows = []
        for raw in reader:
            if raw.get("status") not in ("ok", "error") or None in raw or any(v is None for v in raw.values()):
                continue
            rows.append({key: value if key in _TEXT_COLUMNS else _parse(value) for key, value in raw.items()})
    return rows


class _ResultsFile:
    """results.csv opened for appending; a row with new columns rewrites the file with the wider header."""

    def __init__(self, path: Path, rows: list[dict[str, Scalar]]) -> None:
        self.path = path
        self.rows = list(rows)
        self.columns = list(Table.from_rows(self.rows).columns)
        self._rewrite()

    def _rewrite(self) -> None:
        Table(tuple(self.columns), tuple({c: r.get(c) for c in self.columns} for r in self.rows)).write_csv(self.path)
        self.handle = self.path.open("a", newline="")
        self.writer = csv.writer(self.handle, lineterminator="\n")

    def append(self, row: dict[str, Scalar]) -> None:
        self.rows.append(row)
        new = [key for key in row if key not in self.columns]
        if new:
            self.handle.close()
            self.columns += new
            self._rewrite()
        else:
            self.writer.writerow([_format(row.get(c)) for c in self.columns])
            self.handle.flush()

    def close(self) -> None:
        self.handle.close()


# ---- running -----------------------------------------------------------------------------------

Progress = Callable[[int, int, dict], None]


class StderrBar:
    """A one-line progress bar on stderr: cells done of total and failures so far."""

    def __init__(self, width: int = 30) -> None:
        self.width, self.failed = width, 0

    def __call__(self, done: int, total: int, row: dict) -> None:
        self.failed += row.get("status") != "ok"
        filled = self.width * done // max(total, 1)
        print(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} cells, {self.failed} failed",
              end="\n" if done == total else "", file=sys.stderr, flush=True)


class Sweep(NamedTuple):
    """A named list of cells and the markdown summary of their table."""

    name: str
    cells: list[Cell]
    summary: Callable[[Table], str] | None = None


def run(cells: Sequence[Cell], out: Path, scheduler: str | None = None, workers: int = 2,
        progress: bool | Progress = True, summary: Callable[[Table], str] | None = None,
        retry_errors: bool = False) -> Table:
    """Run the cells missing from ``out/results.csv`` and return the whole table, sorted by id.

    cells: unique ids; out: the output directory (created); scheduler: None for
    a LocalCluster of ``workers`` single-threaded processes, ``"serial"`` (or
    workers=0) to run in this process, else the address of a Dask scheduler;
    progress: True for a stderr bar, False for none, or a callable
    progress(done, total, row) called after each row is written (an exception
    it raises stops the run; the rows written so far are kept for a resume);
    summary: markdown for ``summary.md`` from the final table (default: the table);
    retry_errors: run again the cells recorded with status "error" (after a missing
    package was installed or a worker died), instead of keeping their rows.
    """
    cells = list(cells)
    for cell in cells:
        if not isinstance(cell, Cell):
            raise ValueError(f"cells must be Cell objects, got {type(cell).__name__}")
    ids = [cell.id for cell in cells]
    if len(set(ids)) != len(ids):
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"cell ids must be unique, got duplicates {duplicates[:5]}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0, got {workers!r}")
    if not (isinstance(progress, bool) or callable(progress)):
        raise ValueError(f"progress must be True, False or a callable, got {type(progress).__name__}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a directory, got the file {out}")
    out.mkdir(parents=True, exist_ok=True)
    done = _check_resume(_read_rows(out / RESULTS), cells)
    if retry_errors:
        done = {id: row for id, row in done.items() if row["status"] == "ok"}
    pending = [cell for cell in sorted(cells, key=lambda c: c.id) if cell.id not in done]
    report = StderrBar() if progress is True else (progress or None)

    results = _ResultsFile(out / RESULTS, list(done.values()))
    rows = _execute(pending, scheduler, workers)
    try:
        for count, row in enumerate(rows, start=len(done) + 1):
            results.append(row)
            if report is not None:
                report(count, len(cells), row)
    finally:
        rows.close()  # cancels what is still queued and shuts the local cluster down
        results.close()
    Table.from_rows(results.rows).write_csv(out / RESULTS)
    table = Table.read_csv(out / RESULTS)  # values typed from the text, as on a resume
    (out / SUMMARY).write_text(summary(table) if summary is not None else table.markdown())
    return table


def _check_resume(rows: list[dict[str, Scalar]], cells: list[Cell]) -> dict[str, dict[str, Scalar]]:
    """The rows already computed for these cells; rows of other cells or arguments are refused."""
    specs = {cell.id: cell.spec for cell in cells}
    foreign = [row["id"] for row in rows if row["id"] not in specs]
    if foreign:
        raise ValueError(f"{RESULTS} holds {len(foreign)} rows of cells not in this sweep (e.g. {foreign[0]!r}): "
                         f"choose another out directory")
    changed = [row["id"] for row in rows if row["spec"] != specs[row["id"]]]
    if changed:
        raise ValueError(f"{RESULTS} holds {len(changed)} rows computed with other arguments (e.g. {changed[0]!r}): "
                         f"choose another out directory")
    return {row["id"]: row for row in rows}


def _execute(cells: list[Cell], scheduler: str | None, workers: int):
    """Rows of the cells in completion order."""
    if not cells:
        return
    if scheduler == "serial" or (scheduler is None and workers == 0):
        for cell in cells:
            yield run_cell(cell)
        return
    # distributed takes a second to import: only runs that use it pay for it
    import dask
    from distributed import Client, LocalCluster, as_completed

    if scheduler is None:
        environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_ENV}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", env=WORKER_ENV)
    else:
        cluster = None
    try:
        with Client(cluster if cluster is not None else scheduler) as client:
            futures = {client.submit(run_cell, cell, key=f"cell-{cell.spec}-{i}", pure=False): cell
                       for i, cell in enumerate(cells)}
            try:
                for future in as_completed(futures):
                    try:
                        yield future.result()
                    except Exception as error:  # the worker died (e.g. a crash in native code)
                        cell = futures[future]
                        yield {"id": cell.id, "status": "error", "error": _one_line(error), "spec": cell.spec,
                               "time_cell": None}
            finally:
                client.cancel(list(futures))
    finally:
        if cluster is not None:
            cluster.close()


# ---- command line ------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="i2c-fg sweep", description="Run a registered sweep of independent seeded cells on Dask; rows "
        "stream into OUT/results.csv (resumable: cells already there are skipped) and OUT/summary.md.")
    parser.add_argument("name", help=f"sweep name: {', '.join(sorted(SWEEPS))}")
    parser.add_argument("--quick", action="store_true", help="a small version that runs in well under a minute")
    parser.add_argument("--scheduler", default=None,
                        help="address of a running Dask scheduler, or 'serial' (default: a local cluster)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes, 0 = serial (default 2)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (results.csv, summary.md)")
    parser.add_argument("--retry-errors", action="store_true", help="run again the cells recorded as failed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return parser


def main(argv: list[str]) -> int:
    """``i2c-fg sweep ...`` (argv without the ``sweep`` word); returns the exit status.

    0: every cell ok; 1: some cells failed (recorded in the table); 2: bad arguments (one line on stderr).
    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed its message (or --help)
        return int(exit_.code or 0)
    if args.name not in SWEEPS:
        print(f"i2c-fg sweep: unknown sweep {args.name!r}; available: {', '.join(sorted(SWEEPS))}", file=sys.stderr)
        return 2
    if args.workers < 0:
        print(f"i2c-fg sweep: --workers must be >= 0, got {args.workers}", file=sys.stderr)
        return 2
    sweep = resolve(SWEEPS[args.name])(quick=args.quick)
    start = time.perf_counter()
    try:
        table = run(sweep.cells, args.out, scheduler=args.scheduler, workers=args.workers,
                    progress=not args.no_progress, summary=sweep.summary, retry_errors=args.retry_errors)
    except ValueError as error:
        print(f"i2c-fg sweep: {error}", file=sys.stderr)
        return 2
    failed = len(table.failed)
    print(f"{args.name}: {len(table.rows)} cells ({failed} failed) in {time.perf_counter() - start:.1f} s -> "
          f"{args.out / RESULTS}, {args.out / SUMMARY}")
    return 1 if failed else 0
