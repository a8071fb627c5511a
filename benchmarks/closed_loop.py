"""Closed-loop comparison in RotorPy (lockstep): SE(3) alone against the same planner on three models.

    python benchmarks/closed_loop.py --out out/closed_loop --markdown docs/results/closed_loop.md \\
        --plots docs/results/closed_loop                     # the held-out set (below), 4 controllers each
    python benchmarks/closed_loop.py --set tuning --out out/tuning      # the set the planner was tuned on
    python benchmarks/closed_loop.py --reference my.csv --wind gusty --out out/mine   # someone else's file

Controllers: (a) ``se3``, RotorPy's geometric controller alone; (b) ``nominal``, (c) ``physics``, (d)
``learned``: :class:`lhdyn_ros.planning.mpc.Planner` with the same settings and budget, only the dynamics
differ (:mod:`lhdyn_ros.planning.dynamics`); (e) ``oracle`` and (f) ``oracle-wind``: the same planner on the
simulator's own physics (:mod:`lhdyn_ros.planning.oracle`), from the same measured state, without and with
the wind at the plan's start: the bound of what a better model can give this planner; (g)
``physics-known-disturbance`` and (h) ``learned-known-disturbance``: (c) and (d) told the plant's current
disturbance instead of their observer's estimate (:mod:`lhdyn_ros.planning.known_disturbance`; not flown
unless asked for: minutes per flight). Each flight is one ``lhdyn fly`` run
(:func:`lhdyn_ros.planning.fly.fly`) whose result is written to ``OUT/NAME__CONTROLLER.json`` atomically; a
flight whose file exists is not flown again, so a killed run resumes. The table: per reference and pooled
(RMSE over all samples of all references, max error, crashes, control effort, planning time p50/p99).
Plots: ``PREFIX_paths.png`` (top view of the flown paths per reference) and ``PREFIX_error.png``
(position error over time).

Nothing was tuned on :data:`HELDOUT`; the planner's settings were chosen on :data:`TUNING` only, and a
fine-tuned checkpoint is chosen on :data:`VALIDATION` (``--set validation``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lhdyn_ros import parallel  # noqa: E402
from lhdyn_ros.planning.dynamics import BOUNDS, KNOWN_DISTURBANCE  # noqa: E402
from lhdyn_ros.planning.fly import CONTROLLERS  # noqa: E402

#: what a run flies without --controllers: all but the known-disturbance bounds (minutes per flight)
DEFAULT_CONTROLLERS = tuple(c for c in CONTROLLERS if c not in KNOWN_DISTURBANCE)

LABELS = {"se3": "(a) SE(3) alone", "nominal": "(b) planner, nominal model",
          "physics": "(c) planner, fitted physics + observer", "learned": "(d) planner, learned model",
          "oracle": "(e) planner, oracle: the simulator's physics", "oracle-wind": "(f) oracle + the current wind",
          "physics-known-disturbance": "(g) fitted physics + the current disturbance",
          "learned-known-disturbance": "(h) learned + the current disturbance"}
SHORT = {"oracle": "Oracle (the simulator's physics, no wind)", "oracle-wind": "Oracle + the current wind",
         "physics-known-disturbance": "Fitted physics + the current disturbance",
         "learned-known-disturbance": "Learned + the current disturbance"}


@dataclass(frozen=True)
class Case:
    """One reference flight: ``reference`` as ``lhdyn fly --reference`` takes it, and its conditions."""

    name: str
    reference: str
    seed: int
    wind: str = "none"
    noise: float = 1.0
    vehicle: str = "hummingbird"
    seconds: float = 10.0
    model: str | None = None  # checkpoint for physics and learned (None: the bundled one)
    kind: str = ""            # aggressive, windy, unseen shape, ... (for the bars)
    replicate: int = 0        # > 0: the same reference flown again with other wind gusts and noise


#: a case's model that stands for ``--finetuned PATH`` (a model fine-tuned on the case's vehicle); such cases
#: are left out without it
FINETUNED = "finetuned"

#: the set the planner's settings were chosen on (seeds and shapes unlike the held-out ones)
TUNING = (
    Case("tune-lemniscate-5-gusty", "lemniscate:5", 101, "gusty", kind="tuning"),
    Case("tune-racetrack-5-steady", "racetrack:5", 102, "steady", kind="tuning"),
    Case("tune-circle-3-strong", "circle:3", 103, "strong", kind="tuning"),
    Case("tune-minsnap-3-calm", "minsnap:3", 104, "none", kind="tuning"),
)

#: the held-out set: nothing was tuned on it
HELDOUT = (
    Case("racetrack-6-calm", "racetrack:6", 201, "none", kind="aggressive"),
    Case("racetrack-8-gusty", "racetrack:8", 202, "gusty", kind="aggressive, windy"),
    Case("lemniscate-4-steady", "lemniscate:4", 203, "steady", kind="windy"),
    Case("lemniscate-7-strong", "lemniscate:7", 204, "strong", kind="aggressive, windy"),
    Case("spiral-3-gusty", "spiral:3", 205, "gusty", kind="unseen shape, windy"),
    Case("circle-2-strong", "circle:2", 206, "strong", kind="windy"),
    Case("oscillation-5-noisy", "oscillation:5", 207, "gusty", noise=3.0, kind="aggressive, noisy"),
    Case("parabola-3-calm", "parabola:3", 208, "none", kind="calm"),
    Case("large-lemniscate-3-gusty", "lemniscate:3", 209, "gusty", vehicle="large", model=FINETUNED,
         kind="unseen vehicle, fine-tuned model"),
)
#: the set a fine-tuned checkpoint is chosen on (its flights are never trained on; seeds of neither set above)
VALIDATION = (
    Case("valid-racetrack-7-gusty", "racetrack:7", 501, "gusty", kind="validation"),
    Case("valid-lemniscate-5-strong", "lemniscate:5", 502, "strong", kind="validation"),
    Case("valid-circle-3-gusty", "circle:3", 503, "gusty", kind="validation"),
    Case("valid-oscillation-4-steady", "oscillation:4", 504, "steady", noise=2.0, kind="validation"),
    Case("valid-parabola-2-calm", "parabola:2", 505, "none", kind="validation"),
    Case("valid-spiral-2-strong", "spiral:2", 506, "strong", kind="validation"),
    Case("valid-racetrack-8-gusty", "racetrack:8", 507, "gusty", kind="validation, aggressive"),
    Case("valid-lemniscate-7-strong", "lemniscate:7", 508, "strong", kind="validation, aggressive"),
)
SETS = {"heldout": HELDOUT, "tuning": TUNING, "validation": VALIDATION}


#: a replicate's wind and noise seed: the case's seed + this times the replicate's number
REPLICATE_SEED = 1000
#: a replicate's name: its case's, this mark and the replicate's number (``racetrack-6-calm~2``)
REPLICATE_MARK = "~"


def replicates(cases, n: int) -> tuple:
    """Each case, then its replicates 1 .. n-1 (the same reference; wind gusts and noise drawn anew)."""
    return tuple(Case(**{**c.__dict__, "name": f"{c.name}{REPLICATE_MARK}{i}" if i else c.name, "replicate": i})
                 for c in cases for i in range(n))


def reference_name(name: str) -> str:
    """The name of the case a replicate (:func:`replicates`) was drawn from; a case's own name unchanged."""
    return name.split(REPLICATE_MARK)[0]


