"""Motor inputs at the edge: speeds (rad/s, rpm) and commands (normalised, PWM) -> the row's ``u``.

The models do not care what ``u`` is, as long as training and serving agree. Rows hold:

- for **speeds** (``rad_s``, ``rpm``): rad/s; the physics prior's thrust is ``c_T · Σ (u · U_SCALE)²``;
- for **commands** (``normalized`` 0…1, ``normalized_signed`` −1…1 with −1 the lowest, ``pwm_us`` µs
  between ``pwm_min`` and ``pwm_max``): a *thrust-equivalent speed* ``u = COMMAND_SCALE · sqrt(f(c))`` of
  the command ``c`` normalised to 0…1, with the thrust curve ``f(c) = (1 − m) c + m c²`` (PX4's
  ``THR_MDL_FAC`` model). ``m`` in [0, 1] is fitted on the flights at conversion
  (:func:`fit_thrust_curve`), so the prior's unchanged ``c_T · Σ (u · U_SCALE)²`` is ``c_T · Σ f(c)``:
  thrust from the command through a fitted curve. With ``COMMAND_SCALE`` = 1000 the network sees
  ``u · U_SCALE = sqrt(f(c))`` in 0…1, the same order as the krad/s of the bundled model's speeds, which is
  what lets fine-tuning from the bundled model start from commands.

:class:`MotorInput` is recorded in the dataset (``dataset.json`` ``motors``), copied into the checkpoint's
preprocessing by training and used by the node to turn incoming commands into rows the same way.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .. import quaternion as quat
from .. import state
from ..errors import UsageError

SPEED_UNITS = ("rad_s", "rpm")
COMMAND_UNITS = ("normalized", "normalized_signed", "pwm_us")
#: rows hold commands as COMMAND_SCALE · sqrt(f(c)) ("thrust-equivalent speed"); networks see sqrt(f(c))
COMMAND_SCALE = 1.0 / state.U_SCALE
#: the thrust-curve factors tried by :func:`fit_thrust_curve`
CURVE_GRID = np.linspace(0.0, 1.0, 21)


@dataclass(frozen=True)
class MotorInput:
    """How recorded motor values become the row's ``u`` (see the module doc)."""

    units: str = state.MOTOR_UNITS[0]
    pwm_min: float = 1000.0  #: µs, command 0 (``pwm_us`` only)
    pwm_max: float = 2000.0  #: µs, command 1
    curve: float | None = None  #: thrust-curve factor m (commands only; fitted on the flights)

    def __post_init__(self):
        if self.units not in state.MOTOR_UNITS:
            raise UsageError(f"unknown motor units {self.units!r}", "--motor-units",
                             hint=f"use one of {', '.join(state.MOTOR_UNITS)}")
        if self.units == "pwm_us" and not self.pwm_max > self.pwm_min:
            raise UsageError(f"--pwm-max {self.pwm_max:g} is not above --pwm-min {self.pwm_min:g}", "--pwm-max")

    @property
    def is_command(self) -> bool:
        return self.units in COMMAND_UNITS

    def serves(self, units: str) -> bool:
        """Whether a node whose ``motor_units`` is ``units`` can feed a model of these units: the same, or
        both speeds (rpm is converted to the rad/s rows)."""
        return units == self.units or {units, self.units} <= set(SPEED_UNITS)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> MotorInput:
        """The record of a dataset or checkpoint; one without it is rad/s (what every earlier one holds)."""
        if not d:
            return cls()
        return cls(**{k: d[k] for k in ("units", "pwm_min", "pwm_max", "curve") if k in d})

    def normalised(self, u) -> np.ndarray:
        """Commands as 0…1 (not clipped)."""
        u = np.asarray(u, dtype=np.float64)
        if self.units == "normalized":
            return u
        if self.units == "normalized_signed":
            return 0.5 * (u + 1.0)
        if self.units == "pwm_us":
            return (u - self.pwm_min) / (self.pwm_max - self.pwm_min)
        raise ValueError(f"{self.units} is not a command unit")

    def linear(self, u) -> np.ndarray:
        """Recorded values -> rad/s (speeds) or ``COMMAND_SCALE · c`` (commands, clipped to 0…1): the
        quantity interpolated onto the grid."""
        u = np.asarray(u, dtype=np.float64)
        if self.units == "rad_s":
            return u
        if self.units == "rpm":
            return u * state.RPM_TO_RAD_S
        return COMMAND_SCALE * np.clip(self.normalised(u), 0.0, 1.0)

    def curved(self, linear) -> np.ndarray:
        """``COMMAND_SCALE · c`` -> the row's thrust-equivalent speed ``COMMAND_SCALE · sqrt(f(c))``."""
        if not self.is_command:
            return np.asarray(linear, dtype=np.float64)
        m = 0.0 if self.curve is None else float(self.curve)
        c = np.clip(np.asarray(linear, dtype=np.float64) / COMMAND_SCALE, 0.0, 1.0)
        return COMMAND_SCALE * np.sqrt((1.0 - m) * c + m * c * c)

    def to_rows(self, u) -> np.ndarray:
        """Recorded values straight to the row's ``u`` (for the node: one message at a time)."""
        return self.curved(self.linear(u))


    def from_rows(self, u) -> np.ndarray:
        """The inverse of :meth:`to_rows`: a row's ``u`` back to the recorded units (a planner's command at
        the edge). Commands: ``sqrt(f(c)) = u / COMMAND_SCALE`` solved for ``c`` in 0…1 (rows outside the
        range are clipped into it first), then to ``normalized`` / ``normalized_signed`` / ``pwm_us``."""
        u = np.asarray(u, dtype=np.float64)
        if self.units == "rad_s":
            return u
        if self.units == "rpm":
            return u / state.RPM_TO_RAD_S
        s2 = np.clip(u / COMMAND_SCALE, 0.0, 1.0) ** 2  # f(c) = (1 - m) c + m c² = s²
        m = 0.0 if self.curve is None else float(self.curve)
        if m < 1e-9:
            c = s2
        else:
            c = (np.sqrt((1.0 - m) ** 2 + 4.0 * m * s2) - (1.0 - m)) / (2.0 * m)
        if self.units == "normalized":
            return c
        if self.units == "normalized_signed":
            return 2.0 * c - 1.0
        return self.pwm_min + c * (self.pwm_max - self.pwm_min)

    def row_limits(self, speed_limits: tuple) -> tuple:
        """``(lowest, highest)`` row ``u``: ``speed_limits`` (rad/s, the vehicle's rotors) for speeds; for
        commands 0 and ``COMMAND_SCALE`` (commands 0 and 1)."""
        return (0.0, COMMAND_SCALE) if self.is_command else (float(speed_limits[0]), float(speed_limits[1]))


