"""The constitutive model: the derivative ladder of every term, and the closed forms."""

import numpy as np
import pytest

from reference import constitutive
from reference import gradcheck as gc
from reference.rig import rotation_from_axis_angle

MAT = constitutive.Material()


def stretch_along(d, lam, lateral=1.0):
    """F stretching by lam along the unit vector d and by `lateral` across it."""
    d = d / np.linalg.norm(d)
    return lateral * np.eye(3) + (lam - lateral) * np.outer(d, d)


def states():
    """Deformation gradients with a fibre direction and the fibre stretch each one gives."""
    rng = np.random.default_rng(0)
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    R = rotation_from_axis_angle([0.9, -1.4, 0.6])  # a large rotation, about 100 degrees
    S = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    return {
        "compression": (R @ stretch_along(d, 0.8, 1.08) @ (np.eye(3) + 0.03 * rng.standard_normal((3, 3))), d),
        "stretch_exp": (stretch_along(d, 1.2, 0.93) @ (np.eye(3) + 0.03 * rng.standard_normal((3, 3))), d),
        "stretch_linear": (R @ stretch_along(d, 1.55, 0.85), d),
        "random": (R @ (S @ S.T), d),
        # below J_min, where the deviatoric terms use the inversion-safe extension phi(J)
        "flattened": (R @ stretch_along(d, 1.15, 0.42), d),
        "inverted": (R @ np.diag([-0.3, 0.9, 1.1]) @ (np.eye(3) + 0.05 * rng.standard_normal((3, 3))), d),
    }


def fibre_stretch(F, d):
    return np.linalg.norm(F @ d)


TERM_NAMES = list(constitutive.TERMS)


@pytest.mark.parametrize("term", TERM_NAMES)
@pytest.mark.parametrize("state", list(states()))
def test_derivative_ladder_per_element(term, state):
    F, d = states()[state]
    lam = fibre_stretch(F, d)
    for kink in (0.6, 1.0, 1.4, MAT.lambda_star):  # keep the FD steps off the curves' kinks
        assert abs(lam - kink) > 0.01, (state, lam)
    a = np.array([0.7])

    def psi(f):
        return constitutive.term_energy(term, f.reshape(1, 3, 3), d[None], a, MAT)

    def P(f):
        return constitutive.term_first_piola(term, f.reshape(1, 3, 3), d[None], a, MAT)

    x = F.reshape(-1)
    res1 = gc.check_jacobian(psi, P(x).reshape(1, 9), x, tol=1e-7)
    assert res1.ok, f"P of {term}: {res1}"
    dP = constitutive.term_first_piola_derivative(term, F[None], d[None], a, MAT).reshape(9, 9)
    res2 = gc.check_jacobian(P, dP, x, tol=1e-6)
    assert res2.ok, f"dP/dF of {term}: {res2}"
    assert np.abs(dP).max() > 1e-3 or term.startswith("fibre"), "a vacuous check"


def test_ladder_states_reach_the_inversion_extension():
    # the ladder covers the extension: one state below J_min, one inverted, the rest above
    J = {name: np.linalg.det(F) for name, (F, _) in states().items()}
    assert 0 < J["flattened"] < MAT.j_min and J["inverted"] < 0
    assert sum(j > MAT.j_min for j in J.values()) == 4


def test_volume_factor_is_c2_and_positive():
    jm = MAT.j_min
    J = np.array([-3.0, -0.4, 0.0, 0.1, jm - 1e-7, jm + 1e-7, 0.8, 1.3])
    phi, dphi, ddphi = constitutive.volume_factor(J, jm)
    assert np.all(phi > 0) and np.all(np.isfinite(phi))
    np.testing.assert_allclose(phi[J >= jm], J[J >= jm])
    # continuous with its first and second derivatives at J_min
    assert abs(phi[4] - phi[5]) < 1e-6 and abs(dphi[4] - dphi[5]) < 1e-6 and abs(ddphi[4] - ddphi[5]) < 1e-5
    assert phi[0] < phi[1] < phi[2] < phi[3]  # deeper inversion, smaller phi, larger energy
    for j0 in (-0.4, 0.0, 0.1):
        x = np.array([j0])
        for k in (0, 1):
            res = gc.check_jacobian(lambda v: constitutive.volume_factor(v, jm)[k],
                                    constitutive.volume_factor(x, jm)[k + 1][None], x,
                                    tol=1e-8)
            assert res.ok, f"phi derivative {k + 1} at J = {j0}: {res}"


