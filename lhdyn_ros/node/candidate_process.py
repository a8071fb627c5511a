"""The candidate process: a child process of predictor_node that takes ``~/candidates`` requests and publishes
``~/candidate_forecasts`` answers, so that moving a batch's megabytes never holds the node's GIL.

A 1024 x 600 request is 9.8 MB and its answer 32 MB. In the node's Python process, taking the request
(~10-30 ms), building the answer's message (~20 ms) and publishing it (30-60 ms) each hold the GIL and so
freeze every odometry callback meanwhile. Instead, one shared-memory segment (:class:`CandidateProcess`,
sized for the largest batch the node accepts) holds an answer region and two request slots, and the node
and this process pass only small messages over a socket:

1. this process takes a request (serialized, raw), copies its bytes into a free slot and sends
   ``("request", seq, slot, nbytes)``; with both slots taken (a batch computing and a request the node has
   not yet decided on) it refuses the request at once (``("busy",)``), and one larger than a slot
   (``("oversize", nbytes)``);
2. the node reads the request in place (:class:`.convert.RawMultiArray` over the slot) and checks it; a
   request it refuses (bad, or a batch already computing: ``candidates_busy``) it hands back with
   ``("release", seq)``; an accepted one it computes into the answer region and sends
   ``("publish", seq, shape, labels)``;
3. this process puts the CDR header (:func:`.cdr.multiarray_header`) before the answer's bytes, publishes
   them, and acknowledges with ``("done", seq, error or None)``; the slot and the answer region are free.

The process (``python -m lhdyn_ros.node.candidate_process``, started by the node) has its own rclpy
context and node, ``<node name>_candidates`` in the node's namespace, and subscribes to the node's fully
resolved ``~/candidates`` and publishes on its ``~/candidate_forecasts`` with :func:`request_qos` and
:func:`answer_qos`. It inherits the node's environment (DDS domain and Fast DDS profile), runs at nice +10
relative to the node, ignores SIGINT (the node ends it) and exits when the node closes the socket or dies
(end of file on the socket; the parent pid is checked every second too). It imports rclpy and std_msgs only
(no torch, no numpy): about 65 MB resident, plus the DDS copies of requests and answers.

Lifetime of the shared memory (``/dev/shm/lhdyn_candidates_<pid>_<n>``): created by the node, unlinked by
:meth:`CandidateProcess.close` when the node stops; if the node dies without doing so (SIGKILL), the
standard library's resource tracker process, started with the segment, unlinks it as soon as the node is
gone. Only when the node and its resource tracker are both killed does the segment stay behind.
"""
from __future__ import annotations

import argparse
import itertools
import math
import mmap
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from pathlib import Path