def result_path(out_dir: Path, case: Case, controller: str) -> Path:
    """The file of ``case`` flown by ``controller`` in a run's ``--out`` directory."""
    return Path(out_dir) / f"{case.name}__{controller}.json"


def fly_case(case: Case, controller: str, out_dir: Path, planner_overrides: dict, rate: float = 50.0,
             warmup_by: str = "oracle-wind") -> dict:
    """Fly ``case`` with ``controller`` unless its result file exists; returns the result."""
    from lhdyn_ros.planning import fly as flymod
    from lhdyn_ros.planning.mpc import PlannerConfig

    path = result_path(out_dir, case, controller)
    if path.exists():
        return json.loads(path.read_text())
    import torch

    torch.set_num_threads(1)
    reference = flymod.load_reference(case.reference, case.seed, case.seconds)
    planner = None
    if controller != "se3":
        planner = flymod.make_planner(controller, case.model, case.vehicle, PlannerConfig(**planner_overrides))
    start = time.perf_counter()
    result = flymod.fly(reference, controller, planner, case.vehicle, case.wind, case.noise,
                        case.seed + REPLICATE_SEED * case.replicate, case.seconds, rate=rate, warmup_by=warmup_by)
    result.update({"case": case.name, "kind": case.kind, "wall_s": time.perf_counter() - start,
                   "reference_spec": case.reference})
    flymod.write_json(path, result)
    result["flown_now"] = True
    return result


