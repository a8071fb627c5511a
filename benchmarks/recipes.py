"""Which recipe should ``lhdyn train`` use by default? The candidates trained on one data set, scored per regime.

    python benchmarks/recipes.py --work DIR [--iterations 800] [--batch 256] [--stride 2] \
        [--markdown docs/results/recipes.md]

Every step is skipped when its output exists, so a killed run resumes (a killed training run with
``lhdyn train --resume``):

1. ``DIR/sim/NAME``, ``DIR/ds/NAME`` (``lhdyn simulate`` + ``lhdyn bag2dataset``, :data:`SETS`): ``train``,
   10 minutes of the ``mixture`` regime (every training regime: the paper's trajectory families and hover,
   0.3-8 m/s, every wind, 0-2x noise, three vehicles), split by whole flights about 70/15/15; and four test
   sets, the regime benchmark's own (``benchmarks/regimes.py``, the same regime, length and seed): ``calm``
   and ``slow`` (the gentle flights), ``fast`` and ``gusty`` (the aggressive ones), three 20 s flights each.
2. ``DIR/runs/NAME``: ``lhdyn train`` of each :data:`CANDIDATES` on ``train`` with the same iterations,
   batch and seed (seed 0; the two parametrisations' TCNs also seed 1), one torch thread, at low priority
   (``nice -n 15``).
3. Coupled 60-step forecasts (``lhdyn evaluate``'s :func:`lhdyn_ros.evaluate.evaluate`) of every model and
   of the baselines (nominal physics and physics + observer, fitted on the ``train`` split of ``train``) on
   every test set, every ``--stride`` steps; cached in ``DIR/eval/NAME.json``.

Writes ``DIR/recipes.json`` and the generated tables (``--markdown``): pooled over the four test sets,
gentle (calm + slow), aggressive (fast + gusty) and per regime, with each run's training time.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from regimes import SETS as REGIME_SETS  # noqa: E402
from train_runs import lhdyn, train_until  # noqa: E402

GENTLE, AGGRESSIVE = ("calm", "slow"), ("fast", "gusty")
TEST_SETS = GENTLE + AGGRESSIVE
#: name -> (regime, minutes, flight seconds, seed, all flights in the test split): 10 minutes of the mixture,
#: and the regime benchmark's test sets of those names
SETS = {"train": ("mixture", 10.0, 30.0, 5, False), **{name: REGIME_SETS[name] for name in TEST_SETS}}
#: name -> (label, ``lhdyn train`` options beyond the common ones): the two parametrisations, each with
#: the compact TCN (H 20, which sees the last 15 rows: its receptive field) and with an MLP over the whole
#: 20-row history, and two mixes (the paper's model with the physics prior and observer; the bundled model
#: trained as the paper trains: mse loss, attitude not detached, one learning rate)
CANDIDATES = {
    "bundled-tcn": ("bundled, TCN", ("--parametrisation", "bundled")),
    "paper-tcn": ("paper, TCN", ("--parametrisation", "paper")),
    "bundled-mlp": ("bundled, MLP", ("--parametrisation", "bundled", "--encoder", "mlp")),
    "paper-mlp": ("paper, MLP", ("--parametrisation", "paper", "--encoder", "mlp")),
    "paper-prior-observer": ("paper + physics prior + observer",
                             ("--parametrisation", "paper", "--velocity-frame", "body", "--prior", "physics",
                              "--observer")),
    "bundled-paper-training": ("bundled, trained as the paper (mse, not detached, one lr)",
                               ("--parametrisation", "bundled", "--loss", "mse", "--no-detach-attitude",
                                "--out-lr-scale", "1")),
    # the two parametrisations' TCNs again with another seed (initial weights and batches): the spread
    "bundled-tcn-s1": ("bundled, TCN, seed 1", ("--parametrisation", "bundled", "--seed", "1")),
    "paper-tcn-s1": ("paper, TCN, seed 1", ("--parametrisation", "paper", "--seed", "1")),
}
BASELINES = ("physics", "observer")
METRICS = ("dv", "dw", "dq", "dp_final")


def build(work: Path) -> None:
    """Step 1 (each set skipped when its dataset exists)."""
    from lhdyn_ros.data import simulate

    for name, (regime, minutes, seconds, seed, test_only) in SETS.items():
        sim, ds = work / "sim" / name, work / "ds" / name
        if (ds / "dataset.json").is_file():
            continue
        if not (sim / "manifest.json").is_file():
            simulate.simulate(sim, minutes, seed, ("mcap",), seconds, 1, progress=False, regime=regime)
        lhdyn("bag2dataset", sim, "-o", ds, "--quiet", *(["--split", "test"] if test_only else []))
        print(f"recipes: {name}: {ds}", flush=True)


def train_all(work: Path, iterations: int, batch: int) -> dict:
    """Step 2: each candidate trained (or resumed) until it has ``iterations`` steps; their history.json."""
    common = ("--dataset", work / "ds" / "train", "--batch", batch, "--eval-every", max(1, iterations // 4),
              "--valid-windows", 1024)
    return {name: train_until(work / "runs" / name, iterations, (*common, *extra), "recipes")
            for name, (_, extra) in CANDIDATES.items()}


def evaluate_all(work: Path, stride: int) -> dict:
    """Step 3: per test set, every model and baseline (cached per set while the models are the same)."""
    import torch

    from lhdyn_ros import evaluate as ev
    from lhdyn_ros import files
    from lhdyn_ros.data.flight import Dataset

    torch.set_num_threads(1)
    fit = Dataset.open(work / "ds" / "train")
    models = [work / "runs" / n / "model.pt" for n in CANDIDATES]
    labels = [label for label, _ in CANDIDATES.values()]
    key = {"models": [files.file_sha256(m) for m in models], "labels": labels, "stride": stride,
           "baselines": list(BASELINES)}
    out = {}
    for name in TEST_SETS:
        cache = work / "eval" / f"{name}.json"
        if cache.is_file() and json.loads(cache.read_text()).get("key") == key:
            out[name] = json.loads(cache.read_text())["result"]
            continue
        print(f"recipes: evaluating on {name}", flush=True)
        ds = Dataset.open(work / "ds" / name)
        cands = ev.load_candidates(models, labels, ["coupled"], BASELINES, ds, fit_dataset=fit)
        res = ev.evaluate(ds, cands, ev.EvalConfig(stride=stride), progress=False)
        res = {"candidates": [c["label"] for c in res["candidates"]], "overall": res["overall"],
               "flights": [{"flight": f["flight"], "mean_speed": f["mean_speed"]} for f in res["flights"]]}
        files.write_json(cache, ev.json_safe({"key": key, "result": res}))
        out[name] = res
    return out


def pooled(results: dict, names) -> list:
    """Per candidate: the window-weighted means over the test sets ``names`` (the metrics over all their
    windows)."""
    first = results[names[0]]
    out = []
    for i in range(len(first["candidates"])):
        overall = [results[n]["overall"][i] for n in names]
        w = sum(o["windows"] for o in overall)
        out.append({**{k: sum(o[k] * o["windows"] for o in overall) / w for k in METRICS}, "windows": w})
    return out


def markdown(results: dict, histories: dict, iterations: int, batch: int, stride: int, header: str) -> str:
    """The generated tables (docs/results/recipes.md)."""
    labels = results[TEST_SETS[0]]["candidates"]
    groups = {"all four": TEST_SETS, "gentle (calm, slow)": GENTLE, "aggressive (fast, gusty)": AGGRESSIVE}
    groups.update({n: (n,) for n in TEST_SETS})
    table = {g: pooled(results, names) for g, names in groups.items()}
    train_ds = json.loads((Path(results["_work"]) / "ds" / "train" / "dataset.json").read_text())
    splits = {s: sum(1 for f in train_ds["flights"] if f.get("split") == s) for s in ("train", "valid", "test")}
    minutes = {n: histories[n]["seconds"] / 60 for n in CANDIDATES}
    lines = [header, "",
             f"`benchmarks/recipes.py`: every candidate trained on the same 10 simulated minutes (`mixture` regime: "
             f"{splits['train']} train, {splits['valid']} valid flights of 30 s), {iterations} iterations of {batch} "
             f"windows (H 20, U 10, compact sizes, seed 0 unless the row names another, one torch thread), then "
             f"coupled 60-step forecasts every {stride} steps on the regime benchmark's calm, slow, fast and gusty "
             "test sets (three 20 s flights "
             "each). Baselines fitted on the same training flights. δv [m²/s²], δq [rad], δp@60 [m]; the best "
             "learned value of each column in bold.", "",
             "| recipe | all four δv / δq / δp@60 | gentle δv / δq / δp@60 | aggressive δv / δq / δp@60 | "
             "training, min |", "|---|---|---|---|---|"]
    learned = [i for i, lb in enumerate(labels) if lb in {lab for lab, _ in CANDIDATES.values()}]

    def cells(group):
        rows = table[group]
        best = {k: min(rows[i][k] for i in learned) for k in METRICS}
        out = []
        for i, r in enumerate(rows):
            parts = [(f"**{r[k]:.4f}**" if i in learned and r[k] == best[k] else f"{r[k]:.4f}")
                     for k in ("dv", "dq", "dp_final")]
            out.append(" / ".join(parts))
        return out

    cols = [cells(g) for g in ("all four", "gentle (calm, slow)", "aggressive (fast, gusty)")]
    names = list(CANDIDATES)
    for i, lb in enumerate(labels):
        cpu = f"{minutes[names[i]]:.1f}" if i < len(names) else "–"
        lines.append(f"| {lb} | {cols[0][i]} | {cols[1][i]} | {cols[2][i]} | {cpu} |")
    lines += ["", "Training minutes: wall time of one torch thread at `nice -n 15` on this machine beside other "
              "work (a ratio between rows, not a speed).", ""]
    lines += verdict(table, labels)
    lines += ["", "Per regime (δv / δq / δp@60):", "",
              "| recipe | " + " | ".join(TEST_SETS) + " |", "|---|" + "---|" * len(TEST_SETS)]
    per = [cells(n) for n in TEST_SETS]
    for i, lb in enumerate(labels):
        lines.append(f"| {lb} | " + " | ".join(p[i] for p in per) + " |")
    return "\n".join(lines) + "\n"


def verdict(table: dict, labels: list) -> list:
    """Lines: ``lhdyn train``'s default (the TCN of :data:`lhdyn_ros.train.DEFAULT_PARAMETRISATION`) against
    the other parametrisation's TCN, pooled and on the gentle flights, per metric and seed."""
    from lhdyn_ros.train import DEFAULT_PARAMETRISATION

    other = next(p for p in ("bundled", "paper") if p != DEFAULT_PARAMETRISATION)
    out = []
    for tag in ("", "-s1"):
        mine, theirs = (CANDIDATES[f"{p}-tcn{tag}"][0] for p in (DEFAULT_PARAMETRISATION, other))
        for group in ("all four", "gentle (calm, slow)"):
            a, b = (table[group][labels.index(lb)] for lb in (mine, theirs))
            cells = [f"{name} {a[k]:.4f} against {b[k]:.4f}: {'no worse' if a[k] <= b[k] else 'WORSE'}"
                     for k, name in (("dv", "δv"), ("dq", "δq"), ("dp_final", "δp@60"))]
            out.append(f"- the default recipe (`{mine}`, `lhdyn train` with no flag) against `{theirs}`, {group}: "
                       + "; ".join(cells))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True, help="working directory (data, runs, evaluation cache)")
    p.add_argument("--iterations", type=int, default=800)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--stride", type=int, default=2)
    p.add_argument("--markdown", help="write the tables here (docs/results/recipes.md)")
    p.add_argument("--only-build", action="store_true", help="step 1 only")
    a = p.parse_args(argv)
    work = Path(a.work)
    build(work)
    if a.only_build:
        return 0
    histories = train_all(work, a.iterations, a.batch)
    results = evaluate_all(work, a.stride)
    from lhdyn_ros import files
    from lhdyn_ros.tools import results as log

    files.write_json(work / "recipes.json", {"results": results, "iterations": a.iterations, "batch": a.batch,
                                              "stride": a.stride,
                                              "training_s": {n: h["seconds"] for n, h in histories.items()}})
    log.publish(markdown({**results, "_work": str(work)}, histories, a.iterations, a.batch, a.stride, log.header()),
                a.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
