"""Running a sweep's chunks: in this process, on the local cores, or on a Dask cluster.

A *chunk* is a list of runs ``(index, axis values, validated Scenario)``; a worker
groups the runs
that share a controller configuration and run-out into one
:func:`hil.sim.closed_loop.simulate` call (the compiled kernel), and returns one
row per run: the run index, every axis value, the run's identity and every
metric of :class:`hil.sim.metrics.RunMetrics`. Chunks are independent and
deterministic, so any executor gives the same rows, and a chunk lost with its
worker is simply computed again.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from hil.errors import ConfigError

__all__ = ["validate_scenario", "scenario_inputs", "run_chunk", "run_local", "run_dask", "Chunk"]

#: ``(chunk id, [(run index, axis values, validated Scenario), ...])``
Chunk = tuple[int, list[tuple[int, tuple, object]]]
ChunkFn = Callable[..., list[dict]]

_PATHS: dict[str, object] = {}


def _path(scenario):
    key = json.dumps(scenario.path_spec, sort_keys=True, default=str)
    if key not in _PATHS:
        _PATHS[key] = scenario.build_path()
    return _PATHS[key]


def _constant_links(plan) -> bool:
    g = plan.gateway
    return all(g.delay(d).is_constant and g.loss(d).kind == "none" for d in ("fwd", "back"))


def validate_scenario(d: dict):
    """One run's scenario through the scenario validator and the run planner; the :class:`Scenario`.

    Paths are built once per distinct ``[path]`` table per process.
    """
    from hil.delay import delay_to_steps
    from hil.scenario import parse_scenario, plan_run
    from hil.sim.scenario_run import run_spec

    scenario = parse_scenario(d)
    plan = plan_run(scenario, clock="lockstep", path=_path(scenario))
    spec = run_spec(plan)  # controller, delays, speed
    for what, delay_s in (("ECU->plant delay", spec.delay_fwd_s), ("plant->ECU delay", spec.delay_back_s)):
        delay_to_steps(delay_s, scenario.dt_s, what)  # a whole number of controller steps
    return scenario


def scenario_inputs(scenario):
    """``(RunSpec, ControllerConfig, settle_s, plan)`` of one validated scenario, as :func:`simulate_scenario` has them."""
    from hil.scenario import plan_run
    from hil.sim.scenario_run import run_spec

    plan = plan_run(scenario, clock="lockstep", path=_path(scenario))
    spec = run_spec(plan)
    return spec, scenario.controller_config(), plan.duration_s - spec.duration_s, plan


def run_chunk(chunk_id: int, items: list[tuple[int, tuple, object]], axis_keys: tuple[str, ...],
              engine: str = "auto") -> list[dict]:
    """Simulate one chunk of ``(run index, axis values, validated Scenario)``; one row per run, in order.

    Runs whose gateway links are constant and lossless share one batched :func:`simulate` call per
    controller configuration; a run with delay or loss models goes through
    :func:`hil.sim.scenario_run.simulate_scenario` (its per-step delays, as ``hil sim`` runs it).
    """
    from hil.sim.closed_loop import simulate
    from hil.sim.scenario_run import simulate_scenario

    inputs = [scenario_inputs(sc) for _, _, sc in items]
    groups: dict[tuple, list[int]] = {}
    results: dict[int, object] = {}
    for j, (_, config, settle, plan) in enumerate(inputs):
        if _constant_links(plan):
            groups.setdefault((config, settle), []).append(j)
        else:
            results[j] = simulate_scenario(plan, engine=engine, record="metrics").metrics[0]
    for (config, settle), members in groups.items():
        result = simulate([inputs[j][0] for j in members], config=config, settle_s=settle, engine=engine,
                          record="metrics")  # a row per run: no traces
        results.update(zip(members, result.metrics))
    rows = []
    for j, (index, values, _) in enumerate(items):
        spec = inputs[j][0]
        rows.append({"run": index, **dict(zip(axis_keys, values)), "path": spec.path.name,
                     "controller": spec.controller, "delay_fwd_s": spec.delay_fwd_s,
                     "delay_back_s": spec.delay_back_s, "speed_mps": spec.speed_mps, **results[j].as_dict()})
    return rows


def run_inline(chunks: Iterable[Chunk], axis_keys, engine: str, chunk_fn: ChunkFn = run_chunk
               ) -> Iterator[tuple[int, list[dict]]]:
    for cid, items in chunks:
        yield cid, chunk_fn(cid, items, axis_keys, engine)


def run_local(chunks: list[Chunk], axis_keys, engine: str, *, workers: int | None = None,
              chunk_fn: ChunkFn = run_chunk) -> Iterator[tuple[int, list[dict]]]:
    """Yield ``(chunk id, rows)`` as chunks finish, on ``workers`` local processes (default: every core)."""
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    if workers == 1 or len(chunks) <= 1:
        yield from run_inline(chunks, axis_keys, engine, chunk_fn)
        return
    with ProcessPoolExecutor(max_workers=min(workers, len(chunks))) as pool:
        pending = {pool.submit(chunk_fn, cid, items, axis_keys, engine): cid for cid, items in chunks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut.result()


def run_dask(chunks: list[Chunk], axis_keys, engine: str, *, scheduler: str, digest: str = "",
             chunk_fn: ChunkFn = run_chunk, client=None) -> Iterator[tuple[int, list[dict]]]:
    """Yield ``(chunk id, rows)`` as a Dask cluster at ``scheduler`` (``tcp://host:8786``) finishes them.

    The same chunks as :func:`run_local`, one task each. Dask reschedules the
    task of a worker that dies on another worker (up to
    ``distributed.scheduler.allowed-failures`` times), so no chunk is lost.
    """
    try:
        import distributed
    except ImportError:
        raise ConfigError("--scheduler needs dask.distributed: pip install 'hil[sweep]'") from None
    own = client is None
    if own:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = {client.submit(chunk_fn, cid, items, axis_keys, engine, key=f"hil-sweep-{digest[:12]}-{cid}",
                                 pure=False): cid for cid, items in chunks}
        for fut in distributed.as_completed(list(futures)):
            yield futures[fut], fut.result()
    finally:
        if own:
            client.close()
