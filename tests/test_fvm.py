"""Eq. 3-4: FVM forces, their Jacobian, per-muscle active forces; element and assembled levels."""

import numpy as np
import pytest
from helpers import box_tets, regular_tet

from reference import anatomy, fvm
from reference import constitutive
from reference import gradcheck as gc
from reference.rig import rotation_from_axis_angle


@pytest.fixture(scope="module")
def mesh(tiny):
    return fvm.FVMMesh.from_anatomy(anatomy.Anatomy.from_model(tiny))


def deformed(X, kind, seed=0):
    """Rest positions under a smooth deformation: compression, stretch or a large rotation."""
    rng = np.random.default_rng(seed)
    c = X.mean(axis=0)
    smooth = 0.05 * np.sin(X @ rng.standard_normal((3, 3)) * 0.4)
    if kind == "compression":
        return c + (X - c) * [0.93, 0.96, 0.9] + smooth
    if kind == "stretch":
        return c + (X - c) * [1.08, 1.05, 1.1] + smooth
    if kind == "inverted":  # some tets inside out, some flat (the energy's extension below J_min)
        Y = c + (X - c) * [0.93, 0.96, 0.9] + smooth
        v = np.arange(0, len(X), max(1, len(X) // 12))
        Y[v] += 0.6 * rng.standard_normal((len(v), 3))
        return Y
    # a large rotation of the stretched state (rotation alone would leave fibre stretches near
    # 1, the passive curve's kink, where dP/dF jumps and central differences straddle it)
    R = rotation_from_axis_angle([0.4, -1.1, 0.7])
    return c + ((X - c) * [1.08, 1.05, 1.1] + smooth) @ R.T


ACT = np.linspace(0.1, 0.9, 17)
# random directions move every vertex at once: steps from 1e-4 (a micron) down keep tets valid
SMALL_STEPS = tuple(10.0 ** -k for k in range(4, 9))


def test_inverted_state_reaches_the_extension(mesh):
    J = np.linalg.det(mesh.deformation_gradients(deformed(mesh.X_rest, "inverted")))
    assert (J <= 0).sum() >= 5 and ((J > 0) & (J < mesh.material.j_min)).sum() >= 5


@pytest.mark.parametrize("kind", ["compression", "stretch", "rotation", "inverted"])
def test_forces_are_minus_energy_gradient(mesh, kind):
    X = deformed(mesh.X_rest, kind)
    f = mesh.forces(X, ACT).reshape(1, -1)
    dirs = np.random.default_rng(1).standard_normal((4, X.size))
    res = gc.check_jacobian(lambda x: mesh.energy(x.reshape(-1, 3), ACT), -f, X.reshape(-1), tol=1e-6,
                            directions=dirs, steps=SMALL_STEPS)
    assert res.ok, str(res)
    assert np.abs(f).max() > 1e-2  # not a vacuous check


@pytest.mark.parametrize("kind", ["compression", "stretch", "rotation", "inverted"])
def test_force_jacobian_directional(mesh, kind):
    X = deformed(mesh.X_rest, kind)
    J = mesh.force_jacobian(X, ACT)
    dirs = np.random.default_rng(2).standard_normal((3, X.size))
    res = gc.check_jacobian(lambda x: mesh.forces(x.reshape(-1, 3), ACT), J, X.reshape(-1), tol=1e-6,
                            directions=dirs, steps=SMALL_STEPS)
    assert res.ok, str(res)
    H = mesh.hessian(X, ACT)
    assert abs(H - H.T).max() <= 1e-10 * abs(H).max()


def test_taylor_of_forces(mesh):
    X = deformed(mesh.X_rest, "compression").reshape(-1)
    dx = 0.05 * np.random.default_rng(3).standard_normal(X.size)
    # steps from 1e-2 down: a correct Jacobian gives order 2.00, one scaled by 1 + 1e-3 gives 1.18
    # (from eps0 = 1e-1 the same error still read 1.79, too close to 2 to trust)
    res = gc.taylor_test(lambda x: mesh.forces(x.reshape(-1, 3), ACT), None, X, dx=dx, eps0=1e-2,
                         jvp=lambda x, d: mesh.force_jacobian(x.reshape(-1, 3), ACT) @ d)
    assert abs(res.order - 2) < 0.05, str(res)


def test_active_forces_are_df_da(mesh):
    X = deformed(mesh.X_rest, "stretch")
    res = gc.check_jacobian(lambda a: mesh.forces(X, a), mesh.active_forces(X), ACT, tol=1e-8)
    assert res.ok, str(res)
    # and the split f = f_p + sum_m a_m f_a,m is exact
    np.testing.assert_allclose(mesh.forces(X, ACT).reshape(-1),
                               mesh.forces(X, 0 * ACT).reshape(-1) + mesh.active_forces(X) @ ACT, atol=1e-10)


@pytest.mark.parametrize("kind", ["compression", "rotation"])
def test_single_tet_ladder(kind):
    """Element level: one tet with a fibre, all 12 degrees of freedom."""
    X0, tets = regular_tet(1.3)
    m = fvm.FVMMesh(X0, tets, [0], [[0.0, 0.6, 0.8]], [0], 1)
    X = deformed(X0, kind, seed=5).reshape(-1)
    a = np.array([0.8])
    res = gc.check_jacobian(lambda x: m.energy(x.reshape(4, 3), a), -m.forces(X.reshape(4, 3), a).reshape(1, -1),
                            X, tol=1e-7)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda x: m.forces(x.reshape(4, 3), a), m.force_jacobian(X.reshape(4, 3), a), X, tol=1e-6)
    assert res.ok, str(res)


def test_fvm_equals_fem_and_a_plain_loop(mesh):
    """The area-weighted-normal forces (FVM) equal -vol P grad(phi) (FEM), and a per-element
    Python loop over the same formulas (the slow oracle) gives the same forces."""
    X = deformed(mesh.X_rest, "rotation")
    P = mesh.element_stress(X, ACT)
    fem = np.zeros_like(X)
    np.add.at(fem, mesh.tets, -mesh.vol[:, None, None] * np.einsum("tij,taj->tai", P, mesh.G))
    np.testing.assert_allclose(mesh.forces(X, ACT), fem, atol=1e-11)
    loop = np.zeros_like(X)
    for t in range(40):
        F = (X[mesh.tets[t]].T @ mesh.G[t])[None]  # F = sum_a x_a G_a^T
        Pt = constitutive.first_piola(F)[0]
        for p in np.flatnonzero(mesh.fibre_tets == t):
            d = mesh.fibre_dirs[p][None]
            Pt = Pt + (constitutive.term_first_piola("fibre_passive", F, d)
                       + constitutive.term_first_piola("fibre_active", F, d, ACT[mesh.fibre_muscle[p]][None]))[0]
        for k in range(4):
            loop[mesh.tets[t, k]] += Pt @ mesh.b[t, k]
    part = np.zeros_like(X)
    np.add.at(part, mesh.tets[:40], np.einsum("tij,taj->tai", P[:40], mesh.b[:40]))
    np.testing.assert_allclose(loop, part, atol=1e-12)


def test_rest_state_and_pattern_reuse(mesh):
    np.testing.assert_allclose(mesh.forces(mesh.X_rest, np.zeros(17)), 0.0, atol=1e-12)
    X = deformed(mesh.X_rest, "stretch")
    H1, H2 = mesh.hessian(mesh.X_rest), mesh.hessian(X, ACT)
    assert np.shares_memory(H1.indices, H2.indices) and np.shares_memory(H1.indptr, H2.indptr)
    assert H1.nnz == H2.nnz == mesh.nnz and not np.allclose(H1.data, H2.data)
    # the projected Hessian equals the exact one where every tet is stable (at rest)
    assert abs(mesh.hessian(mesh.X_rest, psd=True) - H1).max() < 1e-9 * abs(H1).max()


def test_projected_hessian_is_positive_semi_definite(mesh):
    """Away from rest the exact Hessian is indefinite; the projected one (closed-form clamping
    per term) is positive semi-definite, and each tet's projected dP/dF too."""
    import scipy.sparse.linalg as spla

    X = deformed(mesh.X_rest, "compression")
    act = np.full(17, 0.8)
    dP = mesh.element_stress_derivative(X, act)
    assert np.linalg.eigvalsh(dP.reshape(-1, 9, 9)).min() < -1e-6  # not vacuous
    dP_psd = mesh.element_stress_derivative(X, act, psd=True)
    w = np.linalg.eigvalsh(0.5 * (dP_psd.reshape(-1, 9, 9) + np.transpose(dP_psd.reshape(-1, 9, 9), (0, 2, 1))))
    assert w.min() > -1e-9 * np.abs(w).max()
    H = mesh.hessian(X, act, psd=True)
    smallest = spla.eigsh(H, k=1, sigma=-1.0, which="LM", return_eigenvectors=False)[0]
    assert smallest > -1e-8 * abs(H).max()


def test_box_stretch_energy_closed_form():
    """A uniformly deformed box: E = volume * Psi(F), and the free-surface forces sum to zero."""
    X0, tets = box_tets(2)
    m = fvm.FVMMesh(X0, tets)
    F = np.array([[1.1, 0.05, 0], [0, 0.95, 0], [0.02, 0, 1.02]])
    X = X0 @ F.T
    assert m.energy(X) == pytest.approx(constitutive.energy_density(F[None])[0], rel=1e-12)
    np.testing.assert_allclose(m.forces(X).sum(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(m.deformation_gradients(X), np.tile(F, (len(tets), 1, 1)), atol=1e-13)


def test_bad_activations(mesh):
    with pytest.raises(ValueError, match=r"activations must have shape \(17,\)"):
        mesh.forces(mesh.X_rest, np.zeros(3))


@pytest.fixture(scope="module")
def layered(tiny):
    # a factor per tet from 1 to 30, as a stiff skin layer would have (and varied within it)
    a = anatomy.Anatomy.from_model(tiny)
    s = np.random.default_rng(7).uniform(1.0, 30.0, len(a.tets))
    return fvm.FVMMesh.from_anatomy(a, stiffness=s)


@pytest.mark.parametrize("kind", ["compression", "inverted"])
def test_per_tet_stiffness_forces_and_jacobian(layered, mesh, kind):
    X = deformed(layered.X_rest, kind)
    # the factor changes the answer (a check that could not tell them apart would pass anyway)
    assert np.abs(layered.forces(X, ACT) - mesh.forces(X, ACT)).max() > 1.0
    f = layered.forces(X, ACT).reshape(1, -1)
    dirs = np.random.default_rng(8).standard_normal((3, X.size))
    res = gc.check_jacobian(lambda x: layered.energy(x.reshape(-1, 3), ACT), -f, X.reshape(-1), tol=1e-6,
                            directions=dirs, steps=SMALL_STEPS)
    assert res.ok, str(res)
    for psd in (False, True):
        H = layered.hessian(X, ACT, psd=psd)
        assert abs(H - H.T).max() <= 1e-10 * abs(H).max()
    res = gc.check_jacobian(lambda x: layered.forces(x.reshape(-1, 3), ACT), layered.force_jacobian(X, ACT),
                            X.reshape(-1), tol=1e-6, directions=dirs, steps=SMALL_STEPS)
    assert res.ok, str(res)
    # a positive factor keeps each tet's projected dP/dF PSD, so the projected Hessian too
    Hp = layered.hessian(X, ACT, psd=True)
    v = np.random.default_rng(9).standard_normal((X.size, 20))
    assert np.einsum("ij,ij->j", v, Hp @ v).min() >= -1e-9 * abs(Hp).max()


def test_per_tet_stiffness_scales_the_isotropic_term_only(mesh):
    twice = fvm.FVMMesh(mesh.X_rest, mesh.tets, mesh.fibre_tets, mesh.fibre_dirs, mesh.fibre_muscle,
                        mesh.n_muscles, stiffness=np.full(len(mesh.tets), 2.0))
    X = deformed(mesh.X_rest, "stretch")
    fibre_active = mesh.energy(X, ACT) - mesh.energy(X, 0 * ACT)
    assert abs(fibre_active) > 1e-3  # the fibres' active part is there, and unchanged by the factor
    assert twice.energy(X, ACT) - twice.energy(X, 0 * ACT) == pytest.approx(fibre_active, rel=1e-12)
    F = mesh.deformation_gradients(X)
    passive_iso = float((mesh.vol * constitutive.term_energy(constitutive.ISOTROPIC, F)).sum())
    assert twice.energy(X, ACT) - mesh.energy(X, ACT) == pytest.approx(passive_iso, rel=1e-10)
    np.testing.assert_allclose(twice.active_forces(X), mesh.active_forces(X), atol=1e-12)


@pytest.mark.parametrize("bad", ["short", "zero", "negative", "nan"])
def test_bad_per_tet_stiffness(mesh, bad):
    s = np.ones(len(mesh.tets))
    if bad == "short":
        s = s[:3]
    else:
        s[:40] = {"zero": 0.0, "negative": -1.0, "nan": np.nan}[bad]
    with pytest.raises(ValueError, match="stiffness: expected one finite factor > 0 per tet"):
        fvm.FVMMesh(mesh.X_rest, mesh.tets, stiffness=s)
