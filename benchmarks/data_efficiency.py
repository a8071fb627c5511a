"""Data-efficiency on an unseen vehicle: minutes of its flights -> error of a fine-tuned model, a model trained
from scratch, and the physics models (nominal, and with the observer) fitted on the same minutes.

    python benchmarks/data_efficiency.py --data DATA --init MODEL.pt --out RESULTS_DIR \
        [--minutes 1 2 5 10 30] [--finetune-iterations 500] [--scratch-iterations 1500] \
        [--markdown OUT.md] [--plot OUT.png]

``DATA`` is the output of ``benchmarks/regimes.py build``: the first N minutes of the ``train`` flights of
``DATA/ds/train-large`` (and all its ``valid`` flights) make each training set; every model is scored on
``DATA/ds/unseen-vehicle`` (coupled, 60 steps). Fine-tuning starts from ``--init`` (``lhdyn train --init``,
physics prior refitted on the N minutes); from scratch uses the same model options as ``--init``. Each
finished point is written to ``RESULTS_DIR/POINT.json`` and skipped on a rerun, so a killed study resumes.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

METRICS = ("dv", "dw", "dq", "dp_final")
#: the rows of each point: the two physics fits of the N minutes, then the two trained models
KINDS = ("physics", "observer", "finetune", "scratch")
BASELINE_KINDS = ("physics", "observer")


def subset(src, out: Path, minutes: float) -> Path:
    """A dataset of the first ``minutes`` of ``src``'s train flights (whole flights, then one cut) + its valid."""
    from lhdyn_ros.data.flight import Dataset, Flight, write_dataset

    if (out / "dataset.json").is_file():
        return out
    ds = Dataset.open(src)
    left, flights = minutes * 60.0, []
    for f in ds.flights("train", mmap=False):
        if left <= 0:
            break
        n = min(len(f), int(round(left / ds.dt)) + 1)
        flights.append(Flight(f.name, f.data[:n].copy(), "train", dict(f.meta)))
        left -= (n - 1) * ds.dt
    if left > ds.dt:
        raise SystemExit(f"data_efficiency: {src} has only {minutes - left / 60.0:.1f} min of train flights, "
                         f"{minutes:g} asked; build a longer set (benchmarks/regimes.py)")
    flights += ds.flights("valid", mmap=False)
    write_dataset(out, flights, ds.rate_hz, {"subset_of": str(src), "train_minutes": minutes})
    return out


