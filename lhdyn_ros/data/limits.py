"""Physical plausibility limits of recorded quadrotor states: what a dataset may hold.

:class:`Limits` is used twice: :mod:`.resample` drops (and counts) the samples outside it while converting
recordings, and readers of a dataset (:meth:`lhdyn_ros.data.flight.Dataset.checked_flights`) refuse a
flight outside the limits it was converted with (recorded in its manifest).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .. import options, state
from ..errors import DataError, UsageError
from ..options import option

#: a quaternion with ``|1 - |q||`` above this is not an attitude (the sample is dropped / refused)
QUAT_DROP_TOL = 0.1


@dataclass(frozen=True)
class Limits:
    """Physical plausibility limits of a quadrotor's recorded state (defaults: any multirotor flown today,
    from slow indoor flights to racing; ``lhdyn simulate``'s most aggressive flights stay well inside).

    A sample outside the absolute limits is dropped; between consecutive kept odometry samples ``Δt`` s
    apart, ``|Δp| <= max_speed Δt + position_step`` and ``|Δv| <= max_accel Δt + velocity_step`` (the
    step terms absorb measurement noise), else the later sample is dropped. Each field is a
    ``lhdyn bag2dataset`` option (``--max-speed`` ...).
    """

    max_position: float = option(1e5, "largest |x|, |y|, |z| of a position, m", metavar="M")
    max_speed: float = option(60.0, "largest speed, m/s", metavar="M/S")
    max_body_rate: float = option(60.0, "largest body rate |ω|, rad/s", metavar="RAD/S")
    max_accel: float = option(150.0, "largest acceleration between samples, m/s²", metavar="M/S²")
    velocity_step: float = option(2.0, "velocity noise allowed on top of --max-accel, m/s", metavar="M/S")
    position_step: float = option(0.5, "position noise allowed on top of --max-speed, m", metavar="M")
    min_motor_speed: float = option(0.0, "smallest motor speed, rad/s", metavar="RAD/S")
    max_motor_speed: float = option(5000.0, "largest motor speed, rad/s", metavar="RAD/S")
    jump_run: int = option(10, "this many rejected jumps in a row are a discontinuity (split there)",
                           metavar="N", minimum=1)

    @classmethod
    def add_arguments(cls, parser):
        """One option per field (``--max-speed`` ...) in a group of their own."""
        options.add_arguments(parser.add_argument_group(
            "plausibility limits (samples outside are dropped and counted)"), cls)

    @classmethod
    def from_args(cls, args) -> Limits:
        lim = options.from_args(cls, args)
        lim.check()
        return lim

    def check(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and (value > 0 or f.name in ("min_motor_speed", "velocity_step",
                                                                     "position_step") and value >= 0)):
                raise UsageError(f"must be a finite number > 0, not {value}", options.flag(f.name))
        if self.min_motor_speed >= self.max_motor_speed:
            raise UsageError(f"{self.min_motor_speed} is not below --max-motor-speed {self.max_motor_speed}",
                             "--min-motor-speed")

    def check_rows(self, rows, where) -> None:
        """DataError unless every row ``[p, v, q, ω, u]`` of a flight is finite and inside these limits
        (for readers of datasets: what evaluation and training can score)."""
        rows = np.asarray(rows)
        if not np.isfinite(rows).all():
            bad = int((~np.isfinite(rows)).any(1).sum())
            raise DataError(f"flight holds NaN or infinite values in {bad} of {len(rows)} rows", where,
                            hint="re-create the dataset with `lhdyn bag2dataset`, which drops such samples")
        qn = np.linalg.norm(rows[:, state.Q], axis=1)
        u = rows[:, state.U]
        tests = [  # (what, values, largest allowed)
            ("|position| (m)", np.abs(rows[:, state.P]), self.max_position),
            ("speed (m/s)", np.linalg.norm(rows[:, state.V], axis=1), self.max_speed),
            ("body rate (rad/s)", np.linalg.norm(rows[:, state.W], axis=1), self.max_body_rate),
            ("motor speed above max (rad/s)", u, self.max_motor_speed),
            ("motor speed below min (rad/s)", -u, -self.min_motor_speed),
            ("quaternion norm error", np.abs(qn - 1.0), QUAT_DROP_TOL),
        ]
        for what, value, limit in tests:
            if value.size and value.max() > limit:
                raise DataError(f"flight holds implausible values: {what} {abs(value.max()):.6g} beyond the "
                                f"limit {abs(limit):g}", where,
                                hint="re-create the dataset with `lhdyn bag2dataset`, which drops such samples")

    @classmethod
    def of_dataset(cls, manifest: dict) -> Limits:
        """The limits a dataset was converted with (recorded in its manifest), else the defaults."""
        saved = (manifest.get("conversion") or {}).get("limits")
        if isinstance(saved, dict):
            try:
                return cls(**{f.name: type(f.default)(saved[f.name]) for f in fields(cls) if f.name in saved})
            except (TypeError, ValueError):
                pass
        return cls()


LIMITS = Limits()