def _fly_star(args):
    return fly_case(*args)


# ------------------------------------------------------------------------------------------------ table
def pooled(results: list) -> dict:
    """RMSE over every sample of every flight, the largest error, crashes, mean effort, planning times."""
    sq, n = 0.0, 0
    for r in results:
        k = max(1, round((r["flown_s"] - r["warmup_s"]) / 0.01))
        sq += r["rmse_m"] ** 2 * k
        n += k
    ms50 = [r["plan_ms_p50"] for r in results if r["plans"]]
    ms99 = [r["plan_ms_p99"] for r in results if r["plans"]]
    return {"rmse_m": float(np.sqrt(sq / max(n, 1))), "max_error_m": max(r["max_error_m"] for r in results),
            "crashes": sum(r["crashed"] for r in results),
            "effort_rad_s": float(np.mean([r["effort_rad_s"] for r in results])),
            "plan_ms_p50": float(np.median(ms50)) if ms50 else 0.0, "plan_ms_p99": max(ms99) if ms99 else 0.0}


#: how much larger a position RMSE must be to count as worse, m (one flight, or a reference's draws pooled)
WORSE_BY_M = 1e-3


def _worse(rmse_a: float, rmse_b: float, crashes_a: int, crashes_b: int) -> bool:
    """Whether ``a`` did worse than ``b``: RMSE larger by more than :data:`WORSE_BY_M`, or more crashes."""
    return rmse_a > rmse_b + WORSE_BY_M or crashes_a > crashes_b


#: the start transient, s: the pooled RMSE is also given from this time on (see :func:`settled`)
SETTLED_S = 1.5


def settled(results: list, after: float = SETTLED_S, before: float = np.inf) -> float:
    """RMSE over every sample from ``after`` s on (and before ``before`` s) of every flight (the flown path's
    ``t``, ``p``, ``p_ref``): the tracking once the start (SE(3)'s warm-up lag and the first plans' catching
    up) is over; ``start`` is the other part."""
    sq, n = 0.0, 0
    for r in results:
        t = np.asarray(r["t"])
        e = np.linalg.norm(np.asarray(r["p"]) - np.asarray(r["p_ref"]), axis=1)[(t >= after) & (t < before)]
        sq, n = sq + float(np.sum(e * e)), n + len(e)
    return float(np.sqrt(sq / n)) if n else float("nan")


def _m(x: float) -> str:
    """A pooled RMSE cell, m; "–" where no flight lasted that long."""
    return f"{x:.3f}" if np.isfinite(x) else "–"


def start(results: list) -> float:
    """RMSE over the samples after the warm-up and before :data:`SETTLED_S` of every flight."""
    return settled(results, after=min(r["warmup_s"] for r in results), before=SETTLED_S)


