import math

import numpy as np
import pytest
import torch

from lhdyn_ros import quaternion as Q


def random_quats(n, seed=0):
    return Q.normalize(np.random.default_rng(seed).normal(size=(n, 4)))


def test_multiply_matches_rotation_composition():
    a, b = random_quats(50, 1), random_quats(50, 2)
    v = np.random.default_rng(3).normal(size=(50, 3))
    np.testing.assert_allclose(Q.rotate(Q.multiply(a, b), v), Q.rotate(a, Q.rotate(b, v)), atol=1e-12)


def test_rotate_known_axis():
    q = Q.from_axis_angle([0, 0, 1], math.pi / 2)
    np.testing.assert_allclose(Q.rotate(q, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(Q.rotate_inverse(q, np.array([0.0, 1, 0])), [1, 0, 0], atol=1e-12)


def test_error_angle_zero_and_half_angle_convention():
    q = random_quats(10)
    np.testing.assert_allclose(Q.error_angle(q, q), 0.0, atol=1e-7)
    np.testing.assert_allclose(Q.error_angle(q, -q), 0.0, atol=1e-7)  # sign-insensitive
    for alpha in (0.1, 1.0, 2.5):
        r = Q.from_axis_angle([1, 2, 3], alpha)
        q1 = Q.multiply(r, q)
        np.testing.assert_allclose(Q.error_angle(q1, q), alpha / 2, atol=1e-9)


def test_torch_and_numpy_agree():
    a, b = random_quats(20, 4), random_quats(20, 5)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    np.testing.assert_allclose(Q.multiply(ta, tb).numpy(), Q.multiply(a, b), atol=1e-12)
    np.testing.assert_allclose(Q.error_angle(ta, tb).numpy(), Q.error_angle(a, b), atol=1e-12)
    rv = np.random.default_rng(6).normal(size=(20, 3))
    np.testing.assert_allclose(Q.exp(torch.from_numpy(rv)).numpy(), Q.exp(rv), atol=1e-12)


@pytest.mark.parametrize("scale", [1e-9, 1e-3, 1.0, 3.0])
def test_exp_log_roundtrip(scale):
    rv = np.random.default_rng(7).normal(size=(30, 3))
    rv = rv / np.linalg.norm(rv, axis=1, keepdims=True) * scale
    np.testing.assert_allclose(Q.log(Q.exp(rv)), rv, atol=1e-9)


def test_slerp_endpoints_and_continuity():
    a, b = random_quats(5, 8), random_quats(5, 9)
    np.testing.assert_allclose(np.abs(np.sum(Q.slerp(a, b, np.zeros(5)) * a, axis=1)), 1, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(Q.slerp(a, b, np.ones(5)) * b, axis=1)), 1, atol=1e-9)
    seq = random_quats(100, 10)
    signs = np.where(np.random.default_rng(11).random(100) < 0.5, -1.0, 1.0)[:, None]
    cont = Q.make_continuous(seq * signs)
    assert np.all(np.sum(cont[1:] * cont[:-1], axis=1) >= 0)  # same hemisphere, pair by pair
    np.testing.assert_allclose(np.abs(np.sum(cont * seq, axis=1)), 1, atol=1e-12)  # same rotations


def test_yaw_is_the_zyx_yaw_of_any_attitude():
    """yaw(q) of q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll) is that yaw, for pitch within ±80° (numpy and torch)."""
    rng = np.random.default_rng(7)
    yaw, pitch, roll = rng.uniform(-3.1, 3.1, 100), rng.uniform(-1.4, 1.4, 100), rng.uniform(-3.1, 3.1, 100)
    q = np.stack([Q.multiply(Q.multiply(Q.from_axis_angle([0, 0, 1], a), Q.from_axis_angle([0, 1, 0], b)),
                             Q.from_axis_angle([1, 0, 0], c)) for a, b, c in zip(yaw, pitch, roll)])
    np.testing.assert_allclose(Q.yaw(q), yaw, atol=1e-9)
    assert torch.allclose(Q.yaw(torch.tensor(q)), torch.tensor(yaw, dtype=torch.float64), atol=1e-9)
