"""``lhdyn evaluate``: open-loop multi-step forecasts over unseen flights, scored as in the paper (§V-C).

Every window of every flight of the split (every ``--stride`` steps) is forecast ``--horizon`` steps
from its history with the recorded controls, by the model under test and by the baselines
(:mod:`lhdyn_ros.baselines`), all predicting the same steps. Metrics (:mod:`lhdyn_ros.metrics`): δv, δω
(mean over the horizon of the squared error norm), δq (mean over the horizon of the half-angle
θ = atan(‖vec(q_gt ⊗ q̂⁻¹)‖ / |w|), rad), δp (mean position error of the integrated velocity, m), per
flight (with its mean and max speed) and over all windows. Learned models run the coupled protocol
through :class:`lhdyn_ros.engine.ForecastEngine`; the ``paper`` protocol and the baselines through
:func:`lhdyn_ros.rollout.unroll`.

Output: a Table II-shaped markdown table on stdout (and ``--markdown``), everything in ``--json``, and
PNG plots in ``--plots`` (error against step; one forecast against the recorded flight).
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint, files, metrics, options, rollout, state
from . import quaternion as quat
from .baselines import ConstantVelocity, NominalPhysics, fit_physics
from .data.flight import Dataset
from .data.windows import WindowSet
from .engine import check_weights
from .errors import DataError, ModelError, UsageError
from .options import option

#: constant velocity; nominal physics; physics + observer (started from the observer's state estimate, the
#: disturbance held: :func:`lhdyn_ros.baselines.window_estimate` over :data:`OBSERVER_HISTORY` rows)
BASELINES = ("constant", "physics", "observer")
OBSERVER_HISTORY = state.HISTORY
#: coupled: a decoupled model's modules read each other's predictions; paper: each reads the recorded state
#: of the other (:func:`lhdyn_ros.rollout.unroll`); both: one table row group each
PROTOCOLS = ("coupled", "paper", "both")
#: metrics on which a learned model must be no worse than the best baseline, per flight
VERDICT_METRICS = ("dv", "dw", "dq", "dp_final")


@dataclass
class EvalConfig:
    """How forecasts are scored: ``lhdyn evaluate``'s flags, :func:`evaluate_models`' and the sweep's
    settings."""

    split: str = option("test", "split to evaluate", metavar="SPLIT")
    horizon: int = option(state.HORIZON, "forecast steps", minimum=1, metavar="T")
    stride: int = option(1, "step between window starts", minimum=1, metavar="N")
    batch: int = option(1024, "windows per forecast batch", minimum=1, metavar="B")
    protocol: str = option("coupled", "coupled: modules read each other's predictions; paper: each decoupled "
                           "module reads the recorded state of the other; both", choices=PROTOCOLS)
    baselines: tuple = option(BASELINES, f"comma list of {','.join(BASELINES)}, or none", metavar="LIST")
    no_engine: bool = option(False, "use the eager rollout instead of the engine")

    def __post_init__(self):
        options.check(self)
        if self.protocol not in PROTOCOLS:
            raise UsageError(f"unknown protocol {self.protocol!r}", "--protocol", hint=f"one of {PROTOCOLS}")
        names = options.parse_list(self.baselines) if isinstance(self.baselines, str) else tuple(self.baselines)
        self.baselines = tuple(b for b in names if b != "none")
        unknown = set(self.baselines) - set(BASELINES)
        if unknown:
            raise UsageError(f"unknown baseline(s) {sorted(unknown)}", "--baselines",
                             hint=f"choose from {', '.join(BASELINES)} or none")


class Candidate:
    """One row group of the table: a forecaster with a label, evaluated under one protocol."""

    def __init__(self, label, model, protocol=EvalConfig.protocol, engine=None, info=None):
        self.label, self.model, self.protocol, self.engine, self.info = label, model, protocol, engine, info

    @property
    def history(self) -> int:
        return int(self.model.cfg.history)

    @torch.no_grad()
    def forecast(self, hist, fut_u, truth):
        """(B, T, 13) forecast from ``hist`` with controls ``fut_u``, over the forecaster's own step ``dt``."""
        if self.engine is not None and self.protocol == "coupled":
            return self.engine.forecast(hist, fut_u)
        return rollout.unroll(self.model, hist, fut_u, truth, protocol=self.protocol)


