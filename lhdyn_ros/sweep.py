"""``lhdyn sweep``: a study (grid x parametrisations x seeds) as one resumable Ray Tune experiment.

A study file (YAML, see ``studies/``) names the trials; each trial is one ``lhdyn train`` run
(:func:`lhdyn_ros.train.train`) followed by one ``lhdyn evaluate`` (:func:`lhdyn_ros.evaluate.evaluate_models`)
of its best checkpoint on the study's split, horizon, stride and protocols, with torch using the trial's CPUs.

Study keys (every option name is an ``lhdyn train`` flag without ``--``: an option of
:class:`lhdyn_ros.train.TrainConfig`):

- ``name``, ``table`` (the report layout: ``history_unroll``, ``predictors`` or ``inputs``), ``description``;
- ``fixed``: options of every trial; ``grid``: option -> list, crossed; ``cases``: a list of option dicts,
  crossed with the grid; ``exclude``: option dicts (a value or a list of values) whose matches are dropped;
- ``parametrisations``: name -> options (every trial runs in each), ``adjust``: ``{when: {...}, set: {...}}``
  options set on the matching trials (e.g. an option that only exists for one predictor type);
- ``budgets``: name -> options plus ``seeds`` (list) and ``evaluation`` (overrides of ``evaluation``);
- ``evaluation``: ``split``, ``horizon``, ``protocols`` (``paper`` / ``coupled``), ``stride``, ``batch``.

Output in ``SWEEP/``: ``study.json`` (the expanded trial list), ``results/KEY.json`` (one per finished trial:
options, metrics per protocol overall and per flight, timings), ``failed/KEY.json`` (error of a failed
trial), ``runs/KEY/`` (the training run: checkpoints, ``train.log``), ``tune/`` (Ray Tune's experiment
state, for ``--resume``), ``summary.json``.

Resuming (``--resume``) restores the Tune experiment: finished trials are kept, unfinished and failed ones
run again, and an interrupted training run continues from its last checkpoint (``lhdyn train --resume``).
Ray is imported inside the functions that need it only (here and in :mod:`lhdyn_ros.parallel`).
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import sys
import time
from pathlib import Path

from . import files, options
from .errors import DataError, LhdynError, UsageError
from .parallel import quiet_ray_env, worker_env

TABLES = ("history_unroll", "predictors", "inputs")
_STUDY_KEYS = {"name", "table", "description", "fixed", "grid", "cases", "exclude", "parametrisations",
               "adjust", "budgets", "evaluation"}
#: the ``evaluation`` keys of a study that are :class:`lhdyn_ros.evaluate.EvalConfig` options (their
#: defaults are its); ``protocols`` lists the protocols each trial is scored under (default both)
_EVAL_OPTIONS = ("split", "horizon", "stride", "batch")
_PROTOCOLS = ("paper", "coupled")
#: options a study may not set: they come from the command line
_RESERVED = {"dataset", "out"}


def _train_fields() -> set:
    from .train import TrainConfig
    return set(options.names(TrainConfig)) - _RESERVED


# ------------------------------------------------------------------------------------------------ study
def load_study(path, budget: str = "cpu") -> dict:
    """Read a study file and expand it into ``{"name", "table", "budget", "evaluation", "trials": [...]}``.

    Each trial: ``key`` (unique, readable), ``parametrisation``, ``seed`` and ``train`` (TrainConfig
    options). Bad files raise :class:`DataError` naming the file and the key."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise DataError("study file not found", path) from None
    except yaml.YAMLError as exc:
        raise DataError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
    if not isinstance(doc, dict):
        raise DataError("a study file is a mapping (name, table, grid, budgets, ...)", path)
    unknown = set(doc) - _STUDY_KEYS
    if unknown:
        raise DataError(f"unknown study keys {sorted(unknown)}", path, hint=f"known: {sorted(_STUDY_KEYS)}")
    allowed = _train_fields()

    def study_options(d, where):
        if d is None:
            return {}
        if not isinstance(d, dict):
            raise DataError(f"{where} must be a mapping of options", path)
        bad = set(d) - allowed
        if bad:
            raise DataError(f"{where}: unknown option(s) {sorted(bad)}", path,
                            hint="options are lhdyn train's (its flags without --, e.g. encoder, history, unroll)")
        return dict(d)

    table = doc.get("table")
    if table not in TABLES:
        raise DataError(f"table must be one of {TABLES}, not {table!r}", path)
    budgets = doc.get("budgets") or {}
    if budget not in budgets:
        raise UsageError(f"no budget {budget!r} in the study", f"{path} (--budget)", hint=f"budgets: {sorted(budgets)}")
    bud = dict(budgets[budget] or {})
    seeds = bud.pop("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise DataError(f"budgets.{budget}.seeds must be a non-empty list of integers", path)
    from .evaluate import EvalConfig
    from .train import TrainConfig

    defaults = options.values(EvalConfig())
    evaluation = {**{k: defaults[k] for k in _EVAL_OPTIONS}, "protocols": list(_PROTOCOLS)}
    evaluation.update(doc.get("evaluation") or {})
    evaluation.update(bud.pop("evaluation", None) or {})
    bad = set(evaluation) - {*_EVAL_OPTIONS, "protocols"}
    if bad or not set(evaluation["protocols"]) <= set(_PROTOCOLS) or not evaluation["protocols"]:
        raise DataError(f"evaluation: unknown keys {sorted(bad)} or protocols {evaluation['protocols']}", path,
                        hint=f"keys {sorted([*_EVAL_OPTIONS, 'protocols'])}, protocols from [paper, coupled]")
    try:
        _eval_config(evaluation)
    except (UsageError, TypeError) as exc:
        raise DataError(f"evaluation: {exc}", path) from None
    bud = study_options(bud, f"budgets.{budget}")
    fixed = study_options(doc.get("fixed"), "fixed")
    grid = study_options(doc.get("grid"), "grid")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise DataError(f"grid.{k} must be a non-empty list", path)
    cases = doc.get("cases") or [{}]
    if not isinstance(cases, list):
        raise DataError("cases must be a list of option mappings", path)
    cases = [study_options(c, f"cases[{i}]") for i, c in enumerate(cases)]
    excludes = [study_options(e, f"exclude[{i}]") for i, e in enumerate(doc.get("exclude") or [])]
    params = doc.get("parametrisations") or {"default": {}}
    params = {str(n): study_options(p, f"parametrisations.{n}") for n, p in params.items()}
    adjust = []
    for i, a in enumerate(doc.get("adjust") or []):
        if not isinstance(a, dict) or set(a) != {"when", "set"}:
            raise DataError(f"adjust[{i}] must have exactly 'when' and 'set'", path)
        adjust.append((study_options(a["when"], f"adjust[{i}].when"), study_options(a["set"], f"adjust[{i}].set")))

    def matches(opts, cond):
        return all(opts.get(k) in (v if isinstance(v, list) else [v]) for k, v in cond.items())

    trials, seen = [], set()
    names = list(grid)
    for combo in itertools.product(*(grid[n] for n in names)):
        for case in cases:
            base = {**fixed, **dict(zip(names, combo)), **case}
            if any(matches(base, e) for e in excludes):
                continue
            for pname, popts in params.items():
                for seed in seeds:
                    opts = {**bud, **base, **popts, "seed": seed}
                    for cond, extra in adjust:
                        if matches(opts, cond):
                            opts.update(extra)
                    key = trial_key(pname, opts)
                    try:  # options that do not go together fail here, not hours into the sweep
                        options.build(TrainConfig, {**opts, "dataset": "", "out": ""})
                    except (UsageError, TypeError) as exc:
                        raise DataError(f"trial {key}: {exc}", path, hint="fix the study's options") from None
                    if key in seen:
                        raise DataError(f"two trials have the same options ({key})", path,
                                        hint="remove the duplicate grid value or case")
                    seen.add(key)
                    trials.append({"key": key, "parametrisation": pname, "seed": seed, "train": opts})
    if not trials:
        raise DataError("the study has no trials (everything excluded?)", path)
    study = {"name": doc.get("name") or path.stem, "table": table, "description": doc.get("description", ""),
             "file": str(path), "budget": budget, "evaluation": evaluation, "trials": trials}
    study["fingerprint"] = hashlib.sha256(json.dumps([study["evaluation"], trials], sort_keys=True)
                                          .encode()).hexdigest()[:16]
    return study


def trial_key(parametrisation: str, opts: dict) -> str:
    """A readable unique name: ``paper-tcn-decoupled-H20-U10-vqwu-s0`` (+ a hash of any other options)."""
    from .train import TrainConfig
    g = {**options.values(TrainConfig(dataset="", out="")), **opts}
    inputs = options.shown(g["inputs"]).replace(",", "").replace(" ", "")
    return f"{parametrisation}-{g['encoder']}-{g['predictor']}-H{g['history']}-U{g['unroll']}-{inputs}-s{g['seed']}"


# ------------------------------------------------------------------------------------------------ trial
def _eval_config(evaluation: dict):
    """The :class:`lhdyn_ros.evaluate.EvalConfig` of a study's ``evaluation`` (no baselines)."""
    from .evaluate import EvalConfig

    protocols = evaluation["protocols"]
    return EvalConfig(**{k: evaluation[k] for k in _EVAL_OPTIONS}, baselines=(),
                      protocol="both" if len(set(protocols)) == 2 else protocols[0])


def _compact(result: dict) -> dict:
    """Metrics per protocol without the per-step curves (kept for the overall numbers only)."""
    return {k: v for k, v in result.items() if k != "per_step"}


def run_trial(spec: dict, ctx: dict, threads: int, log=None) -> dict:
    """Train and evaluate one trial (the same calls as ``lhdyn train`` + ``lhdyn evaluate``); returns the
    record written to ``SWEEP/results/KEY.json``. A record that already exists is returned as it is."""
    import torch

    from .evaluate import evaluate_models
    from .train import TrainConfig, train

    out = Path(ctx["out"])
    res_path = out / "results" / f"{spec['key']}.json"
    if res_path.is_file():
        return json.loads(res_path.read_text())
    torch.set_num_threads(max(1, int(threads)))
    run_dir = out / "runs" / spec["key"]
    run_dir.mkdir(parents=True, exist_ok=True)
    resumed = (run_dir / "last.pt").is_file()
    with open(run_dir / "train.log", "a") as logf:
        def tlog(msg):
            logf.write(msg + "\n")
            logf.flush()
        t0 = time.time()
        cfg = options.build(TrainConfig, {**spec["train"], "dataset": ctx["dataset"], "out": str(run_dir)})
        summary = train(cfg, resume=resumed, quiet=True, log=tlog)
        t1 = time.time()
        ev = ctx["evaluation"]
        protocols = ev["protocols"]
        result = evaluate_models(ctx["dataset"], [str(run_dir / "model.pt")], labels=[spec["key"]],
                                 cfg=_eval_config(ev), progress=False)
        t2 = time.time()
        tlog(f"evaluated in {t2 - t1:.1f} s")
    by_protocol = {}
    for i, c in enumerate(result["candidates"]):
        by_protocol[c["protocol"]] = i
    for p in protocols:  # one-network predictors: the paper protocol is the coupled one
        by_protocol.setdefault(p, by_protocol.get("coupled", by_protocol.get("paper")))
    record = {
        "key": spec["key"], "study": ctx["study"], "parametrisation": spec["parametrisation"],
        "seed": spec["seed"], "train": spec["train"], "status": "ok",
        "metrics": {p: result["overall"][i] for p, i in by_protocol.items()},
        "flights": [{"flight": r["flight"], "mean_speed": r["mean_speed"], "max_speed": r["max_speed"],
                     "windows": r["windows"], **{p: _compact(r["results"][i]) for p, i in by_protocol.items()}}
                    for r in result["flights"]],
        "evaluation": {k: result[k] for k in ("split", "horizon", "stride", "skipped_flights")},
        "steps": summary["steps"], "best_val_loss": summary["best_val_loss"], "resumed": resumed,
        "train_seconds": t1 - t0, "eval_seconds": t2 - t1, "started_at": t0, "finished_at": time.time(),
        "threads": torch.get_num_threads(),
        "host": os.uname().nodename,
    }
    files.write_json(res_path, record)
    failed = out / "failed" / f"{spec['key']}.json"
    if failed.exists():
        failed.unlink()
    return record


def _tune_trial(config: dict) -> None:
    """The Ray Tune function trainable: one :func:`run_trial`, reported once."""
    import ray
    from ray import tune

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1)
    record = run_trial(config["spec"], config["ctx"], threads=max(1, int(round(cpus))))
    flat = {f"{p}_{m}": v for p, r in record["metrics"].items() for m, v in r.items() if m != "per_step"}
    tune.report({"done": 1, "train_seconds": record["train_seconds"], **flat})


