"""Choose, among fine-tuned checkpoints, the one whose planner tracks the validation references best.

    python benchmarks/choose_model.py out/dagger6/run out/dagger6/run_s1 ... [--markdown FILE] [--jobs 2]
    python benchmarks/choose_model.py out/dagger8/run_s1 out/ens8=out/dagger8/run,out/dagger8/run_s1,...

Each ``RUN/model.pt`` (or, given as ``DIR=RUN,RUN,...``, the ensemble of those runs' checkpoints, their
mean forecast, :class:`lhdyn_ros.planning.dynamics.EnsembleDynamics`, flown into ``DIR``) flies
``closed_loop.py --set validation --controllers physics,learned`` into ``RUN/validation`` (resumable, one file
per flight), in two stages: every run on ``--draws`` (two) draws of each reference; the runs whose learned
planner is at least ``--keep`` % below the physics planner pooled fly as many draws again; of those the one
with the lowest pooled learned RMSE is chosen (a tie: the first given). One draw of the aggressive references
decides more than the recipe does (one flight of the 8 m/s gusty racetrack moves a run from 20 % below the
physics planner to 100 % above), hence the second stage. The chosen run's model (``RUN/model.pt``, or an
ensemble's comma-separated checkpoints) is the last line printed; exit 1 when no run is kept. Never give it
the held-out set: it has none to give.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import closed_loop  # noqa: E402


def candidate(spec: str) -> tuple:
    """``(directory, model)`` of a run argument: ``RUN`` -> ``(RUN, "RUN/model.pt")``; ``DIR=RUN,RUN,...`` ->
    ``(DIR, "RUN/model.pt,RUN/model.pt,...")``, an ensemble flown into ``DIR``."""
    out, _, members = spec.partition("=")
    runs = [Path(r) for r in members.split(",") if r] if members else [Path(out)]
    for run in runs:
        if not (run / "model.pt").exists():
            raise FileNotFoundError(f"{run}/model.pt: no such checkpoint (give training run directories)")
    return Path(out), ",".join(str(run / "model.pt") for run in runs)


def fly(run: Path, model: str, draws: int, jobs: int) -> None:
    """The validation flights of ``model`` on ``draws`` draws into ``run/validation`` (those flown already
    are kept)."""
    closed_loop.main(["--set", "validation", "--model", model, "--controllers", "physics,learned",
                      "--replicates", str(draws), "--out", str(run / "validation"), "--jobs", str(jobs)])


def score(run: Path, draws: int) -> dict:
    """Pooled RMSE (m) of the learned and physics planners over ``draws`` draws of the validation set, and
    the gain (%, > 0: learned lower), from the flights' files under ``run/validation``."""
    out = {}
    for c in ("learned", "physics"):
        results = []
        for case in closed_loop.replicates(closed_loop.VALIDATION, draws):
            path = closed_loop.result_path(run / "validation", case, c)
            if not path.exists():
                raise FileNotFoundError(f"{path}: not flown (choose_model.py flies it; was the run cut short?)")
            results.append(json.loads(path.read_text()))
        out[c] = closed_loop.pooled(results)["rmse_m"]
    out["gain"] = 100.0 * (1.0 - out["learned"] / out["physics"])
    return out


def choose(scores: dict, keep: float, draws: int) -> tuple:
    """``(kept runs, chosen run or None)`` from ``scores[run][n]`` (:func:`score` on n draws): kept, the runs
    at least ``keep`` % below physics on ``draws`` draws; chosen, of those scored on ``2 * draws``, the lowest
    learned RMSE there."""
    kept = [run for run, s in scores.items() if s[draws]["gain"] >= keep]
    second = [run for run in kept if 2 * draws in scores[run]]
    chosen = min(second, key=lambda run: scores[run][2 * draws]["learned"]) if second else None
    return kept, chosen


def markdown(scores: dict, kept: list, chosen, keep: float, draws: int) -> str:
    lines = [f"Validation references (closed_loop.py --set validation), learned planner against the physics planner, "
             f"pooled RMSE, m. Kept: at least {keep:g} % below on {draws} draws; chosen: the lowest on {2 * draws}.",
             "", f"| run | {draws} draws: learned / physics | gain | {2 * draws} draws: learned / physics | gain | |",
             "|---|---|---|---|---|---|"]
    for run, s in scores.items():
        a = s[draws]
        row = f"| {run} | {a['learned']:.4f} / {a['physics']:.4f} | {a['gain']:.1f} % |"
        b = s.get(2 * draws)
        row += f" {b['learned']:.4f} / {b['physics']:.4f} | {b['gain']:.1f} % |" if b else " – | – |"
        row += " **chosen** |" if run == chosen else (" kept |" if run in kept else " |")
        lines.append(row)
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="training run directories (each with model.pt), or DIR=RUN,RUN,...: "
                    "the ensemble of those runs, flown into DIR")
    ap.add_argument("--draws", type=int, default=2, help="draws of each reference in the first stage (default 2)")
    ap.add_argument("--keep", type=float, default=25.0,
                    help="gain over the physics planner, %%, that takes a run to the second stage (default 25)")
    ap.add_argument("--jobs", type=int, default=1, help="flights side by side on a local Ray of N CPUs (default 1)")
    ap.add_argument("--markdown", default=None, help="write the table here")
    args = ap.parse_args(argv)
    try:
        models = {str(run): model for run, model in map(candidate, args.runs)}
    except FileNotFoundError as e:
        ap.error(str(e))
    scores = {}
    for run, model in models.items():
        fly(Path(run), model, args.draws, args.jobs)
        scores[run] = {args.draws: score(Path(run), args.draws)}
    kept, _ = choose(scores, args.keep, args.draws)
    for run in kept:
        fly(Path(run), models[run], 2 * args.draws, args.jobs)
        scores[run][2 * args.draws] = score(Path(run), 2 * args.draws)
    kept, chosen = choose(scores, args.keep, args.draws)
    from lhdyn_ros.tools import results as report

    report.publish(markdown(scores, kept, chosen, args.keep, args.draws), args.markdown)
    if chosen is None:
        print(f"choose_model: no run is {args.keep:g} % below the physics planner on {args.draws} draws",
              file=sys.stderr)
        return 1
    print(models[chosen])
    return 0


if __name__ == "__main__":
    sys.exit(main())