def _engine(model, info):
    """The fast engine for ``model`` if it agrees with the eager rollout on a probe forecast, else None (the
    eager rollout is then used: same numbers, slower)."""
    from .engine import ForecastEngine

    engine = ForecastEngine(model, info, mode="fast")
    status = getattr(engine, "status", "")
    if status.startswith("exact (") and "native form" in status:  # it fell back (no compiler, disagreed): say so
        print(f"lhdyn evaluate: {info.get('path', 'model')}: engine {status}", file=sys.stderr)
    g = torch.Generator().manual_seed(0)
    hist = torch.zeros(2, model.cfg.history, state.ROW_DIM)
    hist[..., state.V] = torch.randn(2, 1, 3, generator=g)
    hist[..., state.W] = torch.randn(2, 1, 3, generator=g)
    hist[..., state.Q] = quat.normalize(torch.randn(2, 1, 4, generator=g))
    hist[..., state.U] = 500.0
    fut = torch.full((2, 5, 4), 500.0)
    with torch.no_grad():
        ref = rollout.unroll(model, hist, fut, dt=engine.dt)
        got = torch.as_tensor(engine.forecast(hist, fut), dtype=ref.dtype)
    if not torch.allclose(got, ref, rtol=1e-3, atol=1e-4):
        print(f"lhdyn evaluate: the engine disagrees with the eager rollout for {info.get('path')} "
              f"(max diff {float((got - ref).abs().max()):.3g}); using the eager rollout", file=sys.stderr)
        return None
    return engine


def load_candidates(model_paths, labels, protocols, baselines, ds: Dataset, use_engine=True,
                    fit_dataset: Dataset | None = None) -> list:
    """Learned models (each under each protocol) followed by the baselines; the physics baseline is fitted
    on the ``train`` split of ``fit_dataset`` (default ``ds``)."""
    out = []
    for i, path in enumerate(model_paths):
        model, info = checkpoint.load_model(path)
        check_weights(model, str(path))
        info["sha256"] = files.file_sha256(path)
        rate = info["preprocessing"].get("rate_hz")
        if rate and abs(float(rate) - ds.rate_hz) > 1e-6:
            raise ModelError(f"model was trained at {rate} Hz, the dataset is {ds.rate_hz} Hz", str(path),
                             hint="convert the dataset with `lhdyn bag2dataset --rate` to the model's rate")
        label = labels[i] if labels and i < len(labels) else _default_label(model, path)
        engine = _engine(model, info) if use_engine else None
        for p in protocols:
            if p == "paper" and model.cfg.predictor != "decoupled" and "coupled" in protocols:
                continue  # one network: the paper protocol is the coupled one
            out.append(Candidate(label if len(protocols) == 1 else f"{label} [{p}]", model, p, engine, info))
    if "constant" in baselines:
        out.append(Candidate("constant velocity", ConstantVelocity(ds.dt)))
    if "physics" in baselines or "observer" in baselines:
        fit = fit_dataset or ds
        train = fit.flights("train")
        if not train:
            raise DataError("the physics baseline is fitted on the 'train' split, which is empty", fit.root,
                            hint="use --baselines constant, --fit-dataset with training flights, or a dataset "
                                 "with training flights")
        try:
            params = fit_physics(train, ds.dt)
        except ValueError as exc:
            raise DataError(str(exc), fit.root, hint="use --baselines constant, or longer training flights") from exc
        if "physics" in baselines:
            out.append(Candidate("nominal physics", NominalPhysics(ds.dt, params)))
        if "observer" in baselines:
            out.append(Candidate("physics + observer", NominalPhysics(ds.dt, params, OBSERVER_HISTORY)))
    return out


def _default_label(model, path) -> str:
    c = model.cfg
    return f"{c.encoder.upper()} {c.predictor} H{c.history}"


