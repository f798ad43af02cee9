"""Eq. 1-2: jaw transform and the hybrid rig, against finite differences."""

import numpy as np
import pytest

from reference import gradcheck as gc
from reference import rig


def random_rig(V=30, K=5, seed=0):
    rng = np.random.default_rng(seed)
    return rig.Rig(
        neutral=rng.standard_normal((V, 3)) * 3,
        deltas=rng.standard_normal((K, V, 3)) * 0.5,
        jaw_pivot=np.array([0.2, 1.0, -4.0]),
        jaw_weights=rng.uniform(0, 1, V),
        names=tuple(f"s{k}" for k in range(K)),
    )


ANGLES = {
    "zero": np.zeros(3),
    "tiny": np.array([3e-5, -2e-5, 1e-5]),  # inside the Taylor-series branch
    "thirty_degrees": np.deg2rad(30) * np.array([0.8, 0.36, 0.48]),
    "random": np.random.default_rng(3).uniform(-1.5, 1.5, 3),
}


def rodrigues_reference(omega):
    """Rotation by the textbook unit-axis formula (an independent route to R)."""
    theta = np.linalg.norm(omega)
    if theta == 0:
        return np.eye(3)
    k = rig.hat(omega / theta)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


@pytest.mark.parametrize("omega", list(ANGLES.values()) + list(np.random.default_rng(5).uniform(-3, 3, (20, 3))))
def test_rotation_is_proper(omega):
    R = rig.rotation_from_axis_angle(omega)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(R, rodrigues_reference(omega), atol=1e-14)
    np.testing.assert_allclose(R @ omega, omega, atol=1e-14)  # the axis is fixed


def test_rotation_about_x_opens_downwards():
    R = rig.rotation_from_axis_angle([0.2, 0, 0])
    assert (R @ [0, 0, 1.0])[1] < 0  # a point in front of the pivot moves down


@pytest.mark.parametrize("name", ANGLES)
def test_rotation_derivative_fd(name):
    omega = ANGLES[name]
    dR = rig.rotation_derivative(omega)  # (3, 3, 3), dR[i] = dR/domega_i
    J = dR.reshape(3, 9).T  # (9, 3): rows follow R.reshape(-1)
    res = gc.check_jacobian(lambda w: rig.rotation_from_axis_angle(w), J, omega, tol=1e-8)
    assert res.ok, str(res)


def test_rotation_derivative_at_zero_is_generators():
    np.testing.assert_array_equal(rig.rotation_derivative(np.zeros(3)), rig.hat(np.eye(3)))


def test_series_branch_continuous():
    # on both sides of the switch at |omega| = 1e-3 the two branches agree to round-off
    for t in (1e-3 * (1 - 1e-9), 1e-3 * (1 + 1e-9)):
        omega = t * np.array([0.6, 0.0, 0.8])
        np.testing.assert_allclose(rig.rotation_derivative(omega),
                                   rig.rotation_derivative(omega * (1 + 1e-12)), atol=1e-13)


@pytest.mark.parametrize("name", ANGLES)
def test_jaw_transform_derivative_fd(name):
    p = np.array([0.3, 1.2, -5.0])
    j = np.concatenate([ANGLES[name], [0.1, -0.2, 0.3]])
    dR, dt = rig.jaw_transform_derivative(j, p)
    R, t = rig.jaw_transform(j, p)
    np.testing.assert_allclose(R @ p + t, p + j[3:], atol=1e-13)  # the pivot only translates

    def flat(jj):
        R_, t_ = rig.jaw_transform(jj, p)
        return np.concatenate([R_.reshape(-1), t_])

    J = np.concatenate([dR.reshape(6, 9), dt], axis=1).T  # (12, 6)
    res = gc.check_jacobian(flat, J, j, tol=1e-8)
    assert res.ok, str(res)


STATES = {
    "rest": (np.zeros(5), np.zeros(6)),
    "thirty_degrees": (np.array([0.3, -0.2, 0.5, 1.0, 0.0]),
                       np.concatenate([np.deg2rad(30) * np.array([1.0, 0.1, -0.1]) / 1.01, [0.1, 0.2, -0.3]])),
    "random": (np.random.default_rng(7).uniform(-1, 1, 5), np.random.default_rng(8).uniform(-0.5, 0.5, 6)),
}


