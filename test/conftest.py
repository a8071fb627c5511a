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


@pytest.fixture(scope="session")
def node_model(tmp_path_factory) -> str:
    """The checkpoint the live-node tests serve: the bundled model, else an untrained one of its shape."""
    from lhdyn_ros.node.forecaster import default_model_path
    if Path(default_model_path()).is_file():
        return default_model_path()
    from lhdyn_ros import checkpoint, model
    path = tmp_path_factory.mktemp("model") / "untrained.pt"
    checkpoint.save_checkpoint(path, model.build_model(model.preset("compact")), 100.0)
    return str(path)
