"""Motor units at the planner's edge: rows back to the recorded units, and the limits of a command model."""
import numpy as np
import pytest

from lhdyn_ros import checkpoint, state
from lhdyn_ros import model as M
from lhdyn_ros.data.motors import COMMAND_SCALE, MotorInput
from lhdyn_ros.planning import dynamics


@pytest.mark.parametrize("units, values", [
    ("rad_s", [300.0, 812.5, 1000.0, 2500.0]),
    ("rpm", [3000.0, 7758.9, 12000.0, 20000.0]),
    ("normalized", [0.0, 0.1, 0.55, 1.0]),
    ("normalized_signed", [-1.0, -0.3, 0.25, 1.0]),
    ("pwm_us", [1000.0, 1180.0, 1650.0, 2000.0]),
])
@pytest.mark.parametrize("curve", [None, 0.0, 0.35, 1.0])
def test_rows_go_back_to_the_recorded_units(units, values, curve):
    mi = MotorInput(units=units, curve=curve if units in ("normalized", "normalized_signed", "pwm_us") else None)
    u = np.array(values)
    np.testing.assert_allclose(mi.from_rows(mi.to_rows(u)), u, rtol=1e-9, atol=1e-9)


def test_a_row_outside_the_command_range_is_clipped_to_it():
    mi = MotorInput(units="pwm_us", curve=0.4)
    np.testing.assert_allclose(mi.from_rows([-5.0, 1.2 * COMMAND_SCALE]), [1000.0, 2000.0])


def test_the_planner_limits_of_a_command_model_are_commands_0_and_1(tmp_path):
    net = M.build_model(M.preset("compact"))
    path = checkpoint.save_checkpoint(tmp_path / "cmd.pt", net, state.RATE_HZ,
                                      {"motors": {"units": "pwm_us", "curve": 0.3}})
    dyn = dynamics.learned(path)
    assert dyn.motors.units == "pwm_us"
    np.testing.assert_array_equal(dyn.u_min, 0.0)
    np.testing.assert_array_equal(dyn.u_max, COMMAND_SCALE)
    # the nominal model of the same structure flies the vehicle's rotor speeds
    nom = dynamics.nominal("hummingbird", path)
    assert nom.motors.units == "rad_s" and nom.u_max[0] == dynamics.motor_limits("hummingbird")[1]
    speeds = dynamics.learned(checkpoint.save_checkpoint(tmp_path / "speed.pt", net, state.RATE_HZ))
    assert speeds.u_max[0] == dynamics.motor_limits("hummingbird")[1]


def _planner_params(**over):
    from lhdyn_ros.node import parameters, planner_parameters

    records = planner_parameters.planner_records()
    light = {"mpc_horizon": 20, "mpc_knots": 2, "mpc_iterations": 1, "mpc_first_iterations": 1}
    return parameters.check(dict({r.name: r.default for r in records}, **{**light, **over}), records)


def test_planner_node_takes_and_sends_a_command_models_units_and_refuses_others(tmp_path):
    from std_msgs.msg import Float32MultiArray

    from lhdyn_ros.errors import LhdynError
    from lhdyn_ros.node import planner_parameters
    from lhdyn_ros.node.controller import Controller
    from lhdyn_ros.node.planner_node import build_dynamics
    from lhdyn_ros.planning.mpc import Planner

    net = M.build_model(M.preset("compact"))
    path = checkpoint.save_checkpoint(tmp_path / "cmd.pt", net, state.RATE_HZ,
                                      {"motors": {"units": "pwm_us", "curve": 0.3}})
    with pytest.raises(LhdynError, match="motor_units:=pwm_us"):
        build_dynamics(_planner_params(controller="learned", model_path=str(path)))  # motor_units rad_s
    p = _planner_params(controller="learned", model_path=str(path), motor_units="pwm_us")
    dyn = build_dynamics(p)
    cfg = planner_parameters.planner_config(p)
    ctl = Controller(dict(p, command_lead_s=0.0), dyn, Planner(dyn, cfg), cfg)
    pwm = np.array([1100.0, 1400.0, 1650.0, 1900.0])
    assert ctl.motors(Float32MultiArray(data=pwm.tolist()), 1.0) is None
    rows = ctl.inputs.u_last
    np.testing.assert_allclose(rows, MotorInput("pwm_us", curve=0.3).to_rows(pwm))
    np.testing.assert_allclose(ctl.outgoing(rows), pwm, rtol=1e-9)
    assert np.all(ctl.outgoing(ctl.u_hover) >= 1000.0) and np.all(ctl.outgoing(ctl.u_hover) <= 2000.0)
