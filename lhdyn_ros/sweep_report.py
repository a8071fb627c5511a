"""``lhdyn sweep-report``: the paper's Tables I-III from the results of ``lhdyn sweep``, with the paper's numbers.

For each sweep directory (one study each): the table in the paper's layout for every parametrisation and
evaluation protocol (mean ± std over the seeds; the paper's PI-TCN / NeuroBEM value in parentheses), the
paper's orderings with held / not held (checked the same way on the paper's own numbers), failed and
missing trials, and for the history/unroll study PNG plots of δv and δq against H per encoder and U.
Reads ``SWEEP/study.json``, ``SWEEP/results/*.json`` and ``SWEEP/failed/*.json``; never imports Ray.
"""
from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import numpy as np

from . import files, options
from . import paper_results as P
from .errors import DataError

ENC_NAME = {"mlp": "MLP", "lstm": "LSTM", "gru": "GRU", "tcn": "TCN"}
PRED_NAME = {"full_state": "Full state", "multi_head": "Multi head", "decoupled": "Decoupled"}
PROTOCOL_TEXT = {"paper": "paper protocol (each decoupled network reads the other's recorded state)",
                 "coupled": "coupled protocol (both networks read each other's predictions, as deployed)"}


# ------------------------------------------------------------------------------------------------ load
def load_sweep(path) -> dict:
    """``{"dir", "study", "records", "failed", "missing"}`` of one sweep directory."""
    root = Path(path)
    study_file = root / "study.json"
    if not study_file.is_file():
        raise DataError("not a sweep directory (no study.json)", root, hint="run lhdyn sweep STUDY --out DIR first")
    study = json.loads(study_file.read_text())
    records, failed = [], []
    for p in sorted((root / "results").glob("*.json")):
        try:
            records.append(json.loads(p.read_text()))
        except json.JSONDecodeError:
            raise DataError("unreadable trial result", p, hint="delete it and run lhdyn sweep --resume") from None
    for p in sorted((root / "failed").glob("*.json")):
        failed.append(json.loads(p.read_text()))
    done = {r["key"] for r in records} | {f["key"] for f in failed}
    missing = [t["key"] for t in study["trials"] if t["key"] not in done]
    return {"dir": str(root), "study": study, "records": records, "failed": failed, "missing": missing}


@functools.cache
def _train_defaults() -> dict:
    from .train import TrainConfig
    return options.values(TrainConfig(dataset="", out=""))


def _opt(record, name):
    """A trial's ``lhdyn train`` option: the study's value, else the option's default."""
    return record["train"].get(name, _train_defaults()[name])


def _inputs_row(inputs: str) -> str:
    """'v,q,w,u' -> 'vwq' (the paper's Table III row id: v, ω, q in that order; u is always there)."""
    parts = {c.strip() for c in inputs.split(",")}
    return "".join(c for c in "vwq" if c in parts)


def _stats(values):
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if not len(v):
        return None
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None, "n": int(len(v))}


def _fmt(s, paper=None) -> str:
    if s is None:
        text = "–"
    else:
        text = f"{s['mean']:.3f}" + (f" ± {s['std']:.3f}" if s["std"] is not None else "")
    if paper is not None and any(x is not None for x in paper):
        text += " (" + " / ".join("–" if x is None else f"{x:.3f}" for x in paper) + ")"
    return text


def _group(records, param, protocol, keyfn, metric, flight=None) -> dict:
    """key -> stats over seeds of ``metric`` (overall, or of one flight)."""
    vals: dict = {}
    for r in records:
        if r["parametrisation"] != param:
            continue
        if flight is None:
            m = r["metrics"].get(protocol)
        else:
            m = next((f.get(protocol) for f in r["flights"] if f["flight"] == flight), None)
        if m is None:
            continue
        vals.setdefault(keyfn(r), []).append(m.get(metric))
    return {k: _stats(v) for k, v in vals.items()}


def _mean(stats_by_key, key):
    s = stats_by_key.get(key)
    return None if s is None else s["mean"]