@pytest.mark.parametrize("state", STATES)
def test_rig_jacobian_fd(state):
    r = random_rig()
    b, j = STATES[state]
    K = r.n_shapes
    J = r.jacobian(b, j)
    assert J.shape == (3 * r.n_vertices, K + 6)

    def x_of(w):
        return r.evaluate(w[:K], w[K:])

    res = gc.check_jacobian(x_of, J, np.concatenate([b, j]), tol=1e-7)
    assert res.ok, str(res)


@pytest.mark.parametrize("state", ["thirty_degrees", "random"])
def test_rig_taylor_order_two(state):
    r = random_rig()
    b, j = STATES[state]
    K = r.n_shapes
    res = gc.taylor_test(lambda w: r.evaluate(w[:K], w[K:]), lambda w: r.jacobian(w[:K], w[K:]),
                         np.concatenate([b, j]), eps0=1e-2)
    assert abs(res.order - 2) < 0.15, str(res)


def test_rig_row_order_and_linearity():
    r = random_rig()
    b = np.zeros(5)
    b[2] = 1.0
    # at j = 0 the rig is linear in b and column k of the Jacobian is deltas[k] flattened
    np.testing.assert_allclose(r.evaluate(b, np.zeros(6)), r.neutral + r.deltas[2])
    np.testing.assert_allclose(r.jacobian(b, np.zeros(6))[:, 2], r.deltas[2].reshape(-1))
    # a translation of the jaw moves vertex v by w_v t along each axis: rows 3 v + axis
    J = r.jacobian(b, np.zeros(6))
    np.testing.assert_allclose(J[1::3, 5 + 4], r.jaw_weights)
    np.testing.assert_allclose(J[0::3, 5 + 4], 0)


def test_cranium_and_jaw_vertices():
    r = random_rig()
    w = r.jaw_weights.copy()
    w[0], w[1] = 0.0, 1.0
    r = rig.Rig(r.neutral, r.deltas, r.jaw_pivot, w)
    j = np.array([0.4, 0.1, 0.0, 0.0, 0.5, 0.0])
    x = r.evaluate(np.zeros(5), j)
    np.testing.assert_allclose(x[0], r.neutral[0])
    R, t = rig.jaw_transform(j, r.jaw_pivot)
    np.testing.assert_allclose(x[1], R @ r.neutral[1] + t)


def test_weights_by_name_and_errors():
    r = random_rig()
    np.testing.assert_array_equal(r.weights(s1=0.5), [0, 0.5, 0, 0, 0])
    with pytest.raises(KeyError, match="unknown blendshape 'smile'"):
        r.weights(smile=1.0)
    with pytest.raises(ValueError, match=r"b: expected shape \(5,\)"):
        r.evaluate(np.zeros(4), np.zeros(6))
    with pytest.raises(ValueError, match="j: expected finite values"):
        r.evaluate(np.zeros(5), np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="jaw_weights must lie in"):
        rig.Rig(r.neutral, r.deltas, r.jaw_pivot, r.jaw_weights + 1)
    with pytest.raises(ValueError, match="deltas must have shape"):
        rig.Rig(r.neutral, r.deltas[:, :3], r.jaw_pivot, r.jaw_weights)


@pytest.mark.parametrize("state", STATES)
def test_face_rig_jacobian_fd(tiny, state):
    """The same checks on the embedded face (K = 20 shapes, the jaw about the TMJ pivot)."""
    r = rig.Rig.from_model(tiny)
    K = r.n_shapes
    rng = np.random.default_rng(11)
    b = {"rest": np.zeros(K), "thirty_degrees": rng.uniform(0, 1, K), "random": rng.uniform(-1, 1, K)}[state]
    j = STATES[state][1]
    res = gc.check_jacobian(lambda w: r.evaluate(w[:K], w[K:]), r.jacobian(b, j),
                            np.concatenate([b, j]), tol=1e-7)
    assert res.ok, str(res)


def test_ict_rig_jacobian_directional(ict):
    """On the real ICT rig (9409 vertices, 45 shapes): J v against central differences."""
    r = rig.Rig.from_model(ict)
    K = r.n_shapes
    rng = np.random.default_rng(2)
    w = np.concatenate([rng.uniform(0, 0.5, K), [0.25, 0.05, -0.05, 0.1, 0.0, 0.2]])
    res = gc.check_jacobian(lambda v: r.evaluate(v[:K], v[K:]), r.jacobian(w[:K], w[K:]), w,
                            tol=1e-7, directions=rng.standard_normal((4, K + 6)))
    assert res.ok, str(res)
