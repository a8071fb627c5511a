# predictor_node and candidate_node parameters and their defaults (a node loads this file first and takes the parameters it
# declares; [name]: only that node's; override with `--ros-args -p name:=value` or your own
# --params-file). Generated from lhdyn_ros/node/parameters.py (python -m lhdyn_ros.node.parameters > config/predictor.yaml).
/**:
  ros__parameters:
    # checkpoint file (.pt from `lhdyn train`); empty: the bundled model
    # lhdyn_ros/pretrained/compact_tcn.pt; planner: the bundled planner model compact_tcn_planner.pt
    model_path: ""
    # fast (the model's streamed step compiled natively; exact until it is built) or exact (the
    # reference computation)
    engine_mode: "fast"
    # [predictor_node] torch intra-op threads (1 is fastest for one forecast at a time) (from 1 to 64)
    torch_threads: 1
    # nav_msgs/msg/Odometry input
    odom_topic: "/odom"
    # motor speeds input
    motor_topic: "/motor_speeds"
    # std_msgs/msg/Float32MultiArray (data, 4 values) or sensor_msgs/msg/JointState (velocity)
    motor_type: "std_msgs/msg/Float32MultiArray"
    # units of motor inputs (and of planned controls / candidates): speeds rad_s or rpm, or commands
    # normalized (0..1), normalized_signed (-1..1) or pwm_us; a model trained on other units is refused
    motor_units: "rad_s"
    # frame of the odometry twist: body (REP 105 child frame) or world
    twist_frame: "body"
    # forecast steps of the model's dt (from 1 to 1000)
    horizon: 60
    # [predictor_node] every_odometry: forecast on each odometry message (at most max_forecast_rate_hz);
    # rate: on a timer at publish_rate_hz
    publish_mode: "every_odometry"
    # [predictor_node] forecast rate in publish_mode 'rate' (from 0.1 to 1000.0)
    publish_rate_hz: 50.0
    # [predictor_node] every_odometry: false, each odometry message is forecast in turn (at most
    # odom_qos_depth wait); true, messages already waiting behind the current one all enter the history
    # but only the newest is forecast (for a machine whose forecast takes most of the odometry period: a
    # stale message's forecast delays the rest)
    forecast_newest_only: false
    # [predictor_node] every_odometry: skip a message less than 0.8/this after the last forecast, in
    # odometry time (1 kHz bursts) (from 0.1 to 10000.0)
    max_forecast_rate_hz: 200.0
    # [predictor_node] a ~/planned_controls message is used for this long after arrival (from 0.0 to
    # 3600.0)
    planned_controls_timeout_s: 0.2
    # motor speeds older than this (arrival time) at an odometry message are stale (from 0.001 to
    # 1000000.0)
    motor_stale_s: 0.1
    # [predictor_node] publish_mode 'rate': no forecast when the newest odometry arrived longer ago
    # (from 0.001 to 3600.0)
    odom_stale_s: 0.25
    # largest odometry gap interpolated over inside the history window (from 0.001 to 10.0)
    max_gap_s: 0.05
    # odometry stamps this far backwards restart the history (clock reset); smaller backward steps drop
    # the message (from 0.001 to 1000000000.0)
    reset_backwards_s: 1.0
    # an odometry stamp more than this ahead of both the node clock and the previous stamp plus the time
    # since it arrived is dropped as future; 10 such in a row that follow each other are taken as a
    # clock jump (from 0.001 to 1000000000.0)
    future_stamp_s: 0.2
    # [predictor_node] frame of the published Path; empty: the odometry header frame_id
    frame_id: ""
    # odometry samples kept (bounded memory whatever the input rate) (from 2 to 1000000)
    ring_capacity: 1024
    # largest K accepted on ~/candidates (from 1 to 65536)
    max_candidates: 1024
    # MiB a ~/candidates batch may add to candidate_node's memory: its controls and results with their
    # copies (K x T x 352 bytes: the request in DDS and as rclpy takes it, the float64 controls of it
    # and of a pending one, the results, the answer's bytes in rclpy and DDS) and, in the rest of 90 %
    # of it, the engine's buffers (the batch is computed in as many parts as that takes); a batch whose
    # controls and results alone do not fit is refused (from 4 to 65536)
    candidate_memory_mb: 384
    # [predictor_node] spawn: predictor_node starts candidate_node (the node that answers ~/candidates)
    # as its child process and starts it again when it ends (3 times at most); none: it is started on
    # its own, or not at all
    candidate_node: "spawn"
    # [candidate_node] the candidate requests it answers (predictor_node passes its own ~/candidates,
    # fully resolved)
    candidates_topic: "/predictor_node/candidates"
    # [candidate_node] where the answers go (predictor_node passes its own ~/candidate_forecasts)
    candidate_forecasts_topic: "/predictor_node/candidate_forecasts"
    # [candidate_node] candidate requests answered with their costs (the ~/candidates layout;
    # predictor_node passes its own ~/candidate_cost_requests)
    candidate_cost_requests_topic: "/predictor_node/candidate_cost_requests"
    # [candidate_node] where the costs answers go: K costs, the best candidate's index and its T x 13
    # states (predictor_node passes its own ~/candidate_costs)
    candidate_costs_topic: "/predictor_node/candidate_costs"
    # [candidate_node] nav_msgs/msg/Path the costs are measured against (reliable, transient local,
    # depth 1): pose times from their header stamps, on the odometry's clock, yaw from their
    # orientations; a new message replaces the reference (predictor_node passes its own
    # ~/candidate_reference)
    candidate_reference_topic: "/predictor_node/candidate_reference"
    # candidate_node's threads for a batch (torch intra-op, and the native engine's: 2 splits its tiles
    # over two) (from 1 to 64)
    candidate_torch_threads: 2
    # candidate_node's nice value, all its threads, relative to the process that started it (0: the
    # priority of predictor_node, or of your shell; higher: its batches yield the CPU to everything
    # else; lower needs CAP_SYS_NICE) (from -20 to 19)
    candidate_nice: 0
    # candidate_node's Linux scheduling policy, all its threads: other (normal), batch (CPU-bound, fewer
    # preemptions) or idle (runs only on a core nothing else wants)
    candidate_sched_policy: "other"
    # candidate_node: a request arriving while a batch computes waits (one at most; a newer one replaces
    # it, counted candidates_superseded) instead of being refused at once (candidates_busy)
    candidate_pending: true
    # candidate_node: odometry and motor messages each kept waiting in DDS until it takes them, every
    # 0.05 s and with each request (64: enough up to 1280 Hz) (from 2 to 100000)
    candidate_input_depth: 64
    # candidate_node: a batch whose thread uses no CPU time for this long ends the node (exit code 3;
    # predictor_node starts it again) (from 0.1 to 1000000.0)
    candidate_hang_s: 120.0
    # [candidate_node] SHA-256 the checkpoint file must have (predictor_node passes that of the file it
    # loaded, so candidate_node never serves another model); empty: any
    model_sha256: ""
    # queue depth of the publishers and of the command subscriptions (from 1 to 10000)
    qos_depth: 10
    # queue depth of the odometry subscription: when forecasting falls behind, older messages are shed,
    # so latency stays bounded (from 1 to 10000)
    odom_qos_depth: 5
    # [predictor_node] queue depth of ~/get_forecast requests and responses: calls in flight at once
    # beyond it are lost by DDS (from 1 to 100000)
    service_qos_depth: 4096
    # QoS reliability of the odometry and motor subscriptions: best_effort (accepts any publisher) or
    # reliable
    input_reliability: "best_effort"
    # a warning with the same cause is logged at most this often (from 0.0 to 3600.0)
    warn_throttle_s: 2.0
    # period of the /diagnostics status (from 0.01 to 3600.0)
    diagnostics_period_s: 1.0
    # [predictor_node] benchmarks: at shutdown, write each forecast's timing (odometry stamp; callback
    # start, compute start and end, published, as time.perf_counter s) to this .npz (the last 100 000
    # forecasts); empty: off
    trace_path: ""
    # candidate_node's costs answer: position error weight, 1/m (from 0.0 to 1000000000.0)
    cost_w_pos: 40.0
    # candidate_node's costs answer: velocity error weight, s/m (from 0.0 to 1000000000.0)
    cost_w_vel: 1.0
    # candidate_node's costs answer: thrust-axis error weight (against the flatness axis) (from 0.0 to
    # 1000000000.0)
    cost_w_tilt: 0.5
    # candidate_node's costs answer: yaw error weight, 1/rad (from 0.0 to 1000000000.0)
    cost_w_yaw: 1.0
    # candidate_node's costs answer: body-rate weight, s/rad (from 0.0 to 1000000000.0)
    cost_w_rate: 0.05
    # candidate_node's costs answer: weight on the deviation from hover speed, 1/(rad/s) (from 0.0 to
    # 1000000000.0)
    cost_w_effort: 0.001
    # candidate_node's costs answer: weight on the control change per step, 1/(rad/s) (from 0.0 to
    # 1000000000.0)
    cost_w_smooth: 0.01
    # candidate_node's costs answer: weight multiple of the last step's position and velocity (from 0.0
    # to 1000000000.0)
    cost_terminal: 3.0
    # candidate_node's costs answer: tilt beyond which the cost rises steeply, deg (from 0.0 to
    # 1000000000.0)
    cost_max_tilt: 60.0
    # candidate_node's costs answer: weight on cos(max_tilt) - cos(tilt) beyond max_tilt (0: off) (from
    # 0.0 to 1000000000.0)
    cost_w_max_tilt: 0.0
    # candidate_node's costs answer: body-rate norm beyond which the cost rises steeply, rad/s (from 0.0
    # to 1000000000.0)
    cost_max_rate: 20.0
    # candidate_node's costs answer: weight on the body-rate norm beyond max_rate, s/rad (0: off) (from
    # 0.0 to 1000000000.0)
    cost_w_max_rate: 3.0
    # candidate_node's costs answer: position error beyond which its cost grows linearly, m (0:
    # quadratic) (from 0.0 to 1000000000.0)
    cost_huber: 0.25
