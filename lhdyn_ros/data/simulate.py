"""``lhdyn simulate``: RotorPy flights written as real bags, plus their noise-free ground truth.

Each flight: a RotorPy multirotor (aerodynamic frame drag and rotor drag on, first-order motor lag), its
SE(3) controller tracking one trajectory, wind, integrated with fixed-step RK4 at 400 Hz. Recorded at
200 Hz with motion-capture-like noise. What varies from flight to flight is drawn from a :class:`Regime`
(``--regime``, :data:`REGIMES`) and written into the manifest per flight: trajectory family and mean speed,
wind (none, steady, Dryden gusts, strong gusts), noise scale, and the vehicle (a :data:`VEHICLES` preset
scaled from RotorPy's Hummingbird, each parameter randomised by ``± spread``). Messages:

- ``/odom`` ``nav_msgs/msg/Odometry``: header stamp = sample time, frame ``world`` -> ``base_link``, pose in
  the world frame, twist in the body frame (REP 105); bag receive time = stamp + 1-2 ms latency.
- ``/motor_speeds`` ``std_msgs/msg/Float32MultiArray``: the 4 rotor speeds, rad/s, stamped only by the bag
  receive time (sample time + 0.5-1.5 ms).

Output directory: one bag per flight (``NAME/`` for ROS 2, ``NAME.bag`` for ROS 1), ``NAME.gt.npz`` with
the noise-free state at 200 Hz (t, p, v world, q (w,x,y,z), w body, u, wind) and ``manifest.json``
assigning whole flights to train / valid / test. The same seed gives the same messages.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import files
from .. import quaternion as quat
from ..errors import LhdynError

FORMAT = "lhdyn-sim/1"
FAMILIES = ("circle", "lemniscate", "parabola", "minsnap", "racetrack", "oscillation")
#: families beyond the paper's: hover (small slow drifts about a point) and spiral (a climbing helix, kept
#: out of the training mixture so that it tests an unseen trajectory shape)
ALL_FAMILIES = FAMILIES + ("hover", "spiral")
WINDS = ("none", "steady", "gusty", "strong")
PHYSICS_HZ = 400
RECORD_HZ = 200
T0_NS = 1_700_000_000 * 1_000_000_000  # bag clock of flight 0; flight i starts 1000 s later per index
MAX_ACCEL = 15.0  # m/s^2, the harmonic trajectories are scaled to stay below this
HOVER_SPEED = 0.3  # m/s, the hover family's target mean speed is capped at this
#: a flight is kept only if it followed its plan: mean flown speed at most FOLLOW_SPEED x max(target, 1 m/s)
#: and median distance to the reference at most FOLLOW_DISTANCE; otherwise it is flown again, slower
FOLLOW_SPEED = 1.5
FOLLOW_DISTANCE = 2.0  # m


@dataclass(frozen=True)
class Noise:
    """Motion-capture-like measurement noise (standard deviations, white)."""

    p: float = 0.002      # m
    theta: float = 0.003  # rad, per axis, small rotation applied to the attitude
    v: float = 0.02       # m/s, body twist
    w: float = 0.02       # rad/s, body rates
    u: float = 2.0        # rad/s, motor speeds


NOISE = Noise()


@dataclass(frozen=True)
class Vehicle:
    """A quadrotor as factors on RotorPy's Hummingbird (0.5 kg, 0.17 m arms) and its motor time constant."""

    mass: float = 1.0
    inertia: float = 1.0
    arm: float = 1.0
    thrust: float = 1.0   # k_eta, N/(rad/s)^2
    yaw: float = 1.0      # k_m, Nm/(rad/s)^2
    drag: float = 1.0     # frame drag c_D and rotor drag k_d, k_z, k_h
    tau_m: float = 0.005  # motor time constant, s


#: Vehicle presets; ``large`` is kept out of the training mixture (an unseen vehicle).
VEHICLES = {
    "hummingbird": Vehicle(),
    "heavy": Vehicle(mass=1.5, inertia=1.6, arm=1.05, thrust=1.3, yaw=1.3, drag=1.3, tau_m=0.010),
    "light": Vehicle(mass=0.7, inertia=0.65, arm=0.9, thrust=0.85, yaw=0.85, drag=0.8, tau_m=0.004),
    "large": Vehicle(mass=2.4, inertia=3.6, arm=1.4, thrust=2.0, yaw=2.2, drag=2.0, tau_m=0.020),
}


