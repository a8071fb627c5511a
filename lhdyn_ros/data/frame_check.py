"""Frames checked against each other on a converted flight: the quantities a recording states twice.

- **velocity vs position**: ``v`` against the central difference of ``p`` (both world frame);
- **thrust direction**: the specific force ``dv/dt − g`` (world) against the body z axis ``R e_z``; for a
  multirotor (thrust along body +z, small drag) they point the same way, so a frame flipped on either side
  shows as an angle near 180° or 90°;
- **body rates vs attitude**: ``ω`` (body) against ``2 vec(q* ⊗ dq/dt)``.

``python -m lhdyn_ros.data.frame_check DATASET`` prints them per flight; :func:`check` returns them.
"""
from __future__ import annotations

import sys

import numpy as np

from .. import quaternion as quat
from .. import state


def _rel(a, b) -> float:
    """Median |a − b| over median |b|."""
    return float(np.median(np.linalg.norm(a - b, axis=1)) / max(np.median(np.linalg.norm(b, axis=1)), 1e-9))


def _corr(a, b) -> list[float]:
    """Per-axis correlation of a and b (a sign flip or swapped axes shows as a negative or small value)."""
    return [float(np.corrcoef(a[:, i], b[:, i])[0, 1]) if a[:, i].std() > 0 and b[:, i].std() > 0 else 0.0
            for i in range(a.shape[1])]


def check(flight, dt: float) -> dict:
    """Agreement figures of one flight (t on a uniform grid of step ``dt``), see the module doc."""
    r = np.asarray(flight.rows, dtype=np.float64)
    p, v, q, w = r[:, state.P], r[:, state.V], r[:, state.Q], r[:, state.W]
    dp = (p[2:] - p[:-2]) / (2 * dt)
    dv = (v[2:] - v[:-2]) / (2 * dt)
    dq = (q[2:] - q[:-2]) / (2 * dt)
    qm = q[1:-1]
    w_q = 2.0 * quat.multiply(quat.conjugate(qm), dq)[:, 1:]
    force = dv - np.asarray(state.GRAVITY)
    zb = quat.rotate(qm, np.broadcast_to([0.0, 0.0, 1.0], qm.shape[:-1] + (3,)))
    cos = np.einsum("ij,ij->i", force, zb) / np.maximum(np.linalg.norm(force, axis=1), 1e-9)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return {
        "v_vs_dp_dt": _rel(v[1:-1], dp),
        "v_vs_dp_dt_corr": _corr(v[1:-1], dp),
        "w_vs_dq_dt": _rel(w[1:-1], w_q),
        "w_vs_dq_dt_corr": _corr(w[1:-1], w_q),
        "thrust_axis_deg_median": float(np.median(angle)),
        "thrust_axis_deg_p90": float(np.percentile(angle, 90)),
        "samples": int(len(angle)),
    }


def main(argv=None) -> int:
    from .flight import Dataset

    argv = sys.argv[1:] if argv is None else argv
    ds = Dataset.open(argv[0])
    for f in ds.flights():
        c = check(f, ds.dt)
        vc = " ".join(f"{x:.2f}" for x in c["v_vs_dp_dt_corr"])
        wc = " ".join(f"{x:.2f}" for x in c["w_vs_dq_dt_corr"])
        print(f"{f.name}: |v - dp/dt| / |v| {c['v_vs_dp_dt']:.3f} (corr x y z {vc}); |w - w(dq/dt)| / |w| "
              f"{c['w_vs_dq_dt']:.3f} (corr {wc}); angle(dv/dt - g, body z) median "
              f"{c['thrust_axis_deg_median']:.1f} deg, p90 {c['thrust_axis_deg_p90']:.1f} deg; {c['samples']} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