# --------------------------------------------------------------------------------------------- checks
def _chain(values) -> bool | None:
    """True if strictly decreasing, None if any value is missing."""
    if any(v is None for v in values):
        return None
    return all(a > b for a, b in zip(values, values[1:]))


def _tally(results) -> tuple:
    known = [r for r in results if r is not None]
    return sum(known), len(known)


def _verdict(counts: dict) -> str:
    parts, held = [], True
    for m, (ok, n) in counts.items():
        parts.append(f"{m} {ok}/{n}")
        held = held and n > 0 and ok == n
    if all(n == 0 for _, n in counts.values()):
        return "no data"
    return ("held" if held else "not held") + " (" + ", ".join(parts) + ")"


def history_unroll_checks(get) -> dict:
    """The Table I orderings on ``get(encoder, H, U, metric) -> value or None``; name -> {metric: (ok, n)}."""
    out = {}
    h_up, u_up, tcn_best = {}, {}, {}
    for m in ("dv", "dq"):
        cases = [_chain([get("mlp", 1, 1, m), get("mlp", 5, 1, m)])]
        cases += [_chain([get(e, h, u, m) for h in (5, 10, 20)]) for e in P.ENCODERS for u in (1, 5, 10)]
        h_up[m] = _tally(cases)
        u_up[m] = _tally([_chain([get(e, h, u, m) for u in (1, 5, 10)]) for e in P.ENCODERS for h in (5, 10, 20)])
        rows = []
        for h, u in P.TABLE1_ROWS[1:]:
            vals = {e: get(e, h, u, m) for e in P.ENCODERS}
            if any(v is None for v in vals.values()):
                rows.append(None)
            else:
                rows.append(all(vals["tcn"] < vals[e] for e in P.ENCODERS if e != "tcn"))
        tcn_best[m] = _tally(rows)
    out["H↑: a longer history lowers the error (MLP H1→5, each encoder and U over H 5→10→20)"] = h_up
    out["U↑: a longer multi-step loss lowers the error (each encoder and H over U 1→5→10)"] = u_up
    out["TCN best in every (H, U) row"] = tcn_best
    return out


def _ratio(get, m):
    a, b = get("mlp", 1, 1, m), get("tcn", 20, 10, m)
    return None if a is None or b is None or b <= 0 else a / b


# ------------------------------------------------------------------------------------------- sections
def _header(sweep) -> list:
    st = sweep["study"]
    recs = sweep["records"]
    lines = [f"### {st.get('description') or st['name']}", "",
             f"Study `{st['name']}` (`{st.get('file')}`), budget `{st['budget']}`: {len(st['trials'])} trials, "
             f"{len(recs)} finished, {len(sweep['failed'])} failed, {len(sweep['missing'])} not run. "
             f"Evaluation: {st['evaluation']['horizon']} steps on the `{st['evaluation']['split']}` flights, "
             f"windows every {st['evaluation']['stride']} steps."]
    if recs:
        first = recs[0]
        seeds = sorted({r["seed"] for r in recs})
        lines[-1] += (f" Training: preset `{_opt(first, 'preset')}`, {first['train'].get('iterations')} iterations "
                      f"at batch {_opt(first, 'batch')}, seeds {seeds} (mean ± std over seeds; no ± with one seed).")
    lines.append("")
    return lines


def _params(sweep):
    names = [t["parametrisation"] for t in sweep["study"]["trials"]]
    return list(dict.fromkeys(names))


def _protocols(sweep):
    return list(sweep["study"]["evaluation"]["protocols"])


