"""lhdyn sweep and sweep-report: sweeps of two trials (and one that fails) of a few iterations through a local
Ray and through one separately started ``ray start --head`` on 127.0.0.1 (shared by the tests that join a
cluster), resume, the report, failed trials, bad study files.

Every Ray of these tests runs with its own ``RAY_TMPDIR``; the teardowns end exactly those processes (found
by that variable in their environment) and check that none outlives its sweep or the head. What needs no Ray
of its own (the report, refusals before Ray starts) runs in this process through ``cli.main``.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import synthetic_flights as sf

from lhdyn_ros import cli

REPO = Path(__file__).resolve().parents[1]
ray = pytest.importorskip("ray", reason="ray[tune] is in requirements.txt; lhdyn sweep needs it")

STUDY = """
name: tiny_history
table: history_unroll
fixed: {parametrisation: paper, predictor: decoupled, batch: 16, eval_every: 3, valid_windows: 64}
grid: {encoder: [mlp, tcn]}
cases: [{history: 1, unroll: 1}, {history: 20, unroll: 10, iterations: 6}]
exclude: [{history: 1, encoder: tcn}, {history: 20, encoder: mlp}]
parametrisations: {paper: {}}
evaluation: {horizon: 60, stride: 40, protocols: [paper, coupled]}
budgets:
  cpu: {preset: compact, iterations: 6, seeds: [0]}
"""


def _ray_pids(tmpdir: str) -> list:
    """Processes of this test's Ray (environment or open files under its RAY_TMPDIR), nobody else's."""
    from lhdyn_ros.sweep import processes_under
    return processes_under(tmpdir)


def _gone(tmpdir: str, wait=15.0) -> list:
    """The test's Ray processes still alive after up to ``wait`` s (a stopping Ray takes a moment)."""
    deadline = time.time() + wait
    while _ray_pids(tmpdir) and time.time() < deadline:
        time.sleep(0.25)
    left = []
    for p in _ray_pids(tmpdir):
        try:
            left.append((p, Path(f"/proc/{p}/cmdline").read_bytes()[:80]))
        except OSError:
            pass
    return left


def _end(pids, grace=5.0):
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in pids:
            try:
                os.kill(p, sig)
            except ProcessLookupError:
                pass
        deadline = time.time() + grace
        while time.time() < deadline and any(Path(f"/proc/{p}").exists() and not _zombie(p) for p in pids):
            time.sleep(0.2)


def _zombie(pid) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _new_ray_env() -> dict:
    tmpdir = tempfile.mkdtemp(prefix="lhr-", dir="/tmp")  # short: Ray's socket paths live under it
    return dict(os.environ, RAY_TMPDIR=tmpdir, OMP_NUM_THREADS="1",
                PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))


@pytest.fixture
def ray_env():
    """The environment of a sweep on a local Ray of its own; no process of it may outlive the test."""
    env = _new_ray_env()
    yield env
    _end(_ray_pids(env["RAY_TMPDIR"]))  # a local Ray has stopped by itself; anything left is ended
    left = _gone(env["RAY_TMPDIR"])
    assert not left, f"Ray processes outlived the test: {left}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head():
    """One ``ray start --head`` on 127.0.0.1 (2 CPUs) for the sweeps that join a running cluster
    (``--address``): ``{"env", "address", "pids"}``. Ended at the end of the module; none of its processes
    may be left."""
    env = _new_ray_env()
    port = _free_port()
    ray_cli = str(Path(sys.executable).parent / "ray")
    start = subprocess.run([ray_cli, "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                            "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
                           env=env, capture_output=True, text=True, timeout=120)
    try:
        assert start.returncode == 0, start.stderr[-2000:]
        pids = _ray_pids(env["RAY_TMPDIR"])
        assert pids
        yield {"env": env, "address": f"127.0.0.1:{port}", "pids": pids}
    finally:
        _end(_ray_pids(env["RAY_TMPDIR"]))
        left = _gone(env["RAY_TMPDIR"])
        assert not left, f"processes of the Ray head outlived the tests: {left}"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return sf.make_dataset(tmp_path_factory.mktemp("sweep") / "ds", n_train=2, n_valid=1, n_test=1, seconds=4)


def _study(tmp_path, text=STUDY):
    p = tmp_path / "study.yaml"
    p.write_text(text)
    return p


def _lhdyn(env, *args, timeout=600):  # a hang guard, not a speed limit: a loaded 2-core machine is slow
    return subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout)