#: bytes of one float32 value
_F32 = 4
#: room for a request's header (dims, labels) beyond its controls
REQUEST_HEADER_BYTES = 4096
#: seconds the node waits for an answer's acknowledgement before it takes the process as hung (and ends it)
ACK_TIMEOUT_S = 20.0
_SEGMENTS = itertools.count()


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
    """The node's side: the shared segment, the child process and its messages.

    ``node_name``/``namespace``: the node's (the child is ``<node_name>_candidates``); ``request_topic``,
    ``answer_topic``: the fully resolved topic names; ``answer_values``: float32 values of the largest
    answer (K x T x 13), ``request_values`` those of the largest request's controls (K x T x 4).
    ``on_request(seq, view)`` is called (in this object's reader thread) with a request's serialized bytes,
    a memoryview of its slot; the node must answer it with :meth:`publish` or :meth:`release`.
    ``on_refused(what, nbytes)`` is called for a request the process refused (``"busy"`` or ``"oversize"``).
    ``failure`` is None while the process serves, else one line saying why it does not (it could not start,
    died or hung); ``ready`` is set once its subscription and publisher exist.
    """

    def __init__(self, node_name: str, namespace: str, request_topic: str, answer_topic: str,
                 answer_values: int, request_values: int, on_request, on_refused):
        from multiprocessing import shared_memory

        self.failure: str | None = None
        self.ready = threading.Event()
        self.on_request, self.on_refused = on_request, on_refused
        self.proc = None
        self.shm = None
        self._acks: queue.SimpleQueue = queue.SimpleQueue()
        self._closing = False
        self._send_lock = threading.Lock()
        self.answer_bytes = max(1, answer_values) * _F32
        self.request_bytes = max(1, request_values) * _F32 + REQUEST_HEADER_BYTES  # each of the two slots
        self.segment = f"lhdyn_candidates_{os.getpid()}_{next(_SEGMENTS)}"
        try:
            self.shm = shared_memory.SharedMemory(name=self.segment, create=True,
                                                  size=self.answer_bytes + 2 * self.request_bytes)
        except (OSError, ValueError) as exc:
            self.failure = f"cannot create the shared memory for candidate batches ({exc})"
            return
        parent_sock, child_sock = socket.socketpair()
        env = dict(os.environ)
        # the child imports this same package, wherever the node found it
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", __name__, "--fd", str(child_sock.fileno()), "--segment", self.segment,
                 "--answer-bytes", str(self.answer_bytes), "--request-bytes", str(self.request_bytes),
                 "--node-name", f"{node_name}_candidates",
                 "--namespace", namespace or "/", "--request-topic", request_topic, "--answer-topic", answer_topic,
                 "--parent", str(os.getpid())],
                pass_fds=(child_sock.fileno(),), env=env, stdin=subprocess.DEVNULL)
        except OSError as exc:
            self.failure = f"cannot start the candidate process ({exc})"
            parent_sock.close()
            return
        finally:
            child_sock.close()
        self._conn = Connection(parent_sock.detach())
        threading.Thread(target=self._read, name="candidate_process", daemon=True).start()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def array(self, shape: tuple):
        """A float32 array of ``shape`` over the answer region to write a batch's forecasts into (None if it
        does not fit). Valid until the batch is published; one batch at a time."""
        import numpy as np

        if self.shm is None or math.prod(shape) * _F32 > self.answer_bytes:
            return None
        return np.ndarray(shape, dtype="<f4", buffer=self.shm.buf)

    def _send(self, m) -> bool:
        try:
            with self._send_lock:
                self._conn.send(m)
            return True
        except (OSError, ValueError):  # the process is gone (the reader thread records how) or closed
            return False

    def release(self, seq: int) -> None:
        """Request ``seq`` is refused by the node: the process may take the next."""
        self._send(("release", seq))

    def publish(self, seq: int, shape: tuple, labels: list[str], timeout: float = ACK_TIMEOUT_S) -> str | None:
        """Have the process publish the answer to request ``seq``, of ``shape``, now in the answer region;
        waits for its acknowledgement. None when published, else why not (one line)."""
        if self.failure is not None:
            return self.failure
        if not self._send(("publish", seq, tuple(int(s) for s in shape), list(labels))):
            return self.failure or "the candidate process is gone"
        while True:
            try:
                ack = self._acks.get(timeout=timeout)
            except queue.Empty:
                self.failure = (f"the candidate process (pid {self.proc.pid}) did not acknowledge an answer "
                                f"within {timeout:.0f} s: ended")
                self.proc.kill()
                return self.failure
            if ack is None:  # the process ended
                self._acks.put(None)
                return self.failure or "the candidate process is gone"
            if ack[1] == seq:
                return ack[2]

    def _read(self) -> None:
        """The process's messages (see the module docstring), until it closes the socket."""
        while True:
            try:
                m = self._conn.recv()
            except (EOFError, OSError):
                break
            try:
                if m[0] == "request":
                    start = self.answer_bytes + m[2] * self.request_bytes
                    self.on_request(m[1], self.shm.buf[start:start + m[3]])
                elif m[0] == "done":
                    self._acks.put(m)
                elif m[0] in ("busy", "oversize"):
                    self.on_refused(m[0], m[1] if len(m) > 1 else 0)
                elif m[0] == "ready":
                    self.ready.set()
            except Exception as exc:  # a bug in a handler must not end the reader
                print(f"lhdyn_ros: candidate_process: {type(exc).__name__}: {exc}", file=sys.stderr)
        try:
            code = self.proc.wait(10)
        except subprocess.TimeoutExpired:  # closed its socket but did not exit
            self.proc.kill()
            code = self.proc.wait()
        if not self._closing and self.failure is None:
            self.failure = f"the candidate process (pid {self.proc.pid}) {_exit_text(code)}"
        self._acks.put(None)

    def close(self, timeout: float = 5.0) -> None:
        """End the process (asked first, killed after ``timeout`` s) and unlink the shared memory."""
        self._closing = True
        if self.proc is not None:
            self._send(("stop",))
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            try:
                self._conn.close()
            except OSError:
                pass
        if self.shm is not None:
            try:
                self.shm.close()
            except BufferError:  # a batch's arrays are still referenced: the mapping goes with the process
                pass
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
            self.shm = None