def outside_range(mi: MotorInput, u) -> int:
    """How many samples hold a command outside 0…1 (they are clipped)."""
    if not mi.is_command:
        return 0
    c = mi.normalised(u)
    return int(((c < -1e-6) | (c > 1 + 1e-6)).any(1).sum())


def fit_thrust_curve(flights, dt: float, half_window: int = 3) -> tuple[float, float]:
    """The thrust-curve factor m of :class:`MotorInput` that best explains the flights' specific force
    along the body z axis: ``(dv/dt − g) · R e_z ≈ k Σ f_m(c) − d v_z,body + b``, least squares per m on
    :data:`CURVE_GRID` (the drag term matters: rotors lose thrust in climbs). ``dv/dt`` is the difference
    over ``± half_window`` steps and ``c`` its window mean, which keeps the noise of 100 Hz velocities out
    of the fit. Rows' ``u`` must still be linear (``COMMAND_SCALE · c``). Returns ``(m, R²)``."""
    k = int(half_window)
    fz, cs, vz = [], [], []
    for f in flights:
        r = np.asarray(f.rows, dtype=np.float64)
        if len(r) <= 2 * k + 1:
            continue
        a = (r[2 * k:, state.V] - r[:-2 * k, state.V]) / (2 * k * dt) - np.asarray(state.GRAVITY)
        q = r[k:-k, state.Q]
        zb = quat.rotate(q, np.broadcast_to([0.0, 0.0, 1.0], (len(q), 3)))
        fz.append(np.einsum("ij,ij->i", a, zb))
        vz.append(quat.rotate_inverse(q, r[k:-k, state.V])[:, 2])
        c = np.clip(r[:, state.U] / COMMAND_SCALE, 0.0, 1.0)
        cum = np.vstack([np.zeros((1, c.shape[1])), np.cumsum(c, axis=0)])
        cs.append((cum[2 * k + 1:] - cum[:-2 * k - 1]) / (2 * k + 1))
    if not fz:
        return 0.0, 0.0
    y, c, v = np.concatenate(fz), np.concatenate(cs), np.concatenate(vz)
    best = (np.inf, 0.0)
    for m in CURVE_GRID:
        design = np.column_stack([((1 - m) * c + m * c * c).sum(1), v, np.ones_like(v)])
        sol, *_ = np.linalg.lstsq(design, y, rcond=None)
        res = float(((design @ sol - y) ** 2).sum())
        if res < best[0]:
            best = (res, float(m))
    tot = float(((y - y.mean()) ** 2).sum()) or 1.0
    return best[1], 1.0 - best[0] / tot
