"""candidate_node: answers a sampling planner's ``~/candidates`` batches with their forecasts.

A planner publishes K control sequences of T steps (``Float32MultiArray`` K x T x 4, motor speeds) on
``candidates_topic`` (default ``/predictor_node/candidates``); this node forecasts each from the newest
odometry and publishes the K x T x 13 states on ``candidate_forecasts_topic``
(``/predictor_node/candidate_forecasts``), the request's first-dim label echoed. It keeps its own history:
a :class:`~.forecaster.Forecaster` (predictor_node's code) fed by the odometry and motor topics, so it needs
nothing from predictor_node. Those messages wait in DDS (on subscriptions of a second node that is never
spun, ``candidate_input_depth`` of each) and are taken, in the order received, every
:data:`INTAKE_PERIOD_S` and when a request arrives: one callback per batch of messages instead of one per
message, which costs the executor ~10x less CPU at 100 Hz. Requests on ``candidate_cost_requests_topic``
(the same layout) are answered on ``candidate_costs_topic`` with the K planner costs and the best
candidate's states instead, against the reference Path of ``candidate_reference_topic``
(:mod:`.candidate_costs`). Bad requests are refused with one line and counted on its own ``/diagnostics``
status, ``lhdyn_ros: candidate_node``.

One batch computes at a time, in a thread of its own, while the executor thread takes requests (and with
each, the inputs waiting). A request arriving meanwhile waits (``candidate_pending``: one at most, a newer one
replaces it, ``candidates_superseded``) or is refused at once (``candidates_busy``). Its history is taken
when it arrives. Its scheduling priority is a parameter (``candidate_nice``, ``candidate_sched_policy``,
all threads of the process; default: the same as the process that started it, predictor_node's).

predictor_node starts it as a child process (``candidate_node: spawn``, :class:`Spawner`) and starts it again
when it ends; it can also be started on its own (``candidate_node`` console script, ``ros2 run lhdyn_ros
candidate_node``). A batch whose thread uses no CPU time for ``candidate_hang_s`` (:class:`Watchdog`) ends the
node with exit code :data:`EXIT_HUNG`, one ERROR line first, so whoever started it starts it again.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from . import candidate_costs, convert, forecaster, parameters, spin
from .forecaster import Skip, release_large_blocks
from .health import ERROR, WARN, Health
from .priority import set_priority

#: times predictor_node starts candidate_node again after it ended, in one predictor_node's life
MAX_RESTARTS = 3
#: s between two takes of the waiting odometry and motor speeds (a request takes them too)
INTAKE_PERIOD_S = 0.05
#: candidate_node's exit code when a batch hung (:class:`Watchdog`)
EXIT_HUNG = 3


def thread_cpu_s(ident: int | None) -> float | None:
    """CPU time (s) of the thread ``ident`` (``threading.Thread.ident``) of this process; None if unreadable."""
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(ident))
    except (OSError, TypeError, AttributeError):
        return None


class Watchdog:
    """Whether a batch hung: while it computes (:meth:`begin` .. :meth:`end`), its thread's CPU time
    (``cpu_time()``, s; None: unknown) has not advanced for ``timeout_s`` of ``clock()`` (s). A batch that is
    only slow (starved of CPU on a busy machine) still uses CPU time, so it is not hung."""

    def __init__(self, timeout_s: float, cpu_time: Callable[[], float | None], clock=time.monotonic):
        self.timeout_s, self.cpu_time, self.clock = float(timeout_s), cpu_time, clock
        self.busy = False
        self._since, self._cpu = 0.0, None  # when the CPU time last advanced, and to what

    def begin(self) -> None:
        self._since, self._cpu, self.busy = self.clock(), self.cpu_time(), True

    def end(self) -> None:
        self.busy = False

    def hung(self) -> bool:
        if not self.busy:
            return False
        cpu, now = self.cpu_time(), self.clock()
        if cpu is not None and cpu != self._cpu:
            self._since, self._cpu = now, cpu
        return now - self._since > self.timeout_s


def _request_qos():
    """``candidates_topic``: reliable, depth 4 (requests waiting while the executor takes odometry), volatile."""
    return convert.qos(4)


def _answer_qos():
    """``candidate_forecasts_topic``, ``candidate_costs_topic``: reliable, depth 1 (DDS keeps the last answer),
    volatile."""
    return convert.qos(1)


def reference_qos():
    """``candidate_reference_topic``: reliable, depth 1, transient local (a node started later gets the last
    reference published)."""
    from rclpy.qos import DurabilityPolicy
    q = convert.qos(1)
    q.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return q


class CandidateNode(Node):
    """Odometry + motor speeds + candidate requests in, their forecasts out (see the module docstring).
    ``on_hung``: what a hung batch does (default: log and exit with :data:`EXIT_HUNG`)."""

    def __init__(self, on_hung: Callable[[], None] | None = None, **kwargs):
        super().__init__("candidate_node", **kwargs)
        self.p = p = parameters.declare(self, parameters.CANDIDATE)
        self.health = Health(self.get_logger(), "lhdyn_ros: candidate_node", p["warn_throttle_s"])
        self.fc = forecaster.build(p, candidates=True)
        self.health.values.update(self.fc.info, pid=str(os.getpid()))
        if self.fc.fatal:
            self.health.set_fatal(self.fc.fatal)
        else:
            self.health.message = "waiting for candidates"
        self.on_hung = on_hung or self._exit_hung
        self.cost_cfg = parameters.cost_config(p)
        self.cost_reference = None  # candidate_costs.CostReference of candidate_reference_topic
        self.u_hover = (candidate_costs.hover_speed(self.fc.candidate_engine)
                        if self.fc.candidate_engine is not None else None)
        self._cv = threading.Condition()
        self._next = None      # the CandidateRequest waiting for the batch thread
        self._busy = False     # a batch computes
        self._closing = False
        self._worker = threading.Thread(target=self._work, name="candidate_batches", daemon=True)
        self._worker.start()
        self.watchdog = Watchdog(p["candidate_hang_s"], lambda: thread_cpu_s(self._worker.ident))
        reliable_in = p["input_reliability"] == "reliable"
        self.pub = self.create_publisher(Float32MultiArray, p["candidate_forecasts_topic"], _answer_qos())
        self.pub_costs = self.create_publisher(Float32MultiArray, p["candidate_costs_topic"], _answer_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", convert.qos(p["qos_depth"]))
        motor_cls = JointState if p["motor_type"] == "sensor_msgs/msg/JointState" else Float32MultiArray
        # the inputs wait in these subscriptions' queues until a request takes them (take_inputs)
        self._inputs = Node(f"_{self.get_name()}_inputs", namespace=self.get_namespace(), context=self.context,
                            use_global_arguments=False, start_parameter_services=False, enable_rosout=False)
        qos_in = convert.qos(p["candidate_input_depth"], reliable_in)
        self._input_subs = tuple(self._inputs.create_subscription(cls, self.resolve_topic_name(p[topic]), _unused,
                                                                  qos_in)
                                 for cls, topic in ((motor_cls, "motor_topic"), (Odometry, "odom_topic")))
        # last: a subscriber on the requests means the history is being kept
        self.create_subscription(Float32MultiArray, p["candidates_topic"], self.on_candidates, _request_qos(),
                                 raw=True)
        self.create_subscription(PathMsg, p["candidate_reference_topic"], self.on_cost_reference, reference_qos())
        self.create_subscription(Float32MultiArray, p["candidate_cost_requests_topic"], self.on_cost_request,
                                 _request_qos(), raw=True)
        self.create_timer(float(p["diagnostics_period_s"]), self.on_timer)
        self.create_timer(INTAKE_PERIOD_S, self.take_inputs)
        self.get_logger().info(f"answering {p['candidates_topic']} on {p['candidate_forecasts_topic']} and "
                               f"{p['candidate_cost_requests_topic']} on {p['candidate_costs_topic']} (reference "
                               f"{p['candidate_reference_topic']}) from {p['odom_topic']} + {p['motor_topic']}; "
                               f"engine {self.fc.candidate_engine!r}")

    def report(self, r) -> None:
        """A refusal (:class:`Skip`) to the log and /diagnostics."""
        self.health.problem(r.key, r.text, ERROR if r.error else WARN)

    def take_inputs(self) -> None:
        """The motor speeds and odometry waiting in DDS into the history, in the order they were received,
        each at its arrival time (so each odometry row gets the motor speeds of its time)."""
        for i, msg, arrival in spin.queued_in_order(self._input_subs, int(self.p["candidate_input_depth"])):
            (self.on_motors, self.on_odometry)[i](msg, arrival)

    def on_motors(self, msg, arrival: float | None = None) -> None:
        """One motor message into the history; ``arrival``: when it arrived (time.monotonic s; None: now)."""
        r = self.fc.motors(msg, time.monotonic() if arrival is None else arrival)
        if r is not None:
            self.health.count(r.key)  # predictor_node logs bad input; here it is counted

    def on_odometry(self, msg, arrival: float | None = None) -> None:
        """One odometry message into the history; ``arrival`` as :meth:`on_motors`."""
        arrival = time.monotonic() if arrival is None else arrival
        r = self.fc.odometry(msg, arrival, self.get_clock().now().nanoseconds)
        for note in ((r,) if isinstance(r, Skip) else r.notes):
            self.health.count(note.key)
        if not isinstance(r, Skip):
            self.health.count("odometry")

    def on_candidates(self, raw: bytes) -> None:
        """A request checked with its history (the inputs waiting until now), handed to the batch thread, or
        refused."""
        self.take_inputs()
        req = self.fc.candidate_request(raw, time.monotonic())
        raw = None
        self.health.count("candidate_requests")
        if isinstance(req, Skip):
            return self.report(req)
        self._enqueue(req)

    def on_cost_reference(self, msg) -> None:
        """A reference for the costs (replaces the current one), or refused (the current one is kept)."""
        r = candidate_costs.reference_in(msg, self.p["candidate_reference_topic"])
        if isinstance(r, Skip):
            return self.report(r)
        self.cost_reference = r
        self.health.count("cost_references")

    def on_cost_request(self, raw: bytes) -> None:
        """A cost request checked with its history (the inputs waiting until now) and the reference, handed to
        the batch thread, or refused."""
        self.take_inputs()
        req = candidate_costs.request_in(self.fc, raw, time.monotonic(), self.cost_reference,
                                         self.p["candidate_reference_topic"])
        raw = None
        self.health.count("cost_requests")
        if isinstance(req, Skip):
            return self.report(req)
        self._enqueue(req)

    def _enqueue(self, req) -> None:
        """A checked request (:class:`~.forecaster.CandidateRequest` or
        :class:`~.candidate_costs.CostRequest`) to the batch thread: computed next, waiting, or refused."""
        refused = None
        with self._cv:
            if (self._busy or self._next is not None) and not self.p["candidate_pending"]:
                refused = Skip("candidates_busy", f"dropped candidates {req.label}: the previous batch "
                               "is still computing")
            else:
                if self._next is not None:
                    refused = Skip("candidates_superseded", f"dropped candidates {self._next.label}: "
                                   f"{req.label} arrived while it waited")
                self._next = req
                self._cv.notify()
        if refused is not None:
            self.report(refused)

    def _work(self) -> None:
        """The batch thread: each request computed and its answer published."""
        while True:
            with self._cv:
                while self._next is None and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                req, self._next, self._busy = self._next, None, True
            try:
                self._answer_costs(req) if isinstance(req, candidate_costs.CostRequest) else self._answer(req)
            except Exception as exc:  # a bug must not end the thread: the batch is refused, the node goes on
                self.report(Skip("candidates_failed", f"dropped candidates {req.label}: "
                                 f"{type(exc).__name__}: {exc}", error=True))
            finally:
                with self._cv:
                    self._busy = False

    def _compute(self, compute, req):
        """``compute(req)`` timed (``compute_ms``) under the watchdog."""
        self.watchdog.begin()
        try:
            t0 = time.perf_counter()
            r = compute(req)
            self.health.compute_ms.append((time.perf_counter() - t0) * 1e3)
        finally:
            self.watchdog.end()
        return r

    def _answer(self, req) -> None:
        r = self._compute(self.fc.compute_candidates, req)
        if isinstance(r, Skip):
            return self.report(r)
        head = convert.multiarray_header(r.states.shape, [r.label, "step", "state"])
        self.pub.publish(b"".join((head, memoryview(r.states).cast("B"))))
        self.health.count("candidate_batches")
        self.health.good("answering candidates")

    def _answer_costs(self, req) -> None:
        r = self._compute(lambda q: candidate_costs.compute_costs(self.fc, q, self.cost_cfg, self.u_hover), req)
        if isinstance(r, Skip):
            return self.report(r)
        self.pub_costs.publish(candidate_costs.answer_bytes(r))
        self.health.count("cost_answers")
        self.health.good("answering candidates")

    def on_timer(self) -> None:
        """/diagnostics, and a hung batch ended (:class:`Watchdog`)."""
        if self.watchdog.hung():
            self.on_hung()
        with self._cv:
            self.health.values["batch"] = "computing" if self._busy else "idle"
            self.health.values["pending"] = "1" if self._next is not None else "0"
        self.pub_diag.publish(self.health.diagnostics(self.get_clock().now().to_msg()))

    def _exit_hung(self) -> None:
        self.get_logger().error(f"a batch made no progress for {self.p['candidate_hang_s']:g} s (its thread "
                                f"used no CPU time): candidate_node ends (exit code {EXIT_HUNG})")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_HUNG)

    def destroy_node(self):
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._inputs.destroy_node()
        super().destroy_node()


def _unused(msg) -> None:
    """The input subscriptions' callback: never called (their node is never spun; take_inputs takes them)."""



