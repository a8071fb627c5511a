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
#: file name of the bundled planner model: the bundled model fine-tuned on the planner's own flights
BUNDLED_PLANNER_MODEL = "compact_tcn_planner.pt"
#: the names a model option takes besides a file: name -> file inside :func:`pretrained_dir`
MODEL_NAMES = {"bundled": BUNDLED_MODEL, "planner": BUNDLED_PLANNER_MODEL}


def bundled_model() -> Path:
    """The bundled checkpoint: what predictor_node, the demo and the benchmarks use by default."""
    return pretrained_dir() / BUNDLED_MODEL


def bundled_planner_model() -> Path:
    """The bundled planner checkpoint: the bundled model's network fine-tuned on flights of the planner flown
    on it (four rounds of ``benchmarks/dagger.py``, hummingbird; docs/planning.md), its physics prior and
    observer the bundled model's own. Named ``planner`` wherever a model is given."""
    return pretrained_dir() / BUNDLED_PLANNER_MODEL


def model_file(spec) -> Path:
    """The checkpoint a model option names: a file, or ``bundled`` / ``planner`` (:data:`MODEL_NAMES`);
    None or empty: the bundled model."""
    if spec is None or str(spec) == "":
        return bundled_model()
    name = MODEL_NAMES.get(str(spec))
    return pretrained_dir() / name if name else Path(spec)


def bundled_eval() -> Path:
    """The bundled model's evaluation result (``lhdyn evaluate --json``)."""
    return pretrained_dir() / BUNDLED_MODEL.replace(".pt", "_eval.json")
