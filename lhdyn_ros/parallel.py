"""Independent jobs side by side on this machine, with a local Ray (127.0.0.1, no dashboard): the one way the
benchmarks' ``--jobs`` run (closed-loop flights, DAgger flights). ``lhdyn sweep`` uses Ray Tune
(:mod:`lhdyn_ros.sweep`)."""
from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager


def quiet_ray_env() -> None:
    """Ray and Tune without usage reports, deduplicated logs or default loggers (set before ``ray.init``)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", "1")


@contextmanager
def worker_env(threads: int, paths: Sequence[str]) -> Iterator[None]:
    """The environment a local Ray's workers inherit, for the ``with`` block that starts and stops it:
    ``paths`` first on ``PYTHONPATH`` (then what it held, each once), ``threads`` threads per math library.
    The caller's values come back after the block."""
    names = ("PYTHONPATH", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in names}
    held = (saved["PYTHONPATH"] or "").split(os.pathsep)
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(p for p in (*paths, *held) if p))
    for k in names[1:]:
        os.environ[k] = str(max(1, int(threads)))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run(fn: Callable, items: Sequence, jobs: int) -> Iterator:
    """``fn(item)`` for every item, yielded in the items' order. With ``jobs`` ≤ 1 (or one item) they run here,
    one after another; else as Ray tasks of one CPU each on a local Ray of ``jobs`` CPUs started for the call
    and shut down after it. Its worker processes get this process's environment with ``sys.path`` as
    ``PYTHONPATH`` (a script's own modules import there too) and one thread per math library; what a task
    prints reaches this process's output."""
    if jobs <= 1 or len(items) <= 1:
        for item in items:
            yield fn(item)
        return
    quiet_ray_env()
    import ray

    with worker_env(1, sys.path):
        ray.init(num_cpus=int(jobs), include_dashboard=False, _node_ip_address="127.0.0.1", logging_level="ERROR",
                 configure_logging=True, object_store_memory=100 * 1024 ** 2)
        try:
            task = ray.remote(num_cpus=1)(fn)
            refs = [task.remote(item) for item in items]
            for ref in refs:
                yield ray.get(ref)
        finally:
            ray.shutdown()