def test_energy_is_c2_across_the_extension_threshold():
    # P and dP/dF are continuous where J crosses J_min (a one-parameter family of F through it)
    d = np.array([0.0, 0.6, 0.8])
    base = np.diag([1.0, 0.8, 1.1])
    scale = (MAT.j_min / np.linalg.det(base)) ** (1 / 3)
    F = np.stack([base * scale * (1 + e) for e in (-1e-7, 1e-7)])
    P = constitutive.first_piola(F, np.tile(d, (2, 1)), np.array([0.5, 0.5]))
    dP = constitutive.first_piola_derivative(F, np.tile(d, (2, 1)), np.array([0.5, 0.5]))
    assert np.linalg.det(F[0]) < MAT.j_min < np.linalg.det(F[1])
    assert np.abs(P[0] - P[1]).max() < 1e-5 * np.abs(P).max()
    assert np.abs(dP[0] - dP[1]).max() < 1e-5 * np.abs(dP).max()


def test_fibre_terms_are_active_in_the_ladder():
    # the ladder above must not pass on zero fibre stress
    for state, (F, d) in states().items():
        P = constitutive.term_first_piola("fibre_active", F[None], d[None], np.array([1.0]), MAT)
        assert np.abs(P).max() > 0.1, state
    F, d = states()["stretch_exp"]
    assert np.abs(constitutive.term_first_piola("fibre_passive", F[None], d[None], None, MAT)).max() > 0.1


def test_totals_are_the_sum_of_the_terms_and_batched():
    Fs, ds = zip(*states().values())
    F, d, a = np.array(Fs), np.array(ds), np.array([0.0, 0.3, 1.0, 0.5, 0.8, 0.2])
    total = constitutive.first_piola_derivative(F, d, a, MAT)
    parts = sum(constitutive.term_first_piola_derivative(t, F, d, a, MAT) for t in constitutive.TERMS)
    np.testing.assert_allclose(total, parts, rtol=1e-12, atol=1e-12)
    for t in range(len(F)):  # each row is independent of the others
        np.testing.assert_allclose(constitutive.first_piola(F[t:t + 1], d[t:t + 1], a[t:t + 1], MAT)[0],
                                   constitutive.first_piola(F, d, a, MAT)[t], rtol=1e-13)


def test_active_part_is_linear_in_a():
    F, d = states()["compression"]
    P = [constitutive.first_piola(F[None], d[None], np.array([a]), MAT) for a in (0.0, 0.4, 1.0)]
    np.testing.assert_allclose(P[2] - P[0], 2.5 * (P[1] - P[0]), rtol=1e-12, atol=1e-12)


def test_frame_indifference_and_isotropy():
    rng = np.random.default_rng(4)
    F = np.array([s[0] for s in states().values()])
    d = np.array([s[1] for s in states().values()])
    a = np.full(len(F), 0.6)
    Q = rotation_from_axis_angle(rng.standard_normal(3))
    QF = np.einsum("ij,tjk->tik", Q, F)
    np.testing.assert_allclose(constitutive.energy_density(QF, d, a), constitutive.energy_density(F, d, a), rtol=1e-12)
    np.testing.assert_allclose(constitutive.first_piola(QF, d, a),
                               np.einsum("ij,tjk->tik", Q, constitutive.first_piola(F, d, a)),
                               rtol=1e-10, atol=1e-10)
    # the isotropic terms do not care about a rotation of the material (F Q), the fibre term does
    FQ = np.einsum("tij,jk->tik", F, Q)
    for term in ("mooney_rivlin", "volume"):
        np.testing.assert_allclose(constitutive.term_energy(term, FQ), constitutive.term_energy(term, F), rtol=1e-12)
    assert not np.allclose(constitutive.term_energy("fibre_passive", FQ, d),
                           constitutive.term_energy("fibre_passive", F, d))


def test_zero_stress_at_rest_and_active_stress_along_the_fibre():
    d = np.array([[0.0, 0.6, 0.8], [0, 0, 0]])
    I = np.tile(np.eye(3), (2, 1, 1))
    np.testing.assert_allclose(constitutive.first_piola(I, d, np.zeros(2)), 0.0, atol=1e-14)
    np.testing.assert_allclose(constitutive.energy_density(I, d, np.zeros(2)), 0.0, atol=1e-14)
    P = constitutive.first_piola(I, d, np.ones(2))
    np.testing.assert_allclose(P[0], MAT.sigma_max * np.outer(d[0], d[0]), atol=1e-12)  # f_a(1) = 1
    np.testing.assert_allclose(P[1], 0.0, atol=1e-14)  # no fibre, no fibre stress


def test_uniaxial_closed_form():
    """Isochoric uniaxial stretch: sigma_11 - sigma_22 = 2 (l^2 - 1/l)(mu10 + mu01 / l)."""
    for lam in (0.7, 1.0, 1.3, 2.0):
        F = np.diag([lam, lam ** -0.5, lam ** -0.5])[None]
        P = constitutive.term_first_piola("mooney_rivlin", F) + constitutive.term_first_piola("volume", F)
        sigma = P[0] @ F[0].T / np.linalg.det(F[0])
        expected = 2 * (lam ** 2 - 1 / lam) * (MAT.mu10 + MAT.mu01 / lam)
        assert sigma[0, 0] - sigma[1, 1] == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert sigma[1, 1] == pytest.approx(sigma[2, 2], rel=1e-12, abs=1e-12)