def _exit_text(code: int) -> str:
    if code == EXIT_HUNG:
        return f"ended itself: a batch made no progress (exit code {EXIT_HUNG})"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the thread that started it ends (Linux PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class Spawner:
    """predictor_node's side: candidate_node as a child process (``argv``), started again when it has ended, at
    most ``max_restarts`` times; ``popen``: how a process is started (:class:`subprocess.Popen`)."""

    def __init__(self, argv: list, max_restarts: int = MAX_RESTARTS, popen=subprocess.Popen):
        self.argv, self.max_restarts, self.popen = list(argv), int(max_restarts), popen
        self.restarts, self.failure, self.proc = 0, None, None
        self._start()

    def _start(self) -> None:
        env = dict(os.environ)  # the child imports this same package, wherever this process found it
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self.proc = self.popen(self.argv, env=env, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        except OSError as exc:
            self.proc, self.failure = None, f"cannot start candidate_node ({exc})"

    def check(self) -> str | None:
        """One line if the child ended since the last call: it is then started again, or not (:attr:`failure`)."""
        proc = self.proc
        if proc is None or proc.poll() is None:
            return None
        text = f"candidate_node (pid {proc.pid}) {_exit_text(proc.returncode)}"
        if self.restarts >= self.max_restarts:
            self.proc, self.failure = None, f"{text}; not started again ({self.restarts} restarts)"
            return self.failure
        self.restarts += 1
        self._start()
        return self.failure or f"{text}; started again ({self.restarts} of {self.max_restarts})"

    def status(self) -> str:
        return f"failed: {self.failure}" if self.failure else f"running, pid {self.proc.pid}"

    def close(self, timeout: float = 5.0) -> None:
        """SIGINT, then SIGKILL after ``timeout`` s."""
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except (subprocess.TimeoutExpired, KeyboardInterrupt):  # a second Ctrl-C: do not leave it behind
            proc.kill()
            proc.wait()


def spawn_argv(node, p: dict) -> list:
    """The command line of predictor_node ``node``'s candidate_node: in its namespace, its parameters ``p``,
    its own ``~/candidates`` and ``~/candidate_forecasts``, its input topics as remapped, and the digest of
    the checkpoint it loaded."""
    values = dict(p, candidates_topic=node.resolve_topic_name("~/candidates"),
                  candidate_forecasts_topic=node.resolve_topic_name("~/candidate_forecasts"),
                  candidate_cost_requests_topic=node.resolve_topic_name("~/candidate_cost_requests"),
                  candidate_costs_topic=node.resolve_topic_name("~/candidate_costs"),
                  candidate_reference_topic=node.resolve_topic_name("~/candidate_reference"),
                  odom_topic=node.resolve_topic_name(p["odom_topic"]),
                  motor_topic=node.resolve_topic_name(p["motor_topic"]), model_sha256=forecaster.model_digest(p))
    return [sys.executable, "-m", __name__, "--ros-args", "-r", f"__ns:={node.get_namespace()}",
            *parameters.ros_args(values, parameters.CANDIDATE)]


def _started() -> CandidateNode:
    """The node, at the priority its parameters ask for (logged)."""
    node = CandidateNode()
    node.health.values["priority"] = set_priority(node.p["candidate_nice"], node.p["candidate_sched_policy"])
    node.get_logger().info(f"priority {node.health.values['priority']}, "
                           f"{node.p['candidate_torch_threads']} torch threads")
    return node


def main(argv=None) -> int:
    release_large_blocks()
    return spin.run("candidate_node", parameters.with_params_file(sys.argv if argv is None else argv), _started)


if __name__ == "__main__":
    sys.exit(main())