def section_history_unroll(sweep, orderings: list) -> list:
    recs = sweep["records"]
    lines = _header(sweep)
    lines.append("Cells: ours, mean ± std; in parentheses the paper's PI-TCN / NeuroBEM value. "
                 "δv [m²/s²], δq [rad].")
    keyfn = lambda r: (_opt(r, "encoder"), _opt(r, "history"), _opt(r, "unroll"))  # noqa: E731
    for param in _params(sweep):
        for prot in _protocols(sweep):
            stats = {m: _group(recs, param, prot, keyfn, m) for m in ("dv", "dq")}
            lines += ["", f"#### Table I, parametrisation `{param}`, {PROTOCOL_TEXT[prot]}", "",
                      "| H | U | " + " | ".join(f"{ENC_NAME[e]} δv | {ENC_NAME[e]} δq" for e in P.ENCODERS) + " |",
                      "|---|---|" + "---|" * 8]
            for h, u in P.TABLE1_ROWS:
                cells = []
                for e in P.ENCODERS:
                    pap = [P.TABLE1[(h, u)][ds][e] for ds in P.DATASETS]
                    for i, m in enumerate(("dv", "dq")):
                        cells.append(_fmt(stats[m].get((e, h, u)), [None if c is None else c[i] for c in pap]))
                lines.append(f"| {h} | {u} | " + " | ".join(cells) + " |")
            get = lambda e, h, u, m, stats=stats: _mean(stats[m], (e, h, u))  # noqa: E731
            for name, counts in history_unroll_checks(get).items():
                orderings.append((sweep["study"]["name"], name, param, prot, _verdict(counts)))
            rv, rq = _ratio(get, "dv"), _ratio(get, "dq")
            text = ("MLP H1 U1 / TCN H20 U10: " + " ".join(f"{m} {'–' if r is None else f'{r:.1f}×'}"
                                                          for m, r in (("δv", rv), ("δq", rq))))
            text += "; the paper: PI-TCN 21× / 23×, NeuroBEM 31× / 56×"
            orderings.append((sweep["study"]["name"], "TCN H20 U10 against MLP H1 U1", param, prot, text))
    for ds in P.DATASETS:
        get = lambda e, h, u, m, ds=ds: (lambda c: None if c is None else c[0 if m == "dv" else 1])(  # noqa: E731
            P.TABLE1.get((h, u), {}).get(ds, {}).get(e))
        for name, counts in history_unroll_checks(get).items():
            orderings.append(("paper", name, ds, "paper's numbers", _verdict(counts)))
    return lines


def _flights(recs):
    seen = {}
    for r in recs:
        for f in r["flights"]:
            seen.setdefault(f["flight"], (f["mean_speed"], f["max_speed"]))
    return sorted(seen.items(), key=lambda kv: kv[1][0])


def section_predictors(sweep, orderings: list) -> list:
    recs = sweep["records"]
    lines = _header(sweep)
    lines.append("Test flights ordered by mean speed; cells: ours, mean ± std over seeds. The paper's rows are "
                 "other trajectories (below). δv [m²/s²], δq [rad].")
    keyfn = lambda r: _opt(r, "predictor")  # noqa: E731
    flights = _flights(recs)
    for param in _params(sweep):
        for prot in _protocols(sweep):
            lines += ["", f"#### Table II, parametrisation `{param}`, {PROTOCOL_TEXT[prot]}", "",
                      "| Flight | v_mean [m/s] | v_max [m/s] | " +
                      " | ".join(f"{PRED_NAME[p]} δv | {PRED_NAME[p]} δq" for p in P.PREDICTORS) + " |",
                      "|---|---|---|" + "---|" * 6]
            ok = {"dv": [], "dq": []}
            for name, (vmean, vmax) in flights + [("all", (None, None))]:
                fl = None if name == "all" else name
                stats = {m: _group(recs, param, prot, keyfn, m, flight=fl) for m in ("dv", "dq")}
                cells = [_fmt(stats[m].get(p)) for p in P.PREDICTORS for m in ("dv", "dq")]
                speed = "| | |" if vmean is None else f"| {vmean:.2f} | {vmax:.2f} |"
                lines.append(f"| {'**all windows**' if fl is None else name} {speed} " + " | ".join(cells) + " |")
                if fl is not None:
                    for m in ("dv", "dq"):
                        vals = {p: _mean(stats[m], p) for p in P.PREDICTORS}
                        ok[m].append(None if any(v is None for v in vals.values()) else
                                     all(vals["decoupled"] < vals[p] for p in P.PREDICTORS if p != "decoupled"))
            orderings.append((sweep["study"]["name"], "decoupled best on every flight", param, prot,
                              _verdict({m: _tally(v) for m, v in ok.items()})))
    lines += ["", "The paper's Table II (TCN H20 U10, 10 seeds):", "",
              "| Dataset | Trajectory | v_mean | v_max | " +
              " | ".join(f"{PRED_NAME[p]} δv | {PRED_NAME[p]} δq" for p in P.PREDICTORS) + " |",
              "|---|---|---|---|" + "---|" * 6]
    for ds in P.DATASETS:
        ok = {"dv": [], "dq": []}
        for traj, vm, vx, cells in P.TABLE2[ds]:
            lines.append(f"| {ds} | {traj} | {vm:.2f} | {vx:.2f} | " +
                         " | ".join(f"{cells[p][i]:.3f}" for p in P.PREDICTORS for i in (0, 1)) + " |")
            for i, m in enumerate(("dv", "dq")):
                ok[m].append(all(cells["decoupled"][i] < cells[p][i] for p in P.PREDICTORS if p != "decoupled"))
        orderings.append(("paper", "decoupled best on every flight", ds, "paper's numbers",
                          _verdict({m: _tally(v) for m, v in ok.items()})))
    return lines