@dataclass(frozen=True)
class Regime:
    """The distribution one ``lhdyn simulate`` run draws its flights from (each a tuple/range per flight)."""

    families: tuple = FAMILIES + ("hover",)
    speeds: tuple = (0.3, 8.0)          # target mean speed range, m/s (stratified over the flights)
    winds: tuple = WINDS
    noise: tuple = (0.0, 2.0)           # range of the noise scale (x :data:`NOISE`)
    vehicles: tuple = ("hummingbird", "heavy", "light")
    spread: float = 0.1                 # ± fraction each vehicle factor is randomised by


_PAPER = dict(families=FAMILIES, speeds=(1.0, 7.0))
_TEST = dict(_PAPER, winds=("gusty",), noise=(1.0, 1.0), vehicles=("hummingbird",), spread=0.0)
#: ``mixture`` covers every training regime; ``classic`` is one setup (the paper's families, Hummingbird,
#: gusts, one noise level); the others are the test regimes of ``benchmarks/regimes.py``.
REGIMES = {
    "mixture": Regime(),
    "classic": Regime(**_TEST),
    "calm": Regime(**dict(_TEST, winds=("none",))),
    "gusty": Regime(**dict(_TEST, winds=("strong",))),
    "noisy": Regime(**dict(_TEST, noise=(3.0, 3.0))),
    "slow": Regime(**dict(_TEST, families=("hover", "circle", "lemniscate", "oscillation"), speeds=(0.2, 1.0),
                          winds=("none", "steady"))),
    "fast": Regime(**dict(_TEST, speeds=(7.0, 10.0))),
    "heavy": Regime(**dict(_TEST, vehicles=("heavy",))),
    "light": Regime(**dict(_TEST, vehicles=("light",))),
    "unseen-shape": Regime(**dict(_TEST, families=("spiral",))),
    "unseen-vehicle": Regime(**dict(_TEST, vehicles=("large",))),
}


@dataclass(frozen=True)
class Plan:
    """What one flight will be."""

    index: int
    name: str
    family: str
    speed: float     # target mean speed, m/s
    seconds: float
    seed: int
    split: str
    storage: str
    regime: str = "classic"
    wind: str = "gusty"
    noise_scale: float = 1.0
    vehicle: str = "hummingbird"
    spread: float = 0.0


# ------------------------------------------------------------------------------------------ trajectories
class Harmonic:
    """Flat outputs ``p(t) = c + sum_k a_k sin(n_k w t + phi_k)`` with a sinusoidal yaw; RotorPy's interface."""

    def __init__(self, center, terms, omega, yaw0=0.0, yaw_amp=0.0, yaw_omega=0.0):
        self.c = np.asarray(center, dtype=np.float64)
        self.terms = [(np.asarray(a, dtype=np.float64), float(n), float(phi)) for a, n, phi in terms]
        self.omega = float(omega)
        self.yaw0, self.yaw_amp, self.yaw_omega = yaw0, yaw_amp, yaw_omega

    def derivative(self, t, order):
        out = self.c.copy() if order == 0 else np.zeros(3)
        for a, n, phi in self.terms:
            w = n * self.omega
            out = out + a * (w ** order) * np.sin(w * t + phi + order * np.pi / 2)
        return out

    def update(self, t):
        d = [self.derivative(t, k) for k in range(5)]
        wy = self.yaw_omega
        return {"x": d[0], "x_dot": d[1], "x_ddot": d[2], "x_dddot": d[3], "x_ddddot": d[4],
                "yaw": self.yaw0 + self.yaw_amp * np.sin(wy * t), "yaw_dot": self.yaw_amp * wy * np.cos(wy * t)}