class _Child:
    """This process's side: the request callback (executor thread) and the answers (main thread)."""

    def __init__(self, conn: Connection, buf: mmap.mmap, answer_bytes: int, request_bytes: int):
        self.conn, self.buf = conn, buf
        self.answer_bytes, self.request_bytes = answer_bytes, request_bytes
        self.lock = threading.Lock()  # the slots, and one sender at a time
        self.slots = [None, None]  # seq of the request each slot holds, or None
        self.seq = 0

    def send(self, m) -> None:
        with self.lock:
            self.conn.send(m)

    def _free(self, seq: int) -> None:
        with self.lock:
            self.slots = [None if s == seq else s for s in self.slots]

    def on_request(self, raw: bytes) -> None:
        n = len(raw)
        with self.lock:
            if n > self.request_bytes:
                self.conn.send(("oversize", n))
                return
            if None not in self.slots:
                self.conn.send(("busy",))
                return
            slot = self.slots.index(None)
            start = self.answer_bytes + slot * self.request_bytes
            self.buf[start:start + n] = raw
            self.seq += 1
            self.slots[slot] = self.seq
            self.conn.send(("request", self.seq, slot, n))

    def serve(self, pub, parent: int) -> None:
        from .cdr import multiarray_header

        while True:
            if not self.conn.poll(1.0):
                if os.getppid() != parent:
                    return
                continue
            m = self.conn.recv()
            if m[0] == "release":
                self._free(m[1])
                continue
            if m[0] != "publish":
                return
            _, seq, shape, labels = m
            error = None
            try:
                n = math.prod(shape) * _F32
                if n > self.answer_bytes:
                    raise ValueError(f"{n} bytes of forecasts do not fit the {self.answer_bytes}-byte region")
                with memoryview(self.buf) as view:
                    raw = b"".join((multiarray_header(shape, labels), view[:n]))
                pub.publish(raw)
                raw = None
            except Exception as exc:  # one bad batch is reported to the node, the process goes on
                error = f"publishing failed in the candidate process: {type(exc).__name__}: {exc}"
            self._free(seq)
            self.send(("done", seq, error))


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
    args = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node ends this process (Ctrl-C reaches the whole group)
    try:  # below the node's odometry forecasts, as the node's candidate worker (every thread inherits it)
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
    try:
        pub = node.create_publisher(Float32MultiArray, args.answer_topic, answer_qos())
        node.create_subscription(Float32MultiArray, args.request_topic, child.on_request, request_qos(), raw=True)
        executor.add_node(node)
        spinner.start()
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
    return 0


def _spin(executor) -> None:
    try:
        executor.spin()
    except Exception:  # the context shut down, or the node is gone (a send failed): the main thread ends
        pass


if __name__ == "__main__":
    sys.exit(main())
