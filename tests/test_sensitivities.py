"""Sec. 7: dX/dp of the converged simulation, forward and adjoint, against full Newton solves."""

import dataclasses

import numpy as np
import pytest

from reference import anatomy, rig
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference import sensitivities as sens
from reference.energy import Inputs


@pytest.fixture(scope="module")
def state(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    contacts = qs.default_contacts(a, tiny)
    sim = qs.MuscleSimulation(a, r, collisions=contacts)
    # a non-trivial state: smiling, puckering, lips pressed (in contact), jaw a little off rest
    # and pushed forward
    b = r.weights(AU12_L=0.6, AU24=2.0, AU17=1.0, AU18=0.3)
    j = np.array([0.02, 0.01, -0.01, 0.02, -0.01, 0.25])
    res = sim.solve(b, j, tol=1e-11)
    return sim, b, j, res, sens.Sensitivity(sim, res, b, j)


def solve_X(sim, b, j, X0):
    return sim.solve(b, j, X0=X0, tol=1e-11).X.reshape(-1)


def test_the_state_is_not_trivial(state):
    sim, b, j, res, S = state
    barrier = sim.contacts.barrier
    q = sim.inputs(b, j)
    assert barrier.energy(res.X, q) > 0 and barrier.min_distance(res.X, j) < 0.5 * barrier.dhat  # lips in contact
    a = sim.muscles.activations(b, j)
    assert np.sum(a > 0.05) >= 4  # muscles active
    assert np.abs(sim.tracks.forces(res.X, q.M)).max() > 0.1  # tracks pulling
    # (the teeth, which move with the jaw, stay clear of the tiny face's lips here: their df/dj is
    # exercised by test_the_jaw_columns_through_teeth_that_move_with_the_jaw)


def test_dX_dp_against_full_solves(state):
    sim, b, j, res, S = state
    K = sim.rig.n_shapes
    D = S.dX_dp()
    assert D.shape == (3 * len(res.X), K + 6)
    h = 5e-6  # the barrier is curved on the scale of the lips' gap (hundredths of a mm): keep well inside it
    names = sim.rig.names
    for k in [names.index("AU12_L"), names.index("AU24"), names.index("AU18")] + list(range(K, K + 6)):
        dp = np.zeros(K + 6)
        dp[k] = h
        fd = (solve_X(sim, b + dp[:K], j + dp[K:], res.X) - solve_X(sim, b - dp[:K], j - dp[K:], res.X)) / (2 * h)
        err = np.abs(fd - D[:, k]).max() / np.abs(D[:, k]).max()
        assert err < 1e-6, f"control {k}: relative error {err:.2e}"


def test_dX_da_against_full_solves(state):
    # the equilibrium's response to one muscle's activation, against solves with extra activation
    sim, b, j, res, S = state
    D = S.dX_da()
    a = sim.muscles.activations(b, j)
    h = 1e-5
    inside = np.flatnonzero((a > 10 * h) & (a < 1 - 10 * h))  # where a +- h is not clipped to [0, 1]
    assert len(inside) >= 3
    for m in inside[:3]:
        e = np.zeros(len(a))
        e[m] = h
        plus = sim.solve(b, j, X0=res.X, tol=1e-11, extra_activation=e).X.reshape(-1)
        minus = sim.solve(b, j, X0=res.X, tol=1e-11, extra_activation=-e).X.reshape(-1)
        fd = (plus - minus) / (2 * h)
        assert np.abs(D[:, m]).max() > 1e-3  # the muscle moves the flesh: the test can see a wrong column
        err = np.abs(fd - D[:, m]).max() / np.abs(D[:, m]).max()
        assert err < 1e-6, f"muscle {m}: relative error {err:.2e}"
    C = (3 * sim.problem.constrained[:, None] + np.arange(3)).reshape(-1)
    assert not D[C].any()  # the bones do not move


def test_taylor_order_two(state):
    sim, b, j, res, S = state
    K = sim.rig.n_shapes
    p = np.concatenate([b, j])
    dp = np.random.default_rng(0).uniform(-1, 1, K + 6) * np.concatenate([np.full(K, 0.5), [0.05] * 3, [0.05] * 3])
    out = gc.taylor_test(lambda q: solve_X(sim, q[:K], q[K:], res.X), None, p, dx=dp, eps0=2e-3, n=5,
                         jvp=lambda q, d: S.jvp(d))
    assert abs(out.order - 2) < 0.1, str(out)


def test_forward_and_adjoint_agree(state):
    sim, b, j, res, S = state
    rng = np.random.default_rng(1)
    c = rng.standard_normal(res.X.size)  # phi(X) = c . X
    v = rng.standard_normal(S.n_controls)
    lam = S.adjoint_state(c)
    lhs = lam @ (S.force_derivative() @ v) + c[S.C] @ (S.dXC_dp() @ v)
    rhs = c @ (S.dX_dp() @ v)
    assert lhs == pytest.approx(rhs, rel=1e-10)
    np.testing.assert_allclose(S.adjoint(c), S.dX_dp().T @ c, rtol=1e-9, atol=1e-9)


def test_unconverged_state_is_refused(state):
    sim, b, j, _, _ = state
    bad = sim.solve(b * 1.5, j, max_iter=1, raise_on_failure=False)
    assert not bad.converged
    with pytest.raises(qs.NotConvergedError):
        sens.Sensitivity(sim, bad, b * 1.5, j)


def test_kept_factorisation_gives_the_same_derivatives(state):
    sim, b, j, res, S = state
    kept = sim.solve(b, j, X0=res.X, tol=1e-11, keep_factorisation=True)
    assert kept.factorisation is not None
    S2 = sens.Sensitivity(sim, kept, b, j)
    assert S2.solver is kept.factorisation
    fresh = sens.Sensitivity(sim, dataclasses.replace(kept, factorisation=None, hessian=None), b, j)
    assert fresh.solver is not kept.factorisation
    np.testing.assert_allclose(S2.dX_dp(), fresh.dX_dp(), rtol=1e-9, atol=1e-12)


def test_kept_factorisation_is_the_last_newton_one_refined(state):
    """A solve that takes Newton steps keeps its last factorisation, refined to the exact matrix
    at the answer for the adjoint's one column (no new factorisation); the K + 6 columns of
    dX/dp get a factorisation of their own; both are those of a fresh factorisation."""
    from reference.linalg import RefinedSolver

    sim, b, j, res, S = state
    kept = sim.solve(b, j, tol=1e-11, keep_factorisation=True)  # from the rig's warm start
    assert kept.iterations > 1
    assert isinstance(kept.factorisation, RefinedSolver)
    S2 = sens.Sensitivity(sim, kept, b, j)
    fresh = sens.Sensitivity(sim, dataclasses.replace(kept, factorisation=None, hessian=None), b, j)
    c = np.random.default_rng(3).standard_normal(kept.X.size)
    np.testing.assert_allclose(S2.adjoint(c), fresh.adjoint(c), rtol=1e-9, atol=1e-12)
    assert not kept.factorisation.refactorised and kept.factorisation.sweeps <= 4
    np.testing.assert_allclose(S2.dX_dp(), fresh.dX_dp(), rtol=1e-9, atol=1e-12)
    assert kept.factorisation.refactorised


def test_taylor_order_two_in_the_jaw_alone(state):
    """dX/dj by itself (the rig's jaw, the bones and the teeth moving with it): the remainder of
    the first-order model falls as h^2, and as h with the jaw columns' sign slipped."""
    sim, b, j, res, S = state
    K = sim.rig.n_shapes
    dj = np.array([0.04, -0.02, 0.03, 0.02, 0.01, -0.03])
    D = S.dX_dp()[:, K:]
    assert np.abs(D @ dj).max() > 1e-3  # the jaw moves the flesh
    out = gc.taylor_test(lambda q: solve_X(sim, b, q, res.X), D, j, dx=dj, eps0=2e-3, n=4)
    assert abs(out.order - 2) < 0.1, str(out)
    wrong = gc.taylor_test(lambda q: solve_X(sim, b, q, res.X), -D, j, dx=dj, eps0=2e-3, n=4)
    assert abs(wrong.order - 1) < 0.1, str(wrong)


def test_derivatives_do_not_depend_on_what_was_solved_since(state):
    """The derivatives at a result are a function of that result: solving another pose in between
    (the lips apart, the jaw open) changes nothing."""
    sim, b, j, res, S = state
    before = sens.Sensitivity(sim, dataclasses.replace(res, factorisation=None, hessian=None), b, j).dX_dp()
    sim.solve(sim.rig.weights(AU12_L=1.0, AU12_R=1.0), np.array([0.2, 0, 0, 0, 0, 0]), tol=1e-9)
    after = sens.Sensitivity(sim, dataclasses.replace(res, factorisation=None, hessian=None), b, j).dX_dp()
    assert np.abs(after - before).max() <= 1e-9 * np.abs(before).max()


def test_dX_dp_in_blocks_is_the_same(state):
    """The right-hand sides solved a few columns at a time (for memory) give the same dX/dp, to
    round-off: a direct solver's blocked kernels may round differently for another number of
    right-hand sides (MKL 2026.2's PARDISO: one entry of 1e5 off by 1e-14, 1.5e-11 of itself), so
    the tolerance is relative to the largest entry, far below what a misplaced block would give."""
    sim, b, j, res, S = state
    whole = S.dX_dp()
    assert S.n_controls > 7
    np.testing.assert_allclose(S.dX_dp(block=7), whole, rtol=1e-10, atol=1e-12 * np.abs(whole).max())


def test_taylor_order_two_with_a_skin_layer(state):
    # the whole chain with a skin layer 10 times stiffer (a factor per tet in the flesh's energy)
    sim, b, j, res, _ = state
    layered = qs.MuscleSimulation(sim.anatomy, sim.rig, qs.SimulationOptions(skin_stiffness=10.0, skin_thickness=0.3),
                                  collisions=sim.contacts)
    s = layered.fvm.stiffness
    assert 0.1 * len(s) < (s == 10.0).sum() < 0.9 * len(s)  # a layer, not all or nothing
    depth = sim.anatomy.skin_depth()
    assert depth[s == 10.0].max() < 0.3 <= depth[s == 1.0].min()
    r2 = layered.solve(b, j, X0=res.X, tol=1e-11)
    assert np.abs(r2.X - res.X).max() > 1e-2  # the layer changes the answer
    S2 = sens.Sensitivity(layered, r2, b, j)
    K = sim.rig.n_shapes
    dp = np.random.default_rng(4).uniform(-1, 1, K + 6) * np.concatenate([np.full(K, 0.5), [0.05] * 6])
    out = gc.taylor_test(lambda q: solve_X(layered, q[:K], q[K:], r2.X), None, np.concatenate([b, j]), dx=dp,
                         eps0=2e-3, n=5, jvp=lambda q, d: S2.jvp(d))
    assert abs(out.order - 2) < 0.1, str(out)


def test_jaw_columns_with_bone_vertices_carried_by_both_bones(tiny):
    """dX/dj through bone vertices whose motion is a blend of the two bones' (the volumetric
    flesh's hung band): every constrained vertex given a jaw share of 0.25 or 0.75 instead of 0
    or 1, the whole chain's jaw columns against central differences of full solves."""
    r = rig.Rig.from_model(tiny)
    a0 = anatomy.Anatomy.from_model(tiny)
    a = dataclasses.replace(a0, bone=0.25 + 0.5 * a0.bone)
    sim = qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, tiny))
    b, j = r.weights(AU12_L=0.5, AU24=1.0), np.array([0.1, 0.01, -0.01, 0.02, -0.01, 0.1])
    res = sim.solve(b, j, tol=1e-11)
    np.testing.assert_allclose(res.X[a.constrained], a.constrained_positions(j), atol=1e-12)
    cranium = a0.bone == 0
    assert np.linalg.norm(res.X[a.constrained[cranium]] - a.X[a.constrained[cranium]], axis=1).min() > 1e-3
    D = sens.Sensitivity(sim, res, b, j).dX_dp()[:, r.n_shapes:]
    h = 1e-5
    for k in (0, 3, 5):
        dj = np.zeros(6)
        dj[k] = h
        fd = (solve_X(sim, b, j + dj, res.X) - solve_X(sim, b, j - dj, res.X)) / (2 * h)
        assert np.abs(D[:, k]).max() > 1e-2
        err = np.abs(fd - D[:, k]).max() / np.abs(D[:, k]).max()
        assert err < 1e-6, f"jaw dof {k}: relative error {err:.2e}"