# ------------------------------------------------------------------------------------------------ sweep
def _error_line(err) -> str:
    text = str(err).strip().splitlines()
    for line in reversed(text):  # the last line of a remote traceback names the exception
        if line.strip():
            return line.strip()[:400]
    return repr(err)[:400]


def _progress_callback(out: Path, total: int, log):
    from ray import tune

    class Progress(tune.Callback):
        """One line per finished or failed trial (in the driver)."""

        def __init__(self):
            self.started = set()
            self.t0 = time.time()

        def on_trial_start(self, iteration, trials, trial, **info):
            self.started.add(trial.config["spec"]["key"])

        def on_trial_complete(self, iteration, trials, trial, **info):
            key = trial.config["spec"]["key"]
            res = out / "results" / f"{key}.json"
            done = len(list((out / "results").glob("*.json")))
            if not res.is_file():
                return
            r = json.loads(res.read_text())
            if r.get("finished_at", 0) < self.t0:  # the driver stopped before Tune recorded it: not re-run
                log(f"lhdyn sweep: [{done}/{total}] {key}: finished before, kept")
                return
            parts = [f"{p} δv {m['dv']:.4g} δq {m['dq']:.4g}" for p, m in r["metrics"].items()]
            log(f"lhdyn sweep: [{done}/{total}] {key}: {', '.join(parts)} "
                f"(train {r['train_seconds']:.0f} s, evaluate {r['eval_seconds']:.0f} s"
                f"{', resumed' if r['resumed'] else ''})")

        def on_trial_error(self, iteration, trials, trial, **info):
            key = trial.config["spec"]["key"]
            err = getattr(trial, "error_file", None)
            text = Path(err).read_text() if err and Path(err).is_file() else "see the Tune trial log"
            files.write_json(out / "failed" / f"{key}.json", {"key": key, "status": "failed",
                                                               "error": _error_line(text), "log": err})
            log(f"lhdyn sweep: [failed] {key}: {_error_line(text)}")

    return Progress()