def score(model_path, test, fit, baseline: str | None = None) -> dict:
    """Overall metrics of the checkpoint ``model_path``, or of ``baseline`` (``physics`` / ``observer``)
    fitted on ``fit``'s train flights, on ``test``'s test flights."""
    from lhdyn_ros import evaluate, state
    from lhdyn_ros.data.flight import Dataset

    ds = Dataset.open(test)
    cands = evaluate.load_candidates([model_path] if model_path else [], None, ["coupled"],
                                     (baseline,) if model_path is None else (), ds,
                                     fit_dataset=Dataset.open(fit))
    # every kind on the same windows: those where the longest history of any kind (20 rows) fits
    res = evaluate.evaluate(ds, cands, evaluate.EvalConfig(stride=2), progress=False, min_history=state.HISTORY)
    return {k: res["overall"][0][k] for k in METRICS}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--init", required=True, help="checkpoint to fine-tune (its options are used from scratch too)")
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, nargs="+", default=[1, 2, 5, 10, 30])
    p.add_argument("--finetune-iterations", type=int, default=500)
    p.add_argument("--scratch-iterations", type=int, default=1500)
    p.add_argument("--loss", default="mse", help="training loss of both trained models (lhdyn train --loss)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS),
                   help="compute only these rows (the others are read where their results exist)")
    p.add_argument("--markdown")
    p.add_argument("--plot")
    a = p.parse_args(argv)
    import torch

    from lhdyn_ros import checkpoint, files, options
    from lhdyn_ros.model import ModelConfig
    from lhdyn_ros.train import TrainConfig, train

    torch.set_num_threads(a.threads)
    data, out = Path(a.data), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    test = data / "ds" / "unseen-vehicle"
    # from scratch: the model options of --init (what lhdyn train --init takes from a checkpoint); both trained
    # models: the bundled recipe's training options (lhdyn_ros.train.PARAMETRISATIONS) with --loss
    mcfg = ModelConfig.from_dict(checkpoint.read_checkpoint(a.init)["config"])
    common = dict(parametrisation="bundled", loss=a.loss, eval_every=100)
    opts = dict(common, **options.values(mcfg))
    rows = []
    for minutes in a.minutes:
        ds = subset(data / "ds" / "train-large", out / f"ds_{minutes:g}min", minutes)
        for kind in KINDS:
            res_path = out / f"{kind}_{minutes:g}min.json"
            if res_path.is_file():
                rows.append(json.loads(res_path.read_text()))
                continue
            if kind not in a.kinds:
                continue
            run = out / f"run_{kind}_{minutes:g}min"
            if kind in BASELINE_KINDS:
                model = None
            else:
                if kind == "finetune":
                    kw = dict(common, init=a.init, iterations=a.finetune_iterations)
                else:
                    kw = dict(opts, iterations=a.scratch_iterations)
                cfg = options.build(TrainConfig, dict(dataset=str(ds), out=str(run), **kw))
                train(cfg, resume=True, quiet=True, log=lambda m: None)
                model = run / "model.pt"
            row = {"minutes": minutes, "kind": kind,
                   **score(model, test, ds, kind if kind in BASELINE_KINDS else None)}
            files.write_json(res_path, row, indent=None)
            rows.append(row)
            print(f"{minutes:g} min {kind}: " + ", ".join(f"{k} {row[k]:.4f}" for k in METRICS), flush=True)
    from lhdyn_ros.tools import results

    results.publish(table(rows, a), a.markdown)
    if a.plot:
        plot(rows, a.plot)
    return 0


def table(rows, a) -> str:
    lines = [f"Unseen vehicle (`large` preset): N minutes of its flights; coupled 60-step errors on its test "
             f"flights. Fine-tuned from `{Path(a.init).name}` for {a.finetune_iterations} iterations; from "
             f"scratch {a.scratch_iterations} iterations with the same model options; both physics models "
             "fitted on the same minutes. δv [m²/s²], δω [rad²/s²], δq [rad], δp@60 [m].", "",
             "| minutes | physics δv / δω / δq / δp@60 | physics + observer | fine-tuned | from scratch |",
             "|---|---|---|---|---|"]
    by = {(r["minutes"], r["kind"]): r for r in rows}
    for m in sorted({r["minutes"] for r in rows}):
        cells = []
        base = [by[(m, k)] for k in BASELINE_KINDS if (m, k) in by]
        for kind in KINDS:
            r = by.get((m, kind))
            if r is None:
                cells.append("")
                continue
            mark = lambda k, kind=kind, base=base, r=r: "**" if kind not in BASELINE_KINDS and base and \
                r[k] < min(b[k] for b in base) else ""  # noqa: E731
            cells.append(" / ".join(f"{mark(k)}{r[k]:.4f}{mark(k)}" for k in METRICS))
        lines.append(f"| {m:g} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Bold: better than both physics models fitted on the same minutes.")
    return "\n".join(lines) + "\n"


def plot(rows, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for kind, style in (("physics", "k--o"), ("observer", "g--^"), ("finetune", "b-o"), ("scratch", "r-s")):
        pts = sorted((r["minutes"], r) for r in rows if r["kind"] == kind)
        for axis, k, title in zip(ax, ("dv", "dq", "dp_final"), ("δv [m²/s²]", "δq [rad]", "δp@60 [m]")):
            axis.plot([m for m, _ in pts], [r[k] for _, r in pts], style, label=kind)
            axis.set_xscale("log")
            axis.set_yscale("log")
            axis.set_xlabel("minutes of the vehicle's flights")
            axis.set_title(title)
            axis.grid(True, which="both", alpha=0.3)
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
