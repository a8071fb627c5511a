"""The candidate process: a child process of predictor_node that takes ``~/candidates`` requests, computes their
forecasts and publishes them on ``~/candidate_forecasts``, so that neither a batch's megabytes nor its seconds
of compute ever hold the node's GIL.

A 1024 x 600 request is 9.8 MB, its answer 32 MB, and its forecasts take seconds of CPU. In the node's Python
process, taking the request (~10-30 ms), building and publishing the answer (50-80 ms) and the engine's
Python between its torch calls each hold the GIL and so delay every odometry callback meanwhile. Instead,
one shared-memory segment (:class:`CandidateProcess`, sized for the largest batch the node accepts) holds an
answer region and two request slots, this process loads the node's model itself (the same checkpoint,
parameters and engine mode, :func:`.forecaster.load_engines`, one torch thread), and the node and it pass only
small messages over a socket:

1. this process takes a request (serialized, raw), copies its bytes into a free slot and sends
   ``("request", seq, slot, nbytes)``; with both slots taken (a batch computing and a request the node has
   not yet decided on) it refuses the request at once (``("busy",)``), and one larger than a slot
   (``("oversize", nbytes)``);
2. the node reads the request in place (:class:`.convert.RawMultiArray` over the slot) and checks it; a
   request it refuses (bad, not ready, or a batch already computing: ``candidates_busy``) it hands back with
   ``("release", seq)``; for an accepted one it sends ``("compute", seq, rows)``: the history the batch
   starts from (:meth:`.forecaster.Forecaster.candidate_rows`, H x 17 float64, taken under the
   forecaster's lock when the request is accepted), so this process needs no copy of the node's ring;
3. this process computes the batch with :meth:`.forecaster.Forecaster.candidates` (the node's own code) into
   the answer region, puts the CDR header (:func:`.cdr.multiarray_header`) before the answer's bytes,
   publishes them, and reports ``("done", seq, error or None, refusal or None)`` (a refusal: the
   :class:`~.forecaster.Skip` fields, counted on the node's /diagnostics); the slot and the region are free.

The process (``python -m lhdyn_ros.node.candidate_process``, started by the node) has its own rclpy
context and node, ``<node name>_candidates`` in the node's namespace, and once it has loaded the model
subscribes to the node's fully resolved ``~/candidates`` and publishes on its ``~/candidate_forecasts`` with
:func:`request_qos` and :func:`answer_qos` (so a subscriber on ``~/candidates`` means batches are served;
before it, or while a restarted process loads, a request reaches no one). It inherits the node's
environment (DDS domain and Fast DDS profile), runs at nice +10 relative to the node and computes under
``SCHED_IDLE`` (the computing thread runs only on a core nothing else wants), ignores SIGINT (the
node ends it) and exits when the node closes the socket or dies (end of file on the socket; the parent pid
is checked every second too). A process that dies, or whose batch makes no progress for
:data:`ANSWER_TIMEOUT_S` (then ended), is restarted up to :data:`MAX_RESTARTS` times in the node's life.

Lifetime of the shared memory (``/dev/shm/lhdyn_candidates_<pid>_<n>``): created by the node, unlinked by
:meth:`CandidateProcess.close` when the node stops; if the node dies without doing so (SIGKILL), the
standard library's resource tracker process, started with the segment, unlinks it as soon as the node is
gone. Only when the node and its resource tracker are both killed does the segment stay behind.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import mmap
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

#: bytes of one float32 value
_F32 = 4
#: room for a request's header (dims, labels) beyond its controls
REQUEST_HEADER_BYTES = 4096
#: seconds a batch may go without its computing thread using any CPU time before the node takes the process
#: as hung and ends it (the process runs only on a core nothing else wants: on a busy machine a batch is slow,
#: not hung, as long as it computes)
ANSWER_TIMEOUT_S = 120.0
#: times a candidate process that died or hung is started again in one node's life
MAX_RESTARTS = 3
_SEGMENTS = itertools.count()


def _thread_cpu_s(pid: int) -> float | None:
    """CPU time (s) of process ``pid``'s main thread, the one that computes batches; None if unreadable."""
    try:
        with open(f"/proc/{pid}/task/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def request_qos():
    """QoS of ``~/candidates``: reliable, depth 2 (the request in flight and the next, refused), volatile."""
    return _qos(2)


def answer_qos():
    """QoS of ``~/candidate_forecasts``: reliable, depth 1 (DDS keeps the last answer), volatile."""
    return _qos(1)


def _qos(depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE)


def _exit_text(code) -> str:
    if code is None:
        return "did not exit"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class CandidateProcess:
    """The node's side: the shared segment, the child process (restarted when it dies) and its messages.

    ``node_name``/``namespace``: the node's (the child is ``<node_name>_candidates``); ``request_topic``,
    ``answer_topic``: the fully resolved topic names; ``answer_values``: float32 values of the largest
    answer (K x T x 13), ``request_values`` those of the largest request's controls (K x T x 4); ``params``:
    the node's parameter values (:mod:`.parameters`), from which the child loads the same model, and
    ``model_sha256`` the digest of the checkpoint the node loaded (:func:`.forecaster.model_digest`): a child
    that finds another file there (replaced since) does not serve, and is not started again.
    Callbacks, all called in this object's reader thread:

    - ``on_request(seq, view)``: a request's serialized bytes, a memoryview of its slot; the node answers
      it with :meth:`compute` or :meth:`release`;
    - ``on_refused(what, nbytes)``: a request the process refused (``"busy"`` or ``"oversize"``);
    - ``on_done(seq, error, refusal)``: batch ``seq`` published (both None), not published (``error``: one
      line) or refused by the forecaster (``refusal``: the ``(key, text, error)`` of a
      :class:`~.forecaster.Skip`);
    - ``on_failed(text, restarted, dropped)``: the process died or hung (``text``: one line) and was started
      again (``restarted``), or was not and candidates are over (:attr:`failure` is set); ``dropped``: the
      batch it was computing (its seq; None if none), neither answered nor reported otherwise.

    ``failure`` is None while a process serves or is being started, else one line saying why there is none
    (it could not start, could not load the model, or died or hung once too often); ``ready`` is set while
    one has its subscription, publisher and model.
    """

    def __init__(self, node_name: str, namespace: str, request_topic: str, answer_topic: str,
                 answer_values: int, request_values: int, params: dict, model_sha256: str, on_request,
                 on_refused, on_done, on_failed, max_restarts: int = MAX_RESTARTS):
        from multiprocessing import shared_memory

        self.failure: str | None = None
        self.ready = threading.Event()
        self.on_request, self.on_refused, self.on_done, self.on_failed = on_request, on_refused, on_done, on_failed
        self.proc = None
        self.shm = None
        self.restarts, self.max_restarts = 0, int(max_restarts)
        self.computing: tuple | None = None  # (seq, monotonic time sent) of the batch being computed
        self._hung = None  # why the process was ended as hung
        self._progress = (0.0, None)  # (when, CPU seconds) the computing thread was last seen to use CPU time
        self._conn = None
        self._closing = False
        self._lock = threading.Lock()  # the connection and the process, between the node's threads
        self.answer_bytes = max(1, answer_values) * _F32
        self.request_bytes = max(1, request_values) * _F32 + REQUEST_HEADER_BYTES  # each of the two slots
        self.segment = f"lhdyn_candidates_{os.getpid()}_{next(_SEGMENTS)}"
        self._argv = ["--segment", self.segment, "--answer-bytes", str(self.answer_bytes),
                      "--request-bytes", str(self.request_bytes), "--node-name", f"{node_name}_candidates",
                      "--namespace", namespace or "/", "--request-topic", request_topic,
                      "--answer-topic", answer_topic, "--parent", str(os.getpid()), "--params", json.dumps(params),
                      "--model-sha256", model_sha256]
        try:
            self.shm = shared_memory.SharedMemory(name=self.segment, create=True,
                                                  size=self.answer_bytes + 2 * self.request_bytes)
        except (OSError, ValueError) as exc:
            self.failure = f"cannot create the shared memory for candidate batches ({exc})"
            return
        self.failure = self._start()

    def _start(self) -> str | None:
        """Start a child process and its reader thread; why not (one line) if it cannot be started."""
        parent_sock, child_sock = socket.socketpair()
        env = dict(os.environ)
        # the child imports this same package, wherever the node found it
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            proc = subprocess.Popen([sys.executable, "-m", __name__, "--fd", str(child_sock.fileno())] + self._argv,
                                    pass_fds=(child_sock.fileno(),), env=env, stdin=subprocess.DEVNULL)
        except OSError as exc:
            parent_sock.close()
            return f"cannot start the candidate process ({exc})"
        finally:
            child_sock.close()
        conn = Connection(parent_sock.detach())
        with self._lock:
            self.proc, self._conn = proc, conn
        threading.Thread(target=self._read, args=(proc, conn), name="candidate_process", daemon=True).start()
        return None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def _send(self, m) -> bool:
        try:
            with self._lock:
                self._conn.send(m)
            return True
        except (OSError, ValueError, AttributeError):  # the process is gone (the reader records how) or closed
            return False

    def release(self, seq: int) -> None:
        """Request ``seq`` is refused by the node: the process may take the next."""
        self._send(("release", seq))

    def compute(self, seq: int, rows) -> None:
        """Have the process compute request ``seq`` from the history ``rows`` ((H, 17) float64) and publish it;
        :attr:`computing` until its ``on_done``."""
        import numpy as np

        self.computing = (seq, time.monotonic())
        self._progress = (self.computing[1], _thread_cpu_s(self.proc.pid) if self.proc is not None else None)
        if not self._send(("compute", seq, np.ascontiguousarray(rows, dtype=np.float64).tobytes())):
            self.computing = None
            self.on_done(seq, self.failure or "the candidate process is gone", None)

    def check(self, timeout: float = ANSWER_TIMEOUT_S) -> None:
        """End a process whose computing thread has used no CPU time for ``timeout`` s of its batch (it is then
        restarted, or not)."""
        busy, proc = self.computing, self.proc
        if busy is None or proc is None:
            return
        now = time.monotonic()
        at, last = self._progress
        cpu = _thread_cpu_s(proc.pid)
        if cpu is not None and cpu != last:
            self._progress = at, last = now, cpu
        if now - at > timeout:  # `at` starts as the batch's start (compute)
            self._hung = (f"the candidate process (pid {proc.pid}) made no progress on its batch for "
                          f"{timeout:.0f} s: ended")
            proc.kill()

    def _read(self, proc, conn) -> None:
        """One process's messages (see the module docstring), until it closes the socket; then its end is
        reported and, within :attr:`max_restarts`, another one started."""
        self._hung = None
        cause = None  # the process's own last word: it could not load the model
        while True:
            try:
                m = conn.recv()
            except (EOFError, OSError):
                break
            try:
                if m[0] == "request":
                    start = self.answer_bytes + m[2] * self.request_bytes
                    self.on_request(m[1], self.shm.buf[start:start + m[3]])
                elif m[0] == "done":
                    self.computing = None
                    self.on_done(m[1], m[2], m[3])
                elif m[0] in ("busy", "oversize"):
                    self.on_refused(m[0], m[1] if len(m) > 1 else 0)
                elif m[0] == "ready":
                    self.ready.set()
                elif m[0] == "failed":
                    cause = m[1]
            except Exception as exc:  # a bug in a handler must not end the reader
                print(f"lhdyn_ros: candidate_process: {type(exc).__name__}: {exc}", file=sys.stderr)
        self.ready.clear()
        try:
            code = proc.wait(10)
        except subprocess.TimeoutExpired:  # closed its socket but did not exit
            proc.kill()
            code = proc.wait()
        if self._closing:
            return
        text = cause or self._hung or f"the candidate process (pid {proc.pid}) {_exit_text(code)}"
        busy, self.computing = self.computing, None
        restart = cause is None and self.restarts < self.max_restarts
        if restart:
            self.restarts += 1
            error = self._start()
            if error is not None:
                text, restart = f"{text}; {error}", False
        if not restart:
            self.failure = text
        self.on_failed(text, restart, None if busy is None else busy[0])

    def close(self, timeout: float = 5.0) -> None:
        """End the process (asked first, killed after ``timeout`` s; terminated at once while it still loads
        the model, when it does not read the socket) and unlink the shared memory."""
        self._closing = True
        with self._lock:
            proc, conn = self.proc, self._conn
        if proc is not None:
            if self.ready.is_set():
                self._send(("stop",))
            else:
                proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            try:
                conn.close()
            except OSError:
                pass
        if self.shm is not None:
            try:
                self.shm.close()
            except BufferError:  # a request's view is still referenced: the mapping goes with the process
                pass
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
            self.shm = None


class _Child:
    """This process's side: the request callback (executor thread) and the batches (main thread)."""

    def __init__(self, conn: Connection, buf: mmap.mmap, answer_bytes: int, request_bytes: int):
        self.conn, self.buf, self.view = conn, buf, memoryview(buf)
        self.answer_bytes, self.request_bytes = answer_bytes, request_bytes
        self.lock = threading.Lock()  # the slots, and one sender at a time
        self.slots = [None, None]  # (seq, nbytes) of the request each slot holds, or None
        self.seq = 0
        self.fc = None  # the forecaster

    def send(self, m) -> None:
        with self.lock:
            self.conn.send(m)

    def _slot(self, seq: int, free: bool = False) -> tuple | None:
        """``(start, size)`` in the segment of request ``seq`` (None if no slot holds it); ``free``: the slot
        is free from now on."""
        with self.lock:
            for i, s in enumerate(self.slots):
                if s is not None and s[0] == seq:
                    if free:
                        self.slots[i] = None
                    return self.answer_bytes + i * self.request_bytes, s[1]
        return None

    def on_request(self, raw: bytes) -> None:
        n = len(raw)
        with self.lock:
            if n > self.request_bytes:
                self.conn.send(("oversize", n))
                return
            free = [i for i, s in enumerate(self.slots) if s is None]
            if not free:
                self.conn.send(("busy",))
                return
            start = self.answer_bytes + free[0] * self.request_bytes
            self.buf[start:start + n] = raw
            self.seq += 1
            self.slots[free[0]] = (self.seq, n)
            self.conn.send(("request", self.seq, free[0], n))

    def serve(self, pub, parent: int) -> None:
        while True:
            if not self.conn.poll(1.0):
                if os.getppid() != parent:
                    return
                continue
            m = self.conn.recv()
            if m[0] == "release":
                self._slot(m[1], free=True)
            elif m[0] == "compute":
                self.send(("done", m[1]) + self._batch(pub, m[1], m[2]))
            else:
                return

    def _batch(self, pub, seq: int, rows: bytes) -> tuple:
        """Request ``seq`` computed from the history ``rows`` and published: ``(error, refusal)`` (see
        :class:`CandidateProcess`); its slot is free afterwards."""
        import numpy as np

        from .. import state
        from .cdr import multiarray_header
        from .convert import BadInput, RawMultiArray
        from .forecaster import Skip

        where = self._slot(seq)
        if where is None:
            return f"the candidate process holds no request {seq}", None
        msg = out = None
        try:
            start, n = where
            msg = RawMultiArray(self.view[start:start + n])
            dims = msg.layout.dim
            shape = (int(dims[0].size), int(dims[1].size), state.STATE_DIM)  # checked by the node
            if math.prod(shape) * _F32 > self.answer_bytes:
                return None, ("candidates_too_large", f"dropped candidates: {shape} does not fit the answer region",
                              False)
            out = np.ndarray(shape, dtype="<f4", buffer=self.buf)
            r = self.fc.candidates(msg, time.monotonic(), out=out,
                                   rows=np.frombuffer(rows, dtype=np.float64).reshape(-1, state.ROW_DIM))
            if isinstance(r, Skip):
                return None, (r.key, r.text, r.error)
            raw = b"".join((multiarray_header(shape, [r.label, "step", "state"]), self.view[:out.nbytes]))
            msg = out = r = None
            pub.publish(raw)
            return None, None
        except BadInput as exc:
            return None, ("candidates_bad", f"dropped candidates: {exc}", False)
        except Exception as exc:  # one bad batch is reported to the node, the process goes on
            return f"the candidate process failed on a batch: {type(exc).__name__}: {exc}", None
        finally:
            msg = out = None
            self._slot(seq, free=True)


def _load(params: dict, digest: str):
    """The node's forecaster for candidate batches: the same model (the file of SHA-256 ``digest``) and engine
    mode, one torch thread."""
    import torch

    from ..errors import ModelError
    from .forecaster import Forecaster, default_model_path, load_engines, model_digest, release_large_blocks

    if not digest or model_digest(params) != digest:
        raise ModelError("the checkpoint was replaced since the node loaded it", params["model_path"] or
                         default_model_path(), hint="restart the node to serve the new one")
    release_large_blocks()
    torch.set_num_threads(1)
    fc = Forecaster(params, load_engines(params))
    fc.candidate_engine.warm_up(int(params["horizon"]))  # TorchScript's first calls, before the first batch
    return fc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="predictor_node's candidate process (started by the node)")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--segment", required=True)
    ap.add_argument("--answer-bytes", type=int, required=True)
    ap.add_argument("--request-bytes", type=int, required=True)
    ap.add_argument("--node-name", required=True)
    ap.add_argument("--namespace", default="/")
    ap.add_argument("--request-topic", required=True)
    ap.add_argument("--answer-topic", required=True)
    ap.add_argument("--parent", type=int, required=True)
    ap.add_argument("--params", required=True, help="the node's parameter values, JSON")
    ap.add_argument("--model-sha256", required=True, help="the digest of the checkpoint the node serves")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node ends this process (Ctrl-C reaches the whole group)
    try:  # below the node's odometry forecasts (every thread inherits it)
        os.nice(10)
    except OSError:
        pass
    conn = Connection(args.fd)
    # mapped directly (not through SharedMemory, whose resource tracker would unlink the node's segment
    # when this process exits)
    fd = os.open(f"/dev/shm/{args.segment}", os.O_RDWR)
    try:
        buf = mmap.mmap(fd, 0)
    finally:
        os.close(fd)

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float32MultiArray

    context = rclpy.Context()
    rclpy.init(args=[sys.argv[0]], context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(args.node_name, namespace=args.namespace, context=context,
                             use_global_arguments=False, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    child = _Child(conn, buf, args.answer_bytes, args.request_bytes)
    spinner = threading.Thread(target=_spin, args=(executor,), name="requests")
    code = 0
    try:
        try:
            child.fc = _load(json.loads(args.params), args.model_sha256)
        except Exception as exc:
            from ..errors import LhdynError
            what = exc.line() if isinstance(exc, LhdynError) else f"{type(exc).__name__}: {exc}"
            child.send(("failed", f"the candidate process cannot load the model: {what}"))
            code = 2
            return code
        pub = node.create_publisher(Float32MultiArray, args.answer_topic, answer_qos())
        node.create_subscription(Float32MultiArray, args.request_topic, child.on_request, request_qos(), raw=True)
        executor.add_node(node)
        spinner.start()
        # this thread computes the batches from now on: only on a core nothing else wants (DDS's threads and
        # the request thread keep nice +10, so requests are taken and refused promptly)
        _scheduling(getattr(os, "SCHED_IDLE", None))
        child.send(("ready",))
        child.serve(pub, args.parent)
    except (EOFError, OSError):  # the node is gone
        pass
    finally:
        executor.shutdown(timeout_sec=2.0)
        if spinner.is_alive():
            spinner.join(2.0)
        node.destroy_node()
        rclpy.shutdown(context=context)
    return code


def _scheduling(policy) -> None:
    """The calling thread's scheduling policy (Linux: per thread; threads it starts inherit it)."""
    if policy is None:
        return
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def _spin(executor) -> None:
    try:
        executor.spin()
    except Exception:  # the context shut down, or the node is gone (a send failed): the main thread ends
        pass


if __name__ == "__main__":
    sys.exit(main())
