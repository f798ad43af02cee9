"""Eq. 5: zero-length track springs."""

import numpy as np
import pytest

from reference import gradcheck as gc
from reference.tracks import Tracks


@pytest.fixture
def tracks():
    # two muscles sharing vertex 2
    return Tracks([0, 3, 5], [0, 2, 4, 2, 5], [3.0, 7.0], 6)


def test_energy_forces_hessian_fd(tracks):
    rng = np.random.default_rng(0)
    X, M = rng.standard_normal((6, 3)), rng.standard_normal((5, 3))
    f = tracks.forces(X, M)
    res = gc.check_jacobian(lambda x: tracks.energy(x.reshape(6, 3), M), -f.reshape(1, -1), X.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda x: tracks.forces(x.reshape(6, 3), M), -tracks.hessian(), X.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda m: tracks.forces(X, m.reshape(5, 3)), tracks.force_target_jacobian(),
                            M.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    assert tracks.hessian().diagonal()[6] == pytest.approx(10.0)  # vertex 2 feels both springs


def test_single_spring_closed_form():
    """A vertex on a zero-length spring of stiffness k to M, pushed by a constant force g,
    rests at x = M + g / k (u = f / k)."""
    t = Tracks([0, 1], [0], 4.0, 1)
    M, g = np.array([[1.0, -2.0, 0.5]]), np.array([0.8, 0.4, -1.2])
    H = t.hessian().toarray()
    x = np.linalg.solve(H, (t.forces(np.zeros((1, 3)), M) + g).reshape(-1))  # forces are affine in x
    np.testing.assert_allclose(x, M[0] + g / 4.0)
    np.testing.assert_allclose(t.forces(x.reshape(1, 3), M).reshape(-1) + g, 0.0, atol=1e-14)


def test_negative_stiffness_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        Tracks([0, 1], [0], -1.0, 1)
