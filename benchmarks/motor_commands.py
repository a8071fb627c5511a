"""Fine-tuning the bundled model from motor *commands* against from motor speeds, on the same flights.

    python benchmarks/motor_commands.py --work DIR [--minutes 4] [--iterations 400] [--curve 0.5]

Simulated flights (``lhdyn simulate --regime classic``, RotorPy Hummingbird) are converted once as recorded
(rotor speeds, rad/s) and once as a PX4 ULog per flight whose motors are PWM commands: ``c`` with ``(1 − m) c + m c² =
(ω / ω_max)²`` (thrust ∝ ω², PX4's thrust model with ``THR_MDL_FAC = m``), ``ω_max`` = 1500 rad/s, logged
as ``actuator_outputs`` 1000 + 1000 c µs. The ULogs are converted with the README's command (the thrust
curve is fitted, not given) and the same splits (``--valid`` / ``--test`` patterns). Both datasets are
fine-tuned from the bundled model with the README's recipe and evaluated with ``lhdyn evaluate`` (coupled,
60 steps, test flights; physics baselines fitted on each dataset's train flights). Prints the fitted curve
and each evaluation's overall table.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OMEGA_MAX = 1500.0


def lhdyn(*args) -> str:
    r = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", *map(str, args)], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"lhdyn {' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout


def to_ulogs(speeds: Path, out: Path, m: float) -> None:
    sys.path.insert(0, str(REPO / "test"))
    from ulog_writer import write_px4_flight

    from lhdyn_ros.data.flight import Dataset

    out.mkdir(parents=True, exist_ok=True)
    for f in Dataset.open(speeds).flights(mmap=False):
        y = np.clip(f.u / OMEGA_MAX, 0.0, 1.0) ** 2
        c = (-(1 - m) + np.sqrt((1 - m) ** 2 + 4 * m * y)) / (2 * m) if m > 0 else y
        write_px4_flight(out / f"{f.split}_{f.name}.ulg", f.t - f.t[0], f.p, f.v, f.q, f.w, 1000.0 + 1000.0 * c,
                         motor_source="actuator_outputs")


def overall(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith("| ") and ln.count("|") > 3
            and ln.split("|")[2].strip() == "coupled"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--iterations", type=int, default=400)
    ap.add_argument("--curve", type=float, default=0.5, help="THR_MDL_FAC of the simulated commands")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args(argv)
    w = a.work
    if not (w / "sim" / "manifest.json").is_file():
        lhdyn("simulate", "-o", w / "sim", "--minutes", a.minutes, "--seed", a.seed, "--jobs", 2,
              "--flight-seconds", 30, "--regime", "classic", "--quiet")
    if not (w / "speeds" / "dataset.json").is_file():
        lhdyn("bag2dataset", w / "sim", "-o", w / "speeds", "--quiet")
    if not (w / "commands" / "dataset.json").is_file():
        to_ulogs(w / "speeds", w / "ulog", a.curve)
        lhdyn("bag2dataset", *sorted((w / "ulog").glob("*.ulg")), "-o", w / "commands", "--valid", "valid_*",
              "--test", "test_*", "--quiet")
    motors = json.loads((w / "commands" / "dataset.json").read_text())["motors"]
    print(f"thrust curve: simulated m = {a.curve:g}, fitted m = {motors['curve']:.2f} "
          f"(R² {motors['thrust_curve_r2']:.4f})")
    for name in ("speeds", "commands"):
        run = w / f"run_{name}"
        if not (run / "model.pt").is_file():
            lhdyn("train", "--dataset", w / name, "--out", run, "--init", "bundled", "--parametrisation", "bundled",
                  "--iterations", a.iterations)
        print(f"\n{name}: lhdyn evaluate --model {run / 'model.pt'} --dataset {w / name}")
        print("| Model | protocol | δv [m²/s²] | δω [rad²/s²] | δq [rad] | δp mean [m] | δp at step 60 [m] |")
        for line in overall(lhdyn("evaluate", "--model", run / "model.pt", "--dataset", w / name)):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