@pytest.fixture(scope="module")
def on_the_teeth(tiny):
    """The lower lip pressed on a rigid plate carried by the jaw (a stand-in for the lower teeth,
    just behind the lip's front facets): the barrier's obstacle moves with ``j``, so the jaw's
    columns of dX/dp carry its ``df/dj``."""
    from reference import collisions as col
    from reference.contact import BarrierContact, Obstacle

    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    up, lo = (col.lip_triangles(tiny.triangles, tiny.groups[g]) for g in ("lip_upper", "lip_lower"))
    X = a.X
    n = np.cross(X[lo[:, 1]] - X[lo[:, 0]], X[lo[:, 2]] - X[lo[:, 0]])
    front = lo[n[:, 2] > 0.7 * np.linalg.norm(n, axis=1)]
    used = np.unique(front)
    local = np.full(len(X), -1)
    local[used] = np.arange(len(used))
    plate = Obstacle(X[used] - [0.0, 0.0, 0.06], local[front], 1, "a plate behind the lower lip")
    barrier = BarrierContact((up, lo), len(X), X, [plate], a.jaw_pivot)
    assert barrier.crossings(X, Inputs()) == 0 and barrier.energy(X, Inputs()) == 0  # at rest: clear of it
    sim = qs.MuscleSimulation(a, r, collisions=col.Contacts(barrier))
    b, j = r.weights(AU24=1.0, AU17=0.5), np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05])
    res = sim.solve(b, j, tol=1e-11)
    return sim, b, j, res, barrier