def evaluate(ds: Dataset, candidates, cfg: EvalConfig | None = None, progress=True, min_history: int = 1) -> dict:
    """Score every candidate on every window of ``cfg.split`` (``cfg.horizon`` steps, ``cfg.stride``,
    ``cfg.batch``). Returns the JSON-able result dict. Windows start where the longest history of the
    candidates, and at least ``min_history`` rows, fit (so that scores of separate calls can be compared
    window for window)."""
    cfg = cfg or EvalConfig()
    split, horizon, stride, batch = cfg.split, cfg.horizon, cfg.stride, cfg.batch
    flights = ds.checked_flights(split, f"choose another --split or assign flights to {split!r} in dataset.json")
    h_max = max([int(min_history)] + [c.history for c in candidates])
    need = h_max + horizon
    usable = [f for f in flights if len(f) >= need]
    skipped = [f.name for f in flights if len(f) < need]
    if not usable:
        longest = max(len(f) for f in flights)
        raise DataError(f"every {split!r} flight is shorter than history {h_max} + horizon {horizon} = {need} "
                        f"samples (longest {longest})", ds.root, hint="use a shorter --horizon or longer flights")
    dt = ds.dt
    totals = [metrics.Accumulator() for _ in candidates]
    rows, example = [], None
    sets = [(f, WindowSet.from_flights([f], h_max, horizon, stride=stride, where=f"{ds.root} [{f.name}]"))
            for f in usable]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sum(len(ws) for _, ws in sets) * len(candidates), desc="evaluate", unit="win",
                   file=sys.stderr, dynamic_ncols=True)
    for f, ws in sets:
        accs = [metrics.Accumulator() for _ in candidates]
        for b in ws.iter_batches(batch):
            bt = torch.from_numpy(np.ascontiguousarray(b))
            hist_all, fut_u, truth = rollout.split_window(bt, h_max)
            for c, acc in zip(candidates, accs):
                pred = c.forecast(hist_all[:, h_max - c.history:], fut_u, truth)
                acc.add(pred.cpu().numpy() if isinstance(pred, torch.Tensor) else pred, truth.numpy())
                if bar:
                    bar.update(len(b))
        if example is None:
            example = _example(f, candidates, h_max, horizon)
        summary = f.summary()
        res = [a.result() for a in accs]
        rows.append({"flight": f.name, "mean_speed": summary["mean_speed"], "max_speed": summary["max_speed"],
                     "windows": accs[0].n, "results": res,
                     "worse_than_baseline": worse_than_baseline(candidates, res)})
        for t, a in zip(totals, accs):
            t.merge(a)
    if bar:
        bar.close()
    learned = [i for i, c in enumerate(candidates) if c.info is not None]
    verdict = {"metrics": list(VERDICT_METRICS),
               "worse_flights": [sum(1 for r in rows if r["worse_than_baseline"][i]) if i in learned else None
                                 for i in range(len(candidates))]}
    return {
        "dataset": str(ds.root), "fingerprint": ds.fingerprint(), "split": split, "horizon": horizon,
        "stride": stride, "dt": dt, "skipped_flights": skipped,
        "candidates": [{"label": c.label, "protocol": c.protocol, "history": c.history,
                        "model": (c.info or {}).get("path"), "sha256": (c.info or {}).get("sha256"),
                        "engine": c.engine is not None} for c in candidates],
        "flights": rows, "overall": [t.result() for t in totals], "example": example, "verdict": verdict,
    }


def worse_than_baseline(candidates, results) -> list:
    """Per candidate: the :data:`VERDICT_METRICS` on which a learned model does worse than the best
    baseline of the same flight (``[]`` = no worse on any), ``None`` for a baseline or without baselines."""
    learned = [c.info is not None for c in candidates]
    return worse_metrics(results, learned, [not x for x in learned])


def worse_metrics(results, learned, baseline) -> list:
    """:func:`worse_than_baseline` on one flight's metric dicts: for each ``learned`` entry the
    :data:`VERDICT_METRICS` on which the best of the ``baseline`` entries does better (flags per entry); a
    non-finite figure of a learned entry (a forecast that diverged) counts as worse."""
    base = [r for r, b in zip(results, baseline) if b]
    if not base:
        return [None] * len(results)
    best = {k: min(r[k] for r in base) for k in VERDICT_METRICS}
    return [[k for k in VERDICT_METRICS if not r[k] <= best[k]] if m else None for r, m in zip(results, learned)]