def _harmonic(family, speed, rng, seconds):
    """A Harmonic of ``family`` scaled to mean speed ``speed`` m/s and max acceleration <= MAX_ACCEL."""
    if family == "circle":  # circles and ellipses, slightly tilted
        b = rng.uniform(0.5, 1.0)
        terms = [((1, 0, 0), 1, np.pi / 2), ((0, b, 0), 1, 0.0), ((0, 0, rng.uniform(0, 0.2)), 2, 0.0)]
    elif family == "lemniscate":
        terms = [((1, 0, 0), 1, 0.0), ((0, rng.uniform(0.3, 0.6), 0), 2, 0.0),
                 ((0, 0, rng.uniform(0, 0.15)), 1, np.pi / 2)]
    elif family == "parabola":  # x = A sin, z = k x^2 (parabolic arcs), a little sideways motion
        k = rng.uniform(0.3, 0.6)
        terms = [((1, 0, 0), 1, 0.0), ((0, 0, k / 2), 2, -np.pi / 2), ((0, rng.uniform(0, 0.2), 0), 1, np.pi / 2)]
    elif family == "spiral":  # a helix: a circle climbing and descending
        terms = [((1, 0, 0), 1, np.pi / 2), ((0, 1, 0), 1, 0.0), ((0, 0, rng.uniform(0.2, 0.4)), 0.5, 0.0)]
    elif family == "hover":  # small drifts about a point: speeds of a few cm/s to ~0.3 m/s
        terms = [((1, 0, 0), 1, 0.0), ((0, 1, 0), 2, rng.uniform(0, np.pi)), ((0, 0, 0.5), 1.5, 0.0)]
    elif family == "oscillation":  # back and forth along a mostly horizontal line
        d = np.array([np.cos(a := rng.uniform(0, np.pi)), np.sin(a), rng.uniform(-0.2, 0.2)])
        terms = [(d / np.linalg.norm(d), 1, 0.0)]
    else:
        raise ValueError(family)
    probe = Harmonic((0, 0, 0), terms, 1.0)
    ts = np.linspace(0, 2 * np.pi, 721)[:-1]
    m1 = np.mean([np.linalg.norm(probe.derivative(t, 1)) for t in ts])
    a1 = max(np.linalg.norm(probe.derivative(t, 2)) for t in ts)
    amp = rng.uniform(0.05, 0.3) if family == "hover" else rng.uniform(1.5, 3.0)
    amp = min(max(amp, speed ** 2 * a1 / (MAX_ACCEL * m1 ** 2)), 10.0)
    omega = speed / (amp * m1)
    terms = [(amp * np.asarray(a), n, phi) for a, n, phi in terms]
    yaw_amp = rng.uniform(0.0, 0.8)
    return Harmonic((0, 0, 1.5), terms, omega, yaw0=rng.uniform(-np.pi, np.pi), yaw_amp=yaw_amp,
                    yaw_omega=rng.uniform(0.1, 0.6))


def v_max(speed: float) -> float:
    """Peak reference speed allowed for a target mean speed, m/s."""
    return 2 * speed + 1


def reference_peak_speed(traj, seconds: float, every: float = 0.02) -> float:
    """Largest reference speed |ẋ| of ``traj`` over ``[0, seconds]``, sampled every ``every`` s."""
    return max(float(np.linalg.norm(traj.update(t)["x_dot"])) for t in np.arange(0.0, seconds + every, every))


def _minsnap(points, speed, rng, seconds):
    """A min-snap reference through ``points`` whose speed stays below :func:`v_max`.

    RotorPy's MinSnap does not enforce its ``v_max``: a short segment can make the reference several times
    faster than planned. Such a plan is re-timed slower (v_avg x 0.8, up to 8 times) until it stays below;
    one still above after that is returned as it is (:func:`simulate_flight` checks and draws another).
    """
    from rotorpy.trajectories.minsnap import MinSnap

    yaw = rng.uniform(-0.5, 0.5) + np.cumsum(rng.uniform(-0.3, 0.3, len(points)))
    v_avg = speed
    for _ in range(8):
        traj = MinSnap(points, yaw_angles=yaw, v_avg=v_avg, v_max=v_max(speed), verbose=False)
        if reference_peak_speed(traj, seconds) <= v_max(speed):
            break
        v_avg *= 0.8
    return traj


