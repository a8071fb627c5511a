"""Real PX4 logs through README "Train on your own drone", as a new user would run it, and their frames checked.

    .venv/bin/python benchmarks/real_flights.py LOGDIR [--markdown docs/results/real_flights.md]

``LOGDIR`` holds ``.ulg`` files (in subfolders, any depth) and, optionally, ``SOURCES.tsv``: one line per log,
tab-separated ``file  repo  commit  path  licence  note`` (``file`` relative to ``LOGDIR``; lines starting
with ``#`` are comments), naming where each log came from; a line whose file is absent is listed as not
available. The logs are third-party data: they stay outside the repository, and nothing here needs them.

For each log:

1. **what it is**, from the log itself: board (``ver_hw``; ``PX4_SITL`` or a POSIX build is a simulation),
   duration, ``SDLOG_PROFILE``, the rates of the topics ``bag2dataset`` reads;
2. **the README's commands verbatim** (the ``commands`` block of README.md, in a scratch directory whose
   ``logs/`` holds only this log): the conversion's one-line refusal, or, when it converts, the fine-tune and
   ``lhdyn evaluate``'s output (model and baselines per test flight);
3. **frames checked against each other** (:mod:`lhdyn_ros.data.frame_check`) on a conversion at the log's own
   rates (``--min-log-rate 3 --max-gap 0.5 --split train``, the first motor source that converts): ``v``
   against ``dp/dt``, the specific force against the body z axis, ``ω`` against the attitude's derivative.

Runs ``lhdyn`` at ``nice -n 15`` on one torch thread.
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lhdyn_ros import files  # noqa: E402
from lhdyn_ros.data import frame_check, ulog  # noqa: E402
from lhdyn_ros.data.flight import Dataset  # noqa: E402

MARK = "<!-- commands: test/test_readme_own_drone.py"
RATE_TOPICS = ("vehicle_odometry", "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
               "actuator_motors", "actuator_outputs", "esc_status")
OWN_RATES = ["--min-log-rate", "3", "--max-gap", "0.5", "--split", "train"]


def readme_commands() -> list[str]:
    """The ``lhdyn`` lines of README "Train on your own drone"'s command block (the node line is not run)."""
    text = (REPO / "README.md").read_text()
    body = re.search(r"```bash\n(.*?)```", text[text.index(MARK):], re.S).group(1)
    return [ln.strip() for ln in body.splitlines() if ln.strip().startswith(".venv/bin/lhdyn ")]


def sources(logdir: Path) -> list[dict]:
    """The logs to report: SOURCES.tsv's lines (in its order), then any other ``.ulg`` under ``logdir``."""
    rows, seen = [], set()
    tsv = logdir / "SOURCES.tsv"
    if tsv.is_file():
        keys = ("file", "repo", "commit", "path", "licence", "note")
        for line in tsv.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                row = dict(zip(keys, (line.split("\t") + [""] * len(keys))[:len(keys)], strict=True))
                rows.append(row)
                seen.add(row["file"])
    for p in sorted(logdir.rglob("*.ulg")):
        rel = str(p.relative_to(logdir))
        if rel not in seen:
            rows.append({"file": rel, "repo": "", "commit": "", "path": "", "licence": "", "note": ""})
    return rows


