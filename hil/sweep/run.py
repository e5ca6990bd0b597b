"""Run a whole sweep: validate every run, skip the chunks already on disk, compute the rest, gather the table."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil.sweep.execute import run_chunk, run_dask, run_local
from hil.sweep.spec import SweepSpec, check_runnable
from hil.sweep.store import SweepStore

__all__ = ["SweepOutcome", "run_sweep", "plan_chunks"]


@dataclass
class SweepOutcome:
    rows: list[dict]
    results_file: Path
    chunks_total: int
    chunks_resumed: int  # found on disk and skipped


def plan_chunks(spec: SweepSpec, runs: list[tuple]) -> list[tuple[int, list[tuple[int, tuple, object]]]]:
    """The validated runs ``[(values, Scenario)]`` cut into chunks of ``spec.chunk_runs`` in run order."""
    n = spec.chunk_runs
    return [(cid, [(i, *runs[i]) for i in range(start, min(start + n, len(runs)))])
            for cid, start in enumerate(range(0, len(runs), n))]


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    fmt: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    chunk_fn=run_chunk,
    client=None,
) -> SweepOutcome:
    """Run ``spec`` into ``out`` (resuming what an earlier, interrupted call left there).

    ``progress(runs_done, runs_total)`` is called at the start and after each chunk.
    With ``scheduler`` (or a ``client``) the chunks go to a Dask cluster, else to
    ``workers`` local processes.
    """
    runs = check_runnable(spec)  # every run validated before anything runs
    chunks = plan_chunks(spec, runs)
    store = SweepStore(out, digest=spec.digest, n_runs=len(runs), n_chunks=len(chunks), fmt=fmt)
    done = store.done_chunks()
    todo = [c for c in chunks if c[0] not in done]
    finished = sum(len(items) for cid, items in chunks if cid in done)
    if progress:
        progress(finished, len(runs))
    if scheduler or client is not None:
        results = run_dask(todo, spec.axis_keys, spec.engine, scheduler=scheduler, digest=spec.digest,
                           chunk_fn=chunk_fn, client=client)
    else:
        results = run_local(todo, spec.axis_keys, spec.engine, workers=workers, chunk_fn=chunk_fn)
    for cid, rows in results:
        store.write_chunk(cid, rows)
        finished += len(rows)
        if progress:
            progress(finished, len(runs))
    rows = store.finish(len(chunks))
    return SweepOutcome(rows, store.results_file, len(chunks), len(done))
