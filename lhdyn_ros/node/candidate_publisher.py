"""The candidate publisher: a child process of predictor_node that serialises and publishes
``~/candidate_forecasts``, so that no step of answering a batch holds the node's GIL for long.

A 1024 x 600 answer is 32 MB. Building its message and publishing it from the node's Python process would
hold the GIL for tens of milliseconds and freeze every odometry callback meanwhile. Instead the node's
candidate worker thread writes the forecasts into a shared-memory buffer (:class:`CandidatePublisher`,
sized for the largest batch the node accepts) and sends this process only the batch's shape, labels and
sequence number over a socket; the process puts the CDR header (:func:`.cdr.multiarray_header`) before
the buffer's bytes, publishes them, and acknowledges, after which the buffer may be reused. One batch at a
time: the node's worker waits for the acknowledgement before it accepts the next batch.

The process (``python -m lhdyn_ros.node.candidate_publisher``, started by the node) has its own rclpy
context and node, ``<node name>_candidates`` in the node's namespace, and publishes on the node's fully
resolved ``~/candidate_forecasts`` name with :func:`answer_qos`. It inherits the node's environment (DDS
domain and Fast DDS profile), runs at nice +10 relative to the node, ignores SIGINT (the node ends it) and
exits when the node closes the socket or dies (end of file on the socket; the parent pid is checked every
second too). It imports rclpy and std_msgs only (no torch, no numpy): about 65 MB resident.

Lifetime of the shared memory (``/dev/shm/lhdyn_candidates_<pid>_<n>``): created by the node, unlinked by
:meth:`CandidatePublisher.close` when the node stops; if the node dies without doing so (SIGKILL), the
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

#: bytes of one float32 state value of the answer
_F32 = 4
#: seconds the node waits for a batch's acknowledgement before it takes the process as hung (and ends it)
ACK_TIMEOUT_S = 20.0
_SEGMENTS = itertools.count()


def answer_qos():
    """QoS of ``~/candidate_forecasts``: reliable, depth 1 (DDS keeps the last answer), volatile."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, durability=DurabilityPolicy.VOLATILE,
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


