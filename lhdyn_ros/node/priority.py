"""A node process's CPU scheduling priority (Linux): the nice value and policy of every thread it has, which
the threads it starts later inherit. candidate_node and planner_node take theirs from parameters
(``candidate_nice`` / ``candidate_sched_policy``; ``nice`` / ``sched_policy``)."""
from __future__ import annotations

import os

#: parameter value -> ``os.SCHED_*`` name
POLICIES = {"other": "SCHED_OTHER", "batch": "SCHED_BATCH", "idle": "SCHED_IDLE"}


def set_priority(nice_increment: int, policy: str) -> str:
    """Every thread of this process at scheduling ``policy`` (a key of :data:`POLICIES`) and the nice value it
    was started with plus ``nice_increment`` (0: the priority of the process that started it); what was set,
    or why not (one line)."""
    name = POLICIES[policy]
    nice = min(19, max(-20, os.getpriority(os.PRIO_PROCESS, 0) + int(nice_increment)))
    try:
        for tid in (int(t) for t in os.listdir("/proc/self/task")):
            os.sched_setscheduler(tid, getattr(os, name), os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError) as exc:  # a lower nice needs CAP_SYS_NICE; not Linux
        return f"{name}, nice {os.getpriority(os.PRIO_PROCESS, 0)} (not set: {exc})"
    return f"{name}, nice {nice}"
