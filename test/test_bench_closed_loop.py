"""benchmarks/closed_loop.py's controller list: lhdyn fly's, the slow known-disturbance bounds flown only when
named, an unknown name refused before anything flies."""
import pytest
from bench_scripts import load

from lhdyn_ros.planning import dynamics
from lhdyn_ros.planning.fly import CONTROLLERS


def test_the_default_run_leaves_out_the_known_disturbance_bounds_and_an_unknown_name_is_refused(tmp_path, capsys):
    bench = load("closed_loop")
    assert set(bench.CONTROLLERS) == set(CONTROLLERS) and set(bench.LABELS) == set(CONTROLLERS)
    assert set(bench.DEFAULT_CONTROLLERS) == set(CONTROLLERS) - set(dynamics.KNOWN_DISTURBANCE)
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--set", "validation", "--controllers", "physics,oracel", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and "unknown oracel" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before the run started


def test_the_comparison_line_gives_the_gain_to_a_tenth_of_a_percent_and_names_the_worse_references():
    bench = load("closed_loop")
    cases = [bench.Case("a", "circle:1", 1), bench.Case("b", "circle:1", 2)]
    rmse = {("a", "learned"): 0.0070, ("a", "physics"): 0.0100, ("b", "learned"): 0.0125, ("b", "physics"): 0.0110}
    table = {k: {"rmse_m": v, "crashed": False} for k, v in rmse.items()}
    pools = {"learned": {"rmse_m": 0.00703, "settled_m": 0.0090}, "physics": {"rmse_m": 0.0100, "settled_m": 0.0100}}
    line = bench._compare(cases, table, pools, "learned", "physics", "L")[1]
    assert line.startswith("L: pooled RMSE 29.7 % lower (0.0070 m against 0.0100 m")  # not rounded up to 30 %
    assert "on 1 of 2 references (b)" in line and "From 1.5 s on: 10.0 % lower" in line


def test_no_validation_or_training_flight_shares_a_seed_with_the_held_out_set():
    bench, dagger = load("closed_loop"), load("dagger")
    held = {c.seed for c in bench.HELDOUT}
    # each group of more flights as large as the next group's first seed allows; the last one twice its kinds
    firsts = [first for _, _, first in dagger.GROUPS]
    sizes = [b - a for a, b in zip(firsts, firsts[1:])] + [2 * len(dagger.GROUPS[-1][1])]
    more = [c for (label, kinds, first), n in zip(dagger.GROUPS, sizes)
            for c in dagger.extra_cases(n, kinds, label, first)]
    others = [c.seed for c in (*bench.VALIDATION, *bench.TUNING, *dagger.CASES[len(bench.TUNING):], *more)]
    assert len(set(others)) == len(others) and not held & set(others)
    assert any("aggressive" in c.kind for c in bench.VALIDATION)


def test_with_replicates_each_reference_is_judged_on_its_draws_pooled():
    bench = load("closed_loop")
    cases = bench.replicates((bench.Case("a", "circle:1", 1), bench.Case("b", "circle:1", 2)), 2)
    rmse = {"a": (0.0100, 0.0120), "a~1": (0.0100, 0.0060),   # a: worse on one draw, better pooled
            "b": (0.0060, 0.0040), "b~1": (0.0060, 0.0040)}   # b: 2 mm worse on both
    table = {}
    for name, (learned, physics) in rmse.items():
        for c, v in (("learned", learned), ("physics", physics)):
            table[(name, c)] = {"rmse_m": v, "crashed": False, "flown_s": 10.2, "warmup_s": 0.2, "max_error_m": v,
                                "effort_rad_s": 1.0, "plan_ms_p50": 1.0, "plan_ms_p99": 1.0, "plans": 1}
    (line,) = [x for x in bench._per_reference(cases, table, "learned", "physics", "L") if x]
    assert line == "L, each reference's 2 draws pooled: worse by more than 1 mm, or crashed more often, on 1 of 2 " \
                   "references (b +2.0 mm)."
    assert bench._per_reference(cases[::2], table, "learned", "physics", "L") == []  # one draw each: nothing to add


def test_choose_model_keeps_the_runs_well_below_physics_on_two_draws_and_takes_the_lowest_on_four():
    choose = load("choose_model").choose
    s = lambda learned: {"learned": learned, "physics": 0.020, "gain": 100 * (1 - learned / 0.020)}  # noqa: E731
    scores = {"a": {2: s(0.012), 4: s(0.018)}, "b": {2: s(0.014), 4: s(0.016)}, "c": {2: s(0.017)}}
    assert choose(scores, 25.0, 2) == (["a", "b"], "b")  # c is 15 % below: not flown again, not chosen
    assert choose(scores, 45.0, 2) == ([], None)


def test_choose_model_takes_a_run_or_an_ensemble_of_runs_flown_into_its_own_directory(tmp_path):
    candidate = load("choose_model").candidate
    for name in ("r0", "r1"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.pt").write_bytes(b"")
    r0, r1 = tmp_path / "r0", tmp_path / "r1"
    assert candidate(str(r0)) == (r0, str(r0 / "model.pt"))
    assert candidate(f"{tmp_path / 'ens'}={r0},{r1}") == (tmp_path / "ens", f"{r0 / 'model.pt'},{r1 / 'model.pt'}")
    with pytest.raises(FileNotFoundError, match="r2/model.pt"):
        candidate(f"{tmp_path / 'ens'}={r0},{tmp_path / 'r2'}")
