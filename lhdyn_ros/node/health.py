"""What the node tells the operator: throttled warnings per cause, counters, and a /diagnostics status.

Every problem has a short *cause key* (``odom_bad``, ``motor_stale``, ...). :meth:`Health.problem`
counts it, logs it at most once per ``throttle_s`` per cause (with how many happened meanwhile), and makes it
the current state shown on ``/diagnostics`` until a forecast is published again.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class Health:
    def __init__(self, logger, name: str, throttle_s: float = 2.0, clock=time.monotonic):
        self.logger = logger
        self.name = name
        self.throttle_s = float(throttle_s)
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.level = WARN
        self.message = "starting: waiting for odometry"
        self.fatal: str | None = None  # set when the node cannot forecast at all (no model)
        self.values: dict[str, str] = {}
        self.compute_ms: deque = deque(maxlen=500)  # recent forecast compute times (p50/p99 shown)

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def problem(self, key: str, text: str, level=WARN) -> None:
        """Count ``key``, make ``text`` the current status and log it (throttled per key)."""
        self.count(key)
        if self.fatal is None:
            self.level, self.message = level, text
        if self._log_due(key):
            extra = self._suppressed.pop(key, 0)
            more = f" (+{extra} more since the last warning)" if extra else ""
            # two call sites: rclpy's logger refuses one site logging at two severities
            if level == ERROR:
                self.logger.error(f"{text}{more}")
            else:
                self.logger.warning(f"{text}{more}")
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1

    def report(self, r) -> None:
        """A forecaster's :class:`~.forecaster.Skip` (a problem: ERROR when ``r.error``, else WARN) or
        :class:`~.forecaster.Note` (a problem when its ``status`` is set, else a note); None: nothing."""
        if r is None:
            return
        if getattr(r, "status", True):
            self.problem(r.key, r.text, ERROR if getattr(r, "error", False) else WARN)
        else:
            self.note(r.key, r.text)

    def note(self, key: str, text: str) -> None:
        """A repaired input (message kept): counted and logged throttled, the status stays as it is."""
        self.count(key)
        if self._log_due(key):
            self.logger.warning(text)

    def _log_due(self, key: str) -> bool:
        """Whether ``key`` may be logged now (none in the last ``throttle_s``); if so, from now on not."""
        now = self.clock()
        last = self._last_log.get(key)
        if last is not None and now - last < self.throttle_s:
            return False
        self._last_log[key] = now
        return True

    def set_fatal(self, text: str) -> None:
        self.fatal = text
        self.level, self.message = ERROR, text
        self.logger.error(text)

    def good(self, text: str = "forecasting") -> None:
        if self.fatal is None:
            self.level, self.message = OK, text

    def diagnostics(self, stamp) -> DiagnosticArray:
        if self.compute_ms:
            arr = np.asarray(self.compute_ms)
            self.values["compute_ms_p50"] = f"{np.percentile(arr, 50):.3f}"
            self.values["compute_ms_p99"] = f"{np.percentile(arr, 99):.3f}"
        msg = DiagnosticArray()
        msg.header.stamp = stamp
        st = DiagnosticStatus(level=self.level, name=self.name, message=self.message,
                              hardware_id="lhdyn_ros")
        kv = [KeyValue(key=k, value=str(v)) for k, v in sorted(self.values.items())]
        kv += [KeyValue(key=f"count.{k}", value=str(v)) for k, v in sorted(self.counts.items())]
        st.values = kv
        msg.status = [st]
        return msg
