"""A node's scheduling priority (lhdyn_ros.node.priority), set in a child process so pytest keeps its own."""
import os
import subprocess
import sys

CHILD = """
import os, threading, time
from lhdyn_ros.node.priority import set_priority
stop = threading.Event()
worker = threading.Thread(target=stop.wait, daemon=True)
worker.start()  # a thread that exists before the call
print(set_priority({inc}, "{policy}"))
for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
    print(tid, os.getpriority(os.PRIO_PROCESS, tid), os.sched_getscheduler(tid))
stop.set()
"""


def run_child(inc: int, policy: str) -> list:
    out = subprocess.run([sys.executable, "-c", CHILD.format(inc=inc, policy=policy)], capture_output=True,
                         text=True, timeout=60, check=True).stdout.splitlines()
    return out


def test_set_priority_moves_every_thread_of_the_process_to_the_nice_value_and_policy():
    started = os.getpriority(os.PRIO_PROCESS, 0)
    nice = min(19, started + 2)
    lines = run_child(2, "batch")
    assert lines[0] == f"SCHED_BATCH, nice {nice}", lines
    threads = [tuple(int(x) for x in line.split()) for line in lines[1:]]
    assert len(threads) >= 2, lines  # the main thread and the worker
    assert all(n == nice and pol == os.SCHED_BATCH for _, n, pol in threads), threads


def test_set_priority_zero_keeps_the_priority_of_the_parent():
    started = os.getpriority(os.PRIO_PROCESS, 0)
    lines = run_child(0, "other")
    assert lines[0] == f"SCHED_OTHER, nice {started}", lines
    assert all(int(line.split()[1]) == started for line in lines[1:]), lines


def test_a_flight_splits_its_processes_over_the_cpus_and_each_child_inherits_its_set():
    """``lhdyn fly --realtime --cpus split``: planner_node and candidate_node on the last CPU, predictor_node,
    sim_node and the latency receiver on the others; a process started in :func:`realtime._on_cpus` runs on
    that set, and the caller's own set is back afterwards."""
    from lhdyn_ros.planning import realtime

    sets = realtime.cpu_sets("split", {0, 1, 2})
    assert sets["planner_node"] == sets["candidate_node"] == {2}
    assert sets["predictor_node"] == sets["receiver"] == sets["sim_node"] == {0, 1}
    assert realtime.cpu_sets("split", {3}) == {} and realtime.cpu_sets("shared", {0, 1}) == {}
    mine = os.sched_getaffinity(0)
    if len(mine) < 2:
        return
    one = {min(mine)}
    with realtime._on_cpus(one):
        out = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                             capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == str(sorted(one))
    assert os.sched_getaffinity(0) == mine
