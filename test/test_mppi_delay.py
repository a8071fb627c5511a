"""``lhdyn fly --plan-delay``: lockstep with a real-time loop's delay, so a planner's sensitivity to it is
measured independently of the machine's load. A plan made from the state at t acts from t + S (the previous
plan's controls until then); with ``--compensate-delay`` it starts from the history rolled forward over the
delay under those controls, its time base t + ⌈S / dt⌉·dt (planner_node's latency compensation). Delay 0 is
the plain lockstep flight."""
import numpy as np
import pytest

from lhdyn_ros import state
from lhdyn_ros.planning import fly
from lhdyn_ros.planning.mpc import Planner, PlannerConfig
from lhdyn_ros.planning.reference import Reference

CFG = PlannerConfig(method="mppi", horizon=20, knots=3, samples=8, iterations=1, first_iterations=1,
                    skip_mean_check=True, w_smooth=0.1, w_rate=0.5)


class Recording(Planner):
    """The planner, keeping the time and the last history row of every plan."""

    def plan(self, history_rows, t, reference):
        self.seen.append((t, np.array(history_rows[-1])))
        return super().plan(history_rows, t, reference)

    def reset(self):
        super().reset()
        self.seen = []


@pytest.fixture(scope="module")
def nominal():
    import torch

    from lhdyn_ros.planning import dynamics
    torch.set_num_threads(1)
    return dynamics.nominal()


def flight(dyn, **kw):
    planner = Recording(dyn, CFG)
    ref = Reference.parse("lemniscate:1", seed=0, seconds=0.8)
    res = fly.fly(ref, "nominal", planner, seconds=0.8, warmup=0.3, keep_rows=True, **kw)
    return res, planner.seen


def test_plan_delay_zero_is_the_lockstep_flight_and_a_delay_plans_ahead_or_late(nominal):
    base, seen0 = flight(nominal)
    zero, _ = flight(nominal, plan_delay=0.0, compensate_delay=True)
    assert zero["rmse_m"] == base["rmse_m"] and zero["effort_rad_s"] == base["effort_rad_s"]
    late, seen_late = flight(nominal, plan_delay=0.03)
    ahead, seen_ahead = flight(nominal, plan_delay=0.03, compensate_delay=True)
    measured = base["rows_measured"]
    # without compensation each plan starts from the measured row of its tick, at its time
    t0, row0 = seen0[0]
    assert np.array_equal(row0, measured[int(round(t0 / fly.TICK))])
    assert [t for t, _ in seen_late] == [t for t, _ in seen0]
    # it acts 30 ms later: the first 3 ticks after the warm-up stay SE(3)'s, so the flight differs from there
    assert np.array_equal(late["rows_measured"][:31], measured[:31])
    assert not np.array_equal(late["rows_measured"][:40], measured[:40])
    # compensated: planned 3 steps ahead, from a predicted row (not a measured one), with the queued speeds
    t1, row1 = seen_ahead[0]
    assert t1 == pytest.approx(t0 + 0.03)
    k = int(round(t0 / fly.TICK))
    assert np.linalg.norm(row1[state.P] - ahead["rows_measured"][k][state.P]) > 1e-4  # moved on 30 ms
    assert np.linalg.norm(row1[state.P] - ahead["rows_measured"][k + 3][state.P]) < \
        np.linalg.norm(row1[state.P] - ahead["rows_measured"][k][state.P])
