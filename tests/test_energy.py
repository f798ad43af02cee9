"""The energy-term protocol (reference.energy): the frozen inputs, a pattern of several stencils,
the problem as the plain sum of its terms, and a new term written as one class that the solve and
the sensitivities take without being told of it."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from reference import anatomy, rig
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference import sensitivities as sens
from reference.energy import EnergyTerm, Inputs, element_matrix
from reference.errors import InputError
from reference.geometry import ElementBlockPattern, vertex_dofs
from reference.rig import jaw_transform, jaw_transform_derivative


class JawSpring(EnergyTerm):
    """A term written for this test: each of ``vertices`` tied by a spring of stiffness ``k`` to
    its rest position carried by the jaw, ``E = k/2 sum_v |x_v - T(j) x0_v|^2``.  It has a fixed
    stencil (its vertices) and reads the jaw, so it goes through the problem's pattern and through
    the sensitivities' jaw columns."""

    def __init__(self, vertices, rest, pivot, k):
        self.vertices, self.x0, self.pivot, self.k = np.asarray(vertices), np.asarray(rest)[vertices], pivot, k
        self.stencil = self.vertices[:, None]

    def _target(self, j):
        R, t = jaw_transform(j, self.pivot)
        return self.x0 @ R.T + t

    def energy(self, X, q):
        r = X[self.vertices] - self._target(q.j)
        return 0.5 * self.k * float(np.sum(r * r))

    def forces(self, X, q):
        f = np.zeros_like(X)
        f[self.vertices] = -self.k * (X[self.vertices] - self._target(q.j))
        return f

    def hessian(self, X, q, psd=False):
        return np.broadcast_to(self.k * np.eye(3)[None, :, :, None, None], (len(self.vertices), 3, 3, 1, 1))

    def force_derivatives(self, X, q):
        dR, dt = jaw_transform_derivative(q.j, self.pivot)  # (6, 3, 3), (6, 3)
        dtarget = np.einsum("kab,nb->nak", dR, self.x0) + dt.T[None]  # (n, 3, 6)
        out = np.zeros((X.size, 6))
        out[vertex_dofs(self.vertices)] = self.k * dtarget.reshape(-1, 6)
        return {"j": out}


@pytest.fixture(scope="module")
def tied(tiny):
    """The tiny face with its chin's skin tied to the jaw by JawSpring, smiling, the jaw open."""
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    skin = a.X[:a.n_skin]
    chin = np.flatnonzero((skin[:, 1] < np.quantile(skin[:, 1], 0.15)) & (skin[:, 2] > np.median(skin[:, 2])))
    spring = JawSpring(chin, a.X, a.jaw_pivot, 5.0)
    sim = qs.MuscleSimulation(a, r, collisions=spring)
    b, j = r.weights(AU12_L=0.7, AU12_R=0.7), np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.02])
    res = sim.solve(b, j, tol=1e-11)
    return sim, spring, b, j, res


def test_inputs_are_frozen_copies():
    a = np.array([0.1, 0.2])
    q = Inputs(a=a, j=np.zeros(6))
    a[0] = 0.9  # the caller's array changes; the record does not
    assert q.a[0] == 0.1
    with pytest.raises(ValueError):
        q.a[1] = 0.5  # read-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        q.j = np.ones(6)
    with pytest.raises(InputError, match="Inputs.j"):
        Inputs(j=np.zeros(5))
    with pytest.raises(InputError, match="Inputs.a"):
        Inputs(a=[np.nan])


def test_a_pattern_of_several_stencils_sums_their_blocks():
    rng = np.random.default_rng(0)
    tets, singles = rng.integers(0, 9, (6, 4)), rng.integers(0, 9, (5, 1))
    vt, vs = rng.standard_normal((6, 3, 3, 4, 4)), rng.standard_normal((5, 3, 3, 1, 1))
    pattern = ElementBlockPattern([tets, singles], 9)
    got = pattern.matrix([vt, vs]).toarray()
    ref = (element_matrix(tets, vt, 9) + element_matrix(singles, vs, 9)).toarray()
    assert np.abs(ref).max() > 0.1 and np.abs(got - ref).max() < 1e-13
    one = ElementBlockPattern(tets, 9).matrix(vt).toarray()
    assert np.abs(one - element_matrix(tets, vt, 9).toarray()).max() < 1e-13
    with pytest.raises(InputError, match="2 element array"):
        pattern.matrix([vt])