def section_inputs(sweep, orderings: list) -> list:
    recs = sweep["records"]
    lines = _header(sweep)
    lines.append("u is always an input. Cells: ours, mean ± std; in parentheses the paper's PI-TCN / NeuroBEM "
                 "value where it reports one (its table gives each predictor's error for the rows whose inputs "
                 "contain that quantity). δv [m²/s²], δω [rad²/s²], δq [rad].")
    keyfn = lambda r: _inputs_row(options.shown(_opt(r, "inputs")))  # noqa: E731
    mark = lambda row, c: "✓" if c in row else "✗"  # noqa: E731
    for param in _params(sweep):
        for prot in _protocols(sweep):
            stats = {m: _group(recs, param, prot, keyfn, m) for m in ("dv", "dw", "dq")}
            lines += ["", f"#### Table III, parametrisation `{param}`, {PROTOCOL_TEXT[prot]}", "",
                      "| v | ω | q | δv | δω | δq |", "|---|---|---|---|---|---|"]
            for row in P.TABLE3_ROWS:
                cells = [_fmt(stats[m].get(row), [P.TABLE3[row][m][ds] for ds in P.DATASETS])
                         for m in ("dv", "dw", "dq")]
                lines.append(f"| {mark(row, 'v')} | {mark(row, 'w')} | {mark(row, 'q')} | " + " | ".join(cells) + " |")
            counts = {}
            for m, c in (("dv", "v"), ("dw", "w"), ("dq", "q")):
                rows = [r for r in P.TABLE3_ROWS if c in r and r != "vwq"]
                full = _mean(stats[m], "vwq")
                vals = [_mean(stats[m], r) for r in rows]
                counts[m] = _tally([None if full is None or v is None else full < v for v in vals])
            orderings.append((sweep["study"]["name"], "all inputs best (each error against every subset holding "
                              "its quantity)", param, prot, _verdict(counts)))
    for ds in P.DATASETS:
        counts = {}
        for m, c in (("dv", "v"), ("dw", "w"), ("dq", "q")):
            full = P.TABLE3["vwq"][m][ds]
            counts[m] = _tally([full < P.TABLE3[r][m][ds] for r in P.TABLE3_ROWS
                                if c in r and r != "vwq" and P.TABLE3[r][m][ds] is not None])
        orderings.append(("paper", "all inputs best (each error against every subset holding its quantity)", ds,
                          "paper's numbers", _verdict(counts)))
    return lines


SECTIONS = {"history_unroll": section_history_unroll, "predictors": section_predictors, "inputs": section_inputs}


def _problems(sweep) -> list:
    lines = []
    if sweep["failed"]:
        lines += ["", f"Failed trials of `{sweep['study']['name']}` (not in the tables):", ""]
        lines += [f"- `{f['key']}`: {f.get('error', '?')}" for f in sweep["failed"]]
    if sweep["missing"]:
        lines += ["", f"Not run yet in `{sweep['study']['name']}` ({len(sweep['missing'])}): "
                  + ", ".join(f"`{k}`" for k in sweep["missing"][:20]) + (" ..." if len(sweep["missing"]) > 20 else "")]
    return lines