def make_trajectory(family, speed, rng, seconds):
    """A RotorPy-style trajectory object (``update(t) -> flat outputs``) for ``seconds`` of flight.

    ``speed`` is the target mean speed, m/s (for ``hover`` at most :data:`HOVER_SPEED`)."""
    if family == "hover":
        speed = min(speed, HOVER_SPEED)
    if family in ("circle", "lemniscate", "parabola", "oscillation", "spiral", "hover"):
        return _harmonic(family, speed, rng, seconds)
    length = speed * seconds * 1.15 + 5.0  # path length to cover (min-snap stretches segments a little)
    if family == "minsnap":  # random waypoints in a box
        half = np.clip(1.0 + speed, 2.0, 6.0)
        pts = [np.array([0.0, 0.0, 1.5])]
        while len(pts) < 2 or np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) < length:
            nxt = np.array([rng.uniform(-half, half), rng.uniform(-half, half), rng.uniform(0.5, 3.0)])
            if np.linalg.norm(nxt - pts[-1]) > 1.0:
                pts.append(nxt)
        return _minsnap(np.array(pts), speed, rng, seconds)
    if family == "racetrack":  # laps of a stadium-shaped loop with gates at varying heights
        r = np.clip(0.5 * speed, 1.0, 4.0)
        straight = rng.uniform(2.0, 4.0) * r / 2
        ang = np.linspace(-np.pi / 2, np.pi / 2, 4)
        right = [(straight + r * np.cos(a), r * np.sin(a)) for a in ang]
        left = [(-straight - r * np.cos(a), -r * np.sin(a)) for a in ang]
        loop = np.array(right + left)
        lap = np.sum(np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1))
        laps = int(np.ceil(length / lap))
        xy = np.vstack([loop] * laps + [loop[:1]])
        z = 1.5 + rng.uniform(-0.5, 0.5, len(loop))
        zz = np.concatenate([z] * laps + [z[:1]])
        return _minsnap(np.column_stack([xy, zz]), speed, rng, seconds)
    raise ValueError(f"unknown trajectory family {family!r}")


# ------------------------------------------------------------------------------------------- simulation
def _initial_state(vehicle, flat):
    """Start on the trajectory: its position and velocity, attitude from its acceleration (flatness)."""
    from scipy.spatial.transform import Rotation

    a = flat["x_ddot"] + np.array([0, 0, 9.81])
    b3 = a / np.linalg.norm(a)
    xc = np.array([np.cos(flat["yaw"]), np.sin(flat["yaw"]), 0.0])
    b2 = np.cross(b3, xc)
    b2 /= np.linalg.norm(b2)
    R = np.column_stack([np.cross(b2, b3), b2, b3])
    hover = math.sqrt(vehicle.mass * np.linalg.norm(a) / (4 * vehicle.k_eta))
    return {"x": flat["x"].copy(), "v": flat["x_dot"].copy(), "q": Rotation.from_matrix(R).as_quat(),
            "w": np.zeros(3), "wind": np.zeros(3), "rotor_speeds": np.full(4, hover)}


def vehicle_params(name: str, spread: float, rng) -> dict:
    """RotorPy parameters of preset ``name`` (:data:`VEHICLES`), each factor randomised by ``± spread``."""
    import copy

    from rotorpy.vehicles.hummingbird_params import quad_params

    if name not in VEHICLES:
        raise LhdynError(f"unknown vehicle {name!r}", "simulate", hint=f"use one of {', '.join(VEHICLES)}")
    base = VEHICLES[name]
    draw = lambda x: float(x * (1.0 + rng.uniform(-spread, spread)))  # noqa: E731
    p = copy.deepcopy(quad_params)
    p["mass"] *= draw(base.mass)
    inertia = draw(base.inertia)
    for k in ("Ixx", "Iyy", "Izz"):
        p[k] *= inertia * (1.0 + rng.uniform(-0.5 * spread, 0.5 * spread))
    arm = draw(base.arm)
    p["rotor_pos"] = {k: v * arm for k, v in p["rotor_pos"].items()}
    p["k_eta"] *= draw(base.thrust)
    p["k_m"] *= draw(base.yaw)
    drag = draw(base.drag)
    for k in ("c_Dx", "c_Dy", "c_Dz", "k_d", "k_z", "k_h"):
        p[k] *= drag
    p["tau_m"] = draw(base.tau_m)
    return p


