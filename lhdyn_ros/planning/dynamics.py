"""The planner's dynamics contract and its three models, all served by one forecast engine.

A :class:`Dynamics` scores control sequences the way the planners' candidate call does
(:meth:`lhdyn_ros.engine.ForecastEngine.forecast_candidates`): ``rollout(history_rows (H, 17), controls
(K, T, 4)) -> (K, T, 13)``, control j (rad/s, the four rotor speeds) acting over ``[t + j·dt, t + (j+1)·dt)``
and row j the state ``[p, v, q, ω]`` at ``t + (j+1)·dt`` (layout of :mod:`lhdyn_ros.state`; t is the time of
the history's last row). The controls are rotor speeds as measured, the model's ``u`` input.

Factories, the same structure with different contents, so that a comparison differs in the model only:

- :func:`learned`: a trained checkpoint (the bundled one by default; ``"planner"``: the bundled planner model,
  :func:`lhdyn_ros.resources.bundled_planner_model`), or several, comma-separated: their mean forecast
  (:class:`EnsembleDynamics`).
- :func:`physics`: the same checkpoint's fitted physics prior, rate prior and disturbance observer, with
  no network: a copy of the model whose two decoders' output layers are zero, so every raw network output is
  exactly 0 and :meth:`lhdyn_ros.model.DynamicsModel.compose` leaves prior + observer + rate prior (the
  semi-implicit rigid body of :class:`lhdyn_ros.baselines.NominalPhysics` with the observer, up to the
  quaternion update's second-order term).
- :func:`nominal`: that structure with the prior computed from the simulator vehicle's parameters
  (:func:`nominal_prior`) and no observer.

And benchmark bounds, not models to fly with: :func:`oracle`, the simulator's own physics
(:mod:`lhdyn_ros.planning.oracle`), and :func:`known_disturbance`, a model told the plant's current
disturbance (:mod:`lhdyn_ros.planning.known_disturbance`).

Motor limits ``u_min``/``u_max`` are the vehicle's (RotorPy's ``rotor_speed_min/max``); ``u_hover`` is the
speed at which the model's own prior thrust balances its gravity, equal on the four rotors. A checkpoint
trained on motor *commands* (its ``motors`` record, :class:`lhdyn_ros.data.motors.MotorInput`) has rows of
thrust-equivalent speeds instead: its limits are those of commands 0 and 1, and
``EngineDynamics.motors.from_rows`` turns a planned control back into the command units at the edge.
"""
from __future__ import annotations

import copy
import math
from typing import Protocol

import numpy as np
import torch

from .. import state
from ..data.motors import MotorInput


class Dynamics(Protocol):
    """What a planner needs of a model (see the module doc for the rollout convention)."""

    name: str
    dt: float          # s, one step
    history: int       # rows H the rollout reads (the last H of what it is given)
    u_hover: np.ndarray  # (4,) rad/s
    u_min: np.ndarray    # (4,) rad/s
    u_max: np.ndarray    # (4,) rad/s

    def rollout(self, history_rows: np.ndarray, controls: np.ndarray) -> np.ndarray: ...


class EngineDynamics:
    """A :class:`Dynamics` served by a :class:`lhdyn_ros.engine.ForecastEngine` (fast mode)."""

    def __init__(self, name: str, model, info: dict | None = None, vehicle: str = "hummingbird"):
        from ..engine import ForecastEngine, check_weights

        check_weights(model, name)
        self.name = name
        self.path = (info or {}).get("path")  # the checkpoint file (str), where it came from one
        self.model = model.eval()
        self.engine = ForecastEngine(self.model, info or {}, mode="fast")
        self.dt = float(self.engine.dt)
        self.history = int(self.engine.history)
        # the rows' motor units (the checkpoint's record): rad/s, or a command's thrust-equivalent speed
        self.motors = MotorInput.from_dict(((info or {}).get("preprocessing") or {}).get("motors"))
        lo, hi = self.motors.row_limits(motor_limits(vehicle))
        self.u_min, self.u_max = np.full(4, lo), np.full(4, hi)
        self.u_hover = np.full(4, hover_speed(model))
        self.calls = 0
        self.rollouts = 0

    def rollout(self, history_rows, controls):
        controls = np.asarray(controls, dtype=np.float64)
        self.calls += 1
        self.rollouts += len(controls)
        return self.engine.forecast_candidates(np.asarray(history_rows, dtype=np.float64), controls)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, dt={self.dt}, H={self.history})"