def report(sweeps) -> str:
    """The markdown report of one or more sweeps: a fragment without a title, one ``###`` section per study
    (``####`` per table) and ``### The paper's orderings`` (it sits under a document's ``##`` heading, as
    the ``## Results`` of docs/reproduction.md)."""
    orderings, body = [], []
    for sw in sweeps:
        body += SECTIONS[sw["study"]["table"]](sw, orderings) + _problems(sw) + [""]
    lines = body + ["### The paper's orderings", "",
              "Each ordering is checked case by case on the means over seeds (strictly lower error); \"held\" "
              "means every case, for δv and δq (and δω for the inputs), with the count of cases that held. "
              "The same "
              "check on the paper's own numbers is listed under `paper`.", "",
              "| study | ordering | parametrisation / dataset | protocol | result |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in orderings]
    return "\n".join(lines) + "\n"


def plots(sweeps, out_dir) -> list:
    """δv and δq against H per encoder (colour) and U (line style), one PNG per study, parametrisation and
    protocol of every history/unroll sweep."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    colours = {"mlp": "tab:blue", "lstm": "tab:orange", "gru": "tab:green", "tcn": "tab:red"}
    styles = {1: ":", 5: "--", 10: "-"}
    for sw in sweeps:
        if sw["study"]["table"] != "history_unroll" or not sw["records"]:
            continue
        keyfn = lambda r: (_opt(r, "encoder"), _opt(r, "history"), _opt(r, "unroll"))  # noqa: E731
        for param in _params(sw):
            for prot in _protocols(sw):
                fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
                for ax, m, title in zip(axes, ("dv", "dq"), ("δv [m²/s²]", "δq [rad]")):
                    st = _group(sw["records"], param, prot, keyfn, m)
                    for e in P.ENCODERS:
                        for u in (1, 5, 10):
                            pts = sorted((h, s["mean"], s["std"] or 0.0) for (ee, h, uu), s in st.items()
                                         if ee == e and uu == u and s is not None)
                            if not pts:
                                continue
                            h, mu, sd = map(np.array, zip(*pts))
                            ax.errorbar(h, mu, yerr=sd, color=colours[e], ls=styles.get(u, "-"), marker="o",
                                        ms=3, capsize=2, label=f"{ENC_NAME[e]} U{u}")
                    ax.set_xscale("log")
                    ax.set_yscale("log")
                    ax.set_xticks([1, 5, 10, 20])
                    ax.set_xticklabels(["1", "5", "10", "20"])
                    ax.set_xlabel("history H [steps]")
                    ax.set_title(title)
                    ax.grid(True, which="both", alpha=0.3)
                if axes[0].get_legend_handles_labels()[0]:
                    axes[0].legend(fontsize=7, ncol=2)
                fig.suptitle(f"{sw['study']['name']}: {param} parametrisation, {prot} protocol, "
                             f"{sw['study']['evaluation']['horizon']}-step forecasts")
                fig.tight_layout()
                path = out / f"{sw['study']['name']}_{param}_{prot}_vs_H.png"
                fig.savefig(path, dpi=110)
                plt.close(fig)
                paths.append(path)
    return paths


def add_arguments(p):
    p.add_argument("sweeps", nargs="+", metavar="SWEEP", help="sweep directories (from lhdyn sweep --out)")
    p.add_argument("--markdown", help="write the report here (it is always printed)")
    p.add_argument("--plots", help="write PNG plots (δv, δq against H) into this directory")


def run(args) -> int:
    sweeps = [load_sweep(s) for s in args.sweeps]
    text = report(sweeps)
    print(text, end="")
    if args.markdown:
        files.write_text(args.markdown, text)
    if args.plots:
        for path in plots(sweeps, args.plots):
            print(f"lhdyn sweep-report: wrote {path}", file=sys.stderr)
    return 0