def _cli(capsys, *args):
    """``lhdyn ARGS`` in this process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _check_results(out: Path, tcn_steps=6):
    results = sorted((out / "results").glob("*.json"))
    assert [p.stem for p in results] == ["paper-mlp-decoupled-H1-U1-vqwu-s0", "paper-tcn-decoupled-H20-U10-vqwu-s0"]
    for p in results:
        r = json.loads(p.read_text())
        assert r["status"] == "ok" and r["steps"] == (tcn_steps if r["train"]["encoder"] == "tcn" else 6)
        for prot in ("paper", "coupled"):
            m = r["metrics"][prot]
            assert m["windows"] > 0 and all(0 < m[k] < 100 for k in ("dv", "dw", "dq", "dp"))
        assert r["flights"] and r["flights"][0]["coupled"]["windows"] == r["metrics"]["coupled"]["windows"]
        assert (out / "runs" / p.stem / "model.pt").is_file()
    return [json.loads(p.read_text()) for p in results]


TCN_KEY = "paper-tcn-decoupled-H20-U10-vqwu-s0"


@pytest.mark.integration
@pytest.mark.slow
def test_local_sweep_killed_resumed_and_reported(dataset, tmp_path, ray_env, ray_head, capsys):
    """kill -9 of the driver and its Ray while the second trial trains; --resume runs only what was
    unfinished, the interrupted training continues from its checkpoint, and no Ray process is left.
    A second --resume (on the started head) re-runs nothing; the report of the sweep."""
    out = tmp_path / "sweep"
    study = _study(tmp_path, STUDY.replace("iterations: 6}]", "iterations: 30}]"))
    cmd = [sys.executable, "-m", "lhdyn_ros.cli", "sweep", str(study), "--dataset", str(dataset), "--out", str(out),
           "--num-cpus", "1"]
    driver = subprocess.Popen(cmd, env=ray_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ckpt = out / "runs" / TCN_KEY / "last.pt"
    deadline = time.time() + 1500  # a hang guard (a loaded 2-core machine is slow; a quiet one needs ~30 s)
    while not ckpt.exists() and driver.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    # SIGKILL of the driver and its local Ray at once (a crashed machine): a worker left running would
    # finish the trial before the driver's death reached it, and --resume would have nothing to continue
    for pid in [driver.pid, *_ray_pids(ray_env["RAY_TMPDIR"])]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    driver.wait()
    assert ckpt.exists(), driver.stderr.read()[-3000:]
    finished = {p.stem for p in (out / "results").glob("*.json")}
    assert finished == {"paper-mlp-decoupled-H1-U1-vqwu-s0"}  # the TCN trial was killed while it trained

    rc, _, err = _cli(capsys, "sweep", study, "--dataset", dataset, "--out", out, "--num-cpus", 1)
    assert rc == 2 and "--resume" in err  # never overwrites a sweep
    r = _lhdyn(ray_env, "sweep", study, "--dataset", dataset, "--out", out, "--num-cpus", 1, "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] == 2 and summary["failed"] == []
    assert summary["finished_before"] == 1 and summary["ran_now"] == 1
    assert summary["resumed_from_checkpoint"] == 1  # the interrupted one, from last.pt
    records = _check_results(out, tcn_steps=30)
    left = _gone(ray_env["RAY_TMPDIR"])
    assert not left, f"Ray processes left after the resumed sweep: {left}"

    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}
    r = _lhdyn(ray_head["env"], "sweep", study, "--dataset", dataset, "--out", out, "--address",
               ray_head["address"], "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ran_now"] == 0 and summary["finished_before"] == 2  # nothing finished is re-run
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}

    # the report: our numbers in the Table I layout next to the paper's, the orderings, the plots
    md, plots = tmp_path / "report.md", tmp_path / "plots"
    rc, _, err = _cli(capsys, "sweep-report", out, "--markdown", md, "--plots", plots)
    assert rc == 0, err
    text = md.read_text()
    mlp = next(x for x in records if x["train"]["encoder"] == "mlp")["metrics"]["coupled"]
    tcn = next(x for x in records if x["train"]["encoder"] == "tcn")["metrics"]["paper"]
    assert f"| 1 | 1 | {mlp['dv']:.3f} (1.325 / 1.335) | {mlp['dq']:.3f} (0.366 / 0.334) |" in text
    assert f"{tcn['dv']:.3f} (0.062 / 0.042) | {tcn['dq']:.3f} (0.016 / 0.006) |" in text
    assert "TCN best in every (H, U) row | paper | coupled | no data" in text  # one row, no other encoders
    tcn_coupled = next(x for x in records if x["train"]["encoder"] == "tcn")["metrics"]["coupled"]
    ratios = f"δv {mlp['dv'] / tcn_coupled['dv']:.1f}× δq {mlp['dq'] / tcn_coupled['dq']:.1f}×"
    assert f"MLP H1 U1 / TCN H20 U10: {ratios}" in text
    assert "| paper | TCN best in every (H, U) row | pitcn | paper's numbers | held (dv 9/9, dq 9/9) |" in text
    assert sorted(p.name for p in plots.glob("*.png")) == ["tiny_history_paper_coupled_vs_H.png",
                                                           "tiny_history_paper_paper_vs_H.png"]


@pytest.mark.integration
@pytest.mark.slow
def test_sweep_on_a_started_ray_head_with_a_failed_trial(dataset, tmp_path, ray_head, capsys):
    """The two trials and a third that lhdyn train refuses (windows longer than every flight) on the started
    head: the two finish, the third fails (exit 1, its one line), the head keeps running, the report lists it."""
    failing = "paper-mlp-decoupled-H1-U100000-vqwu-s0"
    study = STUDY.replace("cases: [{history: 1, unroll: 1},",
                          "cases: [{history: 1, unroll: 1}, {history: 1, unroll: 100000},")
    out = tmp_path / "sweep"
    r = _lhdyn(ray_head["env"], "sweep", _study(tmp_path, study), "--dataset", dataset, "--out", out,
               "--address", ray_head["address"])
    assert r.returncode == 1, r.stderr[-3000:]
    assert f"on Ray at {ray_head['address']}" in r.stderr
    assert f"[failed] {failing}" in r.stderr and "long enough" in r.stderr, r.stderr[-3000:]
    _check_results(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == [failing] and summary["finished"] == 2 and summary["trials"] == 3
    assert all(Path(f"/proc/{p}").exists() for p in ray_head["pids"][:1])  # the driver leaves the cluster running
    rc, text, err = _cli(capsys, "sweep-report", out)
    assert rc == 0 and "Table I, parametrisation `paper`" in text, err
    assert "Failed trials of `tiny_history`" in text and failing in text and "long enough" in text


@pytest.mark.integration
@pytest.mark.parametrize("text, message", [
    ("name: x\ntable: nope\nbudgets: {cpu: {}}\n", "table must be one of"),
    ("name: x\ntable: inputs\ngrid: {colour: [1]}\nbudgets: {cpu: {}}\n", "unknown option(s) ['colour']"),
    ("name: x\ntable: inputs\nbudgets: {paper: {}}\n", "no budget 'cpu'"),
    ("name: x\ntable: inputs\n: : :\n", "not valid YAML"),
    ("name: x\ntable: inputs\nfixed: {parametrisation: paper, rate_prior: last}\nbudgets: {cpu: {}}\n",
     "rate_prior needs attitude_frame"),
    ("name: x\ntable: inputs\nevaluation: {horizon: 0}\nbudgets: {cpu: {}}\n", "--horizon: must be >= 1"),
])
def test_bad_study_file_gives_one_line(dataset, tmp_path, capsys, text, message):
    rc, _, err = _cli(capsys, "sweep", _study(tmp_path, text), "--dataset", dataset, "--out", tmp_path / "o")
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()
    assert cli.COMMANDS["sweep"][0] == "lhdyn_ros.sweep"


@pytest.mark.integration
def test_resume_refuses_another_study_or_dataset(dataset, tmp_path, capsys):
    """In a real ``lhdyn sweep`` process (its whole stderr is the one line) and in this one."""
    from lhdyn_ros.sweep import load_study
    study = _study(tmp_path)
    out = tmp_path / "sweep"
    out.mkdir()
    saved = load_study(study)
    saved["dataset_fingerprint"] = "another"
    (out / "study.json").write_text(json.dumps(saved))
    r = _lhdyn(dict(os.environ, PYTHONPATH=str(REPO)), "sweep", study, "--dataset", dataset, "--out", out, "--resume")
    assert r.returncode == 2 and "the dataset differs" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    saved["fingerprint"] = "another"
    (out / "study.json").write_text(json.dumps(saved))
    rc, _, err = _cli(capsys, "sweep", study, "--dataset", dataset, "--out", out, "--resume")
    assert rc == 2 and "the study differs" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in out.iterdir()) == ["study.json"]  # nothing started


def test_studies_expand_as_the_paper_tables():
    from lhdyn_ros.sweep import load_study
    t1 = load_study(REPO / "studies" / "table1_history_unroll.yaml", "cpu")
    assert len(t1["trials"]) == 2 * (1 + 9 * 4)
    assert {t["parametrisation"] for t in t1["trials"]} == {"paper", "bundled"}
    bundled = next(t for t in t1["trials"] if t["parametrisation"] == "bundled")["train"]
    assert bundled["velocity_frame"] == "body" and bundled["detach_attitude"] is True
    t2 = load_study(REPO / "studies" / "table2_predictors.yaml", "paper")
    assert len({t["seed"] for t in t2["trials"]}) == 10 and t2["trials"][0]["train"]["iterations"] == 50000
    mh = next(t for t in t2["trials"] if t["train"]["predictor"] == "multi_head" and t["parametrisation"] == "bundled")
    assert mh["train"]["detach_attitude"] is False  # a decoupled-only option
    t3 = load_study(REPO / "studies" / "table3_inputs.yaml", "cpu")
    assert len(t3["trials"]) == 14 and all(t["train"]["inputs"].endswith("u") for t in t3["trials"])


@pytest.mark.integration
def test_other_commands_never_import_ray():
    code = ("import sys, lhdyn_ros.cli, lhdyn_ros.train, lhdyn_ros.evaluate, lhdyn_ros.engine, "
            "lhdyn_ros.sweep, lhdyn_ros.sweep_report, lhdyn_ros.node.predictor_node; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    r = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(REPO)),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def _fake_sweep(root: Path, study_file: str, metric_fn, flights=(("slow", 1.0, 2.0), ("fast", 3.0, 5.0))):
    """A sweep directory with the real study's trials and results made up by ``metric_fn(train) -> (dv, dq)``
    (no Ray, no training): for the report's layouts and ordering checks."""
    from lhdyn_ros.sweep import load_study
    study = load_study(REPO / "studies" / study_file, "cpu")
    (root / "results").mkdir(parents=True)
    (root / "study.json").write_text(json.dumps(study))
    for t in study["trials"]:
        dv, dq = metric_fn(t["train"])
        m = {"dv": dv, "dw": 2 * dv, "dq": dq, "dp": 0.1, "dp_final": 0.2, "windows": 10}
        rec = {"key": t["key"], "parametrisation": t["parametrisation"], "seed": t["seed"], "train": t["train"],
               "metrics": {"paper": m, "coupled": m},
               "flights": [{"flight": n, "mean_speed": a, "max_speed": b, "windows": 5,
                            "paper": {**m, "dv": dv * a}, "coupled": {**m, "dv": dv * a}} for n, a, b in flights]}
        (root / "results" / f"{t['key']}.json").write_text(json.dumps(rec))
    return root


