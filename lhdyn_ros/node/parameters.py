"""The parameters of predictor_node and candidate_node: one record each (name, default, description, choices
or range, and which of the two nodes declare it).

The records are the one definition: :func:`descriptor` makes the ``rcl_interfaces`` descriptor each is
declared with (read-only: a node reads its parameters once at start-up, so a runtime set is refused;
``additional_constraints`` lists the choices; integer / floating-point ranges), :func:`check` is the start-up
check, and :func:`yaml_text` is ``config/predictor.yaml`` (the test compares them), one file for both nodes
(``/**:``: each node takes the records it declares).
"""
from __future__ import annotations

import dataclasses
import json
import textwrap
import typing
from dataclasses import dataclass

from ..errors import LhdynError
from ..state import HORIZON, MOTOR_UNITS

PREDICTOR, CANDIDATE = "predictor_node", "candidate_node"

@dataclass(frozen=True)
class Param:
    """One parameter; ``choices`` (strings) or ``range`` (inclusive ``(low, high)``) restrict its value."""

    name: str
    default: object
    description: str
    choices: tuple = ()
    range: tuple | None = None
    nodes: tuple = (PREDICTOR, CANDIDATE)  # the nodes that declare it (predictor_node passes candidate_node's on)

    def constraint(self) -> str:
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        if self.range:
            return f"from {self.range[0]} to {self.range[1]}"
        return ""


MOTOR_TYPES = ("std_msgs/msg/Float32MultiArray", "sensor_msgs/msg/JointState")
SCHED_POLICIES = ("other", "batch", "idle")


def priority_params(node: str, at_zero: str, higher: str, prefix: str = "", **kw) -> tuple:
    """A node's ``<prefix>nice`` and ``<prefix>sched_policy`` (:func:`lhdyn_ros.node.priority.set_priority`):
    ``at_zero`` says whose priority 0 keeps, ``higher`` what a higher nice value does; ``kw``: more
    :class:`Param` fields (``nodes``)."""
    return (Param(f"{prefix}nice", 0, f"{node}'s nice value, all its threads, relative to the process that started "
                  f"it (0: {at_zero}; higher: {higher}; lower needs CAP_SYS_NICE)", range=(-20, 19), **kw),
            Param(f"{prefix}sched_policy", "other", f"{node}'s Linux scheduling policy, all its threads: other "
                  "(normal), batch (CPU-bound, fewer preemptions) or idle (runs only on a core nothing else wants)",
                  SCHED_POLICIES, **kw))


