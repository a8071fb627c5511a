"""planner_node's and sim_node's parameters: records of :class:`~.parameters.Param` (name, default,
description, choices or range), declared, checked and written to YAML by the functions of :mod:`.parameters`.

planner_node's records are three kinds, each defined once:

- the input handling it shares with predictor_node (topics, QoS, staleness, gaps: the same record);
- its own (controller, reference, command topic and rates, fallback);
- ``mpc_<field>`` for every field of :class:`lhdyn_ros.planning.mpc.PlannerConfig`, made from the dataclass
  field (default, help, choices, minimum) by :func:`.parameters.config_records`.

``config/planner.yaml`` is :func:`yaml_text` (``python -m lhdyn_ros.node.planner_parameters >
config/planner.yaml``; the test compares them). sim_node's records (:data:`SIM_PARAMETERS`) are declared the
same way; it loads no file.
"""
from __future__ import annotations

import dataclasses

from . import parameters
from .parameters import Param, config_records

#: records shared with predictor_node, by name (the same default, description and range)
SHARED = ("odom_topic", "motor_topic", "motor_type", "motor_units", "twist_frame", "motor_stale_s", "max_gap_s",
          "reset_backwards_s", "future_stamp_s", "ring_capacity", "qos_depth", "odom_qos_depth", "input_reliability",
          "warn_throttle_s", "diagnostics_period_s", "torch_threads", "candidate_cost_requests_topic",
          "candidate_costs_topic", "candidate_reference_topic")
CONTROLLERS = ("learned", "physics", "nominal")
#: where MPPI's costs come from: this process's rollout of the dynamics, or candidate_node's costs answers
FORECAST_SOURCES = ("in_process", "candidates")
#: prefix of the parameters made from PlannerConfig's fields
MPC_PREFIX = "mpc_"

OWN = (
    Param("odom_stale_s", 0.1, "no plan when the newest odometry arrived longer ago (odom_stale: safe command)",
          range=(0.001, 3600.0)),
    Param("controller", "learned", "the planner's dynamics: learned (the checkpoint's network, through the "
          "engine), physics (the checkpoint's fitted physics prior and its disturbance observer) or nominal "
          "(the vehicle's rigid-body parameters)", CONTROLLERS),
    Param("forecast_source", FORECAST_SOURCES[0], "where MPPI's candidate costs come from: in_process (the "
          "controller's dynamics in this process) or candidates (a round trip to candidate_node: a cost request on "
          "candidate_cost_requests_topic, the answer on candidate_costs_topic, against the reference it is sent on "
          "candidate_reference_topic; mpc_method mppi only; no answer within plan_timeout_s: plan_timeout)",
          FORECAST_SOURCES),
    Param("model_path", "", "checkpoint of the learned and physics controllers; empty: the bundled model "
          "lhdyn_ros/pretrained/compact_tcn.pt; planner: the bundled planner model (compact_tcn_planner.pt, the "
          "bundled one fine-tuned on the planner's own flights)"),
    Param("vehicle", "hummingbird", "simulator vehicle whose parameters the nominal controller uses"),
    Param("reference_file", "", "reference CSV (header t,x,y,z[,vx,vy,vz,yaw]: s, m world z up, m/s, rad); "
          "empty: wait for a nav_msgs/msg/Path on reference_topic"),
    Param("reference_topic", "~/reference", "nav_msgs/msg/Path reference: pose times from their header stamps "
          "(ROS time), yaw from their orientations; a new message replaces the reference"),
    Param("reference_start_s", 0.0, "ROS time (s) at which the reference file's t = 0; 0: the stamp of the "
          "first odometry message accepted", range=(0.0, 1e10)),
    Param("reference_timeout_s", 0.0, "a topic reference whose last pose is more than this in the past is "
          "stale (safe command); 0: never (the planner holds the last pose)", range=(0.0, 1e6)),
    Param("command_topic", "/motor_commands", "std_msgs/msg/Float32MultiArray output: 4 motor speeds, rad/s"),
    Param("control_rate_hz", 50.0, "plans per second (each from the newest odometry)", range=(1.0, 1000.0)),
    Param("command_rate_hz", 100.0, "commands per second: between plans, the current plan's control for the "
          "current time (a multiple of control_rate_hz)", range=(1.0, 1000.0)),
    Param("plan_timeout_s", 0.05, "a plan that takes longer than this is discarded (plan_timeout, safe "
          "command)", range=(1e-6, 10.0)),
    Param("command_lead_s", -1.0, "a command is the plan's control this far ahead of now (the motors lag "
          "their command); -1: the vehicle's motor time constant (RotorPy tau_m)", range=(-1.0, 1.0)),
    Param("plan_delay_s", -1.0, "latency compensation: each plan starts from the state this long after its "
          "odometry stamp, predicted by the same dynamics under the commands already sent, and its controls are "
          "timed from there; -1: measured (the odometry's age when planning starts + the median of the recent "
          "planning times); 0: off (plan from the newest odometry). At most plan_hold_s",
          range=(-1.0, 1.0)),
    Param("odom_rate_window_s", 0.5, "the odometry clock's rate against the node clock is measured over this "
          "window (below 1 for a simulator slower than real time) and scales the time since the newest odometry "
          "and the latency compensation; 0: taken as 1", range=(0.0, 60.0)),
    Param("plan_hold_s", 0.1, "the last good plan's controls are sent until it is this old (from its "
          "odometry stamp); after that, with no newer good plan, the hover motor speeds of the controller's "
          "vehicle", range=(0.0, 10.0)),
    *parameters.priority_params("planner_node", "the same priority", "the nodes it shares the cores with, "
                                "predictor_node's forecasts among them, run first when both are ready"),
    Param("result_path", "", "benchmarks: at shutdown, write the plan times, command counts and fallbacks to "
          "this JSON file (atomically); empty: off"),
)


