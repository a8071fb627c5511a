"""The suite's own setup (test/conftest.py): every test process, each pytest-xdist worker included, on DDS
domains that no other test process on the machine holds, with one torch thread."""
import fcntl
import os
import re
from pathlib import Path

import pytest
from ros_helpers import CLAIMS, SESSION_DOMAINS, claim_domain, lock_path, release_domain


def test_this_process_holds_its_session_domain_alone():
    d = int(os.environ["ROS_DOMAIN_ID"])
    assert SESSION_DOMAINS[0] <= d < sum(SESSION_DOMAINS) and d in CLAIMS
    with open(lock_path(d), "a") as f:  # another open file of the lock: as another process would take it
        with pytest.raises(BlockingIOError):
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_a_second_claim_takes_another_domain_and_its_release_frees_it():
    d = claim_domain(*SESSION_DOMAINS)
    assert d != int(os.environ["ROS_DOMAIN_ID"]) and d in CLAIMS
    release_domain(d)
    assert d not in CLAIMS
    with open(lock_path(d), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free again
        fcntl.flock(f, fcntl.LOCK_UN)


def test_the_modules_domain_ranges_and_the_sessions_are_apart():
    calls = re.findall(r"domain_of_module\((\d+), (\d+)\)",
                       "".join(p.read_text() for p in Path(__file__).parent.glob("test_*.py")))
    ranges = sorted([SESSION_DOMAINS] + sorted({(int(b), int(s)) for b, s in calls}))
    assert len(ranges) >= 4  # the session's, the demo's and the two modules' that kill participants
    ids = [d for base, span in ranges for d in range(base, base + span)]
    assert len(set(ids)) == len(ids), ranges
    assert all(0 < i < 150 for i in ids) and all(span >= 8 for _, span in ranges)  # ros_helpers.SESSION_DOMAINS


def test_torch_runs_one_thread_in_every_test_process():
    import torch
    assert torch.get_num_threads() == 1