def test_the_jaw_columns_through_teeth_that_move_with_the_jaw(on_the_teeth, monkeypatch):
    from reference.contact import BarrierContact

    sim, b, j, res, barrier = on_the_teeth
    U = sim.problem.free_dofs
    assert np.abs(barrier.jaw_force_derivative(res.X, j)[U]).max() > 100.0  # the plate pushes, and moves with j
    K = sim.rig.n_shapes
    D = sens.Sensitivity(sim, res, b, j).dX_dp()
    h = 1e-6
    fd = {}
    for k in (K, K + 5):  # the jaw's opening and its slide forward
        dp = np.zeros(K + 6)
        dp[k] = h
        fd[k] = (solve_X(sim, b, j + dp[K:], res.X) - solve_X(sim, b, j - dp[K:], res.X)) / (2 * h)
        err = np.abs(fd[k] - D[:, k]).max() / np.abs(D[:, k]).max()
        assert err < 1e-5, f"jaw parameter {k - K}: relative error {err:.2e}"
    # the mutation that shows the term matters: without the obstacle's df/dj the forward slide is wrong
    monkeypatch.setattr(BarrierContact, "jaw_force_derivative", lambda self, X, j: np.zeros((3 * len(X), 6)))
    bare = dataclasses.replace(res, factorisation=None, hessian=None)
    wrong = sens.Sensitivity(sim, bare, b, j).dX_dp()[:, K + 5]
    assert np.abs(wrong - fd[K + 5]).max() > 1e-2 * np.abs(fd[K + 5]).max()