def _summary(params: dict) -> dict:
    """The vehicle parameters worth recording in the manifest (SI units)."""
    keys = ("mass", "Ixx", "Iyy", "Izz", "k_eta", "k_m", "c_Dx", "c_Dz", "k_d", "tau_m")
    out = {k: float(params[k]) for k in keys}
    out["arm_length"] = float(np.linalg.norm(params["rotor_pos"]["r1"]))
    return out


def make_wind(kind: str, rng, dt: float):
    """A RotorPy wind object (``update(t, x) -> world wind, m/s``) of kind :data:`WINDS`."""
    from rotorpy.wind.default_winds import ConstantWind, NoWind
    from rotorpy.wind.dryden_winds import DrydenGust

    heading = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(heading), np.sin(heading), 0.0])
    if kind == "none":
        return NoWind()
    if kind == "steady":
        w = rng.uniform(0.5, 4.0) * direction
        return ConstantWind(*w)
    if kind == "gusty":
        return DrydenGust(dt=dt, avg_wind=rng.uniform(0.0, 2.0) * direction, sig_wind=rng.uniform(0.1, 0.8, 3))
    if kind == "strong":
        return DrydenGust(dt=dt, avg_wind=rng.uniform(2.0, 5.0) * direction, sig_wind=rng.uniform(0.8, 2.0, 3))
    raise LhdynError(f"unknown wind {kind!r}", "simulate", hint=f"use one of {', '.join(WINDS)}")


def rk4_step(vehicle, s, cmd, t: float, dt: float):
    """One fixed RK4 step of ``dt`` s of RotorPy's own dynamics (``vehicle._s_dot_fn``, its packed state
    ``s``) with the rotor speed command ``cmd`` (4,) rad/s held; the quaternion renormalised."""
    f = lambda y: vehicle._s_dot_fn(t, y, cmd)  # noqa: E731
    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    s = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    s[6:10] /= np.linalg.norm(s[6:10])
    return s


#: a packed state with |v| or |ω| above these (m/s, rad/s) has diverged
DIVERGED_SPEED, DIVERGED_RATE = 40.0, 40.0


def diverged(s) -> bool:
    """Whether packed state ``s`` is non-finite or beyond :data:`DIVERGED_SPEED` / :data:`DIVERGED_RATE`."""
    return (not np.all(np.isfinite(s)) or np.linalg.norm(s[3:6]) > DIVERGED_SPEED
            or np.linalg.norm(s[10:13]) > DIVERGED_RATE)


