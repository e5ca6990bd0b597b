"""`hil sweep --scheduler`: a Dask cluster gives the local run's table, and a killed worker's chunk is recomputed."""

import os
import signal
import time

import pytest

distributed = pytest.importorskip("distributed")  # the test extra installs it; CI runs these

from hil.sweep.execute import run_chunk  # noqa: E402
from hil.sweep.run import run_sweep  # noqa: E402
from hil.sweep.spec import parse_sweep  # noqa: E402


def doc(engine="auto", chunk_runs=2):
    return {
        "name": "dask", "chunk_runs": chunk_runs, "engine": engine,
        "base": {"path": {"maneuver": "single_lane_change"}, "settle_s": 0.5},
        "axes": [{"key": "controller.name", "values": ["cdob_pid", "pid", "smith"]},
                 {"key": "delay.fwd_s", "values": [0.0, 0.01, 0.05, 0.1]}],
    }


@pytest.fixture(scope="module")
def cluster():
    # Loopback only, no dashboard, no multicast discovery: two worker processes with a nanny each.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, scheduler_port=0, silence_logs=40) as c:
        yield c


def test_the_cluster_gives_the_local_run_s_table(tmp_path, cluster):
    spec = parse_sweep(doc())
    local = run_sweep(spec, tmp_path / "local", workers=1)
    remote = run_sweep(spec, tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert remote.rows == local.rows and len(remote.rows) == 12


def slow_chunk(cid, items, axis_keys, engine):
    """The real chunk function, slowed so that a worker can be killed while it holds chunks."""
    time.sleep(0.5)
    return run_chunk(cid, items, axis_keys, engine)


def test_a_killed_worker_s_chunks_are_recomputed_not_lost(tmp_path, cluster):
    spec = parse_sweep(doc(chunk_runs=1))
    local = run_sweep(spec, tmp_path / "local", workers=1)
    with distributed.Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)  # worker address -> pid
        killed = {}

        def progress(done, total):
            if done >= 2 and not killed:  # mid-sweep: kill a worker that is processing a chunk now
                busy = {w: keys for w, keys in client.processing().items() if keys}
                if busy:
                    victim = next(iter(busy))
                    killed[victim] = list(busy[victim])
                    os.kill(pids[victim], signal.SIGKILL)

        remote = run_sweep(spec, tmp_path / "dask", client=client, chunk_fn=slow_chunk, progress=progress)
    assert killed and next(iter(killed.values()))  # a worker died holding at least one chunk
    assert remote.rows == local.rows and len(remote.rows) == 12
