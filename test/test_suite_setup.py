"""The suite's own setup (test/conftest.py): every test process, each pytest-xdist worker included, on DDS
domains that no other worker or module of the run uses, with one torch thread."""
import os
import re
from pathlib import Path

from ros_helpers import SESSION_DOMAINS, domain_id

#: Fast DDS's largest domain id (its ports: 7400 + 250 * domain + offsets, below 65536)
MAX_DOMAIN = 232


def test_this_process_is_on_its_workers_session_domain():
    assert os.environ["ROS_DOMAIN_ID"] == str(domain_id(*SESSION_DOMAINS))


def test_no_two_workers_or_modules_of_a_run_share_a_domain():
    calls = re.findall(r"domain_of_module\((\d+), (\d+)\)",
                       "".join(p.read_text() for p in Path(__file__).parent.glob("test_*.py")))
    ranges = [SESSION_DOMAINS] + sorted({(int(b), int(s)) for b, s in calls})
    assert len(ranges) >= 3  # the session's and the two modules' that kill participants
    ids = [domain_id(base, span, worker) for base, span in ranges for worker in range(8)]
    assert len(set(ids)) == len(ids), ranges
    assert all(0 <= i <= MAX_DOMAIN for i in ids)


def test_torch_runs_one_thread_in_every_test_process():
    import torch
    assert torch.get_num_threads() == 1
