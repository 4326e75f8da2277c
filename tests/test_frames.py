import math

import numpy as np
import pytest

from companion import frames as f


ANGLES = [(0.1, -0.2, 0.3), (-0.7, 0.4, -2.9), (0.0, 0.0, math.pi - 1e-3), (1.2, -1.3, 0.5)]


@pytest.mark.parametrize("euler", ANGLES)
def test_euler_quat_round_trip(euler):
    back = f.quat_to_euler(f.euler_to_quat(*euler))
    assert np.allclose(back, euler, atol=1e-12)


@pytest.mark.parametrize("euler", ANGLES)
def test_quat_and_euler_give_the_same_rotation(euler):
    R = f.rotation_matrix_np(*euler)
    assert np.allclose(R, f.quat_to_rotation_matrix(f.euler_to_quat(*euler)), atol=1e-12)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_rotation_is_body_to_ned():
    # Yaw 90°: body forward points east.
    R = f.rotation_matrix_np(0.0, 0.0, math.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # Pitch up 90° (nose up): body forward points up = −z NED.
    R = f.rotation_matrix_np(0.0, math.pi / 2, 0.0)
    assert np.allclose(R @ [1, 0, 0], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("euler", ANGLES)
def test_euler_rates_inverse(euler):
    phi, theta, _ = euler
    w = (0.3, -0.5, 1.1)
    d = f.euler_rates(phi, theta, *w)
    assert np.allclose(f.body_rates_from_euler_rates(phi, theta, *d), w, atol=1e-12)


def test_euler_rates_match_finite_difference_of_rotation():
    # Integrate R' = R [w]x for a short time and compare with Euler-rate integration.
    phi, theta, psi = 0.2, -0.3, 0.4
    w = np.array([0.4, -0.2, 0.7])
    dt = 1e-6
    R = f.rotation_matrix_np(phi, theta, psi)
    wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R2 = R @ (np.eye(3) + wx * dt)
    d = np.array(f.euler_rates(phi, theta, *w))
    e2 = np.array([phi, theta, psi]) + d * dt
    assert np.allclose(f.rotation_matrix_np(*e2), R2, atol=1e-10)


def test_attitude_error_vector():
    q = f.euler_to_quat(0.0, 0.0, 0.0)
    assert np.allclose(f.attitude_error_vector(q, f.euler_to_quat(0.0, 0.2, 0.0)), (0, 0.2, 0), atol=1e-12)
    # Shortest way round across ±π yaw.
    e = f.attitude_error_vector(f.euler_to_quat(0, 0, 3.1), f.euler_to_quat(0, 0, -3.1))
    assert np.allclose(e, (0, 0, 2 * math.pi - 6.2), atol=1e-9)


def test_paper_frame_is_enu():
    # paper x = east, y = north, z = up
    assert f.paper_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert f.ned_to_paper(f.paper_to_ned((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


def test_wrap_pi():
    assert math.isclose(f.wrap_pi(3 * math.pi / 2), -math.pi / 2)
    assert math.isclose(f.wrap_pi(-3 * math.pi / 2), math.pi / 2)


def test_quat_normalize_rejects_zero():
    with pytest.raises(ValueError, match="no direction"):
        f.quat_normalize((0, 0, 0, 0))


def test_tilt_is_the_angle_of_the_body_z_from_the_vertical_and_nan_for_a_non_finite_attitude():
    assert f.tilt_rad(0.0, 0.0) == 0.0
    assert f.tilt_rad(math.radians(30.0), 0.0) == pytest.approx(math.radians(30.0))
    assert f.tilt_rad(0.0, -math.radians(59.5)) == pytest.approx(math.radians(59.5))
    # roll and pitch together: body z against the vertical, cos(tilt) = cos(phi) cos(theta)
    assert math.cos(f.tilt_rad(0.3, 0.4)) == pytest.approx(math.cos(0.3) * math.cos(0.4))
    assert f.tilt_rad(math.pi, 0.0) == pytest.approx(math.pi)           # upside down
    assert math.isnan(f.tilt_rad(math.nan, 0.0)) and math.isnan(f.tilt_rad(0.0, math.inf))
