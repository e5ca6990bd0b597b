"""A sweep's output folder: finished chunks on disk as they arrive, so an interrupted sweep resumes.

Layout of ``DIR``::

    sweep.json              what sweep this folder holds (the sweep's digest, runs, chunks, format)
    chunks/000012.parquet   the rows of chunk 12, written whole or not at all (temp file + rename)
    results.parquet         every row in run order, once every chunk is there (or .csv)

A chunk file exists only once all its rows are written, so a sweep killed at any
moment loses at most the chunks in flight; started again with the same file
and ``--out`` it skips every chunk on disk. Parquet goes through pyarrow when it
is installed (``pip install 'hil[sweep]'``); otherwise, or with ``fmt="csv"``,
CSV with the same columns.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path

from hil.errors import ConfigError

__all__ = ["SweepStore", "have_pyarrow", "read_table"]


def have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_rows(path: Path, rows: list[dict], fmt: str) -> None:
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        _atomic(path, lambda tmp: pq.write_table(pa.Table.from_pylist(rows), tmp))
        return

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            for r in rows:
                w.writerow({k: repr(v) if isinstance(v, float) else v for k, v in r.items()})

    _atomic(path, write)


def _parse_csv_value(v: str):
    if v in ("True", "False"):
        return v == "True"
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return v


def read_table(path: Path) -> list[dict]:
    """The rows of a chunk or results file (Parquet or CSV), as dicts."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    with open(path, newline="", encoding="utf-8") as fh:
        return [{k: _parse_csv_value(v) for k, v in r.items()} for r in csv.DictReader(fh)]


class SweepStore:
    """The output folder of one sweep (created, or reopened to resume)."""

    def __init__(self, out: Path, *, digest: str, n_runs: int, n_chunks: int, fmt: str | None = None) -> None:
        self.out = Path(out)
        self.chunk_dir = self.out / "chunks"
        meta_file = self.out / "sweep.json"
        if meta_file.exists():
            try:
                meta = json.loads(meta_file.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise ConfigError(f"{meta_file}: unreadable ({exc}); use another --out or delete it") from None
            if meta.get("digest") != digest:
                raise ConfigError(f"{self.out} holds the results of another sweep (its sweep.json differs); "
                                  "use another --out or delete that folder")
            fmt = meta["format"]
        else:
            fmt = fmt or ("parquet" if have_pyarrow() else "csv")
        if fmt not in ("parquet", "csv"):
            raise ConfigError(f"unknown results format {fmt!r}; choose parquet or csv")
        if fmt == "parquet" and not have_pyarrow():
            raise ConfigError(f"{self.out} was written as Parquet and pyarrow is missing: pip install 'hil[sweep]'")
        self.fmt = fmt
        self.chunk_dir.mkdir(parents=True, exist_ok=True)
        if not meta_file.exists():
            meta = {"digest": digest, "runs": n_runs, "chunks": n_chunks, "format": fmt}
            _atomic(meta_file, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8"))
        for stale in self.chunk_dir.glob("*.tmp"):  # left by a killed writer
            stale.unlink(missing_ok=True)

    def _chunk_file(self, cid: int) -> Path:
        return self.chunk_dir / f"{cid:06d}.{self.fmt}"

    def done_chunks(self) -> set[int]:
        out = set()
        for p in self.chunk_dir.glob(f"*.{self.fmt}"):
            if p.stem.isdigit():
                out.add(int(p.stem))
        return out

    def write_chunk(self, cid: int, rows: list[dict]) -> None:
        _write_rows(self._chunk_file(cid), rows, self.fmt)

    @property
    def results_file(self) -> Path:
        return self.out / f"results.{self.fmt}"

    def finish(self, n_chunks: int) -> list[dict]:
        """Every row in run order, written to :attr:`results_file`; the chunks must all be there."""
        missing = sorted(set(range(n_chunks)) - self.done_chunks())
        if missing:
            raise ConfigError(f"{self.out}: chunks {missing[:5]}{'...' if len(missing) > 5 else ''} are missing")
        rows = [r for cid in range(n_chunks) for r in read_table(self._chunk_file(cid))]
        rows.sort(key=lambda r: r["run"])
        _write_rows(self.results_file, rows, self.fmt)
        return rows