def describe(path: Path) -> dict:
    """What the log is, from its own header, parameters and topic rates (``error`` when pyulog cannot read it)."""
    from pyulog import ULog

    try:
        u = ULog(str(path), list(RATE_TOPICS))
    except Exception as exc:  # a damaged file or an LFS pointer: bag2dataset's line says which
        return {"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
    hw = u.msg_info_dict.get("ver_hw", "?")
    os_name = str(u.msg_info_dict.get("sys_os_name", ""))
    sim = "SITL" in str(hw).upper() or os_name.lower() in ("linux", "posix", "darwin")
    rates = {}
    for d in u.data_list:
        rate = ulog._rate(d.data["timestamp"])
        rates[d.name] = max(rates.get(d.name, 0.0), rate)
    prof = u.initial_parameters.get("SDLOG_PROFILE")
    return {"kind": ("simulation" if sim else "hardware") + f" ({hw})",
            "duration_s": (u.last_timestamp - u.start_timestamp) * 1e-6,
            "profile": "not logged" if prof is None else str(int(prof)), "rates": rates}


def run(cmd: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    return subprocess.run(f"nice -n 15 {cmd}", shell=True, cwd=cwd, env=env, capture_output=True, text=True)


def error_line(r: subprocess.CompletedProcess, log: Path, name: str) -> str:
    lines = [ln for ln in r.stderr.replace("\r", "\n").splitlines() if "error:" in ln]
    line = lines[-1].strip() if lines else (r.stderr.strip().splitlines() or ["(no message)"])[-1]
    return line.replace(str(log), name)


def readme_run(log: Path, name: str, cmds: list[str]) -> dict:
    """The README's commands verbatim in a scratch directory: ``logs/`` holds only ``log``."""
    with tempfile.TemporaryDirectory(prefix="real_flights_") as tmp:
        work = Path(tmp)
        (work / "logs").mkdir()
        (work / "logs" / log.name).symlink_to(log.resolve())
        (work / ".venv").symlink_to(Path(sys.prefix))
        out = {"commands": cmds, "outputs": []}
        for cmd in cmds:
            r = run(cmd, work)
            if r.returncode:
                out["refused"] = f"`{cmd.split()[1]}` exit {r.returncode}: " + error_line(r, work / "logs" / log.name,
                                                                                      name)
                return out
            out["outputs"].append(r.stdout)
        return out


def own_rates_check(log: Path, name: str) -> dict:
    """Convert at the log's own rates (the first motor source that converts) and check the frames per flight."""
    with tempfile.TemporaryDirectory(prefix="real_flights_") as tmp:
        last = ""
        for src in ulog.MOTOR_SOURCES:
            ds_dir = Path(tmp) / src
            r = run(f"{shlex.quote(sys.executable)} -m lhdyn_ros.cli bag2dataset {shlex.quote(str(log))} -o "
                    f"{shlex.quote(str(ds_dir))} --quiet --motor-source {src} {' '.join(OWN_RATES)}", Path(tmp))
            if r.returncode == 0:
                ds = Dataset.open(ds_dir)
                flights = [(f.name, f.summary(), frame_check.check(f, ds.dt)) for f in ds.flights()]
                return {"motor_source": src, "flights": flights,
                        "repairs": ds.manifest["repairs"].get(str(log), {})}
            last = error_line(r, log, name)
        return {"refused": last}


def _fmt_rates(rates: dict) -> str:
    return ", ".join(f"{t} {rates[t]:.0f}" for t in RATE_TOPICS if t in rates) or "none of them"


def markdown(logdir: Path, rows: list[dict], results: dict, cmds: list[str]) -> str:
    repos = sorted({r["repo"] for r in rows if r["repo"]})
    out = [
        "Real PX4 logs from public repositories (`benchmarks/real_flights.py LOGDIR`; the logs are not in this "
        f"repository): {', '.join(f'[{r}](https://github.com/{r})' for r in repos)}. Each log is run through "
        "README \"Train on your own drone\"'s commands verbatim, alone in `logs/`: "
        + "; ".join(f"`{c}`" for c in cmds) + ". Its frames are then checked against each other on a "
        f"conversion at its own rates (`bag2dataset LOG {' '.join(OWN_RATES)}`, the first `--motor-source` "
        "that converts): |v − dp/dt| / |v| and the per-axis correlation of v with dp/dt (world ENU); the angle "
        "between the specific force dv/dt − g and the body z axis (a flipped world or body axis gives ~180°); "
        "|ω − ω(dq/dt)| / |ω| and its per-axis correlation (body FLU). Position and velocity logged at ~10 Hz "
        "are interpolated onto the 100 Hz grid, which bounds these figures.",
        "",
        "| log | source (repository, path, licence) | what | duration | SDLOG_PROFILE | logged rates, Hz "
        "| README commands |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        res = results[row["file"]]
        src = f"{row['repo']} `{row['path']}` ({row['licence']})" if row["repo"] else "(not named)"
        if row["note"]:
            src += f"; {row['note']}"
        if res.get("absent"):
            out.append(f"| {row['file']} | {src} | | | | | not available here |")
            continue
        d = res["describe"]
        if "error" in d:
            what = dur = prof = rates = ""
        else:
            what, dur, prof, rates = d["kind"], f"{d['duration_s']:.0f} s", d["profile"], _fmt_rates(d["rates"])
        readme = res["readme"].get("refused") or "converted, trained and evaluated (below)"
        out.append(f"| {row['file']} | {src} | {what} | {dur} | {prof} | {rates} | {readme} |")
    out += ["", "Frames checked at each log's own rates, per converted flight (pieces split at gaps):", "",
            "| log | motor source | flight | duration | mean speed | v vs dp/dt | corr x y z | thrust axis median "
            "/ p90 | ω vs dq/dt | corr x y z |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        res = results[row["file"]]
        if res.get("absent") or "check" not in res:
            continue
        c = res["check"]
        if "refused" in c:
            out.append(f"| {row['file']} | | {c['refused']} | | | | | | | |")
            continue
        for name, summ, k in c["flights"]:
            vc = " ".join(f"{x:.2f}" for x in k["v_vs_dp_dt_corr"])
            wc = " ".join(f"{x:.2f}" for x in k["w_vs_dq_dt_corr"])
            out.append(f"| {row['file']} | {c['motor_source']} | {name} | {summ['duration_s']:.1f} s | "
                       f"{summ['mean_speed']:.2f} m/s | {k['v_vs_dp_dt']:.3f} | {vc} | "
                       f"{k['thrust_axis_deg_median']:.1f}° / {k['thrust_axis_deg_p90']:.1f}° | "
                       f"{k['w_vs_dq_dt']:.3f} | {wc} |")
    trained = [row for row in rows if results[row["file"]].get("readme", {}).get("outputs")
               and len(results[row["file"]]["readme"]["outputs"]) == len(cmds)]
    for row in trained:
        out += ["", f"`lhdyn evaluate` on {row['file']} (README commands):", "", "```",
                results[row["file"]]["readme"]["outputs"][-1].rstrip(), "```"]
    if not trained:
        out += ["", "No log here converts with the README's commands, so none was fine-tuned: each one present "
                "is refused in one line (the topic, its rate and the profile to log with; or what the file is)."]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logdir", type=Path, help="directory of .ulg files (and SOURCES.tsv)")
    ap.add_argument("--markdown", type=Path, default=REPO / "docs" / "results" / "real_flights.md",
                    help="table to write (default docs/results/real_flights.md)")
    a = ap.parse_args(argv)
    cmds = readme_commands()
    rows = sources(a.logdir)
    results = {}
    for row in rows:
        log = a.logdir / row["file"]
        if not log.is_file():
            results[row["file"]] = {"absent": True}
            print(f"{row['file']}: not in {a.logdir}", flush=True)
            continue
        res = {"describe": describe(log), "readme": readme_run(log, row["file"], cmds)}
        print(f"{row['file']}: {res['readme'].get('refused', 'converted')}", flush=True)
        if "error" not in res["describe"]:
            res["check"] = own_rates_check(log, row["file"])
        results[row["file"]] = res
    files.write_text(a.markdown, markdown(a.logdir, rows, results, cmds))
    print(f"wrote {a.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
