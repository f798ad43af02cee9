"""The skin as a thin plate (reference.bending): the Laplacian, the energy's invariance to the bones'
motion, its derivatives against finite differences at the term and in the solve, bad inputs."""

import numpy as np
import pytest

from reference import anatomy, rig
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference.bending import SkinBending, cotangent_laplacian
from reference.energy import Inputs
from reference.errors import InputError


@pytest.fixture(scope="module")
def setup(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    term = SkinBending(a.X[:a.n_skin], a.skin_triangles(), 0.5, len(a.X), r.jaw_weights, r.jaw_pivot)
    return r, a, term


def bent(a, seed=0):
    """Flesh whose skin is bent at the scale of its edges (and the rest of it moved too)."""
    rng = np.random.default_rng(seed)
    return a.X + 0.02 * rng.standard_normal(a.X.shape)


def test_the_laplacian_is_libigls():
    igl = pytest.importorskip("igl")
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 5))
    x = np.c_[u.ravel(), v.ravel(), 0.2 * np.sin(3 * u.ravel()) * v.ravel()] + 0.01 * rng.standard_normal((30, 3))
    tri = np.array([[i * 6 + k, i * 6 + k + 1, (i + 1) * 6 + k] for i in range(4) for k in range(5)]
                   + [[i * 6 + k + 1, (i + 1) * 6 + k + 1, (i + 1) * 6 + k] for i in range(4) for k in range(5)])
    L, area = cotangent_laplacian(x, tri)
    np.testing.assert_allclose(L.toarray(), igl.cotmatrix(x, tri).toarray(), atol=1e-12)
    M = igl.massmatrix(x, tri, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    np.testing.assert_allclose(area, M.diagonal(), rtol=1e-12)


def test_the_laplacian_of_a_linear_function_vanishes_inside_a_flat_mesh():
    # independent of any engine: the cotangent weights reproduce linear functions on a plane
    rng = np.random.default_rng(1)
    u, v = np.meshgrid(np.linspace(0, 1, 7), np.linspace(0, 1, 7))
    x = np.c_[u.ravel(), v.ravel(), np.zeros(49)]
    inner = (np.abs(x[:, :2] - 0.5) < 0.45).all(axis=1)
    x[inner, :2] += 0.015 * rng.standard_normal((inner.sum(), 2))  # small enough that no triangle flips
    tri = np.array([[i * 7 + k, i * 7 + k + 1, (i + 1) * 7 + k] for i in range(6) for k in range(6)]
                   + [[i * 7 + k + 1, (i + 1) * 7 + k + 1, (i + 1) * 7 + k] for i in range(6) for k in range(6)])
    L, _ = cotangent_laplacian(x, tri)
    f = x @ np.array([0.3, -1.2, 0.0]) + 0.7
    assert np.abs((L @ f)[inner]).max() < 1e-12
    assert np.abs(L @ f).max() > 1e-3  # the boundary rows are one-sided: the check can fail
    np.testing.assert_allclose(L @ np.ones(49), 0.0, atol=1e-12)


def test_the_bones_motion_costs_nothing_and_bending_does(setup):
    r, a, term = setup
    for j in (np.zeros(6), np.array([0.2, 0.05, -0.03, 0.01, -0.02, 0.04])):
        q = Inputs(j=j)
        X = a.X.copy()
        X[:a.n_skin] = term.reference(j)
        assert abs(term.energy(X, q)) < 1e-12
        assert np.abs(term.forces(X, q)).max() < 1e-9
        np.testing.assert_allclose(term.reference(j), r.evaluate(np.zeros(r.n_shapes), j), atol=1e-12)
    assert term.energy(X, Inputs()) > 1e-3  # the jaw in q moved the plate's reference: at j = 0 this skin bends
    X[: a.n_skin] += 0.3  # a translation of the whole skin: still no bending
    assert abs(term.energy(X, q)) < 1e-10
    assert term.energy(bent(a), q) > 1e-3


def test_forces_hessian_and_jaw_derivative_against_finite_differences(setup):
    r, a, term = setup
    j0 = np.array([0.1, 0.02, -0.03, 0.01, 0.02, -0.01])
    q0 = Inputs(j=j0)
    X = bent(a, 2)
    f = term.forces(X, q0)
    assert np.abs(f[: a.n_skin]).max() > 1.0 and np.all(f[a.n_skin:] == 0)  # the term acts, on the skin only
    res = gc.check_jacobian(lambda x: term.energy(x.reshape(-1, 3), q0), -f.reshape(1, -1), X.reshape(-1), tol=1e-7)
    assert res.ok, str(res)
    H = term.hessian(X, q0)
    res = gc.check_jacobian(lambda x: term.forces(x.reshape(-1, 3), q0).reshape(-1), -H, X.reshape(-1), tol=1e-7,
                            directions=np.random.default_rng(3).standard_normal((4, X.size)))
    assert res.ok, str(res)
    eig = np.linalg.eigvalsh(term.K.toarray())
    assert eig.min() > -1e-9 * eig.max()  # positive semi-definite: Newton's matrix stays so

    def fj(j):
        return term.forces(X, Inputs(j=j)).reshape(-1)

    assert term.energy(X, q0) != term.energy(X, Inputs())  # the jaw in q moves the plate's reference
    J = term.jaw_force_derivative(X, j0)
    assert np.abs(J).max() > 1.0
    res = gc.check_jacobian(fj, J, j0, tol=1e-7)
    assert res.ok, str(res)
    np.testing.assert_array_equal(term.force_derivatives(X, q0)["j"], J)


def test_bad_inputs_are_refused(setup):
    r, a, _ = setup
    V, tri = a.n_skin, a.skin_triangles()
    for D in (-1.0, 0.0, float("nan"), "1"):
        with pytest.raises(InputError, match="skin bending stiffness"):
            SkinBending(a.X[:V], tri, D, len(a.X), r.jaw_weights, r.jaw_pivot)
    with pytest.raises(InputError, match="n_vertices"):
        SkinBending(a.X[:V], tri, 1.0, V - 1, r.jaw_weights, r.jaw_pivot)
    with pytest.raises(InputError, match="jaw_weights"):
        SkinBending(a.X[:V], tri, 1.0, len(a.X), r.jaw_weights[:-1], r.jaw_pivot)
    flat = a.X[:V].copy()
    flat[tri[0, 2]] = 0.5 * (flat[tri[0, 0]] + flat[tri[0, 1]])  # the first triangle collapsed to a segment
    with pytest.raises(InputError, match="zero area"):
        cotangent_laplacian(flat, tri)
    with pytest.raises(InputError, match="triangles"):
        cotangent_laplacian(a.X[:V], tri + V)
    with pytest.raises(InputError, match="skin_bending"):
        qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=-0.1))
    term = SkinBending(a.X[:V], tri, 1.0, len(a.X), r.jaw_weights, r.jaw_pivot)
    with pytest.raises(InputError, match="X: expected shape"):
        term.energy(a.X[:V], Inputs())