def processes_under(prefix: str) -> list:
    """PIDs (Linux /proc) of live processes with a file open under ``prefix`` or ``RAY_TMPDIR=prefix`` in
    their environment: the processes of one Ray session (its logs and sockets live under its directory)."""
    pids, me = [], os.getpid()
    proc = Path("/proc")
    if not proc.is_dir():
        return pids
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            if (entry / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
            hit = f"RAY_TMPDIR={prefix}".encode() in (entry / "environ").read_bytes().split(b"\0")
            if not hit:
                for fd in (entry / "fd").iterdir():
                    try:
                        if os.readlink(fd).startswith(prefix):
                            hit = True
                            break
                    except OSError:
                        continue
        except OSError:
            continue
        if hit:
            pids.append(int(entry.name))
    return pids


def _reap_stale_session(out: Path, log) -> None:
    """End what is left of the local Ray of a sweep driver that was killed (its agents can outlive it)."""
    info = out / "ray_session.json"
    if not info.is_file():
        return
    old = json.loads(info.read_text())
    try:
        driver = int(old["driver_pid"])
    except (ValueError, KeyError, TypeError):
        driver = None
    if driver is not None and files.pid_alive(driver):
        return  # that driver still runs (or the pid was reused): leave everything alone
    pids = processes_under(old.get("session_dir", "/nonexistent/"))
    for pid in pids:
        try:
            os.kill(pid, 9)
        except OSError:
            pass
    if pids:
        log(f"lhdyn sweep: ended {len(pids)} process(es) left by the stopped sweep's Ray session")
    info.unlink()


def run_sweep(study_path, dataset, out, address=None, cpus_per_trial: float = 1, gpus_per_trial: float = 0,
              budget: str = "cpu", resume: bool = False, num_cpus: int | None = None, log=print) -> dict:
    """Run (or resume) a study on Ray Tune; returns the summary (also ``SWEEP/summary.json``)."""
    from .data.flight import Dataset

    study = load_study(study_path, budget)
    ds = Dataset.open(dataset)  # bad dataset: one line before Ray starts
    out = Path(out).resolve()
    tune_dir = out / "tune"
    saved = out / "study.json"
    if saved.is_file():
        old = json.loads(saved.read_text())
        if not resume:
            raise UsageError("the sweep directory already holds a sweep", str(out),
                             hint="add --resume to continue it, or choose a new --out")
        if old.get("fingerprint") != study["fingerprint"]:
            raise UsageError(f"the study differs from the one this sweep started with ({old.get('file')}, "
                             f"budget {old.get('budget')})", str(out), hint="resume with the same study and --budget")
        if old.get("dataset_fingerprint") not in (None, ds.fingerprint()):
            raise UsageError(f"the dataset differs from the one this sweep started with ({old.get('dataset')})",
                             str(out), hint="resume with the same --dataset")
    if cpus_per_trial <= 0 or gpus_per_trial < 0:
        raise UsageError(f"--cpus-per-trial must be > 0 and --gpus-per-trial >= 0, got {cpus_per_trial:g} and "
                         f"{gpus_per_trial:g}", "lhdyn sweep")
    if gpus_per_trial == 0 and any(str(t["train"].get("device", "cpu")).startswith("cuda") for t in study["trials"]):
        raise UsageError(f"budget {budget!r} trains on CUDA but no GPU is asked for", "--gpus-per-trial",
                         hint="pass --gpus-per-trial 1 (or 0.5 to share a GPU between two trials)")
    out.mkdir(parents=True, exist_ok=True)
    study.update(dataset=str(Path(dataset).resolve()), dataset_fingerprint=ds.fingerprint())
    files.write_json(saved, study)
    total = len(study["trials"])
    finished_before = {p.stem for p in (out / "results").glob("*.json")}
    ctx = {"dataset": str(Path(dataset).resolve()), "out": str(out), "study": study["name"],
           "evaluation": study["evaluation"], "fingerprint": ds.fingerprint()}

    quiet_ray_env()
    import ray
    from ray import tune

    # a local Ray's workers inherit this environment (lhdyn_ros importable, one thread per CPU of a trial);
    # on a cluster, lhdyn_ros must be installed (or on PYTHONPATH) where `ray start` runs
    with worker_env(cpus_per_trial, [str(Path(__file__).resolve().parents[1])]):
        init = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR", configure_logging=True)
        if address:
            init["address"] = address
        else:
            init.update(num_cpus=num_cpus or os.cpu_count() or 1, object_store_memory=200 * 1024 ** 2,
                        _node_ip_address="127.0.0.1")
        started = time.time()
        if not address:
            _reap_stale_session(out, log)
        ray.init(**init)
        if not address:
            session = getattr(getattr(ray._private.worker, "_global_node", None), "get_session_dir_path", None)
            if session:
                files.write_json(out / "ray_session.json", {"driver_pid": os.getpid(), "session_dir": session()})
        try:
            trainable = tune.with_resources(_tune_trial, {"cpu": cpus_per_trial, "gpu": gpus_per_trial})
            callback = _progress_callback(out, total, log)
            if resume and tune.Tuner.can_restore(str(tune_dir)):
                tuner = tune.Tuner.restore(str(tune_dir), trainable=trainable, resume_unfinished=True,
                                           restart_errored=True)
                # Tune does not keep callbacks in its saved state: add the progress lines again
                tuner._local_tuner.get_run_config().callbacks = [callback]
                log(f"lhdyn sweep: resuming {tune_dir} ({len(finished_before)}/{total} trials finished)")
            else:
                if resume:
                    log(f"lhdyn sweep: nothing to resume in {tune_dir}, starting the sweep")
                tuner = tune.Tuner(
                    trainable,
                    param_space={"spec": tune.grid_search(study["trials"]), "ctx": ctx},
                    tune_config=tune.TuneConfig(reuse_actors=False,
                                                trial_dirname_creator=lambda t: t.config["spec"]["key"]),
                    run_config=tune.RunConfig(name="tune", storage_path=str(out), verbose=0, callbacks=[callback],
                                              failure_config=tune.FailureConfig(max_failures=0)),
                )
                log(f"lhdyn sweep: {study['name']} budget {budget}: {total} trials, {cpus_per_trial:g} CPU"
                    f"{f' + {gpus_per_trial:g} GPU' if gpus_per_trial else ''} per trial on "
                    f"{'Ray at ' + address if address else 'a local Ray'} -> {out}")
            grid = tuner.fit()
            errors = {}
            for r in grid:
                if r.error is not None:
                    key = r.config["spec"]["key"] if r.config else "?"
                    errors[key] = _error_line(r.error)
        finally:
            ray.shutdown()
            if not address and (out / "ray_session.json").is_file():
                (out / "ray_session.json").unlink()
    results = {p.stem for p in (out / "results").glob("*.json")}
    for key, line in errors.items():
        if key not in results and not (out / "failed" / f"{key}.json").exists():
            files.write_json(out / "failed" / f"{key}.json", {"key": key, "status": "failed", "error": line})
    failed = sorted(p.stem for p in (out / "failed").glob("*.json")) if (out / "failed").is_dir() else []
    ran = sorted(results - finished_before)
    records = [json.loads((out / "results" / f"{k}.json").read_text()) for k in ran]
    summary = {"study": study["name"], "budget": budget, "trials": total, "finished": len(results),
               "finished_before": len(finished_before), "ran_now": len(ran),
               "resumed_from_checkpoint": sum(1 for r in records if r.get("resumed")),
               "failed": failed, "errors": {k: json.loads((out / 'failed' / f'{k}.json').read_text())["error"]
                                            for k in failed},
               "seconds": time.time() - started}
    files.write_json(out / "summary.json", summary)
    log(f"lhdyn sweep: {summary['finished']}/{total} trials finished ({summary['finished_before']} before this run, "
        f"{summary['ran_now']} now, {summary['resumed_from_checkpoint']} of them from a training checkpoint), "
        f"{len(failed)} failed, {summary['seconds']:.0f} s")
    for k in failed:
        log(f"lhdyn sweep: failed: {k}: {summary['errors'][k]}")
    return summary


def add_arguments(p):
    p.add_argument("study", help="study file (YAML), e.g. studies/table1_history_unroll.yaml")
    p.add_argument("--dataset", required=True, help="dataset directory (from lhdyn bag2dataset)")
    p.add_argument("--out", required=True, help="sweep directory (results/, runs/, tune/)")
    p.add_argument("--address", help="join a running Ray cluster (e.g. 127.0.0.1:6379); default: a local Ray")
    p.add_argument("--cpus-per-trial", type=float, default=1, help="CPUs (= torch threads) per trial (default 1)")
    p.add_argument("--gpus-per-trial", type=float, default=0, help="GPUs per trial (default 0)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    p.add_argument("--budget", default="cpu", help="the study's budget: cpu (default) or paper")
    p.add_argument("--resume", action="store_true", help="continue a killed or stopped sweep in --out")


def run(args) -> int:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise LhdynError("Ray Tune is not installed", "lhdyn sweep",
                         hint="pip install 'ray[tune]' (or this package's [sweep] extra)") from None
    s = run_sweep(args.study, args.dataset, args.out, address=args.address, cpus_per_trial=args.cpus_per_trial,
                  gpus_per_trial=args.gpus_per_trial, budget=args.budget, resume=args.resume,
                  num_cpus=args.num_cpus, log=lambda m: print(m, file=sys.stderr, flush=True))
    return 1 if s["failed"] else 0