def test_report_layouts_and_orderings(tmp_path):
    from lhdyn_ros import sweep_report as R

    def t1(o):  # H and U help, TCN best, except that GRU is best at H 20 U 10 (one row not held)
        enc = {"mlp": 4.0, "lstm": 2.0, "gru": 3.0, "tcn": 1.0}[o["encoder"]]
        if o["encoder"] == "gru" and o["history"] == 20 and o["unroll"] == 10:
            enc = 0.1
        return enc / (o["history"] * o["unroll"]), 0.5 * enc / o["history"]

    def t2(o):
        return {"full_state": 3.0, "multi_head": 2.0, "decoupled": 1.0}[o["predictor"]], 0.01

    def t3(o):  # every input lowers every error
        n = len(o["inputs"].split(","))
        return 1.0 / n, 0.1 / n

    sweeps = [R.load_sweep(_fake_sweep(tmp_path / name, f, fn)) for name, f, fn in
              (("t1", "table1_history_unroll.yaml", t1), ("t2", "table2_predictors.yaml", t2),
               ("t3", "table3_inputs.yaml", t3))]
    text = R.report(sweeps)
    levels = {line.split(" ")[0] for line in text.splitlines() if line.startswith("#")}
    assert levels == {"###", "####"}  # a fragment for a document's "## Results" section, no title of its own
    row = "| table1_history_unroll | {} | {} | coupled | {} |"
    assert row.format("TCN best in every (H, U) row", "paper", "not held (dv 8/9, dq 8/9)") in text
    assert row.format("U↑: a longer multi-step loss lowers the error (each encoder and H over U 1→5→10)", "bundled",
                      "held (dv 12/12, dq 0/12)".replace("held", "not held")) in text  # δq does not depend on U
    assert "| table1_history_unroll | H↑: a longer history lowers the error (MLP H1→5, each encoder and U over H " \
           "5→10→20) | paper | paper | held (dv 13/13, dq 13/13) |" in text
    assert "| table1_history_unroll | TCN H20 U10 against MLP H1 U1 | paper | paper | MLP H1 U1 / TCN H20 U10: " \
           "δv 800.0× δq 80.0×" in text
    assert "| table2_predictors | decoupled best on every flight | bundled | paper | not held (dv 2/2, dq 0/2) |" \
        in text  # equal δq is not lower
    assert "| slow | 1.00 | 2.00 | 3.000 ± 0.000 | 0.010 ± 0.000 | 2.000 ± 0.000 | 0.010 ± 0.000 | 1.000 ± 0.000 |" \
        in text
    assert "| **all windows** | | | 3.000 ± 0.000 | 0.010 ± 0.000 | 2.000 ± 0.000 |" in text
    assert "| fast | 3.00 | 5.00 | 9.000 ± 0.000 |" in text.split("### Table II")[1]
    assert "| table3_inputs | all inputs best (each error against every subset holding its quantity) | paper | " \
           "coupled | held (dv 3/3, dw 3/3, dq 3/3) |" in text
    assert "| ✓ | ✓ | ✓ | 0.250 (0.009 / 0.072) | 0.500 (0.008 / 0.091) | 0.025 (0.021 / 0.006) |" in text
    # the paper's own Table II: decoupled has the larger δq on one NeuroBEM flight (Race Track, 9.94 m/s)
    assert ("| paper | decoupled best on every flight | neurobem | paper's numbers | "
            "not held (dv 12/12, dq 11/12) |") in text
    paths = R.plots(sweeps, tmp_path / "plots")
    assert len(paths) == 4 and all(p.stat().st_size > 10_000 for p in paths)
