import numpy as np
import pytest

from torquewatch.trajectory import quintic


@pytest.mark.parametrize("v0", [None, np.array([0.2, -0.1, 0.0])])
def test_quintic_meets_its_boundary_conditions(v0):
    p0, p1, duration = np.array([0.1, -0.5, 1.0]), np.array([0.4, -0.2, 0.7]), 2.5
    q, qd, qdd = quintic(p0, p1, duration, np.array([0.0, duration, duration + 1.0]), v0=v0)
    start_velocity = np.zeros(3) if v0 is None else v0
    np.testing.assert_allclose(q[0], p0, atol=1e-12)
    np.testing.assert_allclose(qd[0], start_velocity, atol=1e-12)
    np.testing.assert_allclose(qdd[0], 0.0, atol=1e-12)
    for k in (1, 2):  # at the end, and held after it
        np.testing.assert_allclose(q[k], p1, atol=1e-12)
        np.testing.assert_allclose(qd[k], 0.0, atol=1e-12)
        np.testing.assert_allclose(qdd[k], 0.0, atol=1e-12)


def test_quintic_derivatives_are_consistent():
    p0, p1, v0, duration, eps = np.array([0.0, 1.0]), np.array([0.5, -1.0]), np.array([0.3, 0.4]), 3.0, 1e-6
    t = np.array([0.7, 1.9])
    q_minus, qd_minus, _ = quintic(p0, p1, duration, t - eps, v0=v0)
    q_plus, qd_plus, _ = quintic(p0, p1, duration, t + eps, v0=v0)
    _, qd, qdd = quintic(p0, p1, duration, t, v0=v0)
    np.testing.assert_allclose((q_plus - q_minus) / (2 * eps), qd, atol=1e-8)
    np.testing.assert_allclose((qd_plus - qd_minus) / (2 * eps), qdd, atol=1e-7)


def test_rest_to_rest_is_the_classic_profile():
    p0, p1, duration = np.array([0.2]), np.array([-0.4]), 4.0
    t = np.linspace(0, duration, 9)
    s = t / duration
    q, _, _ = quintic(p0, p1, duration, t)
    np.testing.assert_allclose(q[:, 0], 0.2 - 0.6 * (10 * s**3 - 15 * s**4 + 6 * s**5), atol=1e-12)
