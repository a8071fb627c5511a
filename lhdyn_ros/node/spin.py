"""Every node's ``main``: rclpy started, the node built and spun until Ctrl-C or shutdown, a user error one line."""
from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable, Iterator

import rclpy
import rclpy.executors

from ..errors import LhdynError

_interrupted: list[int] = []


def _on_sigint(signum, frame) -> None:
    """Python's own Ctrl-C behaviour, remembered: rclpy's handler chains to this one."""
    _interrupted.append(signum)
    raise KeyboardInterrupt


def run(name: str, args: list, make: Callable, spin: Callable | None = None,
        finish: Callable | None = None) -> int:
    """Start rclpy with ``args``, build the node with ``make()`` and spin it (``spin(node)``, default
    :func:`rclpy.spin`) until Ctrl-C or shutdown; the exit code. A :class:`LhdynError` (a bad parameter, an
    unusable file) is one line ``NAME: error: ...`` on stderr and exit code 2; anything else keeps its
    traceback. ``finish(node)`` runs before the node is destroyed and may return a non-zero exit code."""
    signal.signal(signal.SIGINT, _on_sigint)  # before rclpy.init, which chains its handler to it
    rclpy.init(args=args)
    node, code = None, 0
    try:
        node = make()
        (spin or rclpy.spin)(node)
    except LhdynError as exc:
        print(f"{name}: error: {exc.line()}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    except Exception:
        # Ctrl-C lands at any point of a spin: rclpy's handler shuts the context down and a take in flight
        # raises (RuntimeError "Unable to convert call argument", RCLError) instead of KeyboardInterrupt.
        # After a Ctrl-C that is the stop, not a fault; without one the exception keeps its traceback.
        if node is None or not _interrupted:
            raise
    finally:
        if node is not None:
            if finish is not None:
                code = finish(node) or code
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


def queued(sub, limit: int, info: bool = False) -> Iterator:
    """The messages already queued on subscription ``sub``, at most ``limit`` (the executor's own take; none
    if rclpy's internals changed or the subscription is being destroyed); with ``info``, ``(message, message
    info)`` pairs (``received_timestamp``: system clock ns)."""
    for _ in range(limit):
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception:
            return
        if taken is None:
            return
        yield taken if info else taken[0]


def received_age(info: dict | None, wall_ns: int | None = None) -> float:
    """Seconds since the middleware received a message (its message info's ``received_timestamp``, system
    clock ns), as of ``wall_ns`` (default: now); 0 if it has none or it lies ahead."""
    received = int((info or {}).get("received_timestamp") or 0)
    if not received:
        return 0.0
    return max(0.0, ((time.time_ns() if wall_ns is None else wall_ns) - received) * 1e-9)


def queued_in_order(subs: tuple, limit: int, clock: Callable[[], float] = time.monotonic) -> list:
    """The messages queued on the subscriptions ``subs``, at most ``limit`` of each, merged in the order the
    middleware received them: ``(index into subs, message, arrival)``, the arrival on ``clock`` (s) from the
    message's ``received_timestamp`` (now, if it has none or it lies ahead)."""
    now, wall_ns = clock(), time.time_ns()
    taken = []
    for i, sub in enumerate(subs):
        for msg, info in queued(sub, limit, info=True):
            received = int(info.get("received_timestamp") or 0)
            taken.append((received or wall_ns, i, msg, now - received_age(info, wall_ns)))
    taken.sort(key=lambda w: w[:2])
    return [(i, msg, arrival) for _, i, msg, arrival in taken]
