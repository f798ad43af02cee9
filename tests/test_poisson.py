"""Eq. 10-11: the tet Laplacian and the per-blendshape harmonic precompute."""

import numpy as np
import pytest
from helpers import boundary_vertices, box_tets, regular_tet

from reference import geometry, poisson


def test_regular_tet_closed_form():
    a = 1.7
    L = poisson.laplacian(*regular_tet(a)).toarray()
    # |grad phi|^2 = 1/h^2 with h = a sqrt(2/3); vol = a^3 / (6 sqrt 2); off-diagonal = -diag / 3
    expected = np.full((4, 4), -a * np.sqrt(2) / 24)
    np.fill_diagonal(expected, a * np.sqrt(2) / 8)
    np.testing.assert_allclose(L, expected, rtol=1e-13)


@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_symmetric_psd_rows_sum_to_zero(jitter):
    X, tets = box_tets(4, jitter=jitter)
    L = poisson.laplacian(X, tets)
    assert abs(L - L.T).max() <= 1e-14 * abs(L).max()
    assert np.abs(L.sum(axis=1)).max() <= 1e-12 * abs(L).max()
    w = np.linalg.eigvalsh(L.toarray())
    assert w.min() > -1e-12 * w.max() and np.sum(w < 1e-10 * w.max()) == 1  # one null vector


@pytest.mark.parametrize("s", [1e8, 1e-8])
def test_scale_invariance(s):
    X, tets = box_tets(3, jitter=0.3)
    L = poisson.laplacian(X, tets)
    Ls = poisson.laplacian(s * X, tets)
    assert abs(Ls / s - L).max() <= 1e-12 * abs(L).max()
    # and the harmonic solves do not change at all
    b = boundary_vertices(X)
    g = np.random.default_rng(0).standard_normal(len(b))
    u = poisson.DirichletSolver(L, b).solve(g)
    us = poisson.DirichletSolver(Ls, b).solve(g)
    np.testing.assert_allclose(us, u, rtol=1e-10, atol=1e-12)


def test_p1_exactness_for_linear_fields():
    X, tets = box_tets(4, jitter=0.3, seed=4)
    L = poisson.laplacian(X, tets)
    b = boundary_vertices(X)
    A = np.array([[0.3, -1.2, 2.0], [1.0, 0.5, -0.7]])  # two linear fields at once
    u_exact = X @ A.T + np.array([0.1, -2.0])  # (N, 2)
    u = poisson.DirichletSolver(L, b).solve(u_exact[b])
    interior = np.setdiff1d(np.arange(len(X)), b)
    assert len(interior) > 10
    np.testing.assert_allclose(u[interior], u_exact[interior], atol=1e-12)


def test_inverted_tet_is_reported():
    X, tets = regular_tet()
    with pytest.raises(ValueError, match="non-positive volume"):
        poisson.laplacian(X, tets[:, [0, 2, 1, 3]])
    flat = X.copy()
    flat[3] = flat[:3].mean(axis=0)
    with pytest.raises(ValueError, match="inverted or degenerate"):
        geometry.tet_gradients(flat, tets)


def test_gradients_reproduce_linear_functions():
    X, tets = box_tets(2, jitter=0.3)
    G, vol = geometry.tet_gradients(X, tets)
    a = np.array([0.4, -1.0, 2.5])
    f = X @ a
    grad = np.einsum("ta,tad->td", f[tets], G)
    np.testing.assert_allclose(grad, np.tile(a, (len(tets), 1)), atol=1e-12)
    assert vol.sum() == pytest.approx(1.0)


def test_linearity_of_the_precompute():
    X, tets = box_tets(4, jitter=0.2, seed=2)
    b_idx = np.flatnonzero(X[:, 2] > 1 - 1e-9)  # "skin" on top, Neumann elsewhere
    solver = poisson.DirichletSolver(poisson.laplacian(X, tets), b_idx)
    rng = np.random.default_rng(1)
    B = rng.standard_normal((5, len(b_idx), 3))
    dX = poisson.blendshape_volume_basis(solver, B)
    assert dX.shape == (5, len(X), 3)
    np.testing.assert_array_equal(dX[:, b_idx], B)  # Dirichlet values are exact
    w = rng.standard_normal(5)
    combined = poisson.blendshape_volume_basis(solver, np.einsum("k,kvd->vd", w, B)[None])[0]
    np.testing.assert_allclose(combined, np.einsum("k,knd->nd", w, dX), atol=1e-12)
    # a constant shift of the skin moves the whole volume rigidly (the null space of L)
    shift = poisson.blendshape_volume_basis(solver, np.tile([1.0, -2.0, 0.5], (1, len(b_idx), 1)))[0]
    np.testing.assert_allclose(shift, np.tile([1.0, -2.0, 0.5], (len(X), 1)), atol=1e-12)


