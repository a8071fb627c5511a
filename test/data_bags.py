"""Small synthetic flights written as real bags (through rosbags), with knobs to break them.

Used by the test_data_* tests: ``make_flight`` gives analytic arrays, ``write_bag`` writes them in any
storage, optionally with JointState motors, rpm units or a world-frame twist.
"""
from __future__ import annotations

import numpy as np

from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import bagio

T0_NS = 1_650_000_000 * 1_000_000_000


def make_flight(seconds=3.0, rate=200.0):
    """A yawing circle: p, v world, q (w,x,y,z), w body, u rad/s at ``rate`` Hz; t from 0."""
    n = int(round(seconds * rate)) + 1
    t = np.arange(n) / rate
    om = 1.2
    p = np.column_stack([2 * np.cos(om * t), 2 * np.sin(om * t), 1.5 + 0.1 * np.sin(2 * om * t)])
    v = np.column_stack([-2 * om * np.sin(om * t), 2 * om * np.cos(om * t), 0.2 * om * np.cos(2 * om * t)])
    yaw_rate, roll = 0.8, 0.1
    q = quat.multiply(quat.exp(np.column_stack([0 * t, 0 * t, yaw_rate * t])),
                      quat.from_axis_angle([1.0, 0.0, 0.0], roll)[None, :].repeat(n, 0))
    # body rates of q(t) = Rz(yaw_rate t) Rx(roll): w_body = Rx(roll)^T (0, 0, yaw_rate)
    w = quat.rotate_inverse(quat.from_axis_angle([1.0, 0.0, 0.0], roll)[None, :].repeat(n, 0),
                            np.tile([0.0, 0.0, yaw_rate], (n, 1)))
    u = np.column_stack([800 + 50 * np.sin(t + k) for k in range(4)])
    return {"t": t, "p": p, "v": v, "q": q, "w": w, "u": u}


def write_bag(path, f, storage="mcap", motor="array", motor_units="rad_s", twist_frame="body",
              odom_topic="/odom", motor_topic="/motor_speeds", odom_stamps=None, motor_values=None,
              skip_odom=False, skip_motors=False, extra_topics=()):
    """Write flight ``f`` (from :func:`make_flight`, possibly edited) as a bag; returns ``path``.

    ``odom_stamps`` overrides the odometry header stamps (s from T0); ``motor_values`` is a list of
    per-message value lists (any length) instead of ``f["u"]``.
    """
    n = len(f["t"])
    stamps = T0_NS + np.round((f["t"] if odom_stamps is None else np.asarray(odom_stamps)) * 1e9).astype(np.int64)
    if twist_frame == "body":
        lin, ang = quat.rotate_inverse(f["q"], f["v"]), f["w"]
    else:
        lin, ang = f["v"], quat.rotate(f["q"], f["w"])
    scale = 60.0 / (2 * np.pi) if motor_units == "rpm" else 1.0
    values = motor_values if motor_values is not None else [list(r * scale) for r in f["u"]]
    mtype = bagio.JOINT_STATE if motor == "joint" else "std_msgs/msg/Float32MultiArray"
    with bagio.BagWriter(path, storage) as w:
        ts = w.ts
        if not skip_odom:
            w.add_topic(odom_topic, bagio.ODOM_TYPE)
        if not skip_motors:
            w.add_topic(motor_topic, mtype)
        for topic, msgtype in extra_topics:
            w.add_topic(topic, msgtype)
        for i in range(n):
            log = T0_NS + int(round(f["t"][i] * 1e9)) + 1_000_000
            if not skip_odom:
                w.write(odom_topic, log, bagio.odometry(ts, int(stamps[i]), f["p"][i], f["q"][i], lin[i], ang[i]))
            if not skip_motors and i < len(values):
                if motor == "joint":
                    w.write(motor_topic, log, bagio.joint_state(ts, T0_NS + int(round(f["t"][i] * 1e9)),
                                                               values[i]))
                else:
                    w.write(motor_topic, log, bagio.motor_array(ts, values[i]))
    return path


def bag_path(tmp_path, name, storage):
    return tmp_path / (f"{name}.bag" if storage == "ros1" else name)


def assert_matches_ground_truth(dataset, sim_dir, storage, min_duration):
    """Every flight of ``dataset`` from a ``storage`` bag of the simulate output ``sim_dir`` matches the
    simulator's noise-free ground truth within the noise the manifest says was added."""
    import json
    from pathlib import Path

    sim_dir = Path(sim_dir)
    m = json.loads((sim_dir / "manifest.json").read_text())
    entries = [e for e in dataset.entries() if e["storage"] == storage]
    assert entries, f"no {storage} flight"
    for entry in entries:
        f = dataset.load(entry)
        sim = next(s for s in m["flights"] if s["name"] == entry["name"])
        noise = {k: v * sim.get("noise_scale", 1.0) for k, v in m["noise"].items()}
        assert entry["split"] == sim["split"]
        gt = np.load(sim_dir / sim["ground_truth"])
        # the grid falls on the 200 Hz samples: t in the dataset is s since the first odometry stamp
        t_bag = f.t + (entry["t0_ns"] - int(gt["t0_ns"])) * 1e-9
        i = np.round(t_bag * 200).astype(int)
        assert np.abs(gt["t"][i] - t_bag).max() < 1e-6
        assert f.summary()["duration_s"] > min_duration
        speed = np.linalg.norm(gt["v"][i], axis=1, keepdims=True)
        # v is rotated into the world frame with the noisy attitude: noise v plus |v| x attitude noise
        v_sigma = np.sqrt(noise["v"] ** 2 + (speed * noise["theta"]) ** 2 * 2 / 3)
        z_v = (f.v - gt["v"][i]) / v_sigma
        assert np.sqrt((z_v ** 2).mean()) < 1.3 and np.abs(z_v).max() < 6.0
        z_w = (f.w - gt["w"][i]) / noise["w"]
        assert np.sqrt((z_w ** 2).mean()) < 1.3 and np.abs(z_w).max() < 6.0
        ang = quat.error_angle(gt["q"][i], f.q)  # half-angle of the error rotation
        assert np.sqrt((ang ** 2).mean()) < 1.3 * np.sqrt(3) * noise["theta"] / 2
        assert np.abs(f.p - gt["p"][i]).max() < 6 * noise["p"]
        # motors are stamped by receive time, 0.5-1.5 ms after the sample: compare 1 ms back
        u_gt = np.column_stack([np.interp(gt["t"][i] - 0.001, gt["t"], gt["u"][:, k]) for k in range(4)])
        assert np.sqrt(((f.u - u_gt) ** 2).mean()) < 1.5 * noise["u"]
        # and the noise is really there: the dataset is not the ground truth itself
        assert np.sqrt(((f.v - gt["v"][i]) ** 2).mean()) > 0.5 * noise["v"]