def test_small_strain_limit_is_linear_elasticity():
    dP = constitutive.first_piola_derivative(np.eye(3)[None])[0]
    mu, lam = MAT.shear_modulus, MAT.lame_lambda
    I = np.eye(3)
    C = mu * (np.einsum("ik,jl->ijkl", I, I) + np.einsum("il,jk->ijkl", I, I)) + lam * np.einsum("ij,kl->ijkl", I, I)
    np.testing.assert_allclose(dP, C, atol=1e-12)


def test_fast_stiffness_equals_the_chain_rule_oracle():
    """The regrouped closed forms that the FVM assembly uses equal term_first_piola_derivative
    (the plain chain rule) to round-off, at the test states, at random ones, and with d = 0 rows."""
    rng = np.random.default_rng(7)
    F = np.stack([f for f, _ in states().values()] + list(np.eye(3) + 0.6 * rng.standard_normal((200, 3, 3))))
    J = np.linalg.det(F)
    assert (J < 0).sum() > 10 and ((0 < J) & (J < MAT.j_min)).sum() > 10  # inverted and flat tets too
    d = rng.standard_normal((len(F), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:6] = np.stack([v for _, v in states().values()])
    d[-5:] = 0.0  # no fibre
    a = rng.random(len(F))
    iso = constitutive.term_first_piola_derivative(constitutive.ISOTROPIC, F)
    assert np.abs(constitutive.isotropic_stiffness(F) - iso).max() < 1e-12 * np.abs(iso).max()
    fib = constitutive.term_first_piola_derivative(constitutive.FIBRE, F, d, a)
    assert np.abs(fib).max() > 1.0  # the fibres do act
    assert np.abs(constitutive.fibre_stiffness(F, d, a) - fib).max() < 1e-12 * np.abs(fib).max()
    assert np.abs(constitutive.fibre_stiffness(F, d, a)[-5:]).max() == 0.0


def test_analytic_eigensystem_and_closed_form_projections():
    """The isotropic eigen-system reproduces dP/dF (orthonormal vectors), also at rest and with
    equal singular values; the closed-form projections equal the eigendecomposition's."""
    rng = np.random.default_rng(8)
    F = np.concatenate([np.eye(3) + 0.3 * rng.standard_normal((300, 3, 3)),
                        np.eye(3)[None], np.diag([1.2, 1.2, 0.9])[None], np.diag([-0.5, 1.0, 1.0])[None],
                        np.eye(3) + 0.8 * rng.standard_normal((100, 3, 3)),  # many inverted or flat
                        np.stack([f for f, _ in states().values()])])
    assert (np.linalg.det(F) < 0).sum() > 10
    lam, Q = constitutive.isotropic_eigensystem(F)
    exact = constitutive.isotropic_stiffness(F).reshape(-1, 9, 9)
    assert np.abs(Q @ (lam[:, :, None] * np.transpose(Q, (0, 2, 1))) - exact).max() < 1e-12 * np.abs(exact).max()
    assert np.abs(np.transpose(Q, (0, 2, 1)) @ Q - np.eye(9)).max() < 1e-12
    assert (lam < 0).any()  # some states are indefinite: the projection does something
    oracle = constitutive.project_psd(constitutive.isotropic_stiffness(F))
    assert np.abs(constitutive.isotropic_stiffness_psd(F) - oracle).max() < 1e-12 * np.abs(oracle).max()
    d = rng.standard_normal((len(F), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:3] = 0.0
    a = rng.random(len(F))
    fibre_oracle = constitutive.project_psd(constitutive.fibre_stiffness(F, d, a))
    assert np.abs(constitutive.fibre_stiffness(F, d, a) - fibre_oracle).max() > 1.0  # indefinite somewhere
    assert np.abs(constitutive.fibre_stiffness_psd(F, d, a) - fibre_oracle).max() < 1e-12 * np.abs(fibre_oracle).max()


def test_psd_projection():
    F, d = states()["compression"]
    dP = constitutive.first_piola_derivative(F[None], d[None], np.array([1.0]))
    assert np.linalg.eigvalsh(dP.reshape(9, 9)).min() < 0  # compression + activation: indefinite
    proj = constitutive.project_psd(dP)
    assert np.linalg.eigvalsh(proj.reshape(9, 9)).min() > -1e-10
    at_rest = constitutive.first_piola_derivative(np.eye(3)[None])
    np.testing.assert_allclose(constitutive.project_psd(at_rest), at_rest, atol=1e-10)
    # the projection is the nearest PSD matrix: eigenvalues clamped, eigenvectors kept
    A = 0.5 * (dP.reshape(9, 9) + dP.reshape(9, 9).T)
    w, Q = np.linalg.eigh(A)
    np.testing.assert_allclose(proj.reshape(9, 9), Q @ np.diag(np.maximum(w, 0)) @ Q.T, atol=1e-10)


def test_inverted_elements_have_finite_growing_energy():
    # the energy is defined through inversion and grows as a tet is squashed through J = 0
    t = np.linspace(1.0, -1.0, 21)
    F = np.stack([np.diag([s, 1.0, 1.0]) for s in t])
    psi = constitutive.energy_density(F)
    assert np.all(np.isfinite(psi)) and np.all(np.isfinite(constitutive.first_piola_derivative(F)))
    assert np.all(np.diff(psi) > 0)


def test_passive_curve_is_blemker_delp_after_a_flat_c2_start():
    """The passive curve departs from Blemker and Delp's only on (1, 1 + h): by at most 0.0018
    (of sigma_max; 0.0017 measured, at l = 1.0125), not at all from 1 + h on (to round-off, up
    to l* and on its linear continuation); it starts flat and is C2 where the two meet."""
    m = MAT
    h, ls = m.passive_blend, m.lambda_star
    l = np.linspace(0.9, 1.8, 90001)
    _, f, df = constitutive.fibre_passive_curve(l, m)
    fs, dfs = m.P1 * np.expm1(m.P2 * (ls - 1)), m.P1 * m.P2 * np.exp(m.P2 * (ls - 1))
    theirs = np.where(l <= 1, 0.0, np.where(l <= ls, m.P1 * np.expm1(m.P2 * (l - 1)), fs + dfs * (l - ls)))
    gap = np.abs(f - theirs)
    assert 1e-3 < gap.max() < 1.8e-3 and 1 < l[np.argmax(gap)] < 1 + h
    assert gap[l >= 1 + h].max() < 1e-14
    assert np.all(np.diff(f) >= 0) and f.min() == 0  # monotone, never pushing
    _, f1, df1 = constitutive.fibre_passive_curve(np.array([1 + 1e-6]), m)
    assert f1[0] < 1e-10 and df1[0] < 1e-4  # flat at rest: force and stiffness start from zero
    # C2 at 1 + h: the slope's one-sided differences agree (a C1 join would differ by O(1))
    e = 1e-7
    _, _, d = constitutive.fibre_passive_curve(np.array([1 + h - 2 * e, 1 + h - e, 1 + h, 1 + h + e, 1 + h + 2 * e]), m)
    left, right = (d[2] - d[0]) / (2 * e), (d[4] - d[2]) / (2 * e)
    assert abs(left - right) < 1e-4 * abs(right)


def test_blemker_delp_curves():
    # passive: zero up to 1 and flat there (C1 at rest), C1 at lambda*; active: 1 at the
    # optimal length, zero outside [0.4, 1.6]
    ls = MAT.lambda_star
    _, f, df = constitutive.fibre_passive_curve(np.array([0.9, 1.0, ls - 1e-9, ls + 1e-9, 1.0 + 1e-9]), MAT)
    assert f[0] == f[1] == 0 and f[2] == pytest.approx(f[3]) and df[2] == pytest.approx(df[3])
    assert df[4] < 1e-7  # no stiffness jump at the rest length
    psi, f, _ = constitutive.fibre_active_curve(np.array([0.3, 0.6, 1.0, 1.4, 1.7]))
    np.testing.assert_allclose(f, [0, 0.36, 1, 0.36, 0])
    assert psi[2] == 0 and psi[0] < 0 < psi[4]
    for curve, points in ((lambda l: constitutive.fibre_passive_curve(l, MAT), [1.02, 1.2, 1.6]),
                          (constitutive.fibre_active_curve, [0.5, 0.9, 1.2, 1.5])):
        for l in points:
            x = np.array([l])
            res = gc.check_jacobian(lambda v: curve(v)[0], curve(x)[1][None], x, tol=1e-8)
            assert res.ok, str(res)
            res = gc.check_jacobian(lambda v: curve(v)[1], curve(x)[2][None], x, tol=1e-8)
            assert res.ok, str(res)


def test_rows_without_a_fibre_have_no_fibre_energy():
    """``d = 0`` marks a tet without a fibre: its energy is the isotropic one whatever ``a`` is
    (the active antiderivative is negative at zero stretch; found by the oracle's JAX backend)."""
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.1 * rng.standard_normal((4, 3, 3))
    d = np.zeros((4, 3))
    a = np.full(4, 0.8)
    np.testing.assert_allclose(constitutive.energy_density(F, d, a, MAT), constitutive.energy_density(F, material=MAT),
                               rtol=1e-14)
