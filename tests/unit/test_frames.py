import numpy as np
import pytest

from companion import frames


def random_rotvec(rng, max_angle=np.pi):
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis) * rng.uniform(0.0, max_angle)


def test_skew_is_the_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(frames.skew(a) @ b, np.cross(a, b), rtol=0, atol=1e-15)


def test_quaternion_dcm_round_trip_and_product(rng):
    for _ in range(50):
        p = frames.q_from_rotvec(random_rotvec(rng))
        q = frames.q_from_rotvec(random_rotvec(rng))
        C = frames.C_from_q(p)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-14)
        p_back = frames.q_from_C(C)
        np.testing.assert_allclose(p_back, p * np.sign(p[0]), atol=1e-14)
        np.testing.assert_allclose(frames.C_from_q(frames.q_multiply(p, q)),
                                   frames.C_from_q(p) @ frames.C_from_q(q), atol=1e-14)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_q_from_C_at_half_turns_takes_each_branch(axis):
    # trace -1: Shepperd's method picks the largest diagonal element, one branch per axis
    phi = np.zeros(3)
    phi[axis] = np.pi - 1e-3
    q = frames.q_from_rotvec(phi)
    np.testing.assert_allclose(frames.q_from_C(frames.C_from_q(q)), q, atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 3.0, np.pi - 1e-6])
def test_rotvec_round_trip_including_small_and_large_angles(rng, angle):
    axis = rng.normal(size=3)
    phi = axis / np.linalg.norm(axis) * angle
    np.testing.assert_allclose(frames.rotvec_from_C(frames.C_from_rotvec(phi)), phi, atol=1e-12)


def test_rotvec_of_a_known_rotation():
    # 90 deg about z takes x to y
    C = frames.C_from_rotvec(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(C @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def test_euler_round_trip_and_yaw_range(rng):
    for _ in range(100):
        rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        back = np.array(frames.rpy_from_q(frames.q_from_C(frames.C_nb_from_euler(*rpy))))
        np.testing.assert_allclose(frames.wrap_pi(back - rpy), 0.0, atol=1e-12)
    yaw = frames.rpy_from_q(frames.q_from_C(frames.C_nb_from_euler(0.0, 0.0, np.pi)))[2]
    assert -np.pi <= yaw < np.pi
    assert frames.rpy_from_q((0.0, 0.0, 0.0, 1.0))[2] == -np.pi


def test_euler_is_zyx_with_frd_body():
    # pitch up 10 deg: body x (forward) points up, i.e. negative down component
    C = frames.C_nb_from_euler(0.0, np.radians(10.0), 0.0)
    assert (C @ [1.0, 0.0, 0.0])[2] == pytest.approx(-np.sin(np.radians(10.0)))
    # yaw 90 deg: body x points east
    np.testing.assert_allclose(frames.C_nb_from_euler(0.0, 0.0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_euler_jacobian_against_finite_differences(rng):
    rpy = np.array([0.3, -0.4, 2.5])
    J = frames.theta_n_from_rpy_jacobian(rpy[1], rpy[2])
    C = frames.C_nb_from_euler(*rpy)
    eps = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        Cp, Cm = frames.C_nb_from_euler(*(rpy + d)), frames.C_nb_from_euler(*(rpy - d))
        col = (frames.rotvec_from_C(Cp @ C.T) - frames.rotvec_from_C(Cm @ C.T)) / (2 * eps)
        np.testing.assert_allclose(J[:, i], col, atol=1e-9)  # central difference: O(eps^2)
    # the inverse, written out: exact to rounding (the entries are O(1) at this pitch)
    np.testing.assert_allclose(frames.rpy_from_theta_n_jacobian(rpy[1], rpy[2]) @ J, np.eye(3), atol=1e-15)
