"""The ``lhdyn`` command: one entry point, one module per subcommand.

Each subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int``; only the chosen one is
imported, so ``lhdyn simulate`` never loads torch, ``lhdyn train`` never loads rotorpy and only ``lhdyn sweep``
loads Ray. A :class:`~lhdyn_ros.errors.LhdynError` (bad input: a usage, data, model or training error) becomes
one line on stderr and exit code 2; any other exception is a bug and propagates with its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import LhdynError

#: name -> (module, one-line help)
COMMANDS = {
    "simulate": ("lhdyn_ros.data.simulate", "simulate RotorPy flights and write them as ROS 2 bags"),
    "bag2dataset": ("lhdyn_ros.data.bag2dataset", "convert bags (ROS 2 sqlite3/mcap, ROS 1) or CSV logs to a dataset"),
    "split": ("lhdyn_ros.data.splits", "change a dataset's train / valid / test splits without converting again"),
    "train": ("lhdyn_ros.train", "train a dynamics model with the multi-step loss"),
    "evaluate": ("lhdyn_ros.evaluate", "open-loop multi-step forecasts over unseen flights, scored against baselines"),
    "export": ("lhdyn_ros.export", "write a checkpoint's one-step model as ONNX (for C++ planners)"),
    "sweep": ("lhdyn_ros.sweep", "run a study (studies/*.yaml) of train + evaluate trials on Ray Tune, resumable"),
    "sweep-report": ("lhdyn_ros.sweep_report", "the paper's tables and orderings from a sweep's results"),
    "fly": ("lhdyn_ros.planning.fly", "fly a reference in closed loop in RotorPy: SE(3) or the planner on a model"),
    "demo": ("lhdyn_ros.demo", "start predictor_node on the bundled model, replay a sample bag, report accuracy"),
}


def _top_parser() -> argparse.ArgumentParser:
    epilog = "commands:\n" + "\n".join(f"  {k:<12} {h}" for k, (_, h) in COMMANDS.items())
    p = argparse.ArgumentParser(prog="lhdyn", description="Learned long-horizon quadrotor dynamics.",
                                epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND", help="one of the commands below")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if not argv or argv[0] in ("-h", "--help"):
            top.print_help()
            return 0
        top.parse_args(argv[:1])  # prints the usage error and exits 2
    name, rest = argv[0], argv[1:]
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"lhdyn {name}", description=help_text)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except LhdynError as exc:
        print(f"lhdyn {name}: error: {exc.line()}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"lhdyn {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
