# planner_node parameters and their defaults (a node loads this file first and takes the parameters it
# declares; [name]: only that node's; override with `--ros-args -p name:=value` or your own
# --params-file). Generated from lhdyn_ros/node/planner_parameters.py (python -m lhdyn_ros.node.planner_parameters > config/planner.yaml).
/**:
  ros__parameters:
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
    # motor speeds older than this (arrival time) at an odometry message are stale (from 0.001 to
    # 1000000.0)
    motor_stale_s: 0.1
    # largest odometry gap interpolated over inside the history window (from 0.001 to 10.0)
    max_gap_s: 0.05
    # odometry stamps this far backwards restart the history (clock reset); smaller backward steps drop
    # the message (from 0.001 to 1000000000.0)
    reset_backwards_s: 1.0
    # an odometry stamp more than this ahead of both the node clock and the previous stamp plus the time
    # since it arrived is dropped as future; 10 such in a row that follow each other are taken as a
    # clock jump (from 0.001 to 1000000000.0)
    future_stamp_s: 0.2
    # odometry samples kept (bounded memory whatever the input rate) (from 2 to 1000000)
    ring_capacity: 1024
    # queue depth of the publishers and of the command subscriptions (from 1 to 10000)
    qos_depth: 10
    # queue depth of the odometry subscription: when forecasting falls behind, older messages are shed,
    # so latency stays bounded (from 1 to 10000)
    odom_qos_depth: 5
    # QoS reliability of the odometry and motor subscriptions: best_effort (accepts any publisher) or
    # reliable
    input_reliability: "best_effort"
    # a warning with the same cause is logged at most this often (from 0.0 to 3600.0)
    warn_throttle_s: 2.0
    # period of the /diagnostics status (from 0.01 to 3600.0)
    diagnostics_period_s: 1.0
    # torch intra-op threads (1 is fastest for one forecast at a time) (from 1 to 64)
    torch_threads: 1
    # candidate requests answered with their costs (the ~/candidates layout; predictor_node passes its
    # own ~/candidate_cost_requests)
    candidate_cost_requests_topic: "/predictor_node/candidate_cost_requests"
    # where the costs answers go: K costs, the best candidate's index and its T x 13 states
    # (predictor_node passes its own ~/candidate_costs)
    candidate_costs_topic: "/predictor_node/candidate_costs"
    # nav_msgs/msg/Path the costs are measured against (reliable, transient local, depth 1): pose times
    # from their header stamps, on the odometry's clock, yaw from their orientations; a new message
    # replaces the reference (predictor_node passes its own ~/candidate_reference)
    candidate_reference_topic: "/predictor_node/candidate_reference"
    # no plan when the newest odometry arrived longer ago (odom_stale: safe command) (from 0.001 to
    # 3600.0)
    odom_stale_s: 0.1
    # the planner's dynamics: learned (the checkpoint's network, through the engine), physics (the
    # checkpoint's fitted physics prior and its disturbance observer) or nominal (the vehicle's rigid-
    # body parameters)
    controller: "learned"
    # where MPPI's candidate costs come from: in_process (the controller's dynamics in this process) or
    # candidates (a round trip to candidate_node: a cost request on candidate_cost_requests_topic, the
    # answer on candidate_costs_topic, against the reference it is sent on candidate_reference_topic;
    # mpc_method mppi only; no answer within plan_timeout_s: plan_timeout)
    forecast_source: "in_process"
    # checkpoint of the learned and physics controllers; empty: the bundled model
    # lhdyn_ros/pretrained/compact_tcn.pt; planner: the bundled planner model (compact_tcn_planner.pt,
    # the bundled one fine-tuned on the planner's own flights)
    model_path: ""
    # simulator vehicle whose parameters the nominal controller uses
    vehicle: "hummingbird"
    # reference CSV (header t,x,y,z[,vx,vy,vz,yaw]: s, m world z up, m/s, rad); empty: wait for a
    # nav_msgs/msg/Path on reference_topic
    reference_file: ""
    # nav_msgs/msg/Path reference: pose times from their header stamps (ROS time), yaw from their
    # orientations; a new message replaces the reference
    reference_topic: "~/reference"
    # ROS time (s) at which the reference file's t = 0; 0: the stamp of the first odometry message
    # accepted (from 0.0 to 10000000000.0)
    reference_start_s: 0.0
    # a topic reference whose last pose is more than this in the past is stale (safe command); 0: never
    # (the planner holds the last pose) (from 0.0 to 1000000.0)
    reference_timeout_s: 0.0
    # std_msgs/msg/Float32MultiArray output: 4 motor speeds, rad/s
    command_topic: "/motor_commands"
    # plans per second (each from the newest odometry) (from 1.0 to 1000.0)
    control_rate_hz: 50.0
    # commands per second: between plans, the current plan's control for the current time (a multiple of
    # control_rate_hz) (from 1.0 to 1000.0)
    command_rate_hz: 100.0
    # a plan that takes longer than this is discarded (plan_timeout, safe command) (from 1e-06 to 10.0)
    plan_timeout_s: 0.05
    # a command is the plan's control this far ahead of now (the motors lag their command); -1: the
    # vehicle's motor time constant (RotorPy tau_m) (from -1.0 to 1.0)
    command_lead_s: -1.0
    # latency compensation: each plan starts from the state this long after its odometry stamp,
    # predicted by the same dynamics under the commands already sent, and its controls are timed from
    # there; -1: measured (the odometry's age when planning starts + the median of the recent planning
    # times); 0: off (plan from the newest odometry). At most plan_hold_s (from -1.0 to 1.0)
    plan_delay_s: -1.0
    # the odometry clock's rate against the node clock is measured over this window (below 1 for a
    # simulator slower than real time) and scales the time since the newest odometry and the latency
    # compensation; 0: taken as 1 (from 0.0 to 60.0)
    odom_rate_window_s: 0.5
    # the last good plan's controls are sent until it is this old (from its odometry stamp); after that,
    # with no newer good plan, the hover motor speeds of the controller's vehicle (from 0.0 to 10.0)
    plan_hold_s: 0.1
    # planner_node's nice value, all its threads, relative to the process that started it (0: the same
    # priority; higher: the nodes it shares the cores with, predictor_node's forecasts among them, run
    # first when both are ready; lower needs CAP_SYS_NICE) (from -20 to 19)
    nice: 0
    # planner_node's Linux scheduling policy, all its threads: other (normal), batch (CPU-bound, fewer
    # preemptions) or idle (runs only on a core nothing else wants)
    sched_policy: "other"
    # benchmarks: at shutdown, write the plan times, command counts and fallbacks to this JSON file
    # (atomically); empty: off
    result_path: ""
    # optimiser: gauss-newton or mppi
    mpc_method: "gauss-newton"
    # planning horizon T, model steps (from 2 to 2147483647)
    mpc_horizon: 50
    # control knots over the horizon (linear between them) (from 1 to 2147483647)
    mpc_knots: 8
    # solver iterations per plan (from 1 to 2147483647)
    mpc_iterations: 2
    # solver iterations of the first plan after a reset (from 1 to 2147483647)
    mpc_first_iterations: 6
    # finite-difference step of the Gauss-Newton Jacobian, rad/s (from 0.001 to 1000000000.0)
    mpc_fd_step: 10.0
    # initial Levenberg damping (relative to the Gauss-Newton diagonal) (from 0.0 to 1000000000.0)
    mpc_damping: 0.01
    # largest change of one knot per iteration, rad/s (from 1.0 to 1000000000.0)
    mpc_max_step: 150.0
    # gauss-newton: take each step without trying it at 1, 1/2, 1/4 (one batched call per iteration
    # instead of two)
    mpc_skip_line_search: false
    # gauss-newton: each plan also costs the hover plan and the rotor speeds held (two rollouts in its
    # first batch) and starts from the cheapest of them and the last plan
    mpc_restart: false
    # restart: the hover plan is one of the other starts (false: only the rotor speeds held; in fast
    # flight the hover plan can look cheaper over the horizon and start a crash)
    mpc_restart_hover: true
    # restart: another start replaces the last plan only when its cost is below this fraction of the
    # last plan's (1: whenever it is cheaper) (from 0.0 to 1000000000.0)
    mpc_restart_margin: 1.0
    # mppi: candidates per iteration (a plan's rollouts are better spent on iterations than on samples)
    # (from 2 to 2147483647)
    mpc_samples: 32
    # mppi: knot noise standard deviation, rad/s (from 0.0 to 1000000000.0)
    mpc_sigma: 30.0
    # mppi: temperature relative to the cost spread (from 1e-06 to 1000000000.0)
    mpc_temperature: 0.1
    # mppi: plan the last iteration's weighted mean without rolling it out (one rollout, or
    # candidate_node round trip, less per plan; its cost is then the cheapest sample's)
    mpc_skip_mean_check: false
    # position error weight, 1/m (from 0.0 to 1000000000.0)
    mpc_w_pos: 40.0
    # velocity error weight, s/m (from 0.0 to 1000000000.0)
    mpc_w_vel: 1.0
    # thrust-axis error weight (against the flatness axis) (from 0.0 to 1000000000.0)
    mpc_w_tilt: 0.5
    # yaw error weight, 1/rad (from 0.0 to 1000000000.0)
    mpc_w_yaw: 1.0
    # body-rate weight, s/rad (from 0.0 to 1000000000.0)
    mpc_w_rate: 0.05
    # weight on the deviation from hover speed, 1/(rad/s) (from 0.0 to 1000000000.0)
    mpc_w_effort: 0.001
    # weight on the control change per step, 1/(rad/s) (from 0.0 to 1000000000.0)
    mpc_w_smooth: 0.01
    # weight multiple of the last step's position and velocity (from 0.0 to 1000000000.0)
    mpc_terminal: 3.0
    # tilt beyond which the cost rises steeply, deg (from 0.0 to 1000000000.0)
    mpc_max_tilt: 60.0
    # weight on cos(max_tilt) - cos(tilt) beyond max_tilt (0: off) (from 0.0 to 1000000000.0)
    mpc_w_max_tilt: 0.0
    # body-rate norm beyond which the cost rises steeply, rad/s (from 0.0 to 1000000000.0)
    mpc_max_rate: 20.0
    # weight on the body-rate norm beyond max_rate, s/rad (0: off) (from 0.0 to 1000000000.0)
    mpc_w_max_rate: 3.0
    # position error beyond which its cost grows linearly, m (0: quadratic) (from 0.0 to 1000000000.0)
    mpc_huber: 0.25