PARAMETERS = (
    Param("model_path", "", "checkpoint file (.pt from `lhdyn train`); empty: the bundled model "
          "lhdyn_ros/pretrained/compact_tcn.pt; planner: the bundled planner model compact_tcn_planner.pt"),
    Param("engine_mode", "fast", "fast (the model's streamed step compiled natively; exact until it is built) "
          "or exact (the reference computation)", ("fast", "exact")),
    Param("torch_threads", 1, "torch intra-op threads (1 is fastest for one forecast at a time)", range=(1, 64),
          nodes=(PREDICTOR,)),
    Param("odom_topic", "/odom", "nav_msgs/msg/Odometry input"),
    Param("motor_topic", "/motor_speeds", "motor speeds input"),
    Param("motor_type", MOTOR_TYPES[0], "std_msgs/msg/Float32MultiArray (data, 4 values) or "
          "sensor_msgs/msg/JointState (velocity)", MOTOR_TYPES),
    Param("motor_units", "rad_s", "units of motor inputs (and of planned controls / candidates): speeds rad_s or "
          "rpm, or commands normalized (0..1), normalized_signed (-1..1) or pwm_us; a model trained on other units "
          "is refused", MOTOR_UNITS),
    Param("twist_frame", "body", "frame of the odometry twist: body (REP 105 child frame) or world",
          ("body", "world")),
    Param("horizon", HORIZON, "forecast steps of the model's dt", range=(1, 1000)),
    Param("publish_mode", "every_odometry", "every_odometry: forecast on each odometry message (at most "
          "max_forecast_rate_hz); rate: on a timer at publish_rate_hz", ("every_odometry", "rate"), nodes=(PREDICTOR,)),
    Param("publish_rate_hz", 50.0, "forecast rate in publish_mode 'rate'", range=(0.1, 1000.0), nodes=(PREDICTOR,)),
    Param("forecast_newest_only", False, "every_odometry: false, each odometry message is forecast in turn (at "
          "most odom_qos_depth wait); true, messages already waiting behind the current one all enter the "
          "history but only the newest is forecast (for a machine whose forecast takes most of the odometry "
          "period: a stale message's forecast delays the rest)", nodes=(PREDICTOR,)),
    Param("max_forecast_rate_hz", 200.0, "every_odometry: skip a message less than 0.8/this after the last "
          "forecast, in odometry time (1 kHz bursts)", range=(0.1, 10000.0), nodes=(PREDICTOR,)),
    Param("planned_controls_timeout_s", 0.2, "a ~/planned_controls message is used for this long after "
          "arrival", range=(0.0, 3600.0), nodes=(PREDICTOR,)),
    Param("motor_stale_s", 0.1, "motor speeds older than this (arrival time) at an odometry message are stale",
          range=(0.001, 1e6)),
    Param("odom_stale_s", 0.25, "publish_mode 'rate': no forecast when the newest odometry arrived longer ago",
          range=(0.001, 3600.0), nodes=(PREDICTOR,)),
    Param("max_gap_s", 0.05, "largest odometry gap interpolated over inside the history window",
          range=(0.001, 10.0)),
    Param("reset_backwards_s", 1.0, "odometry stamps this far backwards restart the history (clock reset); "
          "smaller backward steps drop the message", range=(0.001, 1e9)),
    Param("future_stamp_s", 0.2, "an odometry stamp more than this ahead of both the node clock and the "
          "previous stamp plus the time since it arrived is dropped as future; 10 such in a row that follow "
          "each other are taken as a clock jump", range=(0.001, 1e9)),
    Param("frame_id", "", "frame of the published Path; empty: the odometry header frame_id", nodes=(PREDICTOR,)),
    Param("ring_capacity", 1024, "odometry samples kept (bounded memory whatever the input rate)",
          range=(2, 1_000_000)),
    Param("max_candidates", 1024, "largest K accepted on ~/candidates", range=(1, 65536)),
    Param("candidate_memory_mb", 384, "MiB a ~/candidates batch may add to candidate_node's memory: its "
          "controls and results with their copies (K x T x 352 bytes: the request in DDS and as rclpy takes "
          "it, the float64 controls of it and of a pending one, the results, the answer's bytes in rclpy and "
          "DDS) and, in the rest of 90 % of it, the engine's buffers (the batch is computed in as many parts "
          "as that takes); a batch whose controls and results alone do not fit is refused", range=(4, 65536)),
    Param("candidate_node", "spawn", "spawn: predictor_node starts candidate_node (the node that answers "
          "~/candidates) as its child process and starts it again when it ends (3 times at most); none: it is "
          "started on its own, or not at all", ("spawn", "none"), nodes=(PREDICTOR,)),
    Param("candidates_topic", "/predictor_node/candidates", "the candidate requests it answers "
          "(predictor_node passes its own ~/candidates, fully resolved)", nodes=(CANDIDATE,)),
    Param("candidate_forecasts_topic", "/predictor_node/candidate_forecasts", "where the "
          "answers go (predictor_node passes its own ~/candidate_forecasts)", nodes=(CANDIDATE,)),
    Param("candidate_cost_requests_topic", "/predictor_node/candidate_cost_requests", "candidate requests "
          "answered with their costs (the ~/candidates layout; predictor_node passes its own "
          "~/candidate_cost_requests)", nodes=(CANDIDATE,)),
    Param("candidate_costs_topic", "/predictor_node/candidate_costs", "where the costs answers go: K costs, "
          "the best candidate's index and its T x 13 states (predictor_node passes its own ~/candidate_costs)",
          nodes=(CANDIDATE,)),
    Param("candidate_reference_topic", "/predictor_node/candidate_reference", "nav_msgs/msg/Path the costs are "
          "measured against (reliable, transient local, depth 1): pose times from their header stamps, on the "
          "odometry's clock, yaw from their orientations; a new message replaces the reference (predictor_node "
          "passes its own ~/candidate_reference)", nodes=(CANDIDATE,)),
    Param("candidate_torch_threads", 2, "candidate_node's threads for a batch (torch intra-op, and the native "
          "engine's: 2 splits its tiles over two)", range=(1, 64)),
    *priority_params("candidate_node", "the priority of predictor_node, or of your shell",
                     "its batches yield the CPU to everything else", prefix="candidate_"),
    Param("candidate_pending", True, "candidate_node: a request arriving while a batch computes "
          "waits (one at most; a newer one replaces it, counted candidates_superseded) instead of being refused "
          "at once (candidates_busy)"),
    Param("candidate_input_depth", 64, "candidate_node: odometry and motor messages each kept waiting in DDS "
          "until it takes them, every 0.05 s and with each request (64: enough up to 1280 Hz)",
          range=(2, 100000)),
    Param("candidate_hang_s", 120.0, "candidate_node: a batch whose thread uses no CPU time for "
          "this long ends the node (exit code 3; predictor_node starts it again)", range=(0.1, 1e6)),
    Param("model_sha256", "", "SHA-256 the checkpoint file must have (predictor_node passes "
          "that of the file it loaded, so candidate_node never serves another model); empty: any",
          nodes=(CANDIDATE,)),
    Param("qos_depth", 10, "queue depth of the publishers and of the command subscriptions", range=(1, 10000)),
    Param("odom_qos_depth", 5, "queue depth of the odometry subscription: when forecasting falls behind, older "
          "messages are shed, so latency stays bounded", range=(1, 10000)),
    Param("service_qos_depth", 4096, "queue depth of ~/get_forecast requests and responses: calls in flight at "
          "once beyond it are lost by DDS", range=(1, 100000), nodes=(PREDICTOR,)),
    Param("input_reliability", "best_effort", "QoS reliability of the odometry and motor subscriptions: "
          "best_effort (accepts any publisher) or reliable", ("best_effort", "reliable")),
    Param("warn_throttle_s", 2.0, "a warning with the same cause is logged at most this often",
          range=(0.0, 3600.0)),
    Param("diagnostics_period_s", 1.0, "period of the /diagnostics status", range=(0.01, 3600.0)),
    Param("trace_path", "", "benchmarks: at shutdown, write each forecast's timing (odometry stamp; callback "
          "start, compute start and end, published, as time.perf_counter s) to this .npz (the last 100 000 "
          "forecasts); empty: off", nodes=(PREDICTOR,)),
)



