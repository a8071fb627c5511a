"""A 50 Hz log: train at its rate, or resample it to 100 Hz? Both measured on the same flights.

    python benchmarks/rates.py --work DIR [--minutes 6] [--flight-seconds 30] [--seed 11] [--jobs 1] \
        [--iterations 300] [--repeats 1] [--markdown docs/results/rates.md]

Every step is skipped when its output exists, so a killed run resumes (a killed training run with
``lhdyn train --resume``):

1. ``DIR/sim``: ``lhdyn simulate --regime classic`` (RotorPy Hummingbird, gusts; odometry and motor speeds
   at 200 Hz).
2. ``DIR/bags50``: each bag decimated to 50 Hz as a 50 Hz recorder logs it: every 4th message of each topic,
   bytes, stamps and receive times as recorded (:func:`decimate_bag`). No simulate manifest beside them, so
   the splits are ``bag2dataset``'s rule for one's own recordings: whole recordings, about 70/15/15.
3. ``DIR/ds50``, ``DIR/ds100``: ``lhdyn bag2dataset --rate 50`` (every row a recorded sample) and ``--rate
   100`` (the grid is phase-locked to the first odometry stamp: every other row is a recorded sample, the
   rows between are interpolated).
4. ``DIR/runs``: (a) ``50hz``: from scratch at 50 Hz (model dt 0.02 s); (b) ``100hz``: from scratch at 100 Hz;
   (c) ``100hz-bundled``: fine-tuned from the bundled 100 Hz model (``--init bundled`` refuses another step).
   ``--repeats N``: (a) and (b) also with training seeds 1 .. N - 1. All with the bundled model's options
   (:data:`RECIPE`), the same ``--iterations`` and batch (512 windows of H + U = 30 rows each: the same number
   of windows and the same compute per iteration; a 50 Hz window spans twice the time), one torch thread, at
   idle priority (``nice -n 15 chrt -i 0``).
5. Evaluation on the test flights over the same time, 0.6 s: 30 steps at 50 Hz, 60 at 100 Hz, from the same
   forecast origins (every recorded sample where a 20-row history fits at both rates: the last history row is
   a recorded sample at both). Scored against the recorded 50 Hz samples only: a 100 Hz forecast's steps 2,
   4, ..., 60. Its odd steps fall between samples, where the 100 Hz dataset holds interpolations, not
   measurements; the ``all 60 grid rows`` rows score them too, against the interpolations, to show what
   that changes. Baselines: nominal physics and physics + observer, fitted on the train split at each rate
   and run at that rate, scored the same way.

Writes ``DIR/rates.json`` and the markdown table (``--markdown``).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from train_runs import lhdyn, train_until  # noqa: E402

#: the bundled model's options (lhdyn_ros.train.PARAMETRISATIONS, docs/training.md "The bundled model"); H 20 and
#: U 10 are the defaults
RECIPE = ("--parametrisation", "bundled")
BUNDLED_LABEL = "bundled model, not tuned"


def runs(repeats: int) -> dict:
    """Run name -> (dataset, rate, label, extra ``lhdyn train`` options): (a) and (b) with training seeds 0 ..
    ``repeats - 1`` (seed 0 unnamed), then (c)."""
    out = {}
    for seed in range(repeats):
        tag, opt = ("", ()) if seed == 0 else (f"-seed{seed}", ("--seed", seed))
        out[f"50hz{tag}"] = ("ds50", 50, f"(a) 50 Hz, from scratch{f', seed {seed}' if seed else ''}", opt)
        out[f"100hz{tag}"] = ("ds100", 100, f"(b) 100 Hz, from scratch{f', seed {seed}' if seed else ''}", opt)
    out["100hz-bundled"] = ("ds100", 100, "(c) 100 Hz, fine-tuned from the bundled model", ("--init", "bundled"))
    return out
HORIZON_S = 0.6
HISTORY = 20  # rows, every model here and the observer baseline
DECIMATE = 4  # 200 Hz -> 50 Hz


def decimate_bag(src: Path, out: Path, every: int = DECIMATE, storage: str = "mcap") -> dict:
    """Write bag ``src`` as ``out`` keeping every ``every``-th message of each topic (the first included), as
    recorded: message content, receive times and (in the messages) stamps unchanged. Written in a hidden
    sibling and renamed, so ``out`` is whole or absent. Returns ``{topic: (kept, read)}``."""
    from lhdyn_ros import files
    from lhdyn_ros.data import bagio

    stage = files.temp_dir(out)
    counts = {}
    try:
        with bagio.BagWriter(stage / out.name, storage) as w:
            for topic, msgtype, log_ns, msg in bagio.read_raw(src):
                if topic not in counts:
                    w.add_topic(topic, msgtype)
                    counts[topic] = [0, 0]
                if counts[topic][1] % every == 0:
                    w.write(topic, log_ns, msg)
                    counts[topic][0] += 1
                counts[topic][1] += 1
        files.replace_dir(stage / out.name, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return {k: tuple(v) for k, v in counts.items()}


def prepare(work: Path, minutes: float, seconds: float, seed: int, jobs: int) -> None:
    """Steps 1-3 (each skipped when done)."""
    from lhdyn_ros.data import simulate

    sim, b50 = work / "sim", work / "bags50"
    if not (sim / "manifest.json").is_file():
        simulate.simulate(sim, minutes, seed, ("mcap",), seconds, jobs, progress=False, regime="classic")
    manifest = json.loads((sim / "manifest.json").read_text())
    b50.mkdir(parents=True, exist_ok=True)
    for e in manifest["flights"]:
        if not (b50 / e["bag"] / "metadata.yaml").is_file():
            decimate_bag(sim / e["bag"], b50 / e["bag"])
    bags = [b50 / e["bag"] for e in manifest["flights"]]
    for rate in (50, 100):
        if not (work / f"ds{rate}" / "dataset.json").is_file():
            lhdyn("bag2dataset", *bags, "-o", work / f"ds{rate}", "--rate", rate, "--quiet")


def train_all(work: Path, iterations: int, repeats: int) -> dict:
    """Step 4: each run trained (or resumed) until it has ``iterations`` steps; returns its history.json."""
    return {name: train_until(work / "runs" / name, iterations, ("--dataset", work / ds, *RECIPE, *extra), "rates",
                              idle=True)
            for name, (ds, _, _, extra) in runs(repeats).items()}


def aligned_windows(f50, f100, horizon50: int, history: int = HISTORY):
    """Windows of the same forecast origins at both rates: ``(w50 (B, history + horizon50, 17), w100 (B,
    history + 2 horizon50, 17))``. Origin ``a`` (a 50 Hz row, a recorded sample) is the last history row at
    both rates: 50 Hz rows ``a - history + 1 .. a + horizon50``, 100 Hz rows ``j - history + 1 .. j + 2
    horizon50`` with ``j`` the 100 Hz row of the same time; every origin where both fit. Raises ValueError
    unless every 50 Hz row is a row of the 100 Hz flight at the same time."""
    r50, r100 = np.asarray(f50.rows), np.asarray(f100.rows)
    t50, t100 = np.asarray(f50.t), np.asarray(f100.t)
    off = int(np.argmin(np.abs(t100 - t50[0])))
    j = off + 2 * np.arange(len(r50))
    inside = j < len(r100)
    if (not inside.any() or not np.allclose(t100[j[inside]], t50[inside], rtol=0, atol=1e-6)
            or not np.allclose(r100[j[inside]], r50[inside], rtol=1e-5, atol=1e-5)):
        raise ValueError(f"{f50.name}: the 50 Hz rows are not rows of the 100 Hz flight at the same times")
    a = np.arange(len(r50))
    ok = (a >= history - 1) & (a + horizon50 < len(r50)) & (j - history + 1 >= 0) & (j + 2 * horizon50 < len(r100))
    a, j = a[ok], j[ok]
    i50 = a[:, None] + np.arange(-history + 1, horizon50 + 1)
    i100 = j[:, None] + np.arange(-history + 1, 2 * horizon50 + 1)
    return r50[i50], r100[i100]


def evaluate(work: Path, repeats: int) -> dict:
    """Step 5: every candidate on the aligned test windows; metrics per flight and pooled."""
    import torch

    from lhdyn_ros import evaluate as ev
    from lhdyn_ros import metrics, resources
    from lhdyn_ros.data.flight import Dataset

    torch.set_num_threads(1)
    ds50, ds100 = Dataset.open(work / "ds50"), Dataset.open(work / "ds100")
    h50 = int(round(HORIZON_S * ds50.rate_hz))
    groups = {}  # rate -> candidates (learned models, then nominal physics, physics + observer)
    for rate, ds in ((50, ds50), (100, ds100)):
        mine = [(work / "runs" / n / "model.pt", label) for n, (_, r, label, _) in runs(repeats).items() if r == rate]
        if rate == 100:
            mine.append((resources.bundled_model(), BUNDLED_LABEL))
        groups[rate] = ev.load_candidates([m for m, _ in mine], [lb for _, lb in mine], ["coupled"],
                                          ("physics", "observer"), ds)
    rows = []  # (label, rate, scored on, learned?)
    for rate, cands in groups.items():
        for c in cands:
            label = c.label if c.info is not None else f"{c.label}, {rate} Hz"
            rows.append((label, rate, "recorded samples", c.info is not None))
            if rate == 100:
                rows.append((label, rate, "all 60 grid rows", c.info is not None))
    test100 = {f.name: f for f in ds100.flights("test")}
    accs = {r[:3]: metrics.Accumulator() for r in rows}
    per_flight, cpu = [], {}
    for f50 in ds50.flights("test"):
        w50, w100 = aligned_windows(f50, test100[f50.name], h50)
        truth = w50[:, HISTORY:, :13]
        flight_acc = {}
        for rate, cands in groups.items():
            w = torch.from_numpy(np.ascontiguousarray(w50 if rate == 50 else w100, dtype=np.float32))
            hist, fut_u, tr = w[:, :HISTORY], w[:, HISTORY:, 13:], w[:, HISTORY:, :13]
            for c in cands:
                label = c.label if c.info is not None else f"{c.label}, {rate} Hz"
                t0 = time.process_time()
                pred = np.asarray(c.forecast(hist, fut_u, tr))
                cpu[label] = cpu.get(label, 0.0) + time.process_time() - t0
                scored = [("recorded samples", pred if rate == 50 else pred[:, 1::2], truth)]
                if rate == 100:
                    scored.append(("all 60 grid rows", pred, tr.numpy()))
                for on, p, t in scored:
                    a = metrics.Accumulator()
                    a.add(p, t)
                    flight_acc[(label, rate, on)] = a
                    accs[(label, rate, on)].merge(a)
        res = {k: a.result() for k, a in flight_acc.items()}
        per_flight.append({"flight": f50.name, "mean_speed": f50.summary()["mean_speed"],
                           "windows": len(w50), "results": {" | ".join(map(str, k)): _short(v)
                                                            for k, v in res.items()}})
    cpu_ratio = cpu[runs(1)["100hz"][2]] / max(cpu[runs(1)["50hz"][2]], 1e-9)
    return {
        "horizon_s": HORIZON_S, "history": HISTORY, "steps": {"50": h50, "100": 2 * h50},
        "datasets": {r: _describe(d) for r, d in (("50", ds50), ("100", ds100))},
        "rows": [{"label": l, "rate": r, "scored_on": on, "learned": learned,
                  **_short(accs[(l, r, on)].result())} for l, r, on, learned in rows],
        "flights": per_flight, "forecast_cpu_ratio_100_over_50": cpu_ratio,
    }


def _short(r: dict) -> dict:
    return {k: r[k] for k in ("dv", "dw", "dq", "dp", "dp_final", "windows")}


def _describe(ds) -> dict:
    out = {"rate_hz": ds.rate_hz, "dt": ds.dt, "path": str(ds.root), "fingerprint": ds.fingerprint()}
    for s in ("train", "valid", "test"):
        fl = ds.flights(s)
        out[s] = {"flights": len(fl), "rows": int(sum(len(f) for f in fl)),
                  "windows_h20_u10": int(sum(max(0, len(f) - 30 + 1) for f in fl))}
    return out


def markdown(res: dict, histories: dict, iterations: int) -> str:
    """The generated table (docs/results/rates.md)."""
    d50, d100 = res["datasets"]["50"], res["datasets"]["100"]
    batch = 512
    lines = [
        f"Simulated flights recorded at 50 Hz (`benchmarks/rates.py`: RotorPy, classic regime, odometry and motor "
        f"speeds decimated from 200 to 50 Hz before conversion); {d50['train']['flights']} train, "
        f"{d50['valid']['flights']} valid, {d50['test']['flights']} test recordings (whole recordings, "
        f"`bag2dataset`'s rule). Every model: the bundled model's options (compact decoupled TCN, H 20, U 10, "
        f"physics prior, observer, log loss), {iterations} iterations of {batch} windows, one torch thread. "
        f"Windows in the train split: {d50['train']['windows_h20_u10']} at 50 Hz (0.6 s each), "
        f"{d100['train']['windows_h20_u10']} at 100 Hz (0.3 s each); each run saw {iterations * batch} "
        f"windows ({iterations * batch / d50['train']['windows_h20_u10']:.1f} passes over the 50 Hz ones, "
        f"{iterations * batch / d100['train']['windows_h20_u10']:.1f} over the 100 Hz ones) at the same compute "
        f"per iteration (30 rows per window at both rates). Coupled forecasts over {res['horizon_s']} s "
        f"({res['steps']['50']} steps "
        f"at 50 Hz, {res['steps']['100']} at 100 Hz) from the same {res['rows'][0]['windows']} origins on the "
        "test flights, scored against the recorded 50 Hz samples (a 100 Hz forecast's even steps); `all 60 "
        "grid rows` also scores its odd steps, against interpolated rows. δv [m²/s²], δω [rad²/s²], δq [rad], "
        "δp mean and at 0.6 s [m].", "",
        "| model | rate | scored on | δv | δω | δq | δp | δp@0.6 s |", "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['label']} | {r['rate']} Hz | {r['scored_on']} | {r['dv']:.4f} | {r['dw']:.4f} | "
                     f"{r['dq']:.4f} | {r['dp']:.4f} | {r['dp_final']:.4f} |")
    measured = [r for r in res["rows"] if r["scored_on"] == "recorded samples"]
    learned = [(r["label"], r["rate"]) for r in measured if r["learned"]]
    observers = [(r["label"], r["rate"]) for r in measured if r["label"].startswith("physics + observer")]
    lines += ["", "Per test flight, against the recorded samples: δv / δq / δp@0.6 s; `*`: the better of the "
              "two physics + observer baselines does better on that metric.", "",
              "| flight | v_mean | " + " | ".join(l for l, _ in learned + observers) + " |",
              "|---|---|" + "---|" * (len(learned) + len(observers))]
    for f in res["flights"]:
        get = {k: f["results"][f"{k[0]} | {k[1]} | recorded samples"] for k in learned + observers}
        best = {m: min(get[k][m] for k in observers) for m in ("dv", "dq", "dp_final")}
        cells = []
        for k in learned + observers:
            v = get[k]
            mark = {m: "*" if k in learned and v[m] > best[m] else "" for m in best}
            cells.append(f"{v['dv']:.4f}{mark['dv']} / {v['dq']:.4f}{mark['dq']} / "
                         f"{v['dp_final']:.3f}{mark['dp_final']}")
        lines.append(f"| {f['flight']} | {f['mean_speed']:.2f} | " + " | ".join(cells) + " |")
    lines += ["", f"Forecast CPU per 0.6 s, 100 Hz model over 50 Hz model (same origins, same process): "
              f"{res['forecast_cpu_ratio_100_over_50']:.2f}×. Best validation loss after {iterations} iterations: "
              + ", ".join(f"{n} {h['best_val_loss']:.2f}" for n, h in histories.items())
              + " (each at its own rate, not comparable across rates)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=6.0)
    ap.add_argument("--flight-seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--jobs", type=int, default=1, help="simulation processes")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1, help="training seeds of the from-scratch runs (a), (b)")
    ap.add_argument("--markdown", type=Path)
    a = ap.parse_args(argv)
    prepare(a.work, a.minutes, a.flight_seconds, a.seed, a.jobs)
    histories = train_all(a.work, a.iterations, a.repeats)
    res = evaluate(a.work, a.repeats)
    res["iterations"] = a.iterations
    res["train_seconds"] = {n: h.get("seconds") for n, h in histories.items()}
    from lhdyn_ros import files
    from lhdyn_ros.tools import results

    files.write_json(a.work / "rates.json", res)
    results.publish(markdown(res, histories, a.iterations), a.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