def markdown(cases, table: dict, controllers, title: str) -> str:
    """Per reference and pooled: RMSE / max error (m), crashes, effort (rad/s), plan ms p50 / p99."""
    lines = [title, "",
             "| reference | conditions | " + " | ".join(LABELS[c] for c in controllers) + " |",
             "|---|---|" + "---|" * len(controllers)]
    for case in cases:
        cells = []
        for c in controllers:
            r = table.get((case.name, c))
            if r is None:
                cells.append("not flown")
                continue
            text = f"{r['rmse_m']:.3f} / {r['max_error_m']:.2f}"
            if r["crashed"]:
                text += f" **crashed at {r['flown_s']:.1f} s**"
            cells.append(text)
        cond = f"{case.wind} wind, noise x{case.noise:g}"
        if case.vehicle != "hummingbird":
            cond += f", {case.vehicle}"
        lines.append(f"| {case.name} ({case.reference}) | {cond} | " + " | ".join(cells) + " |")
    # pooled over the references every controller flew to the end: a crash cuts a flight short, and its
    # few samples would weigh less than a whole flight's
    common = [case for case in cases if all((case.name, c) in table and not table[(case.name, c)]["crashed"]
                                            for c in controllers)]
    pools = {}
    for c in controllers:
        rs = [table[(case.name, c)] for case in common]
        if rs:
            pools[c] = pooled(rs)
            pools[c]["settled_m"] = settled(rs)
            pools[c]["start_m"] = start(rs)
            pools[c]["crashes"] = sum(table[(case.name, c)]["crashed"] for case in cases if (case.name, c) in table)
    lines.append(f"| **pooled RMSE / max error** ({len(common)} of {len(cases)} references: those no controller "
                 "crashed on) | | " + " | ".join(
        f"**{pools[c]['rmse_m']:.3f}** / {pools[c]['max_error_m']:.2f}" if c in pools else ""
        for c in controllers) + " |")
    lines.append(f"| pooled RMSE from {SETTLED_S:g} s on (the start left out) | | " + " | ".join(
        _m(pools[c]['settled_m']) if c in pools else "" for c in controllers) + " |")
    lines.append(f"| pooled RMSE before {SETTLED_S:g} s (the start) | | " + " | ".join(
        _m(pools[c]['start_m']) if c in pools else "" for c in controllers) + " |")
    lines.append("| crashes | | " + " | ".join(str(pools[c]["crashes"]) if c in pools else ""
                                              for c in controllers) + " |")
    lines.append("| effort, RMS rad/s from hover | | " + " | ".join(
        f"{pools[c]['effort_rad_s']:.0f}" if c in pools else "" for c in controllers) + " |")
    lines.append("| plan ms p50 / p99 | | " + " | ".join(
        (f"{pools[c]['plan_ms_p50']:.0f} / {pools[c]['plan_ms_p99']:.0f}" if pools[c]["plan_ms_p50"] else "–")
        if c in pools else "" for c in controllers) + " |")
    lines += _compare(cases, table, pools, "learned", "physics", "Learned against fitted physics + observer")
    lines += _per_reference(cases, table, "learned", "physics", "Learned against fitted physics + observer")
    for bound in BOUNDS:
        lines += _compare(cases, table, pools, bound, "physics",
                          f"{SHORT[bound]} against fitted physics + observer", ranks=False)
    if any(c in BOUNDS for c in pools):
        lines += ["", f"Position RMSE from {SETTLED_S:g} s on per reference, m:", "",
                  "| reference | " + " | ".join(LABELS[c] for c in controllers) + " |",
                  "|---|" + "---|" * len(controllers)]
        for case in cases:
            lines.append(f"| {case.name} | " + " | ".join(
                _m(settled([table[(case.name, c)]])) if (case.name, c) in table else "not flown"
                for c in controllers) + " |")
    return "\n".join(lines) + "\n"


def _compare(cases, table: dict, pools: dict, a: str, b: str, label: str, ranks: bool = True) -> list:
    """One line: controller ``a``'s pooled RMSE against ``b``'s (all, and from :data:`SETTLED_S` on); with
    ``ranks``, the references where ``a`` is worse by more than 1 mm or crashed where ``b`` did not."""
    if a not in pools or b not in pools:
        return []
    gain = 1.0 - pools[a]["rmse_m"] / pools[b]["rmse_m"]
    text = (f"{label}: pooled RMSE {100 * abs(gain):.1f} % {'lower' if gain >= 0 else 'higher'} "
            f"({pools[a]['rmse_m']:.4f} m against {pools[b]['rmse_m']:.4f} m, pooled as above)")
    if ranks:
        worse = [case.name for case in cases if (case.name, a) in table and (case.name, b) in table
                 and _worse(table[(case.name, a)]["rmse_m"], table[(case.name, b)]["rmse_m"],
                            table[(case.name, a)]["crashed"], table[(case.name, b)]["crashed"])]
        text += (f"; worse by more than {1000 * WORSE_BY_M:g} mm, or crashed where it did not, on {len(worse)} of "
                 f"{len(cases)} references" + (f" ({', '.join(worse)})" if worse else ""))
    late = 1.0 - pools[a]["settled_m"] / pools[b]["settled_m"]
    if not np.isfinite(late):  # flights shorter than SETTLED_S
        return ["", text + "."]
    text += (f". From {SETTLED_S:g} s on: {100 * abs(late):.1f} % {'lower' if late >= 0 else 'higher'} "
             f"({pools[a]['settled_m']:.4f} m against {pools[b]['settled_m']:.4f} m).")
    return ["", text]


