"""lhdyn_ros.parallel: the benchmarks' --jobs, side by side on a local Ray."""
import os

import pytest

from lhdyn_ros import parallel


def square_and_pid(x):
    return x * x, os.getpid()


def test_one_job_runs_the_items_here_in_order():
    me = os.getpid()
    assert list(parallel.run(square_and_pid, [1, 2, 3], 1)) == [(1, me), (4, me), (9, me)]


@pytest.mark.integration
def test_jobs_run_in_ray_workers_and_come_back_in_the_items_order():
    import ray

    before = {k: os.environ.get(k) for k in ("PYTHONPATH", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = list(parallel.run(square_and_pid, list(range(6)), 2))
    assert [v for v, _ in out] == [i * i for i in range(6)]
    assert os.getpid() not in {pid for _, pid in out}  # worker processes, not this one
    assert not ray.is_initialized()  # the local Ray is shut down after the call
    assert {k: os.environ.get(k) for k in before} == before  # the workers' environment was for them only


def test_worker_env_is_the_blocks_own(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", "/held")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    with parallel.worker_env(2, ["/first", "/held"]):
        assert os.environ["PYTHONPATH"] == os.pathsep.join(["/first", "/held"])
        assert os.environ["OMP_NUM_THREADS"] == os.environ["MKL_NUM_THREADS"] == "2"
    assert os.environ["PYTHONPATH"] == "/held" and os.environ["MKL_NUM_THREADS"] == "7"
    assert "OMP_NUM_THREADS" not in os.environ