#: the largest value of a range that the dataclass field bounds only from below
UNBOUNDED = {int: 2**31 - 1, float: 1e9}


def config_records(cls, prefix: str) -> tuple:
    """One :class:`Param` per field of the dataclass ``cls`` (fields made with :func:`lhdyn_ros.options.option`):
    ``prefix + name``, the field's default and help, its choices, ``range`` from its ``minimum`` up. A field
    whose default is None or not a bool, int, float or str is not a ROS parameter (skipped)."""
    hints = typing.get_type_hints(cls)
    records = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        kind = next((a for a in typing.get_args(kind) if a is not type(None)), kind)
        if f.default is dataclasses.MISSING or f.default is None or kind not in (bool, int, float, str):
            continue
        meta = f.metadata
        default = kind(f.default)
        choices = tuple(str(c) for c in meta.get("choices") or ()) if kind is str else ()
        rng = None
        if kind in (int, float) and meta.get("minimum") is not None:
            rng = (kind(meta["minimum"]), UNBOUNDED[kind])
        records.append(Param(prefix + f.name, default, meta.get("help", "") or f.name, choices, rng))
    return tuple(records)


def _cost_records() -> tuple:
    """candidate_node's ``cost_<field>`` records: the fields of :class:`lhdyn_ros.planning.mpc.PlannerConfig`
    that the cost reads (:data:`COST_FIELDS`), made by :func:`config_records` as planner_node's ``mpc_`` are;
    predictor_node declares them too and passes them on to the candidate_node it starts."""
    from ..planning.mpc import PlannerConfig
    return tuple(dataclasses.replace(r, description=f"candidate_node's costs answer: {r.description}")
                 for r in config_records(PlannerConfig, COST_PREFIX) if r.name[len(COST_PREFIX):] in COST_FIELDS)


#: the :class:`~lhdyn_ros.planning.mpc.PlannerConfig` fields ``mpc.residuals`` reads (a test checks the list)
COST_FIELDS = ("w_pos", "w_vel", "w_tilt", "w_yaw", "w_rate", "w_effort", "w_smooth", "terminal", "max_tilt",
               "w_max_tilt", "max_rate", "w_max_rate", "huber")
#: prefix of candidate_node's cost weights
COST_PREFIX = "cost_"
PARAMETERS = PARAMETERS + _cost_records()
BY_NAME = {p.name: p for p in PARAMETERS}


