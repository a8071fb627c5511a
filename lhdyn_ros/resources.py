"""Where the package's own files are: config, the Fast DDS loopback profile, the bundled model.

Works for a source checkout, an editable or plain pip install, and a colcon-style install (share dir found
through the ament index).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "lhdyn_ros"
_HERE = Path(__file__).resolve().parent


def _share_dirs():
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory(PACKAGE))
    except (ImportError, LookupError, OSError):  # no ament_index_python, not in a prefix, AMENT_PREFIX_PATH unset
        pass
    else:
        yield share
    yield Path(sys.prefix) / "share" / PACKAGE
    yield _HERE.parent  # source checkout / editable install: repo root holds config/


def config_file(name: str) -> Path:
    """Path of ``config/<name>`` from the first location that has it."""
    for base in _share_dirs():
        path = base / "config" / name
        if path.is_file():
            return path
    raise FileNotFoundError(f"config/{name} not found in the ament share dir, {sys.prefix}/share or the checkout")


def fastdds_profile() -> Path:
    """The loopback-only Fast DDS profile shipped with the package."""
    return config_file("fastdds_localhost.xml")


def loopback_env(base: dict | None = None) -> dict:
    """Environment for ROS 2 processes that must keep all DDS traffic on 127.0.0.1 (the one definition: the
    demo, the tests and the benchmarks apply it to themselves and to the processes they start)."""
    env = dict(os.environ if base is None else base)
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(fastdds_profile())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return env


def pretrained_dir() -> Path:
    """Directory of the bundled pretrained model (inside the Python package)."""
    return _HERE / "pretrained"


#: file name of the bundled model inside :func:`pretrained_dir`
BUNDLED_MODEL = "compact_tcn.pt"


def bundled_model() -> Path:
    """The bundled checkpoint: what predictor_node, the demo and the benchmarks use by default."""
    return pretrained_dir() / BUNDLED_MODEL


def bundled_eval() -> Path:
    """The bundled model's evaluation result (``lhdyn evaluate --json``)."""
    return pretrained_dir() / BUNDLED_MODEL.replace(".pt", "_eval.json")
