"""The jaw of a rig that has none: rigid fits, the pivot, poses, weights and residual shapes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reference import jaw
from reference.rig import Rig


def test_rigid_fit_recovers_a_motion_and_ignores_zero_weights():
    rng = np.random.default_rng(0)
    P = rng.standard_normal((50, 3))
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    c = np.array([0.4, -1.0, 2.0])
    Q = P @ R.T + c
    Q[:5] += 10.0  # outliers with zero weight
    w = np.ones(50)
    w[:5] = 0.0
    R_fit, c_fit = jaw.rigid_fit(P, Q, w)
    assert np.abs(R_fit - R).max() < 1e-12 and np.abs(c_fit - c).max() < 1e-12
    R_bad, _ = jaw.rigid_fit(P, Q)  # with the outliers counted, the fit is off
    assert np.abs(R_bad - R).max() > 1e-2


@pytest.fixture(scope="module")
def synthetic():
    """A symmetric point cloud with a known jaw (pivot, weights, four poses) and shapes made by it."""
    rng = np.random.default_rng(1)
    half = rng.uniform([0.1, -8, 0], [6, 4, 10], (300, 3))
    n = np.concatenate([half, half * [-1, 1, 1]])
    w = np.clip((-n[:, 1] - 1.0) / 3.0, 0.0, 1.0)  # chin 1, cranium 0, a band between
    p = np.array([0.0, 1.0, 0.5])
    poses = {"jawOpen": np.array([0.3, 0, 0, 0, 0, 0]), "jawLeft": np.array([0, 0.04, 0.02, 0.3, 0, 0]),
             "jawRight": np.array([0, -0.04, -0.02, -0.3, 0, 0]), "jawForward": np.array([0.02, 0, 0, 0, 0, 0.5])}
    rig = Rig(n, np.zeros((1, len(n), 3)), p, w)
    shapes = {k: rig.evaluate(np.zeros(1), j) - n for k, j in poses.items()}
    names = ["other"] + list(shapes)
    deltas = np.stack([0.1 * rng.standard_normal(n.shape)] + list(shapes.values()))
    return n, deltas, names, p, w, poses


def test_estimate_recovers_a_known_jaw(synthetic):
    n, deltas, names, p, w, poses = synthetic
    # the rigid set admits vertices whose motion the rigid fit explains to 10%, so the vertices of
    # the band with weights above ~0.9 bias the estimate a little: stated accuracy 1 mm, 3%
    est = jaw.estimate_jaw(n, deltas, names)
    assert np.abs(est.pivot - p).max() < 0.1
    for k, j in poses.items():
        assert np.linalg.norm(est.poses[k] - j) < 0.03 * np.linalg.norm(j), k
        assert est.explained[k] > 0.97  # the joint carries (nearly) all of a purely rigid shape
    moving = np.linalg.norm(deltas[1], axis=1) > 0.1
    assert np.abs(est.weights - w)[moving].max() < 0.05
    exact = jaw.estimate_jaw(n, deltas, names, rigid_tol=1e-6)  # only the truly rigid vertices
    assert np.abs(exact.pivot - p).max() < 1e-8 and np.abs(exact.poses["jawOpen"] - poses["jawOpen"]).max() < 1e-8
    assert "jaw pivot" in str(est)


def test_estimated_rig_reproduces_the_jaw_shapes(synthetic):
    n, deltas, names, _, _, _ = synthetic
    rng = np.random.default_rng(2)
    deltas = deltas.copy()
    deltas[1:] += 0.05 * rng.standard_normal(deltas[1:].shape)  # non-rigid parts for the residuals
    est = jaw.estimate_jaw(n, deltas, names)
    B = np.stack([est.residuals[k] for k in jaw.JAW_SHAPES])
    rig = Rig(n, B, est.pivot, est.weights, jaw.JAW_SHAPES)
    for k, name in enumerate(jaw.JAW_SHAPES):
        x = rig.evaluate(np.eye(4)[k], est.poses[name])
        assert np.abs(x - (n + deltas[names.index(name)])).max() < 1e-10, name
        assert 0.5 < est.explained[name] < 1.0


def test_estimate_refuses_a_rig_without_jaw_shapes(synthetic):
    n, deltas, names, *_ = synthetic
    with pytest.raises(ValueError, match="no shape"):
        jaw.estimate_jaw(n, deltas[:2], names[:2])
