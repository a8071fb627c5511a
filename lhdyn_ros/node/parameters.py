"""predictor_node's parameters: one record each (name, default, description, choices or range).

The records are the one definition: :func:`descriptor` makes the ``rcl_interfaces`` descriptor each is
declared with (read-only: the node reads its parameters once at start-up, so a runtime set is refused;
``additional_constraints`` lists the choices; integer / floating-point ranges), :func:`check` is the start-up
check, and :func:`yaml_text` is ``config/predictor.yaml`` (the test compares them).
"""
from __future__ import annotations

import textwrap
from dataclasses import dataclass

from ..errors import LhdynError


@dataclass(frozen=True)
class Param:
    """One parameter; ``choices`` (strings) or ``range`` (inclusive ``(low, high)``) restrict its value."""

    name: str
    default: object
    description: str
    choices: tuple = ()
    range: tuple | None = None

    def constraint(self) -> str:
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        if self.range:
            return f"from {self.range[0]} to {self.range[1]}"
        return ""


MOTOR_TYPES = ("std_msgs/msg/Float32MultiArray", "sensor_msgs/msg/JointState")

PARAMETERS = (
    Param("model_path", "", "checkpoint file (.pt from `lhdyn train`); empty: the bundled model "
          "lhdyn_ros/pretrained/compact_tcn.pt"),
    Param("engine_mode", "fast", "fast (streamed TCN) or exact (the reference computation)", ("fast", "exact")),
    Param("torch_threads", 1, "torch intra-op threads (1 is fastest for one forecast at a time)", range=(1, 64)),
    Param("odom_topic", "/odom", "nav_msgs/msg/Odometry input"),
    Param("motor_topic", "/motor_speeds", "motor speeds input"),
    Param("motor_type", MOTOR_TYPES[0], "std_msgs/msg/Float32MultiArray (data, 4 values) or "
          "sensor_msgs/msg/JointState (velocity)", MOTOR_TYPES),
    Param("motor_units", "rad_s", "units of motor speeds (and of planned controls / candidates): rad_s or rpm",
          ("rad_s", "rpm")),
    Param("twist_frame", "body", "frame of the odometry twist: body (REP 105 child frame) or world",
          ("body", "world")),
    Param("horizon", 60, "forecast steps of the model's dt", range=(1, 1000)),
    Param("publish_mode", "every_odometry", "every_odometry: forecast on each odometry message (at most "
          "max_forecast_rate_hz); rate: on a timer at publish_rate_hz", ("every_odometry", "rate")),
    Param("publish_rate_hz", 50.0, "forecast rate in publish_mode 'rate'", range=(0.1, 1000.0)),
    Param("forecast_newest_only", True, "every_odometry: odometry messages already waiting behind the current "
          "one all enter the history, but only the newest is forecast (when forecasting falls behind, a stale "
          "message's forecast is wasted work and delays the rest)"),
    Param("max_forecast_rate_hz", 200.0, "every_odometry: skip a message less than 0.8/this after the last "
          "forecast, in odometry time (1 kHz bursts)", range=(0.1, 10000.0)),
    Param("planned_controls_timeout_s", 0.2, "a ~/planned_controls message is used for this long after "
          "arrival", range=(0.0, 3600.0)),
    Param("motor_stale_s", 0.1, "motor speeds older than this (arrival time) at an odometry message are stale",
          range=(0.001, 1e6)),
    Param("odom_stale_s", 0.25, "publish_mode 'rate': no forecast when the newest odometry arrived longer ago",
          range=(0.001, 3600.0)),
    Param("max_gap_s", 0.05, "largest odometry gap interpolated over inside the history window",
          range=(0.001, 10.0)),
    Param("reset_backwards_s", 1.0, "odometry stamps this far backwards restart the history (clock reset); "
          "smaller backward steps drop the message", range=(0.001, 1e9)),
    Param("future_stamp_s", 0.2, "an odometry stamp more than this ahead of both the node clock and the "
          "previous stamp plus the time since it arrived is dropped as future; 10 such in a row that follow "
          "each other are taken as a clock jump", range=(0.001, 1e9)),
    Param("frame_id", "", "frame of the published Path; empty: the odometry header frame_id"),
    Param("ring_capacity", 1024, "odometry samples kept (bounded memory whatever the input rate)",
          range=(2, 1_000_000)),
    Param("max_candidates", 1024, "largest K accepted on ~/candidates", range=(1, 65536)),
    Param("candidate_memory_mb", 384, "MiB a ~/candidates batch may add to the memory of the node and its "
          "candidate process together (the process takes, computes and answers it): its controls and results "
          "with their DDS copies (K x T x 320 bytes: the request and the next in shared memory, a float64 "
          "copy, the shared answer, the messages in rclpy and DDS) and, in the rest of 90 % of it, the "
          "engine's buffers (the batch is computed in as many parts as that takes); a batch whose controls "
          "and results alone do not fit is refused", range=(4, 65536)),
    Param("qos_depth", 10, "queue depth of the publishers and of the command subscriptions", range=(1, 10000)),
    Param("odom_qos_depth", 5, "queue depth of the odometry subscription: when forecasting falls behind, older "
          "messages are shed, so latency stays bounded", range=(1, 10000)),
    Param("service_qos_depth", 4096, "queue depth of ~/get_forecast requests and responses: calls in flight at "
          "once beyond it are lost by DDS", range=(1, 100000)),
    Param("input_reliability", "best_effort", "QoS reliability of the odometry and motor subscriptions: "
          "best_effort (accepts any publisher) or reliable", ("best_effort", "reliable")),
    Param("warn_throttle_s", 2.0, "a warning with the same cause is logged at most this often",
          range=(0.0, 3600.0)),
    Param("diagnostics_period_s", 1.0, "period of the /diagnostics status", range=(0.01, 3600.0)),
    Param("trace_path", "", "benchmarks: at shutdown, write each forecast's timing (odometry stamp; callback "
          "start, compute start and end, published, as time.perf_counter s) to this .npz (the last 100 000 "
          "forecasts); empty: off"),
)