class EnsembleDynamics:
    """The mean forecast of several :class:`EngineDynamics` of one layout (same step, history, rotor units
    and limits): each member rolls the candidates out on its own, the rows are averaged and the quaternion
    renormalised. Members trained from one start with different seeds err differently where their flights
    were few; the mean is what none of them alone forecasts worse. Costs one rollout per member."""

    def __init__(self, members: list):
        first = members[0]
        for m in members[1:]:
            if (m.dt, m.history, m.motors.units) != (first.dt, first.history, first.motors.units) or not (
                    np.array_equal(m.u_min, first.u_min) and np.array_equal(m.u_max, first.u_max)):
                raise ValueError(f"{m.path}: not the layout of {first.path} (step, history, rotor units or "
                                 "limits differ); an ensemble's members must share them")
        self.name, self.members = "learned", members
        self.path = ",".join(str(m.path) for m in members)
        self.dt, self.history, self.motors = first.dt, first.history, first.motors
        self.u_min, self.u_max = first.u_min, first.u_max
        self.u_hover = np.mean([m.u_hover for m in members], axis=0)
        self.calls = 0
        self.rollouts = 0

    def rollout(self, history_rows, controls):
        self.calls += 1
        self.rollouts += len(controls)
        mean = np.mean([m.rollout(history_rows, controls) for m in self.members], axis=0)
        mean[..., state.Q] /= np.linalg.norm(mean[..., state.Q], axis=-1, keepdims=True)
        return mean

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.path!r}, dt={self.dt}, H={self.history})"


# -------------------------------------------------------------------------------------------- factories
def learned(model_path=None, vehicle: str = "hummingbird"):
    """The trained model at ``model_path`` (None: the bundled one; a name of
    :func:`lhdyn_ros.resources.model_file`, e.g. ``"planner"``); several, comma-separated: their
    :class:`EnsembleDynamics`."""
    paths = members(model_path)
    if len(paths) > 1:
        return EnsembleDynamics([learned(p, vehicle) for p in paths])
    model, info = _load((paths or [None])[0])
    return EngineDynamics("learned", model, info, vehicle)


def physics(model_path=None, vehicle: str = "hummingbird") -> EngineDynamics:
    """The checkpoint's fitted physics prior + its disturbance observer (+ rate prior), no network; of an
    ensemble (comma-separated paths), the first member's, which must be every member's."""
    paths = members(model_path)
    model, info = _load((paths or [None])[0])
    for other in paths[1:]:
        _same_prior(model, info, *_load(other))
    if model.cfg.prior != "physics":
        raise ValueError(f"{info.get('path')}: the model has no physics prior (prior={model.cfg.prior!r}); "
                         "the physics dynamics needs a checkpoint trained with --prior physics")
    return EngineDynamics("physics", without_network(model), info, vehicle)


def nominal(vehicle: str = "hummingbird", model_path=None) -> EngineDynamics:
    """A rigid body with the simulator vehicle's nominal parameters (:func:`nominal_prior`), no observer,
    in the structure of the checkpoint at ``model_path`` (None: the bundled one; only its layout is used; of
    an ensemble, the first member's)."""
    model, info = _load((members(model_path) or [None])[0])
    cfg = copy.deepcopy(model.cfg)
    cfg.observer = False
    if cfg.prior != "physics":
        cfg.prior, cfg.velocity_frame = "physics", "body"
    from ..model import build_model

    bare = build_model(cfg)
    bare.load_state_dict(model.state_dict(), strict=False)
    bare.set_physics_prior(nominal_prior(vehicle, cfg.dt))
    # the vehicle's rotors (rad/s) and parameters, no checkpoint's (path: what a result names as flown)
    speeds = {**info, "path": None,
              "preprocessing": {**(info.get("preprocessing") or {}), "motors": {"units": "rad_s"}}}
    return EngineDynamics("nominal", without_network(bare), speeds, vehicle)


def oracle(vehicle: str = "hummingbird", wind_known: bool = False, lead: float | None = None):
    """The simulator's own physics for ``vehicle`` (:class:`lhdyn_ros.planning.oracle.OracleDynamics`): a
    benchmark tool for the best any model could do with this planner, not a model to fly with. It starts
    from the history's last (measured) row; ``wind_known``: the true wind at the plan's start, held."""
    from .oracle import OracleDynamics

    return OracleDynamics(_vehicle(vehicle)[2], wind_known=wind_known, lead=lead)


def known_disturbance(kind: str, model_path=None, vehicle: str = "hummingbird"):
    """The ``physics`` or ``learned`` dynamics told the plant's current disturbance instead of its observer's
    estimate (:class:`lhdyn_ros.planning.known_disturbance.KnownDisturbance`): a benchmark bound, lockstep."""
    from .known_disturbance import KnownDisturbance

    return KnownDisturbance(FACTORIES[kind](model_path, vehicle))


FACTORIES = {"learned": learned, "physics": physics, "nominal": nominal}
#: the oracle bounds by name: without and with the current wind
ORACLES = {"oracle": False, "oracle-wind": True}
#: the known-disturbance bounds by name: the model each one tells the plant's current disturbance
KNOWN_DISTURBANCE = {"physics-known-disturbance": "physics", "learned-known-disturbance": "learned"}
#: every benchmark bound: it reads the simulator, so it flies in lockstep only
BOUNDS = (*ORACLES, *KNOWN_DISTURBANCE)


def make(kind: str, model_path=None, vehicle: str = "hummingbird"):
    """``learned``, ``physics``, ``nominal``, or a benchmark bound (:data:`BOUNDS`), by name."""
    if kind == "nominal":
        return nominal(vehicle, model_path)
    if kind in ORACLES:
        return oracle(vehicle, wind_known=ORACLES[kind])
    if kind in KNOWN_DISTURBANCE:
        return known_disturbance(KNOWN_DISTURBANCE[kind], model_path, vehicle)
    if kind not in FACTORIES:
        raise ValueError(f"unknown dynamics {kind!r} (use one of {', '.join([*FACTORIES, *BOUNDS])})")
    return FACTORIES[kind](model_path, vehicle)