def _per_reference(cases, table: dict, a: str, b: str, label: str) -> list:
    """With replicates (``NAME~i``): one line, each reference's draws pooled, ``a`` against ``b``: the
    references where ``a`` is worse by more than :data:`WORSE_BY_M` or crashed more often, and by how much
    (mm)."""
    groups: dict = {}
    for case in cases:
        if (case.name, a) in table and (case.name, b) in table:
            groups.setdefault(reference_name(case.name), []).append(case.name)
    draws = max((len(v) for v in groups.values()), default=0)
    if draws < 2:
        return []
    worse = []
    for ref, names in groups.items():
        ra, rb = [table[(n, a)] for n in names], [table[(n, b)] for n in names]
        la, lb = pooled(ra)["rmse_m"], pooled(rb)["rmse_m"]
        if _worse(la, lb, sum(r["crashed"] for r in ra), sum(r["crashed"] for r in rb)):
            worse.append(f"{ref} {1000 * (la - lb):+.1f} mm")
    return ["", f"{label}, each reference's {draws} draws pooled: worse by more than {1000 * WORSE_BY_M:g} mm, or "
                f"crashed more often, on {len(worse)} of {len(groups)} references"
                + (f" ({', '.join(worse)})" if worse else "") + "."]


def plots(cases, table: dict, controllers, prefix: str) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"se3": "tab:gray", "nominal": "tab:orange", "physics": "tab:blue", "learned": "tab:red",
              "oracle": "tab:green", "oracle-wind": "tab:olive", "physics-known-disturbance": "tab:cyan",
              "learned-known-disturbance": "tab:pink"}
    n = len(cases)
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    written = []
    for kind in ("paths", "error"):
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
        for ax, case in zip(axes.flat, cases):
            for c in controllers:
                r = table.get((case.name, c))
                if r is None:
                    continue
                p, pr, t = np.array(r["p"]), np.array(r["p_ref"]), np.array(r["t"])
                if kind == "paths":
                    if c == controllers[0]:
                        ax.plot(pr[:, 0], pr[:, 1], "k--", lw=1.0, label="reference")
                    ax.plot(p[:, 0], p[:, 1], color=colors[c], lw=0.9, label=c)
                else:
                    ax.plot(t, np.linalg.norm(p - pr, axis=1), color=colors[c], lw=0.9, label=c)
            ax.set_title(case.name, fontsize=9)
            if kind == "paths":
                ax.set_aspect("equal", "datalim")
                ax.set_xlabel("x [m]")
                ax.set_ylabel("y [m]")
            else:
                ax.set_yscale("log")
                ax.set_xlabel("t [s]")
                ax.set_ylabel("position error [m]")
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.suptitle("top view of the flown paths" if kind == "paths" else "position error over time")
        fig.tight_layout()
        path = f"{prefix}_{kind}.png"
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def planner_overrides(ap, items) -> dict:
    """``--planner FIELD=VALUE`` items as PlannerConfig keyword arguments (an unknown field is a usage error)."""
    from lhdyn_ros.planning.mpc import PlannerConfig

    overrides, default = {}, PlannerConfig()
    for item in items:
        key, _, value = item.partition("=")
        if key not in PlannerConfig.__dataclass_fields__:
            ap.error(f"--planner {item}: no PlannerConfig field {key!r}")
        kind = type(getattr(default, key))
        overrides[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return overrides


def main(argv=None) -> int:
    from lhdyn_ros.planning.fly import WARMUP_BY

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=tuple(SETS), default="heldout", help="which references (default heldout)")
    ap.add_argument("--reference", action="append",
                    help="fly these instead (a CSV file or family[:speed]; repeat); conditions from the flags below")
    ap.add_argument("--wind", default="none", help="wind of --reference flights (default none)")
    ap.add_argument("--noise", type=float, default=None,
                    help="noise scale: of --reference flights (default 1); given with a set, it replaces each case's")
    ap.add_argument("--vehicle", default="hummingbird", help="vehicle of --reference flights")
    ap.add_argument("--seconds", type=float, default=None, help="flight length (default: each case's; a CSV's own)")
    ap.add_argument("--seed", type=int, default=0, help="seed of --reference flights (default 0)")
    ap.add_argument("--model", default=None,
                    help="checkpoint for physics and learned, or planner: the bundled planner model (default: "
                         "the bundled one; not on the --finetuned case)")
    ap.add_argument("--finetuned", default=None, metavar="MODEL.pt",
                    help="the model fine-tuned on the unseen 'large' vehicle (its held-out case is left out without)")
    ap.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS),
                    help=f"comma list of {', '.join(CONTROLLERS)} (default {', '.join(DEFAULT_CONTROLLERS)})")
    ap.add_argument("--only", default=None, help="comma list of case names to fly")
    ap.add_argument("--planner", action="append", default=[], metavar="FIELD=VALUE",
                    help="a PlannerConfig override (repeat), e.g. horizon=60")
    ap.add_argument("--rate", type=float, default=50.0, help="planning rate, Hz (default 50)")
    ap.add_argument("--out", required=True, help="directory of the per-flight JSON results (resumable)")
    ap.add_argument("--markdown", default=None, help="write the table here")
    ap.add_argument("--plots", default=None, metavar="PREFIX", help="write PREFIX_paths.png and PREFIX_error.png")
    ap.add_argument("--jobs", type=int, default=1, help="flights side by side on a local Ray of N CPUs (default 1)")
    ap.add_argument("--replicates", type=int, default=1, metavar="N",
                    help="fly each reference N times, with other wind gusts and noise (default 1)")
    ap.add_argument("--warmup-by", default="oracle-wind", choices=WARMUP_BY,
                    help="who flies the 0.2 s warm-up of every flight (lhdyn fly --warmup-by; default oracle-wind: "
                         "every controller takes over on the reference)")
    args = ap.parse_args(argv)

    overrides = planner_overrides(ap, args.planner)
    if args.reference:
        cases = tuple(Case(Path(r).stem.replace(":", "-") if r.endswith(".csv") else r.replace(":", "-"), r,
                           args.seed, args.wind, 1.0 if args.noise is None else args.noise, args.vehicle,
                           args.seconds if args.seconds else (None if r.endswith(".csv") else 10.0), args.model,
                           kind="given") for r in args.reference)
    else:
        cases = []
        for c in SETS[args.set]:
            model = c.model if c.model == FINETUNED else (args.model or c.model)
            if model == FINETUNED:
                if not args.finetuned:
                    print(f"closed_loop: {c.name} left out (it needs --finetuned MODEL.pt)", file=sys.stderr)
                    continue
                model = args.finetuned
            noise = c.noise if args.noise is None else args.noise
            cases.append(Case(**{**c.__dict__, "model": model, "seconds": args.seconds or c.seconds,
                                 "noise": noise}))
        cases = tuple(cases)
    if args.only:
        keep = set(args.only.split(","))
        cases = tuple(c for c in cases if c.name in keep)
    cases = replicates(cases, max(1, args.replicates))
    controllers = tuple(c for c in args.controllers.split(",") if c)
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        ap.error(f"--controllers: unknown {', '.join(unknown)} (use {', '.join(CONTROLLERS)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "planner.json").write_text(json.dumps({"overrides": overrides}, indent=1) + "\n")
    jobs = [(case, c, out, overrides, args.rate, args.warmup_by) for case in cases for c in controllers]
    from lhdyn_ros.planning.fly import line

    results = []
    for j, r in zip(jobs, parallel.run(_fly_star, jobs, args.jobs)):  # each flight's line, in the jobs' order
        if r.pop("flown_now", False):
            print(f"{j[0].name:<28} {line(r)} [{r['wall_s']:.0f} s]", flush=True)
        results.append(r)
    table = {(j[0].name, j[1]): r for j, r in zip(jobs, results)}
    which = "given" if args.reference else ("held-out" if args.set == "heldout" else args.set)
    title = (f"Closed loop in RotorPy, lockstep, {which} references. Each cell: position RMSE / max error, m "
             f"(after the 0.2 s warm-up, flown by {args.warmup_by}).")
    from lhdyn_ros.tools import results as report

    report.publish(markdown(cases, table, controllers, title), args.markdown)
    if args.plots:
        for p in plots(cases, table, controllers, args.plots):
            print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