def cost_config(values: dict):
    """The :class:`~lhdyn_ros.planning.mpc.PlannerConfig` of candidate_node's ``cost_`` parameter ``values``
    (its other fields at their defaults: the cost does not read them)."""
    from ..planning.mpc import PlannerConfig
    return PlannerConfig(**{f: values[COST_PREFIX + f] for f in COST_FIELDS})


def records(node: str = PREDICTOR) -> tuple:
    """The records ``node`` (:data:`PREDICTOR` or :data:`CANDIDATE`) declares."""
    return tuple(p for p in PARAMETERS if node in p.nodes)


def defaults(node: str | None = None) -> dict:
    """name -> default of every record (``node``: of those it declares)."""
    return {p.name: p.default for p in (PARAMETERS if node is None else records(node))}


def check(values: dict, records: tuple = PARAMETERS, config: str = "config/predictor.yaml") -> dict:
    """``values`` (name -> value) checked against those of ``records`` they name (default: predictor_node's and
    candidate_node's; ``config``: the file the hint names); :class:`LhdynError` naming the first bad one."""
    for p in records:
        if p.name not in values:
            continue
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


def declare(node, which: str | tuple = PREDICTOR, config: str = "config/predictor.yaml") -> dict:
    """Declare the parameters of ``which`` (a node name, :data:`PREDICTOR` or :data:`CANDIDATE`, or a tuple of
    records such as the planner's) on the rclpy ``node`` (read-only, with their descriptors) and return the
    checked values; :class:`LhdynError` naming the first bad one (wrong type, out of range, not a choice)."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    recs = records(which) if isinstance(which, str) else tuple(which)
    for p in recs:
        try:
            node.declare_parameter(p.name, p.default, descriptor(p))
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            kind = {bool: "true or false", int: "an integer", float: "a floating-point number (1.0, not 1)",
                    str: "a string"}[type(p.default)]
            what = "wrong type" if isinstance(exc, InvalidParameterTypeException) else "out of range"
            raise LhdynError(f"{what}: must be {kind} {p.constraint()}".rstrip(), f"parameter {p.name}",
                             hint=f"fix {config} or the --ros-args -p value") from None
    return check({p.name: node.get_parameter(p.name).value for p in recs}, recs, config)


def with_params_file(args: list, name: str = "predictor.yaml") -> list:
    """``args`` (``sys.argv``-like) with ``config/<name>`` loaded first, so later ``--params-file`` / ``-p``
    override it; unchanged when the file is not installed (the code defaults equal the file's)."""
    from .. import resources
    try:
        defaults = str(resources.config_file(name))
    except FileNotFoundError:
        return list(args)
    return [args[0], "--ros-args", "--params-file", defaults] + list(args[1:])


def yaml_value(v) -> str:
    """``v`` as a YAML scalar (the file's, and a ``-p name:=value`` argument's)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and "." not in repr(v) and "e" in repr(v):
        return repr(v).replace("e", ".0e")  # 1e-05 would be a string in YAML 1.1
    return json.dumps(v) if isinstance(v, str) else repr(v)


def ros_args(values: dict, node: str) -> list:
    """``-p name:=value`` arguments for the parameters of ``node`` taken from ``values``."""
    return [a for p in records(node) for a in ("-p", f"{p.name}:={yaml_value(values[p.name])}")]


def yaml_text(records: tuple = PARAMETERS, node: str = "predictor_node and candidate_node",
              module: str = "lhdyn_ros.node.parameters", config: str = "config/predictor.yaml") -> str:
    """``config`` (default ``config/predictor.yaml``): every parameter of ``records`` with its default, its
    description as a comment (``[name]``: a parameter only that node declares)."""
    lines = [f"# {node} parameters and their defaults (a node loads this file first and takes the parameters it",
             "# declares; [name]: only that node's; override with `--ros-args -p name:=value` or your own",
             f"# --params-file). Generated from {module.replace('.', '/')}.py (python -m {module} > {config}).",
             "/**:", "  ros__parameters:"]
    shared = records is PARAMETERS  # the one file predictor_node and candidate_node both read: say whose
    for p in records:
        text = p.description + (f" ({p.constraint()})" if p.range else "")
        text = f"[{p.nodes[0]}] {text}" if shared and len(p.nodes) == 1 else text
        lines += textwrap.wrap(text, 104, initial_indent="    # ", subsequent_indent="    # ")
        lines.append(f"    {p.name}: {yaml_value(p.default)}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(yaml_text(), end="")
