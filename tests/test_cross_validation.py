"""The reference against independent engines: libigl's cotangent Laplacian and harmonic solve,
scipy's spherical harmonics and rotations.  (The irradiance against a quadrature of its defining
integral is in test_render.py; the jaw sensitivity's Taylor remainder in test_sensitivities.py.)"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import sph_harm_y

from reference import anatomy, poisson, render, rig


@pytest.fixture(scope="module")
def flesh(tiny):
    return anatomy.Anatomy.from_model(tiny)


def test_the_tet_laplacian_is_libigls_cotangent_matrix(flesh):
    igl = pytest.importorskip("igl")
    L = poisson.laplacian(flesh.X, flesh.tets).toarray()
    C = igl.cotmatrix(flesh.X, flesh.tets).toarray()  # libigl: negative semi-definite, L = -C
    assert np.abs(C).max() > 0.1
    assert np.abs(L + C).max() <= 1e-12 * np.abs(C).max()


def test_the_dirichlet_solve_is_libigls_harmonic(flesh):
    igl = pytest.importorskip("igl")
    V = flesh.n_skin
    g = np.stack([np.sin(flesh.X[:V, 0]), flesh.X[:V, 1] * flesh.X[:V, 2]], axis=1)
    ours = poisson.DirichletSolver(poisson.laplacian(flesh.X, flesh.tets), np.arange(V)).solve(g)
    theirs = igl.harmonic(flesh.X, flesh.tets, np.arange(V), g, 1)
    assert np.abs(ours[V:] - ours[V:].mean(axis=0)).max() > 0.1  # the interior is not constant
    assert np.abs(ours - theirs).max() <= 1e-10 * np.abs(g).max()


def test_the_sh_basis_is_scipys_real_spherical_harmonics():
    rng = np.random.default_rng(0)
    n = rng.standard_normal((200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    theta, phi = np.arccos(n[:, 2]), np.arctan2(n[:, 1], n[:, 0])

    def real(l, m):  # the real harmonics from scipy's complex ones (Condon-Shortley phase removed)
        Y = sph_harm_y(l, abs(m), theta, phi)
        if m == 0:
            return Y.real
        s = np.sqrt(2) * (-1) ** m
        return s * (Y.imag if m < 0 else Y.real)

    # the reference's order (Ramamoorthi and Hanrahan 2001): (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1),
    # (2,0), (2,1), (2,2)
    lm = [(0, 0), (1, -1), (1, 0), (1, 1), (2, -2), (2, -1), (2, 0), (2, 1), (2, 2)]
    theirs = np.stack([real(l, m) for l, m in lm], axis=1)
    ours = render.sh_basis(n)
    assert np.abs(ours - theirs).max() <= 1e-13


@pytest.mark.parametrize("omega", [[0.3, -0.5, 0.2], [1e-7, 2e-7, -1e-7], [2.5, 0.4, -1.0]])
def test_rotations_are_scipys(omega):
    R, _ = rig.jaw_transform(np.concatenate([omega, np.zeros(3)]), np.zeros(3))
    assert np.abs(R - Rotation.from_rotvec(omega).as_matrix()).max() <= 1e-15
