"""Helpers of the tests that run ROS nodes in the test process."""
import fcntl
import os
import tempfile
import time

import numpy as np

#: the test run: the pid of its first pytest process (pytest-xdist's workers inherit it), where each process's
#: search for a free DDS domain starts (:func:`claim_domain`)
RUN_ID = int(os.environ.setdefault("LHDYN_TEST_RUN_ID", str(os.getpid())))
#: this process's pytest-xdist worker number (0 without xdist)
WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
#: ``(base, span)`` of the sessions' DDS domains (test/conftest.py), above the modules' own (:func:`domain_of_module`).
#: Every test domain is below 150: ``lhdyn fly --realtime`` and benchmarks/bench_closed_loop_realtime.py take
#: 150-229 when ROS_DOMAIN_ID is not set (a benchmark beside the suite), and domain 0 is ROS's default
SESSION_DOMAINS = (100, 50)


def domain_id(base: int, span: int, worker: int = WORKER) -> int:
    """Where the search of :func:`claim_domain` in ``[base, base + span)`` starts for ``worker`` of this run: the
    workers of one run start at different domains."""
    return base + (RUN_ID + worker) % span


#: the domains this process holds: {domain: its open lock file} (a lock is released when its file is closed,
#: or when the process ends, however it ends)
CLAIMS: dict = {}


def lock_path(domain: int) -> str:
    return os.path.join(tempfile.gettempdir(), f"lhdyn-test-ros-domain-{domain}.lock")


def claim_domain(base: int, span: int) -> int:
    """A DDS domain in ``[base, base + span)`` that no other test process on this machine holds (of this run or
    of a concurrent one, in any checkout), held by this one until :func:`release_domain`: the first free one
    from :func:`domain_id` on, each taken with an exclusive ``flock`` on its lock file (:func:`lock_path`). So
    no two test processes share a domain, and no node of another answers a client of this one."""
    for k in range(span):
        d = base + (domain_id(base, span) - base + k) % span
        if d in CLAIMS:
            continue
        f = open(lock_path(d), "a")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        CLAIMS[d] = f
        return d
    raise RuntimeError(f"every DDS domain of {base}-{base + span - 1} is held by other test processes "
                       f"({lock_path(base)} ...): wait for them to end")


def release_domain(domain: int) -> None:
    f = CLAIMS.pop(domain, None)
    if f is not None:
        f.close()


def domain_of_module(base: int, span: int):
    """Body of a module's ``own_domain`` override: ROS_DOMAIN_ID a :func:`claim_domain` ``(base, span)`` while the
    module runs (ranges of the overrides: 5-24, 30-54, 60-89, 90-99; the session's: :data:`SESSION_DOMAINS`)."""
    before = os.environ["ROS_DOMAIN_ID"]
    domain = claim_domain(base, span)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    yield
    os.environ["ROS_DOMAIN_ID"] = before
    release_domain(domain)


def spinner(executor):
    """``spin_until(cond, timeout=30.0)``: spin ``executor`` until ``cond()`` holds or the timeout (s) passes;
    the last ``cond()``."""
    def spin_until(cond, timeout=30.0):
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            executor.spin_once(0.05)
        return cond()
    return spin_until


def feed(node, bag, n: int = 30):
    """``n`` odometry messages of ``bag``'s flight at 100 Hz (after its first motor speeds) into ``node``'s
    history by direct calls (``on_motors`` / ``on_odometry``), stamped after what it holds; the flight."""
    from lhdyn_ros.tools.replay import load_flights, motor_msg, odometry_msg
    flight = load_flights([bag], seconds=1.0)[0]
    node.on_motors(motor_msg(flight.u[0]))
    base = node.fc.ring.newest_t
    base = 10**18 if base is None else int(round(base * 1e9)) + 10_000_000
    for i in range(n):
        node.on_odometry(odometry_msg(flight, i, base + i * 10_000_000))
    return flight


class _NaNEngine:
    """A candidate engine whose results are not finite (a model that diverges)."""

    def __init__(self, engine):
        self.engine, self.max_buffer_bytes = engine, None

    def __getattr__(self, name):
        return getattr(self.engine, name)

    def forecast_candidates(self, rows, controls, out=None):
        out[:] = np.nan
        return out


def diverging(node, send, spin_until) -> bool:
    """``send()`` a request while ``node``'s candidate engine returns NaN; whether the node counted it as a
    non-finite forecast (``forecast_nonfinite``). The engine is restored after."""
    engine = node.fc.candidate_engine
    node.fc.candidate_engine = _NaNEngine(engine)
    before = node.health.counts.get("forecast_nonfinite", 0)
    try:
        send()
        return spin_until(lambda: node.health.counts.get("forecast_nonfinite", 0) == before + 1)
    finally:
        node.fc.candidate_engine = engine