BY_NAME = {p.name: p for p in PARAMETERS}


def defaults() -> dict:
    return {p.name: p.default for p in PARAMETERS}


def check(values: dict, records: tuple = PARAMETERS, config: str = "config/predictor.yaml") -> dict:
    """``values`` (name -> value) checked against ``records`` (default: predictor_node's; ``config``: the file
    the hint names); :class:`LhdynError` naming the first bad one."""
    for p in records:
        v = values[p.name]
        if type(v) is not type(p.default):
            raise LhdynError(f"{v!r} is a {type(v).__name__}, expected a {type(p.default).__name__}",
                             f"parameter {p.name}", hint=f"fix {config} or the --ros-args -p value")
        if (p.choices and v not in p.choices) or (p.range and not p.range[0] <= v <= p.range[1]):
            raise LhdynError(f"{v!r} is not {p.constraint()}", f"parameter {p.name}",
                             hint=f"fix {config} or the --ros-args -p value")
    return dict(values)


def descriptor(p: Param):
    """The ``rcl_interfaces/msg/ParameterDescriptor`` ``p`` is declared with (read-only)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    kinds = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
             float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
    d = ParameterDescriptor(name=p.name, type=kinds[type(p.default)], description=p.description,
                            additional_constraints=p.constraint(), read_only=True)
    if p.range and isinstance(p.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]), to_value=float(p.range[1]))]
    elif p.range:
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    return d


def declare(node, records: tuple = PARAMETERS, config: str = "config/predictor.yaml") -> dict:
    """Declare every parameter of ``records`` (default: predictor_node's) on the rclpy ``node`` (read-only,
    with its descriptor) and return the checked values; :class:`LhdynError` naming the first bad one (wrong
    type, out of range, not a choice)."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    for p in records:
        try:
            node.declare_parameter(p.name, p.default, descriptor(p))
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            kind = {bool: "true or false", int: "an integer", float: "a floating-point number (1.0, not 1)",
                    str: "a string"}[type(p.default)]
            what = "wrong type" if isinstance(exc, InvalidParameterTypeException) else "out of range"
            raise LhdynError(f"{what}: must be {kind} {p.constraint()}".rstrip(), f"parameter {p.name}",
                             hint=f"fix {config} or the --ros-args -p value") from None
    return check({p.name: node.get_parameter(p.name).value for p in records}, records, config)


def with_params_file(args: list, name: str) -> list:
    """``args`` (``sys.argv``-like) with ``config/<name>`` loaded first, so later ``--params-file`` / ``-p``
    override it; unchanged when the file is not installed (the code defaults equal the file's)."""
    from .. import resources
    try:
        defaults = str(resources.config_file(name))
    except FileNotFoundError:
        return list(args)
    return [args[0], "--ros-args", "--params-file", defaults] + list(args[1:])


def yaml_text(records: tuple = PARAMETERS, node: str = "predictor_node",
              module: str = "lhdyn_ros.node.parameters", config: str = "config/predictor.yaml") -> str:
    """``config`` (default ``config/predictor.yaml``): every parameter of ``records`` with its default, its
    description as a comment."""
    lines = [f"# {node} parameters and their defaults (the node loads this file first; override with",
             "# `--ros-args -p name:=value` or your own --params-file). Generated from",
             f"# {module.replace('.', '/')}.py (python -m {module} > {config}).",
             "/**:", "  ros__parameters:"]
    for p in records:
        text = p.description + (f" ({p.constraint()})" if p.range else "")
        lines += textwrap.wrap(text, 104, initial_indent="    # ", subsequent_indent="    # ")
        v = p.default
        value = ("true" if v else "false") if isinstance(v, bool) else (f'"{v}"' if isinstance(v, str) else repr(v))
        lines.append(f"    {p.name}: {value}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(yaml_text(), end="")