@pytest.fixture(scope="module")
def smile(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    b = r.weights(AU12_L=0.8, AU12_R=0.8, AU26=0.4)
    j = np.array([0.08, 0.01, 0.0, 0.0, 0.0, 0.05])
    return r, a, b, j


def test_a_plate_smooths_the_simulated_skin(smile):
    """The plate's answer: the skin's bending energy is lower, the solve converges, and with the
    bones' motion alone nothing changes (the rest is an equilibrium)."""
    r, a, b, j = smile
    plain = qs.MuscleSimulation(a, r)
    plate = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=0.3))
    term = plate.contacts.terms[-1]
    assert isinstance(term, SkinBending) and plain.contacts is None
    X0 = plain.solve(b, j).X
    X1 = plate.solve(b, j).X
    q = Inputs(j=j)
    assert term.energy(X1, q) < 0.8 * term.energy(X0, q)
    still = plate.solve(np.zeros(r.n_shapes), np.zeros(6))
    assert np.abs(still.X - a.X).max() < 1e-6 and still.iterations == 0


def test_a_simulation_has_one_plate_whatever_contacts_it_is_given(smile, tiny):
    r, a, _, _ = smile
    contacts = qs.default_contacts(a, tiny)
    plated = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=0.3), collisions=contacts)
    again = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=1.0), collisions=plated.contacts)
    plates = [t for t in again.contacts.terms if isinstance(t, SkinBending)]
    assert len(plates) == 1 and plates[0].D == 1.0 and again.contacts.barrier is contacts.barrier
    bare = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=0.0), collisions=plated.contacts)
    assert not any(isinstance(t, SkinBending) for t in bare.contacts.terms)
    assert len(bare.contacts.terms) == len(contacts.terms)
    assert qs.MuscleSimulation(a, r, collisions=contacts).contacts is contacts  # untouched
    only = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=0.3))
    assert qs.MuscleSimulation(a, r, collisions=only.contacts).contacts is None


def test_taylor_order_two_with_the_plate(smile, tiny):
    # the whole chain, dX/dp, with the plate on the skin and the lips' contact: the jaw moves
    # the plate's reference (df/dj of the plate acts)
    from reference import sensitivities as sens

    r, a, b, j = smile
    sim = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=0.3), collisions=qs.default_contacts(a, tiny))
    res = sim.solve(b, j, tol=1e-11)
    plate = sim.contacts.terms[-1]
    assert np.abs(plate.jaw_force_derivative(res.X, j)[sim.problem.free_dofs]).max() > 0.1
    S = sens.Sensitivity(sim, res, b, j)
    K = r.n_shapes
    dp = np.random.default_rng(5).uniform(-1, 1, K + 6) * np.concatenate([np.full(K, 0.5), [0.05] * 6])
    out = gc.taylor_test(lambda q: sim.solve(q[:K], q[K:], X0=res.X, tol=1e-11).X.reshape(-1), None,
                         np.concatenate([b, j]), dx=dp, eps0=2e-3, n=5, jvp=lambda q, d: S.jvp(d))
    assert abs(out.order - 2) < 0.1, str(out)