def planner_config_records() -> tuple:
    from ..planning.mpc import PlannerConfig
    return config_records(PlannerConfig, MPC_PREFIX)


def planner_config(values: dict):
    """The :class:`~lhdyn_ros.planning.mpc.PlannerConfig` of checked parameter ``values``."""
    from ..planning.mpc import PlannerConfig
    names = {f.name for f in dataclasses.fields(PlannerConfig)}
    return PlannerConfig(**{k[len(MPC_PREFIX):]: v for k, v in values.items()
                            if k.startswith(MPC_PREFIX) and k[len(MPC_PREFIX):] in names})


def source_problem(source: str, method: str) -> str | None:
    """Why forecast source ``source`` cannot serve planner ``method`` (None: it can): candidates answer one
    cost per candidate, and Gauss-Newton needs the residual vectors."""
    if source == "candidates" and method != "mppi":
        return (f"forecast_source candidates needs mpc_method mppi, not {method} (Gauss-Newton needs residual "
                "vectors; a costs answer has one cost per candidate)")
    return None


def check_source(values: dict) -> None:
    """The ``forecast_source`` against ``mpc_method`` (:func:`source_problem`; one-line
    :class:`~lhdyn_ros.errors.LhdynError`)."""
    from ..errors import LhdynError
    problem = source_problem(values["forecast_source"], values[MPC_PREFIX + "method"])
    if problem:
        raise LhdynError(problem, "parameter forecast_source",
                         hint="set mpc_method:=mppi or forecast_source:=in_process")


def planner_records() -> tuple:
    """planner_node's parameters, in declaration order."""
    return tuple(parameters.BY_NAME[n] for n in SHARED) + OWN + planner_config_records()


SIM_PARAMETERS = (
    Param("vehicle", "hummingbird", "RotorPy vehicle preset of the plant"),
    Param("wind", "none", "wind of the plant (lhdyn_ros.planning.plant)"),
    Param("noise_scale", 1.0, "odometry and motor-speed noise, times the simulated flights' noise",
          range=(0.0, 100.0)),
    Param("seed", 0, "random seed of the noise and the wind", range=(0, 2**31 - 1)),
    Param("reference", "", "the reference the errors are measured against, the start state and the SE(3) "
          "warm-up's target: a CSV file (t,x,y,z[,vx,vy,vz,yaw]) or family[:speed] "
          "(lhdyn_ros.planning.reference); empty: hover at the origin"),
    Param("reference_seed", 0, "seed of a built-in reference family", range=(0, 2**31 - 1)),
    Param("seconds", 10.0, "flight time (s of plant time); then the result is written and the node exits",
          range=(0.01, 1e6)),
    Param("warmup_s", 0.0, "seconds flown by RotorPy's SE(3) controller on the measurements before the "
          "commands are applied (errors count from then on); at least seconds: SE(3) flies it all",
          range=(0.0, 1e6)),
    Param("max_error_m", 3.0, "a position error above this after the warm-up ends the flight as crashed",
          range=(0.01, 1e6)),
    Param("odom_topic", "/odom", "nav_msgs/msg/Odometry output (pose world, twist body: REP 105)"),
    Param("motor_topic", "/motor_speeds", "std_msgs/msg/Float32MultiArray output: measured motor speeds, rad/s"),
    Param("command_topic", "/motor_commands", "std_msgs/msg/Float32MultiArray input: 4 motor speeds, rad/s"),
    Param("clock", "wall", "wall: the plant runs in real time; lockstep: one odometry period per command "
          "(waiting wait_command_s at most), plant time on /clock for nodes with use_sim_time",
          ("wall", "lockstep")),
    Param("wait_command_s", 0.5, "lockstep: the longest wait for a command before the plant steps anyway "
          "(counted)", range=(0.0, 3600.0)),
    Param("max_catchup_s", 0.03, "the most plant time integrated at once to catch up with the wall clock; "
          "further behind, the plant pauses (counted). Below the nodes' max_gap_s (0.05 s), so that the odometry "
          "stamps of a late tick still make a history window", range=(0.0025, 10.0)),
    Param("odom_rate_hz", 100.0, "odometry and motor-speed messages per second", range=(1.0, 1000.0)),
    Param("frame_id", "world", "odometry header frame"),
    Param("child_frame_id", "base_link", "odometry child frame"),
    Param("wait_subscribers", 0, "the clock starts once the odometry topic has this many subscribers and the "
          "command topic a publisher (none needed when SE(3) flies it all; 0: at once)", range=(0, 100)),
    Param("start_timeout_s", 120.0, "waiting longer than this for them ends the node with an error",
          range=(0.1, 1e6)),
    Param("command_timeout_s", 0.1, "a command older than this is still held, and each such step counted "
          "(command_stale)", range=(0.001, 100.0)),
    Param("result_path", "", "JSON file of the flight (true path, errors, commands, odometry send times), "
          "written atomically at the end; empty: none"),
    Param("qos_depth", 10, "queue depth of the publishers and of the command subscription", range=(1, 10000)),
    *parameters.priority_params("sim_node", "the same priority", "the nodes under test that share its core run "
                                "first when both are ready, as if the world were not on the computer"),
)


def yaml_text() -> str:
    """``config/planner.yaml``."""
    return parameters.yaml_text(planner_records(), "planner_node", "lhdyn_ros.node.planner_parameters",
                                "config/planner.yaml")


if __name__ == "__main__":
    print(yaml_text(), end="")