def evaluate_models(dataset, model_paths, labels=None, cfg: EvalConfig | None = None, fit_dataset=None,
                    progress=True) -> dict:
    """What ``lhdyn evaluate`` computes, as a library call: open ``dataset`` (a directory or a
    :class:`Dataset`), load the checkpoints (each under ``cfg.protocol``) and ``cfg.baselines``, score them
    all (:func:`evaluate`) and return the result dict (``overall`` and ``flights`` metrics per candidate)."""
    cfg = cfg or EvalConfig()
    ds = dataset if isinstance(dataset, Dataset) else Dataset.open(dataset)
    protocols = ("paper", "coupled") if cfg.protocol == "both" else (cfg.protocol,)
    if fit_dataset is not None and not isinstance(fit_dataset, Dataset):
        fit_dataset = Dataset.open(fit_dataset)
    cands = load_candidates(model_paths, labels, protocols, cfg.baselines, ds, use_engine=not cfg.no_engine,
                            fit_dataset=fit_dataset)
    return evaluate(ds, cands, cfg, progress=progress)


def _example(f, candidates, h_max, horizon) -> dict:
    """One forecast from the middle of flight ``f`` for the forecast-vs-flight plot."""
    ws = WindowSet.from_flights([f], h_max, horizon)
    b = torch.from_numpy(np.ascontiguousarray(ws.batch([len(ws) // 2])))
    hist_all, fut_u, truth = rollout.split_window(b, h_max)
    preds = {c.label: np.asarray(c.forecast(hist_all[:, h_max - c.history:], fut_u, truth))[0].tolist()
             for c in candidates}
    return {"flight": f.name, "history": hist_all[0, :, :state.STATE_DIM].numpy().tolist(),
            "truth": truth[0].numpy().tolist(), "predictions": preds}


def json_safe(obj):
    """``obj`` with every non-finite float as ``None``, so that it dumps as strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def markdown(result: dict) -> str:
    """The paper's Table II layout (flight, v_mean, v_max, δv and δq per candidate) + an overall table."""
    labels = [c["label"] for c in result["candidates"]]
    head = "| Flight | v_mean [m/s] | v_max [m/s] | " + " | ".join(f"{l} δv | {l} δq" for l in labels) + " |"
    sep = "|" + "---|" * (3 + 2 * len(labels))
    lines = [f"{result['horizon']}-step open-loop forecasts on the {result['split']!r} flights "
             f"(stride {result['stride']}). δv [m²/s²]: mean over the horizon of ‖v - v̂‖²; δq [rad]: mean "
             "half-angle atan(‖vec(q ⊗ q̂⁻¹)‖/|w|).", "", head, sep]
    for r in result["flights"]:
        marks = r.get("worse_than_baseline") or [None] * len(labels)
        cells = " | ".join(f"{x['dv']:.4f}{'*' if 'dv' in (m or []) else ''} | "
                           f"{x['dq']:.4f}{'*' if 'dq' in (m or []) else ''}" for x, m in zip(r["results"], marks))
        lines.append(f"| {r['flight']} | {r['mean_speed']:.2f} | {r['max_speed']:.2f} | {cells} |")
    cells = " | ".join(f"**{x['dv']:.4f}** | **{x['dq']:.4f}**" for x in result["overall"])
    lines.append(f"| **all ({result['overall'][0]['windows']} windows)** | | | {cells} |")
    lines += ["", "| Model | protocol | δv [m²/s²] | δω [rad²/s²] | δq [rad] | δp mean [m] | δp at step "
              f"{result['horizon']} [m] |", "|---|---|---|---|---|---|---|"]
    for c, x in zip(result["candidates"], result["overall"]):
        lines.append(f"| {c['label']} | {c['protocol']} | {x['dv']:.4f} | {x['dw']:.4f} | {x['dq']:.4f} | "
                     f"{x['dp']:.4f} | {x['dp_final']:.4f} |")
    verdict = result.get("verdict", {})
    worse = verdict.get("worse_flights") or []
    if any(n is not None for n in worse) and any(c["model"] is None for c in result["candidates"]):
        lines += ["", f"`*`: worse than the best baseline on that flight. Flights where a model is worse than the best "
                  f"baseline on any of {', '.join(verdict['metrics'])}:"]
        lines += [f"- {c['label']}: {n} of {len(result['flights'])}" for c, n in zip(result["candidates"], worse)
                  if n is not None]
    if result["skipped_flights"]:
        lines += ["", f"Skipped (shorter than history + horizon): {', '.join(result['skipped_flights'])}"]
    return "\n".join(lines) + "\n"


def plots(result: dict, out_dir) -> list:
    """Error against step (δv, δq) for every candidate, and the example forecast against the flight."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = np.arange(1, result["horizon"] + 1)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for c, x in zip(result["candidates"], result["overall"]):
        ps = x["per_step"]
        ax[0].semilogy(steps, ps["ev"], label=c["label"])
        ax[1].semilogy(steps, ps["eq"], label=c["label"])
        ax[2].semilogy(steps, ps["ep"], label=c["label"])
    for a, t in zip(ax, ("‖v - v̂‖² [m²/s²]", "θ [rad]", "‖p - p̂‖ [m]")):
        a.set_xlabel("step")
        a.set_title(t)
        a.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    paths = [out / "error_vs_step.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    ex = result["example"]
    if ex:
        hist, truth = np.array(ex["history"]), np.array(ex["truth"])
        th = (np.arange(-len(hist) + 1, 1)) * result["dt"]
        tf = np.arange(1, len(truth) + 1) * result["dt"]
        fig, ax = plt.subplots(2, 3, figsize=(15, 7), sharex=True)
        names = ("vx", "vy", "vz", "qx", "qy", "qz")
        cols = (3, 4, 5, 7, 8, 9)
        for a, n, col in zip(ax.flat, names, cols):
            a.plot(np.concatenate([th, tf]), np.concatenate([hist[:, col], truth[:, col]]), "k-", lw=2,
                   label="recorded")
            for label, pred in ex["predictions"].items():
                a.plot(tf, np.array(pred)[:, col], "--", label=label)
            a.axvline(0, color="gray", lw=0.8)
            a.set_title(n)
            a.grid(True, alpha=0.3)
        ax[0, 0].legend(fontsize=7)
        for a in ax[1]:
            a.set_xlabel("time from forecast start [s]")
        fig.suptitle(f"{result['horizon']}-step forecast, flight {ex['flight']}")
        fig.tight_layout()
        paths.append(out / "forecast_example.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _write_whole(path, text: str):
    """Write ``text`` to ``path`` through a temporary sibling and a rename: a kill leaves the old file or
    the new one, never a torn one."""
    try:
        files.write_text(path, text)
    except OSError as exc:
        raise DataError(f"cannot write: {exc.strerror or exc}", str(path), hint="choose a writable path") from None


@dataclass
class RunOptions:
    """What ``lhdyn evaluate`` reads and writes (beside ``--model`` and ``--label``)."""

    dataset: str = option(help="dataset directory", metavar="DIR")
    fit_dataset: str | None = option(None, "fit the physics baseline on this dataset's train split", metavar="DIR",
                                     default_text="--dataset")
    json: str | None = option(None, "write all results here", metavar="FILE", default_text="none")
    markdown: str | None = option(None, "write the markdown table here", metavar="FILE", default_text="none")
    plots: str | None = option(None, "write PNG plots into this directory", metavar="DIR", default_text="none")
    threads: int = option(0, "torch CPU threads (0: torch's choice)", minimum=0, metavar="N")
    quiet: bool = option(False, "no progress bar")


def add_arguments(p):
    p.add_argument("--model", action="append", required=True, metavar="MODEL.pt",
                   help="model checkpoint (RUN/model.pt); repeat to compare several")
    p.add_argument("--label", action="append", help="table label per --model, in order")
    options.add_arguments(p, RunOptions)
    options.add_arguments(p, EvalConfig)


def run(args) -> int:
    opts = options.from_args(RunOptions, args)
    cfg = options.from_args(EvalConfig, args)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    result = evaluate_models(opts.dataset, args.model, args.label, cfg, fit_dataset=opts.fit_dataset,
                             progress=not opts.quiet)
    table = markdown(result)
    print(table, end="")
    if opts.markdown:
        _write_whole(opts.markdown, table)
    if opts.json:
        _write_whole(opts.json, json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n")
    if opts.plots:
        for path in plots(result, opts.plots):
            print(f"lhdyn evaluate: wrote {path}", file=sys.stderr)
    return 0
