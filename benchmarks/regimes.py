"""Regime benchmark: test sets by regime, training sets, and every model against every baseline per flight.

    python benchmarks/regimes.py build --out DATA [--jobs 2]
    python benchmarks/regimes.py run --out DATA --model A.pt [--label A] ... --fit train-mixture \
        [--json OUT.json] [--markdown OUT.md] [--summary OUT.md] [--stride 2]
    python benchmarks/regimes.py render OUT.json [--markdown OUT.md] [--summary OUT.md]

``build`` simulates (``lhdyn simulate``) and converts (``lhdyn bag2dataset``) each set below into
``DATA/sim/NAME`` and ``DATA/ds/NAME``; a set whose dataset exists is skipped, so a killed build resumes.
Test sets (every flight in the ``test`` split), one per regime of :data:`lhdyn_ros.data.simulate.REGIMES`:
calm, gusty, noisy, slow, fast, heavy, light, unseen-shape (the spiral family, never trained on) and
unseen-vehicle (the ``large`` preset, never trained on). Training sets: ``train-mixture`` (every training
regime) and ``train-large`` (45 min of the unseen vehicle, 30 of them in ``train``, for fine-tuning and the
data-efficiency study).

``run`` evaluates the models on every test set (``lhdyn evaluate``, coupled protocol, 60 steps) with the
constant-velocity baseline and the physics model fitted on the ``train`` split of ``--fit``, and marks per
flight whether each model is no worse than the best baseline on δv, δω, δq and δp@60.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: name -> (regime, minutes, flight seconds, seed, all flights in the test split)
SETS = {
    "calm": ("calm", 1.0, 20.0, 101, True),
    "gusty": ("gusty", 1.0, 20.0, 102, True),
    "noisy": ("noisy", 1.0, 20.0, 103, True),
    "slow": ("slow", 1.0, 20.0, 104, True),
    "fast": ("fast", 1.0, 20.0, 105, True),
    "heavy": ("heavy", 1.0, 20.0, 106, True),
    "light": ("light", 1.0, 20.0, 107, True),
    "unseen-shape": ("unseen-shape", 1.0, 20.0, 108, True),
    "unseen-vehicle": ("unseen-vehicle", 1.0, 20.0, 109, True),
    "train-mixture": ("mixture", 30.0, 30.0, 5, False),
    "train-large": ("unseen-vehicle", 45.0, 30.0, 7, False),  # 30 min of it in the train split
}
TEST_SETS = [k for k, v in SETS.items() if v[4]]


def build(out: Path, jobs: int, names=None) -> None:
    from lhdyn_ros import cli
    from lhdyn_ros.data import simulate

    for name in names or SETS:
        regime, minutes, seconds, seed, test_only = SETS[name]
        sim, ds = out / "sim" / name, out / "ds" / name
        if (ds / "dataset.json").is_file():
            print(f"{name}: {ds} exists, skipped", flush=True)
            continue
        if not (sim / "manifest.json").is_file():
            simulate.simulate(sim, minutes, seed, ("mcap",), seconds, jobs, progress=False, regime=regime)
        args = ["bag2dataset", str(sim), "-o", str(ds), "--quiet"] + (["--split", "test"] if test_only else [])
        if cli.main(args) != 0:
            raise SystemExit(f"regimes: converting {sim} failed")
        print(f"{name}: {ds}", flush=True)


def run(out: Path, models, labels, fit: str, stride: int, threads: int) -> dict:
    import torch

    from lhdyn_ros import evaluate
    from lhdyn_ros.data.flight import Dataset

    torch.set_num_threads(threads)
    fit_ds = Dataset.open(out / "ds" / fit)
    results = {}
    for name in TEST_SETS:
        ds = Dataset.open(out / "ds" / name)
        cands = evaluate.load_candidates(models, labels, ["coupled"], evaluate.BASELINES, ds, fit_dataset=fit_ds)
        res = evaluate.evaluate(ds, cands, evaluate.EvalConfig(stride=stride), progress=False)
        results[name] = res
        counts = res["verdict"]["worse_flights"]
        print(f"{name}: " + "; ".join(f"{c['label']} worse than the best baseline on {n} of "
                                      f"{len(res['flights'])} flights" for c, n in zip(res["candidates"], counts)
                                      if c["model"]), flush=True)
    return results


def markdown(results: dict, fit: str, summary_only: bool = False) -> str:
    """One row per (regime, flight): each model's δv, δq, δp@60, marked where a baseline does better; then
    the count of such flights per model and the overall errors per regime (``summary_only``: those two)."""
    from lhdyn_ros.evaluate import VERDICT_METRICS

    first = next(iter(results.values()))
    labels = [c["label"] for c in first["candidates"]]
    lines = [f"Coupled 60-step forecasts per test flight; physics fitted on `{fit}`. δv [m²/s²], δq [rad], "
             "δp@60 [m]. `*` marks a model cell where the best baseline (constant velocity, nominal physics or "
             "physics + observer) does better on that metric; a model is 'no worse' on a flight when none of "
             f"{', '.join(VERDICT_METRICS)} is marked.", "",
             "| regime | flight | v_mean | " + " | ".join(f"{l} δv / δq / δp@60" for l in labels) + " |",
             "|" + "---|" * (3 + len(labels))]
    worse = {l: 0 for l in labels}
    n_flights = 0
    for name, res in results.items():
        for r in res["flights"]:
            n_flights += 1
            cells = []
            for c, x, mark in zip(res["candidates"], r["results"], r["worse_than_baseline"]):
                m = {k: ("*" if k in (mark or []) else "") for k in ("dv", "dw", "dq", "dp_final")}
                cells.append(f"{x['dv']:.4f}{m['dv']} / {x['dq']:.4f}{m['dq']} / {x['dp_final']:.3f}{m['dp_final']}")
                if mark:
                    worse[c["label"]] += 1
            lines.append(f"| {name} | {r['flight']} | {r['mean_speed']:.2f} | " + " | ".join(cells) + " |")
    if summary_only:
        lines = [f"Coupled 60-step forecasts, physics fitted on `{fit}`; per-flight table: the full markdown of "
                 "`benchmarks/regimes.py run`."]
    plain = [c["label"] for c in first["candidates"] if not c["model"] and c["label"] != OBSERVER_LABEL]
    worse_plain = count_worse(results, plain)
    worse_plain_pos = count_worse(results, plain, FORECAST_METRICS)
    lines += ["", "| model | flights worse than the best baseline on any metric | ... than constant velocity "
              "or nominal physics | ... than those two on δv, δq or δp@60 |", "|---|---|---|---|"]
    for c in first["candidates"]:
        if c["model"]:
            lines.append(f"| {c['label']} | {worse[c['label']]} of {n_flights} | "
                         f"{worse_plain[c['label']]} of {n_flights} | {worse_plain_pos[c['label']]} of {n_flights} |")
    lines += ["", "Overall per regime (all windows):", "",
              "| regime | " + " | ".join(f"{l} δv / δq / δp@60" for l in labels) + " |",
              "|" + "---|" * (1 + len(labels))]
    for name, res in results.items():
        cells = [f"{x['dv']:.4f} / {x['dq']:.4f} / {x['dp_final']:.3f}" for x in res["overall"]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    pooled = [pool([res["overall"][i] for res in results.values()]) for i in range(len(labels))]
    lines.append("| **all regimes** | " + " | ".join(f"{x['dv']:.4f} / {x['dq']:.4f} / {x['dp_final']:.3f}"
                                                   for x in pooled) + " |")
    return "\n".join(lines) + "\n"


OBSERVER_LABEL = "physics + observer"
#: the metrics of a forecast's velocity, attitude and position (the verdict's less δω)
FORECAST_METRICS = ("dv", "dq", "dp_final")


def count_worse(results: dict, baseline_labels: list, metrics=None) -> dict:
    """Per model label: the flights on which one of ``baseline_labels`` does better on a verdict metric
    (:func:`lhdyn_ros.evaluate.worse_metrics`), or on one of ``metrics`` when given."""
    from lhdyn_ros.evaluate import worse_metrics

    out = {}
    for res in results.values():
        learned = [bool(c["model"]) for c in res["candidates"]]
        baseline = [c["label"] in baseline_labels for c in res["candidates"]]
        for r in res["flights"]:
            for c, marks in zip(res["candidates"], worse_metrics(r["results"], learned, baseline)):
                if marks is not None:
                    marks = [m for m in marks if metrics is None or m in metrics]
                    out[c["label"]] = out.get(c["label"], 0) + bool(marks)
    return out


def pool(overall: list) -> dict:
    """Window-weighted means of per-regime overall metrics: the metrics over all windows of all regimes."""
    from lhdyn_ros.evaluate import VERDICT_METRICS

    n = sum(o["windows"] for o in overall)
    return {k: sum(o[k] * o["windows"] for o in overall) / n for k in VERDICT_METRICS}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--out", required=True)
    b.add_argument("--jobs", type=int, default=2)
    b.add_argument("--only", nargs="*", choices=tuple(SETS), help="build only these sets")
    r = sub.add_parser("run")
    r.add_argument("--out", required=True)
    r.add_argument("--model", action="append", required=True)
    r.add_argument("--label", action="append")
    r.add_argument("--fit", default="train-mixture", help="dataset (a set name) the physics model is fitted on")
    r.add_argument("--stride", type=int, default=2)
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--json")
    r.add_argument("--markdown")
    r.add_argument("--summary", help="also write the summary tables alone (counts, overall per regime) here")
    t = sub.add_parser("render", help="the tables again from a run's --json (no evaluation)")
    t.add_argument("json_in", metavar="RUN.json")
    t.add_argument("--fit", default="train-mixture", help="the --fit of that run (named in the table)")
    t.add_argument("--markdown")
    t.add_argument("--summary")
    a = p.parse_args(argv)
    if a.cmd == "build":
        build(Path(a.out), a.jobs, a.only)
        return 0
    if a.cmd == "render":
        a.json = None
        results = json.loads(Path(a.json_in).read_text())
    else:
        results = run(Path(a.out), a.model, a.label, a.fit, a.stride, a.threads)
    from lhdyn_ros import files
    from lhdyn_ros.tools import results as report

    report.publish(markdown(results, a.fit), a.markdown)
    if a.summary:
        files.write_text(a.summary, markdown(results, a.fit, summary_only=True))
    if a.json:
        slim = {k: {kk: vv for kk, vv in v.items() if kk != "example"} for k, v in results.items()}
        for v in slim.values():  # per-step curves stay out: the table's numbers are what is kept
            for x in v["overall"] + [r for f in v["flights"] for r in f["results"]]:
                x.pop("per_step", None)
        files.write_json(a.json, slim, indent=1, allow_nan=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
