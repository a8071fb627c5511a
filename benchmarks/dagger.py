"""Fine-tune a model on flights flown by the planner itself (one DAgger round), then compare in closed loop.

    python benchmarks/dagger.py --out out/dagger                       # fly, record, fine-tune the bundled model
    python benchmarks/closed_loop.py --model out/dagger/run/model.pt --out out/closed_loop_dagger ...

The models are trained on flights of the SE(3) controller; the planner commands what SE(3) never does (rotor
speeds swinging between their limits within 0.1 s at an aggressive start), where a network's forecast has no
data behind it. One round:

1. fly :data:`CASES` (the closed-loop benchmark's ``TUNING`` references, and more seeds of the same kind;
   none of the ``HELDOUT`` ones) with the planner on the model to fine-tune (``--controller``, default
   ``learned``), in RotorPy, lockstep (:func:`lhdyn_ros.planning.fly.fly`); every flight's measured rows
   (the noisy 100 Hz odometry and rotor speeds the planner saw, from the first tick on, the warm-up (``--warmup-by``)
   included; a crashed flight up to its last ``CRASH_CUT`` s before the crash) are saved as
   ``OUT/flights/NAME.npy``, atomically, so a killed run resumes;
2. write them as one dataset (``OUT/dataset``, :func:`lhdyn_ros.data.flight.write_dataset`): the
   ``valid`` cases are its validation flights, the others its training flights (``--extra N`` adds N more
   training flights, :func:`extra_cases`, ``--slow N`` N slow ones, :data:`SLOW_KINDS`, and ``--fast N`` N
   fast ones, :data:`FAST_KINDS`);
   ``--aggregate DATASET`` adds an earlier round's flights, as DAgger aggregates every round's data;
   ``--vehicle NAME`` flies every flight with that vehicle preset (for a model fine-tuned on that vehicle);
3. ``lhdyn train --init MODEL --dataset OUT/dataset --out OUT/run --no-refit-prior`` (the default
   ``--train-args``: the checkpoint's physics prior is kept, so ``physics`` on ``OUT/run/model.pt`` is
   MODEL's physics + observer and only the network learns; without ``--no-refit-prior`` the prior is refitted
   on these flights, as a fine-tune does by default); ``--resume`` continues a killed run.

Compare ``closed_loop.py --model OUT/run/model.pt`` (both the physics and the learned planner on the
fine-tuned checkpoint) with the bundled model's table. Nothing here reads the held-out references.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from closed_loop import TUNING, Case  # noqa: E402

from lhdyn_ros import parallel  # noqa: E402

#: seconds of a crashed flight left out before its crash (the diverging part is the plant's, not data)
CRASH_CUT = 0.3

#: the flights: the tuning references, more seeds of their kinds (300s), and two validation flights (400s)
CASES = TUNING + (
    Case("dagger-racetrack-7-gusty", "racetrack:7", 301, "gusty", kind="train"),
    Case("dagger-lemniscate-6-strong", "lemniscate:6", 302, "strong", kind="train"),
    Case("dagger-oscillation-4-gusty", "oscillation:4", 303, "gusty", noise=2.0, kind="train"),
    Case("dagger-parabola-2-calm", "parabola:2", 304, "none", kind="train"),
    Case("dagger-valid-racetrack-6-steady", "racetrack:6", 401, "steady", kind="valid"),
    Case("dagger-valid-lemniscate-4-gusty", "lemniscate:4", 402, "gusty", kind="valid"),
)

#: the kinds of :data:`CASES`' extra training flights (``--extra N``: seeds 310, 311, ...), cycled
EXTRA_KINDS = (("racetrack", 7.0, "gusty", 1.0), ("lemniscate", 6.0, "strong", 1.0), ("oscillation", 4.0, "gusty", 2.0),
               ("parabola", 2.0, "none", 1.0), ("racetrack", 5.0, "steady", 1.0), ("circle", 3.0, "strong", 1.0))


#: the kinds of the slow training flights (``--slow N``: seeds 330, 331, ...), cycled: 0.3-2.5 m/s, climbing and
#: descending (parabola, minsnap) in every wind; the other flights are mostly 5-8 m/s, and a planner's model
#: fine-tuned on those alone forecasts gentle flight worse than the physics prior it started from
SLOW_KINDS = (("parabola", 1.5, "gusty", 1.0), ("minsnap", 2.0, "strong", 1.0), ("circle", 1.5, "gusty", 1.0),
              ("lemniscate", 2.5, "strong", 1.0), ("minsnap", 1.5, "gusty", 1.0), ("hover", 0.3, "strong", 1.0),
              ("parabola", 2.5, "steady", 1.0), ("oscillation", 2.0, "strong", 1.0), ("minsnap", 2.5, "none", 1.0),
              ("circle", 1.0, "steady", 1.0), ("lemniscate", 1.5, "gusty", 1.0), ("parabola", 1.0, "strong", 1.0))


#: the kinds of the fast training flights (``--fast N``: seeds 350, 351, ...), cycled: the 7-8 m/s racetracks
#: and lemniscates in wind, the planner's most aggressive flights, which the extra flights reach at 7 m/s only
FAST_KINDS = (("racetrack", 8.0, "gusty", 1.0), ("lemniscate", 7.0, "strong", 1.0), ("racetrack", 8.0, "steady", 1.0),
              ("lemniscate", 8.0, "gusty", 1.0))


#: the first seed of the extra, the slow and the fast flights
EXTRA_SEED, SLOW_SEED, FAST_SEED = 310, 330, 350
#: the groups of more training flights (``--extra``, ``--slow``, ``--fast``): label, kinds, first seed, in seed
#: order; a group flown with the next may hold at most as many flights as seeds lie before the next one's first
GROUPS = (("extra", EXTRA_KINDS, EXTRA_SEED), ("slow", SLOW_KINDS, SLOW_SEED), ("fast", FAST_KINDS, FAST_SEED))


def extra_cases(n: int, kinds=EXTRA_KINDS, label: str = "extra", first_seed: int = EXTRA_SEED) -> tuple:
    """``n`` more training flights of ``kinds`` (default :data:`EXTRA_KINDS`), seeds ``first_seed`` on (none
    of the held-out seeds 201-209)."""
    out = []
    for i in range(n):
        family, speed, wind, noise = kinds[i % len(kinds)]
        out.append(Case(f"dagger-{label}-{i}-{family}-{speed:g}-{wind}", f"{family}:{speed:g}", first_seed + i, wind,
                        noise=noise, kind="train"))
    return tuple(out)


def fly_one(args) -> str:
    """Fly one case with the planner and save its measured rows (t + 17 columns) as OUT/flights/NAME.npy."""
    case, controller, model, out, overrides, dither, warmup_by = args
    path = out / "flights" / f"{case.name}.npy"
    if path.exists():
        return f"{case.name}: exists"
    import torch

    torch.set_num_threads(1)
    from lhdyn_ros import files
    from lhdyn_ros.planning import fly as flymod
    from lhdyn_ros.planning.mpc import PlannerConfig

    reference = flymod.load_reference(case.reference, case.seed, case.seconds)
    planner = flymod.make_planner(controller, model, case.vehicle, PlannerConfig(**overrides))
    r = flymod.fly(reference, controller, planner, case.vehicle, case.wind, case.noise, case.seed, case.seconds,
                   model=model, keep_rows=True, dither=dither, warmup_by=warmup_by)
    flight = flymod.as_flight(r, case.name, crash_cut=CRASH_CUT)
    files.write_atomic(path, lambda p: _save(p, flight.data))
    return f"{case.name:<34} {flymod.line(r)}; {len(flight)} rows kept"


def _save(path, array) -> None:
    with open(path, "wb") as fh:
        np.save(fh, array, allow_pickle=False)


def main(argv=None) -> int:
    from lhdyn_ros.planning.fly import WARMUP_BY

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="directory: flights/, dataset/, run/ (resumable)")
    ap.add_argument("--init", default="bundled", help="checkpoint to fly and fine-tune (default: the bundled one)")
    ap.add_argument("--controller", default="learned", choices=("learned", "physics", "nominal"),
                    help="whose planner flies the data (default learned: on-policy)")
    ap.add_argument("--iterations", type=int, default=300, help="fine-tuning iterations (default 300)")
    ap.add_argument("--batch", type=int, default=256, help="windows per iteration (default 256)")
    ap.add_argument("--train-args", default="--parametrisation bundled --eval-every 100 --no-refit-prior",
                    help="more lhdyn train options")
    ap.add_argument("--planner", action="append", default=[], metavar="FIELD=VALUE",
                    help="a PlannerConfig override of the planner that flies (repeat), e.g. w_max_rate=0")
    ap.add_argument("--jobs", type=int, default=1, help="flights side by side on a local Ray of N CPUs (default 1)")
    ap.add_argument("--dither", type=float, default=0.0, metavar="S",
                    help="fly with a random offset per rotor, N(0, S) rad/s, on each plan's commands (fly --dither)")
    ap.add_argument("--warmup-by", default="se3", choices=WARMUP_BY,
                    help="who flies each flight's 0.2 s warm-up (lhdyn fly --warmup-by; default se3; oracle-wind: "
                         "the start closed_loop.py's benchmarks take over from)")
    ap.add_argument("--extra", type=int, default=0, metavar="N", help="N more training flights (extra_cases)")
    ap.add_argument("--slow", type=int, default=0, metavar="N", help="N more slow training flights (SLOW_KINDS)")
    ap.add_argument("--fast", type=int, default=0, metavar="N", help="N more fast training flights (FAST_KINDS)")
    ap.add_argument("--vehicle", default=None, help="fly every flight with this vehicle preset instead of the "
                                                   "cases' own (hummingbird); --init a model of that vehicle")
    ap.add_argument("--aggregate", action="append", default=[], metavar="DATASET",
                    help="an earlier round's dataset whose flights join this round's (repeat): DAgger's aggregation")
    args = ap.parse_args(argv)
    from closed_loop import planner_overrides

    overrides = planner_overrides(ap, args.planner)

    from lhdyn_ros.data.flight import Flight, write_dataset

    out = Path(args.out)
    (out / "flights").mkdir(parents=True, exist_ok=True)
    model = None if args.init == "bundled" else args.init
    counts = {label: getattr(args, label) for label, _, _ in GROUPS}
    for (a, _, first_a), (b, _, first_b) in zip(GROUPS, GROUPS[1:]):
        if counts[b] and counts[a] > first_b - first_a:
            ap.error(f"--{a} {counts[a]} with --{b}: the {a} flights' seeds would reach the {b} ones' "
                     f"({first_b}); at most {first_b - first_a}")
    cases = CASES + sum((extra_cases(counts[label], kinds, label, first) for label, kinds, first in GROUPS), ())
    if args.vehicle:
        cases = tuple(dataclasses.replace(c, vehicle=args.vehicle) for c in cases)
    jobs = [(c, args.controller, model, out, overrides, args.dither, args.warmup_by) for c in cases]
    for line in parallel.run(fly_one, jobs, args.jobs):
        print(line, flush=True)

    dataset = out / "dataset"
    if not (dataset / "dataset.json").exists():
        from lhdyn_ros.data.flight import Dataset

        flights = [dataclasses.replace(f, name=f"round{i}-{f.name}") for i, d in enumerate(args.aggregate)
                   for f in Dataset.open(d).flights(mmap=False) if f.split in ("train", "valid")]
        for c in cases:
            data = np.load(out / "flights" / f"{c.name}.npy")
            if len(data) < 100:
                print(f"dagger: {c.name} left out ({len(data)} rows)", file=sys.stderr)
                continue
            flights.append(Flight(c.name, data, split="valid" if c.kind == "valid" else "train",
                                  meta={"source": "closed loop", "controller": args.controller,
                                        "reference": c.reference, "seed": c.seed, "wind": c.wind,
                                        "noise": c.noise, "vehicle": c.vehicle, "warmup_by": args.warmup_by}))
        write_dataset(dataset, flights, 100.0, extra={"dagger": {"init": args.init, "controller": args.controller,
                                                               "planner": overrides, "dither": args.dither,
                                                               "warmup_by": args.warmup_by,
                                                               "vehicle": args.vehicle or Case.vehicle}})
        print(f"dagger: wrote {dataset} ({len(flights)} flights)")
    cmd = [str(Path(sys.executable).parent / "lhdyn"), "train", "--dataset", str(dataset), "--out", str(out / "run"),
           "--init", args.init, "--iterations", str(args.iterations), "--batch", str(args.batch), "--threads", "1",
           "--quiet", *args.train_args.split()]
    if (out / "run" / "last.pt").exists():
        cmd.append("--resume")
    print("dagger:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    hist = json.loads((out / "run" / "history.json").read_text())
    for h in hist["history"]:
        print(f"  step {h['step']:>4}: valid loss {h['loss']:.3f}, dv {h['dv']:.4f}, dw {h['dw']:.4f}, "
              f"dq {h['dq']:.4f}")
    print(f"dagger: {out / 'run' / 'model.pt'} (best valid loss {hist['best_val_loss']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