def test_the_problem_is_the_sum_of_its_terms(tiny):
    """Energy, forces, Hessian and input derivatives of the problem equal the sums of its terms'
    own, at a state where every term (flesh, tracks, the lips' barrier) is active."""
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    sim = qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, tiny))
    b, j = r.weights(AU24=2.0, AU17=1.0), np.array([0.02, 0, 0, 0, 0, 0])
    res = sim.solve(b, j)
    q, X, prob = sim.inputs(b, j), res.X, sim.problem
    terms = prob.terms
    assert [type(t).__name__ for t in terms] == ["FleshTerm", "TrackTerm", "Contacts"]
    assert all(t.energy(X, q) != 0 for t in terms)  # each term is exercised
    assert abs(prob.energy(X, q) - sum(t.energy(X, q) for t in terms)) < 1e-12 * abs(prob.energy(X, q))
    assert np.abs(prob.forces(X, q) - sum(t.forces(X, q) for t in terms)).max() < 1e-10
    for psd in (False, True):
        H = prob.hessian(X, q, psd)
        ref = sum(t.hessian_matrix(X, q, psd) for t in terms)
        assert abs(H - ref).max() < 1e-9 * abs(ref).max()
    assert abs(terms[2].hessian_matrix(X, q)).max() > 1.0  # the barrier's block is in the sum
    d = prob.force_derivatives(X, q)
    assert set(d) == {"a", "M", "j"}  # the flesh reads a, the tracks M, the lower teeth j
    assert np.abs(d["a"] - sim.fvm.active_forces(X)).max() == 0
    assert abs(d["M"] - sim.tracks.force_target_jacobian()).max() == 0


def test_asking_for_the_inputs_changes_nothing(tiny):
    """A term reads the jaw from the inputs it is given: asking the simulation for the inputs of
    another pose (as a derivative object does) does not move its teeth."""
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    contacts = qs.default_contacts(a, tiny)
    sim = qs.MuscleSimulation(a, r, collisions=contacts)
    q = sim.inputs(np.zeros(r.n_shapes), np.array([0.2, 0, 0, 0, 0, 0]))
    X = a.X.copy()
    X[a.constrained] = q.X_C
    before = sim.problem.energy(X, q)
    sim.inputs(np.zeros(r.n_shapes), np.array([-0.1, 0, 0, 0, 0, 0]))
    assert sim.problem.energy(X, q) == before
    lower = contacts.barrier.positions(X, q.j)[contacts.barrier.bone == 1]
    assert np.abs(lower - contacts.barrier.positions(X, np.zeros(6))[contacts.barrier.bone == 1]).max() > 0.01


def test_a_new_term_has_exact_derivatives(tied):
    sim, spring, b, j, res = tied
    q = sim.inputs(b, j)
    X = res.X + 0.01 * np.random.default_rng(1).standard_normal(res.X.shape)
    assert spring.energy(X, q) > 0
    r1 = gc.check_jacobian(lambda x: spring.energy(x.reshape(-1, 3), q), -spring.forces(X, q).reshape(1, -1),
                           X.reshape(-1))
    r2 = gc.check_jacobian(lambda x: spring.forces(x.reshape(-1, 3), q).reshape(-1),
                           -spring.hessian_matrix(X, q).toarray(), X.reshape(-1))
    r3 = gc.check_jacobian(lambda jj: spring.forces(X, Inputs(j=jj)).reshape(-1), spring.force_derivatives(X, q)["j"],
                           j)
    assert r1.ok and r2.ok and r3.ok, (r1, r2, r3)


def test_the_solve_and_the_sensitivities_take_a_new_term(tied, monkeypatch):
    """The problem builds the new term's stencil into its pattern, the solve balances it, and the
    jaw columns of dX/dp carry its df/dj, checked against full solves; without that df/dj they
    are wrong (the term matters)."""
    sim, spring, b, j, res = tied
    q = sim.inputs(b, j)
    U = sim.problem.free_dofs
    assert spring in sim.problem.terms and sim.problem._pattern is not None
    assert np.abs(spring.forces(res.X, q).reshape(-1)[U]).max() > 0.01  # the springs pull at the answer
    assert np.abs(sim.problem.forces(res.X, q).reshape(-1)[U]).max() <= 1e-11
    K = sim.rig.n_shapes
    D = sens.Sensitivity(sim, res, b, j).dX_dp()
    h, fd = 1e-6, {}
    for k in (K, K + 5):
        dp = np.zeros(K + 6)
        dp[k] = h
        plus = sim.solve(b, j + dp[K:], X0=res.X, tol=1e-11).X
        minus = sim.solve(b, j - dp[K:], X0=res.X, tol=1e-11).X
        fd[k] = (plus - minus).reshape(-1) / (2 * h)
        err = np.abs(fd[k] - D[:, k]).max() / np.abs(D[:, k]).max()
        assert err < 1e-5, f"jaw parameter {k - K}: relative error {err:.2e}"
    monkeypatch.setattr(JawSpring, "force_derivatives", lambda self, X, q: {})
    wrong = sens.Sensitivity(sim, dataclasses.replace(res, factorisation=None, hessian=None), b, j).dX_dp()
    assert np.abs(wrong[:, K + 5] - fd[K + 5]).max() > 1e-2 * np.abs(fd[K + 5]).max()


def test_a_term_outside_the_protocol_is_refused(tiny):
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    with pytest.raises(InputError, match="EnergyTerm"):
        qs.MuscleSimulation(a, r, collisions=object())
    with pytest.raises(InputError, match="EnergyTerm"):
        qs.QuasistaticProblem([sp.eye(3)], [], a.X)
