"""The benchmark scripts (benchmarks/*.py) as modules, for the tests of their pieces."""
import importlib.util
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load(name: str):
    """``benchmarks/<name>.py``, imported under the module name ``<name>_bench``."""
    spec = importlib.util.spec_from_file_location(f"{name}_bench", BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # registered first: a dataclass in it looks its module up while it is made
    spec.loader.exec_module(mod)
    return mod
