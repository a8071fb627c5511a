"""Shared test setup: loopback-only DDS for every ROS process, one torch thread, small temp datasets."""
import os
from pathlib import Path

import pytest

from lhdyn_ros import resources

REPO = Path(__file__).resolve().parents[1]
os.environ.update(resources.loopback_env())
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO
