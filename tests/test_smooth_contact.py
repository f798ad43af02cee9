"""Lip contact without pairs (:class:`reference.collisions.SmoothLipContact`): its derivatives at
every level, its zero force at rest, and an answer that does not depend on what was solved before."""

import numpy as np
import pytest

from reference import anatomy, rig
from reference import collisions as col
from reference import gradcheck as gc
from reference import quasistatics as qs


@pytest.fixture(scope="module")
def setup(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    up, lo = tiny.groups["lip_upper"], tiny.groups["lip_lower"]
    lips = col.SmoothLipContact(col.lip_triangles(tiny.triangles, up), col.lip_triangles(tiny.triangles, lo), a.X)
    return r, a, lips


def pressed(r, a):
    """Flesh with the skin where the rig puts it when the jaw clenches: the lips overlap."""
    X = a.X.copy()
    X[:a.n_skin] = r.evaluate(r.weights(), np.array([-0.04, 0, 0, 0, 0, 0]))
    return X


def test_rest_shape_is_free_of_smooth_contact_forces(setup):
    _, a, lips = setup
    assert lips.energy(a.X) == 0.0 and np.abs(lips.forces(a.X)).max() == 0.0
    d, cov = lips.distances(a.X)
    assert (cov > lips.fade[0]).sum() >= 4  # vertices near the other lip: their onset is their rest d
    near = cov > lips.fade[0]
    assert np.all(lips.onset[near] <= d[near] + 1e-15) and np.any(lips.onset[near] < lips.delta)


def test_smooth_contact_derivatives_with_the_fade_and_the_quotient_active(setup):
    r, a, lips = setup
    X = pressed(r, a)
    verts, d = lips.active(X)
    assert len(verts) >= 5
    # the state exercises every term: vertices past the cubic onset, and vertices in the fade
    dall, cov = lips.distances(X)
    on = np.isin(lips.vertices, verts)
    F = lips._fade(cov)[0]
    assert np.any(on & (F > 0) & (F < 1)) and np.any(on & (F == 1))
    assert np.any((lips.onset - dall)[on] > lips.delta)  # past the cubic part
    x = X.reshape(-1)
    dirs = np.random.default_rng(0).standard_normal((3, x.size)) * 1e-3
    f = lips.forces(X)
    res = gc.check_jacobian(lambda y: lips.energy(y.reshape(-1, 3)), -f.reshape(1, -1), x, tol=1e-6,
                            directions=dirs, steps=(1e-3, 1e-4, 1e-5, 1e-6))
    assert res.ok, str(res)
    H = lips.hessian(X)
    res = gc.check_jacobian(lambda y: lips.forces(y.reshape(-1, 3)), -H, x, tol=1e-6,
                            directions=dirs, steps=(1e-3, 1e-4, 1e-5, 1e-6))
    assert res.ok, str(res)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-10)  # action = reaction
    assert abs(H - H.T).max() < 1e-10
    # the dense blocks couple a vertex to all its triangles' corners: more than one triangle each
    assert H.nnz > 12 * 12 * len(verts)
    P = lips.hessian(X, psd=True)
    used = np.unique(P.nonzero()[0])
    assert np.linalg.eigvalsh(P.toarray()[np.ix_(used, used)]).min() > -1e-9
    assert np.linalg.eigvalsh(H.toarray()[np.ix_(used, used)]).min() < -1e-6  # the exact one is not PSD


def test_smooth_contact_element_terms_fd():
    # one vertex against three triangles of a bent patch: the per-(vertex, triangle) N_t, D_t
    # and their gradients and Hessians in the 12 coordinates
    rng = np.random.default_rng(3)
    rest = np.array([[0, 0, 0.2], [-1, 0, 0], [1, 0, 0], [0, 1, 0.1], [0, -1, 0.1]], float)
    lips = col.SmoothLipContact(np.array([[1, 2, 3], [2, 1, 4]]), np.zeros((0, 3), int), rest, radius=2.0)
    rows = np.array([[0, 1, 2, 3], [0, 2, 1, 4]])
    A = lips.area[0][:2]
    X = rest + 0.1 * rng.standard_normal(rest.shape)
    z = X[[0, 1, 2, 3]].reshape(-1)

    def terms(v, k):
        Y = X.copy()
        Y[[0, 1, 2, 3]] = v.reshape(4, 3)
        return lips._terms(Y, rows[:1], A[:1], 0)[k]

    _, _, gN, gD, hN, hD = lips._terms(X, rows[:1], A[:1], 2)
    for k, g in ((0, gN), (1, gD)):
        assert np.abs(g).max() > 1e-3
        assert gc.check_jacobian(lambda v: terms(v, k), g, z, tol=1e-8).ok

    def grads(v, k):
        Y = X.copy()
        Y[[0, 1, 2, 3]] = v.reshape(4, 3)
        return lips._terms(Y, rows[:1], A[:1], 1)[2 + k][0]

    for k, h in ((0, hN[0]), (1, hD[0])):
        res = gc.check_jacobian(lambda v: grads(v, k), h, z, tol=1e-7)
        assert res.ok, str(res)


@pytest.fixture(scope="module")
def smooth_sim(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    return lambda: qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, tiny, lips="smooth"))


def test_smooth_contact_answer_does_not_depend_on_the_previous_solve(smooth_sim):
    # with pairs, the pairs a solve ends with (and so its answer) can depend on the solve before;
    # without pairs the energy is one function of X and the same controls give the same answer
    fresh, used = smooth_sim(), smooth_sim()
    r = fresh.rig
    b, j = r.weights(AU24=1.0), np.zeros(6)
    used.solve(r.weights(), np.array([-0.04, 0, 0, 0, 0, 0]), tol=1e-9)  # the clench first
    a, c = fresh.solve(b, j, tol=1e-10), used.solve(b, j, tol=1e-10)
    assert a.converged and c.converged
    lips = fresh.problem.collisions.lips
    assert len(lips.active(a.X)[0]) >= 3  # the lips are pressed together
    assert np.abs(a.X - c.X).max() < 1e-8


def test_default_contacts_names_the_lip_kinds(tiny):
    a = anatomy.Anatomy.from_model(tiny)
    assert isinstance(qs.default_contacts(a, tiny, lips="smooth").lips, col.SmoothLipContact)
    with pytest.raises(ValueError, match="'pairs', 'smooth' or 'barrier'"):
        qs.default_contacts(a, tiny, lips="closest")
    with pytest.raises(ValueError, match="fade"):
        col.SmoothLipContact(np.zeros((0, 3), int), np.zeros((0, 3), int), a.X, radius=1.0, fade=(0.3, 0.1))