# ----------------------------------------------------------------------------------------------- pieces
def members(model_path) -> list:
    """The checkpoints a model option names: ``"a.pt,b.pt"`` -> ``["a.pt", "b.pt"]``; None or empty: []."""
    return [p.strip() for p in str(model_path).split(",") if p.strip()] if model_path else []


def _same_prior(model, info, other, other_info) -> None:
    """Refuse an ensemble whose members' physics priors differ (its physics baseline would be ambiguous)."""
    ours, theirs = model.state_dict(), other.state_dict()
    for key in (k for k in ours if k.startswith("prior_")):
        if key not in theirs or not torch.equal(ours[key], theirs[key]):
            raise ValueError(f"{other_info.get('path')}: its physics prior ({key}) is not that of "
                             f"{info.get('path')}; fine-tune the members with --no-refit-prior from one start")


def _load(model_path):
    from .. import resources
    from ..checkpoint import load_model

    model, info = load_model(resources.model_file(model_path))
    return model, info


def without_network(model):
    """A copy of ``model`` whose decoders' output layers are zero (raw network outputs exactly 0)."""
    bare = copy.deepcopy(model).eval()
    outs = []
    if bare.cfg.predictor == "decoupled":
        outs = [bare.velocity_net.decoder.out, bare.attitude_net.decoder.out]
    elif bare.cfg.predictor == "multi_head":
        outs = [bare.velocity_head.out, bare.attitude_head.out]
    else:
        outs = [bare.net.decoder.out]
    with torch.no_grad():
        for layer in outs:
            layer.weight.zero_()
            layer.bias.zero_()
    return bare


def motor_limits(vehicle: str) -> tuple:
    """``(rotor_speed_min, rotor_speed_max)`` of the simulator vehicle, rad/s."""
    lo, hi, _ = _vehicle(vehicle)
    return float(lo), float(hi)


def _vehicle(name: str):
    from ..data.simulate import vehicle_params

    p = vehicle_params(name, 0.0, np.random.default_rng(0))
    return p["rotor_speed_min"], p["rotor_speed_max"], p


def nominal_prior(vehicle: str, dt: float = state.DT) -> dict:
    """The physics prior's coefficients (keys of :func:`lhdyn_ros.baselines.fit_physics`) from RotorPy's
    nominal parameters of ``vehicle`` (no randomisation), in the prior's scaling ``(u · U_SCALE)²``:

    - thrust ``c_T = k_eta / m``; gravity (0, 0, -9.81);
    - mixer ``A = J⁻¹ [moments of a unit (u · U_SCALE)² on each rotor]`` (RotorPy's own body wrench with no
      airspeed or rates: thrust lever arms and the rotor drag torque ``k_m``);
    - gyroscopic ``k = ((J_y - J_z)/J_x, (J_z - J_x)/J_y, (J_x - J_y)/J_z)`` (from ``-J⁻¹ ω × J ω``);
    - drag: RotorPy's rotor drag ``k_d`` (x, y) and ``k_z`` (z) per rotor, linear in the rotor speed,
      evaluated at four rotors at hover, over the mass; the quadratic frame drag (``c_D``) is left out;
    - torque bias 0.
    """
    from rotorpy.vehicles.multirotor import Multirotor

    params = _vehicle(vehicle)[2]
    m = float(params["mass"])
    J = np.array([params["Ixx"], params["Iyy"], params["Izz"]], dtype=np.float64)
    rig = Multirotor(params, aero=False)
    scale = 1.0 / state.U_SCALE  # u · U_SCALE = 1
    mixer = np.zeros((3, 4))
    for i in range(4):
        speeds = np.zeros(4)
        speeds[i] = scale
        _, moment = rig.compute_body_wrench(np.zeros(3), speeds, np.zeros(3))
        mixer[:, i] = moment / J
    c_thrust = float(params["k_eta"]) * scale ** 2 / m
    hover = math.sqrt(9.81 * m / (4.0 * float(params["k_eta"])))
    drag = 4.0 * hover * np.array([params["k_d"], params["k_d"], params["k_z"]]) / m
    gyro = np.array([(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]])
    return {"g": np.array(state.GRAVITY), "c_thrust": c_thrust, "drag": drag, "mixer": mixer, "gyro": gyro,
            "bias": np.zeros(3)}


def hover_speed(model) -> float:
    """Rotor speed (rad/s, all four equal) at which ``model``'s prior thrust balances its gravity; 0 for a
    model without a physics prior (the planner then starts from the measured speeds)."""
    if getattr(model.cfg, "prior", "none") != "physics":
        return 0.0
    c = float(model.prior_thrust.reshape(-1)[0])
    g = float(torch.linalg.vector_norm(model.prior_g))
    return math.sqrt(g / (4.0 * c)) / state.U_SCALE if c > 0 else 0.0