class CandidatePublisher:
    """The node's side: the shared buffer, the child process and its acknowledgements.

    ``node_name``/``namespace``: the node's (the child is ``<node_name>_candidates``); ``topic``: the fully
    resolved answer topic; ``capacity``: float32 values the buffer holds (the largest K x T x 13 accepted).
    ``failure`` is None while answers can be published, else one line saying why not (the process could
    not start, died or hung); ``ready`` is set once the child's publisher exists.
    """

    def __init__(self, node_name: str, namespace: str, topic: str, capacity: int):
        from multiprocessing import shared_memory

        self.failure: str | None = None
        self.ready = threading.Event()
        self.proc = None
        self.shm = None
        self._acks: queue.SimpleQueue = queue.SimpleQueue()
        self._closing = False
        self._seq = 0
        self.segment = f"lhdyn_candidates_{os.getpid()}_{next(_SEGMENTS)}"
        try:
            self.shm = shared_memory.SharedMemory(name=self.segment, create=True, size=max(1, capacity) * _F32)
        except (OSError, ValueError) as exc:
            self.failure = f"cannot create the shared memory for candidate answers ({exc})"
            return
        parent_sock, child_sock = socket.socketpair()
        env = dict(os.environ)
        # the child imports this same package, wherever the node found it
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", __name__, "--fd", str(child_sock.fileno()), "--segment", self.segment,
                 "--node-name", f"{node_name}_candidates", "--namespace", namespace or "/", "--topic", topic,
                 "--parent", str(os.getpid())],
                pass_fds=(child_sock.fileno(),), env=env, stdin=subprocess.DEVNULL)
        except OSError as exc:
            self.failure = f"cannot start the candidate publisher process ({exc})"
            parent_sock.close()
            return
        finally:
            child_sock.close()
        self._conn = Connection(parent_sock.detach())
        threading.Thread(target=self._read, name="candidate_publisher", daemon=True).start()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def array(self, shape: tuple):
        """A float32 array of ``shape`` over the shared buffer to write a batch's forecasts into (None if it
        does not fit). Valid until the next :meth:`publish`; one batch at a time."""
        import numpy as np

        count = math.prod(shape)
        if self.shm is None or count * _F32 > self.shm.size:
            return None
        return np.ndarray(shape, dtype="<f4", buffer=self.shm.buf)

    def publish(self, shape: tuple, labels: list[str], timeout: float = ACK_TIMEOUT_S) -> str | None:
        """Have the child publish the batch of ``shape`` now in the buffer; waits for its acknowledgement.
        None when published, else why not (one line)."""
        if self.failure is not None:
            return self.failure
        self._seq += 1
        try:
            self._conn.send(("publish", self._seq, tuple(int(s) for s in shape), list(labels)))
        except OSError:  # the reader thread records how the process ended
            return self.failure or "the candidate publisher process is gone"
        while True:
            try:
                ack = self._acks.get(timeout=timeout)
            except queue.Empty:
                self.failure = (f"the candidate publisher process (pid {self.proc.pid}) did not acknowledge a "
                                f"batch within {timeout:.0f} s: ended")
                self.proc.kill()
                return self.failure
            if ack is None:  # the process ended
                self._acks.put(None)
                return self.failure
            if ack[1] == self._seq:
                return ack[2]

    def _read(self) -> None:
        """The child's messages: ``("ready",)`` once, then ``("done", seq, error or None)`` per batch."""
        while True:
            try:
                m = self._conn.recv()
            except (EOFError, OSError):
                break
            if m[0] == "ready":
                self.ready.set()
            elif m[0] == "done":
                self._acks.put(m)
        try:
            code = self.proc.wait(10)
        except subprocess.TimeoutExpired:  # closed its socket but did not exit
            self.proc.kill()
            code = self.proc.wait()
        if not self._closing and self.failure is None:
            self.failure = f"the candidate publisher process (pid {self.proc.pid}) {_exit_text(code)}"
        self._acks.put(None)

    def close(self, timeout: float = 5.0) -> None:
        """End the child (asked first, killed after ``timeout`` s) and unlink the shared memory."""
        self._closing = True
        if self.proc is not None:
            try:
                self._conn.send(("stop",))
            except OSError:
                pass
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
            except BufferError:  # a batch array is still referenced: the mapping goes with the process
                pass
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
            self.shm = None


def _serve(conn: Connection, buf: mmap.mmap, pub, parent: int) -> None:
    from .cdr import multiarray_header

    while True:
        if not conn.poll(1.0):
            if os.getppid() != parent:
                return
            continue
        try:
            m = conn.recv()
        except (EOFError, OSError):
            return
        if m[0] != "publish":
            return
        _, seq, shape, labels = m
        error = None
        try:
            n = math.prod(shape) * _F32
            if n > len(buf):
                raise ValueError(f"{n} bytes of forecasts do not fit the {len(buf)}-byte buffer")
            with memoryview(buf) as view:
                raw = b"".join((multiarray_header(shape, labels), view[:n]))
            pub.publish(raw)
            raw = None
        except Exception as exc:  # one bad batch is reported to the node, the process goes on
            error = f"publishing failed in the candidate publisher process: {type(exc).__name__}: {exc}"
        try:
            conn.send(("done", seq, error))
        except OSError:
            return


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="predictor_node's candidate publisher (started by the node)")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--segment", required=True)
    ap.add_argument("--node-name", required=True)
    ap.add_argument("--namespace", default="/")
    ap.add_argument("--topic", required=True)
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
    fd = os.open(f"/dev/shm/{args.segment}", os.O_RDONLY)
    try:
        buf = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
    finally:
        os.close(fd)

    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float32MultiArray

    context = rclpy.Context()
    rclpy.init(args=[sys.argv[0]], context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(args.node_name, namespace=args.namespace, context=context,
                             use_global_arguments=False, start_parameter_services=False)
    try:
        pub = node.create_publisher(Float32MultiArray, args.topic, answer_qos())
        conn.send(("ready",))
        _serve(conn, buf, pub, args.parent)
    except (EOFError, OSError):  # the node is gone
        pass
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
        buf.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