def simulate_flight(plan: Plan) -> dict:
    """Fly ``plan``; returns the noise-free record at RECORD_HZ (sim time t from 0) and stats."""
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.multirotor import Multirotor

    speed = plan.speed
    retries = []  # why each earlier attempt was not kept
    for attempt in range(4):  # a plan that was not flown as planned is retried slower, deterministically
        rng = np.random.default_rng([plan.seed, attempt])
        np.random.seed(int(rng.integers(2 ** 31)))  # Dryden gusts draw from numpy's global generator
        traj = make_trajectory(plan.family, speed, rng, plan.seconds)
        if plan.family in ("minsnap", "racetrack"):
            peak = reference_peak_speed(traj, plan.seconds)
            if peak > v_max(speed):
                retries.append(f"reference peak {peak:.1f} m/s over v_max {v_max(speed):.1f} at {speed:.2f} m/s")
                speed *= 0.75
                continue
        params = vehicle_params(plan.vehicle, plan.spread, rng)
        vehicle = Multirotor(params, aero=True)
        controller = SE3Control(params)
        dt = 1.0 / PHYSICS_HZ
        wind = make_wind(plan.wind, rng, dt)
        s = vehicle._pack_state(_initial_state(vehicle, traj.update(0.0)))
        n_rec = int(round(plan.seconds * RECORD_HZ)) + 1
        every = PHYSICS_HZ // RECORD_HZ
        rec = np.zeros((n_rec, 3 + 3 + 4 + 3 + 4 + 3))
        ref = np.zeros((n_rec, 3))  # the reference position at the record times, m world
        ok = True
        for k in range((n_rec - 1) * every + 1):
            t = k * dt
            st = vehicle._unpack_state(s)
            flat = traj.update(t)
            if k % every == 0:
                rec[k // every] = np.concatenate([st["x"], st["v"], quat.from_xyzw(st["q"]), st["w"],
                                                  st["rotor_speeds"], s[13:16]])
                ref[k // every] = flat["x"]
            if k == (n_rec - 1) * every:
                break
            s[13:16] = wind.update(t, st["x"])
            st["wind"] = s[13:16]
            cmd = controller.update(t, st, flat)["cmd_motor_speeds"]
            cmd = np.clip(cmd, vehicle.rotor_speed_min, vehicle.rotor_speed_max)
            s = rk4_step(vehicle, s, cmd, t, dt)
            if diverged(s):
                ok = False
                break
        if not ok:
            retries.append(f"diverged at {speed:.2f} m/s")
        else:
            mean_speed = float(np.linalg.norm(rec[:, 3:6], axis=1).mean())
            distance = float(np.median(np.linalg.norm(rec[:, 0:3] - ref, axis=1)))
            if mean_speed > FOLLOW_SPEED * max(speed, 1.0) or distance > FOLLOW_DISTANCE:
                retries.append(f"not followed at {speed:.2f} m/s (mean speed {mean_speed:.1f} m/s, median "
                               f"distance to the reference {distance:.1f} m)")
            else:
                break
        speed *= 0.75
    else:
        raise LhdynError(f"flight {plan.name} ({plan.family}) was not flown as planned at any speed tried: "
                         + "; ".join(retries), "simulate", hint="try another --seed")
    t = np.arange(n_rec) / RECORD_HZ
    q = quat.make_continuous(rec[:, 6:10])
    return {"t": t, "p": rec[:, 0:3], "v": rec[:, 3:6], "q": q, "w": rec[:, 10:13], "u": rec[:, 13:17],
            "wind": rec[:, 17:20], "speed_flown": speed, "vehicle_params": _summary(params),
            "tracking_m": distance, "retries": retries}


def write_flight_bag(path, storage, gt, t0_ns, rng, noise: Noise = NOISE, odom_topic="/odom",
                     motor_topic="/motor_speeds"):
    """Write the noisy measurements of ground truth ``gt`` as a bag (messages as documented above)."""
    from . import bagio

    n = len(gt["t"])
    stamps = t0_ns + np.round(gt["t"] * 1e9).astype(np.int64)
    p = gt["p"] + rng.normal(0, noise.p, (n, 3))
    q = quat.normalize(quat.multiply(gt["q"], quat.exp(rng.normal(0, noise.theta, (n, 3)))))
    q = quat.make_continuous(q)
    v_body = quat.rotate_inverse(gt["q"], gt["v"]) + rng.normal(0, noise.v, (n, 3))
    w_body = gt["w"] + rng.normal(0, noise.w, (n, 3))
    u = np.maximum(gt["u"] + rng.normal(0, noise.u, (n, 4)), 0.0)  # a speed sensor reads no negative speeds
    odom_lat = rng.integers(1_000_000, 2_000_000, n)
    motor_lat = rng.integers(500_000, 1_500_000, n)
    with bagio.BagWriter(path, storage) as w:
        ts = w.ts
        w.add_topic(odom_topic, bagio.ODOM_TYPE)
        w.add_topic(motor_topic, "std_msgs/msg/Float32MultiArray")
        for i in range(n):
            w.write(motor_topic, stamps[i] + motor_lat[i], bagio.motor_array(ts, u[i]))
            w.write(odom_topic, stamps[i] + odom_lat[i], bagio.odometry(ts, int(stamps[i]), p[i], q[i],
                                                                      v_body[i], w_body[i]))


def _splits(n, rng):
    """Whole flights to train/valid/test, about 70/15/15; valid and test get one each as soon as possible."""
    n_test = 0 if n < 2 else max(1, round(0.15 * n))
    n_valid = 0 if n < 3 else max(1, round(0.15 * n))
    order = rng.permutation(n)
    split = ["train"] * n
    for i in order[:n_test]:
        split[i] = "test"
    for i in order[n_test:n_test + n_valid]:
        split[i] = "valid"
    return split


def plan_flights(minutes, seed, flight_seconds=60.0, storages=("mcap",), regime: str = "mixture"):
    """Plans for ``minutes`` of flight drawn from ``REGIMES[regime]``: families in turn, mean speeds
    stratified over the regime's range, winds and vehicles balanced over the flights."""
    if regime not in REGIMES:
        raise LhdynError(f"unknown regime {regime!r}", "--regime", hint=f"use one of {', '.join(REGIMES)}")
    r = REGIMES[regime]
    total = minutes * 60.0
    n = max(1, int(math.ceil(total / flight_seconds - 1e-9)))
    seconds = total / n
    rng = np.random.default_rng(seed)
    lo, hi = r.speeds
    speeds = lo + (hi - lo) * (rng.permutation(n) + rng.uniform(0, 1, n)) / n
    splits = _splits(n, rng)
    seeds = rng.integers(0, 2 ** 31, n)
    winds = rng.permutation(n) % len(r.winds)
    vehicles = rng.permutation(n) % len(r.vehicles)
    noise = rng.uniform(r.noise[0], r.noise[1], n)
    plans = []
    for i in range(n):
        fam = r.families[(i + seed) % len(r.families)]
        plans.append(Plan(index=i, name=f"flight_{i:03d}_{fam}", family=fam, speed=round(float(speeds[i]), 3),
                          seconds=float(seconds), seed=int(seeds[i]), split=splits[i],
                          storage=storages[i % len(storages)], regime=regime, wind=r.winds[winds[i]],
                          noise_scale=round(float(noise[i]), 3), vehicle=r.vehicles[vehicles[i]],
                          spread=r.spread))
    return plans


def scaled_noise(scale: float) -> Noise:
    """:data:`NOISE` with every standard deviation multiplied by ``scale``."""
    return Noise(**{k: v * scale for k, v in asdict(NOISE).items()})


def run_plan(plan: Plan, out_dir: str) -> dict:
    """Simulate one plan and write its bag (noise: :data:`NOISE` x ``plan.noise_scale``) and ground truth;
    returns its manifest entry."""
    out = Path(out_dir)
    start = time.perf_counter()
    gt = simulate_flight(plan)
    sim_wall = time.perf_counter() - start
    bag = f"{plan.name}.bag" if plan.storage == "ros1" else plan.name
    t0_ns = T0_NS + plan.index * 1000 * 1_000_000_000
    stage = files.temp_dir(out / plan.name)  # the bag is written whole in a hidden sibling, then moved in
    try:
        write_flight_bag(stage / bag, plan.storage, gt, t0_ns, np.random.default_rng([plan.seed, 99]),
                         scaled_noise(plan.noise_scale))
        _publish(stage, out, bag)
    finally:
        _remove(stage)
    gt_file = f"{plan.name}.gt.npz"

    def save_gt(tmp: Path) -> None:
        with open(tmp, "wb") as fh:  # a file object: np.savez would append .npz to the temporary name
            np.savez_compressed(fh, t=gt["t"], t0_ns=np.int64(t0_ns), p=gt["p"], v=gt["v"], q=gt["q"], w=gt["w"],
                                u=gt["u"], wind=gt["wind"])

    files.write_atomic(out / gt_file, save_gt)
    speed = np.linalg.norm(gt["v"], axis=1)
    entry = asdict(plan)
    entry.update({"bag": bag, "ground_truth": gt_file, "t0_ns": int(t0_ns), "speed_flown": gt["speed_flown"],
                  "retries": gt["retries"], "tracking_m": gt["tracking_m"],
                  "mean_speed": float(speed.mean()), "max_speed": float(speed.max()),
                  "duration_s": float(gt["t"][-1]), "vehicle_params": gt["vehicle_params"],
                  "wind_rms": float(np.sqrt(np.mean(np.sum(gt["wind"] ** 2, axis=1)))), "sim_wall_s": sim_wall})
    return entry


def _publish(stage: Path, out: Path, bag: str) -> None:
    """Move the finished bag ``stage/bag`` to ``out/bag``: a ROS 2 bag directory in one swap
    (:func:`lhdyn_ros.files.replace_dir`); a ROS 1 file's ``.sha256`` beside it first, then the file, each
    renamed into place (:func:`lhdyn_ros.files.write_atomic`), so a bag is never seen without its digest."""
    import shutil

    src = stage / bag
    if src.is_dir():
        files.replace_dir(src, out / bag)
        return
    for f in sorted(stage.iterdir(), key=lambda f: f == src):  # the digest before the bag
        files.write_atomic(out / f.name, lambda tmp, f=f: shutil.move(f, tmp))


def _remove(path: Path):
    import shutil

    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def _run_plan_star(args):
    return run_plan(*args)


def simulate(out_dir, minutes, seed, storages=("mcap",), flight_seconds=60.0, jobs=1, progress=True,
             regime: str = "mixture") -> dict:
    """Simulate and write all flights and the manifest; returns the manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plans = plan_flights(minutes, seed, flight_seconds, storages, regime)
    from tqdm import tqdm

    bar = tqdm(total=len(plans), unit="flight", desc="simulate", disable=not progress)
    from ..parallel import run

    entries = []
    for e in run(_run_plan_star, [(p, str(out)) for p in plans], min(jobs, len(plans))):
        entries.append(e)
        bar.update(1)
    bar.close()
    sim_s = sum(e["duration_s"] for e in entries)
    wall_s = sum(e.pop("sim_wall_s") for e in entries)
    manifest = {
        "format": FORMAT, "seed": seed, "minutes": minutes, "storages": list(storages),
        "flight_seconds": flight_seconds, "regime": regime, "regime_spec": asdict(REGIMES[regime]),
        "vehicle": "rotorpy multirotor (aero drag, rotor drag, motor lag), presets scaled from the hummingbird",
        "physics_hz": PHYSICS_HZ, "record_hz": RECORD_HZ, "noise": asdict(NOISE),
        "topics": {"odom": "/odom", "motors": "/motor_speeds"}, "frames": {"odom": "world", "child": "base_link",
                                                                            "twist": "body"},
        "flights": entries,
        "splits": {s: [e["name"] for e in entries if e["split"] == s] for s in ("train", "valid", "test")},
    }
    files.write_json(out / "manifest.json", manifest)
    if progress:
        rate = sim_s / wall_s if wall_s else float("nan")
        print(f"simulated {len(entries)} flights, {sim_s / 60:.1f} min of flight, {rate:.1f} sim-s per "
              f"core-second -> {out}")
    return manifest


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(parser):
    parser.add_argument("-o", "--out", required=True, help="output directory (bags, ground truth, manifest)")
    parser.add_argument("--minutes", type=float, default=2.0, help="total minutes of flight (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same bags")
    parser.add_argument("--storage", default="mcap",
                        help="mcap, sqlite3 or ros1, or a comma list used in turn per flight (default mcap)")
    parser.add_argument("--flight-seconds", type=float, default=60.0, help="length of each flight (default 60)")
    parser.add_argument("--jobs", type=int, default=1, help="flights simulated side by side on a local Ray of N CPUs")
    parser.add_argument("--regime", choices=tuple(REGIMES), default="mixture",
                        help="what the flights are drawn from: mixture (every training regime, default), classic "
                             "(one setup: Hummingbird, gusts, the paper's families) or a test regime")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    storages = tuple(s.strip() for s in args.storage.split(",") if s.strip())
    bad = [s for s in storages if s not in ("mcap", "sqlite3", "ros1")]
    if bad or not storages:
        raise LhdynError(f"unknown storage {','.join(bad) or args.storage!r}", "--storage",
                         hint="use mcap, sqlite3 or ros1")
    if not (args.minutes > 0 and args.flight_seconds >= 2.0):
        raise LhdynError("need --minutes > 0 and --flight-seconds >= 2", "--minutes")
    if args.jobs < 1:
        raise LhdynError("need --jobs >= 1", "--jobs")
    jobs = min(args.jobs, os.cpu_count() or 1)
    simulate(args.out, args.minutes, args.seed, storages, args.flight_seconds, jobs, progress=not args.quiet,
             regime=args.regime)
    return 0
