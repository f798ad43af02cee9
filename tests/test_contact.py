"""Contact that cannot cross (reference.contact): IPC's barrier between the lips' and the teeth's
surfaces, assembled, by finite differences and against IPC Toolkit; the quasistatic solve with it
(no step crosses, the answer is a function of the inputs) and its derivatives."""

import numpy as np
import pytest

from reference import anatomy, rig
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference import sensitivities as sens
from reference.contact import BarrierContact, Obstacle, stiffness_for
from reference.energy import Inputs

ipctk = pytest.importorskip("ipctk")


def grid(n, z, offset=0, size=1.0):
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), np.full(n * n, z)])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return P, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]) + offset


@pytest.fixture(scope="module")
def sheets():
    """Two sheets of flesh triangles pressed towards each other, and a third on the jaw under them:
    point-triangle and edge-edge pairs between all three, with the jaw ``j`` turned a little."""
    rng = np.random.default_rng(1)
    P1, T1 = grid(6, 0.0)
    P2, T2 = grid(5, 0.5, offset=36)
    rest = np.vstack([P1, P2])
    obstacle = Obstacle(*grid(4, -0.5), bone=1)
    c = BarrierContact([T1, T2], len(rest), rest, [obstacle], pivot=np.array([0.5, 0.5, -2.0]), dhat=0.1)
    X = rest.copy()
    X[36:, 2] -= 0.45
    X[:36, 2] -= 0.38
    X += rng.normal(scale=0.02, size=X.shape)
    return c, X, np.array([0.02, 0.01, 0.0, 0.0, 0.0, 0.05])


def ipc_mesh(c):
    mesh = ipctk.CollisionMesh(np.asfortranarray(c._eps_rest), np.asfortranarray(c.edges, dtype=np.int32),
                               np.asfortranarray(c.faces, dtype=np.int32))
    mesh.can_collide = (ipctk.make_vertex_patches_filter(c.patch.astype(np.int32))
                        & ipctk.make_static_obstacle_filter(c.n_flesh))
    return mesh


def against_ipc_toolkit(c, X, j):
    """(ours, IPC Toolkit's) energy, gradient, Hessian and projected Hessian on the surface, the
    jaw at ``j``."""
    V = c.positions(X, j)
    mesh = ipc_mesh(c)
    collisions = ipctk.NormalCollisions()
    collisions.build(mesh, V, c.dhat)
    B = ipctk.BarrierPotential(c.dhat, c.kappa)
    theirs = (B(collisions, mesh, V), B.gradient(collisions, mesh, V), B.hessian(collisions, mesh, V),
              B.hessian(collisions, mesh, V, ipctk.PSDProjectionMethod.CLAMP))
    ours = (c.energy(X, Inputs(j=j)), c.surface_gradient(X, j).reshape(-1), c.surface_hessian(X, j),
            c.surface_hessian(X, j, psd=True))
    return ours, theirs, len(collisions)


def test_the_sheets_exercise_every_kind_of_pair(sheets):
    c, X, j = sheets
    pt, ee, _, _ = c._pairs(c.positions(X, j))
    assert len(pt) > 20 and len(ee) > 50
    surface_bone = c.bone[c.faces[pt[:, 1], 0]]
    assert (surface_bone == 1).any() and (surface_bone < 0).any()  # against the jaw's sheet and the flesh's
    assert np.abs(c.jaw_force_derivative(X, j)).max() > 0.1


def test_forces_and_hessian_by_differences(sheets):
    c, X, j = sheets
    q = Inputs(j=j)
    x = X.reshape(-1)
    f = c.forces(X, q)
    assert np.abs(f).max() > 1.0
    D = np.random.default_rng(0).normal(size=(12, x.size))  # random directions through every coordinate
    assert gc.check_jacobian(lambda v: c.energy(v.reshape(-1, 3), q), -f.reshape(1, -1), x, tol=1e-7, directions=D)
    H = c.hessian(X, q)
    assert gc.check_jacobian(lambda v: -c.forces(v.reshape(-1, 3), q).reshape(-1), H, x, tol=1e-6, directions=D)
    assert abs(H - H.T).max() <= 1e-10 * abs(H).max()


def test_the_broad_phase_memo_changes_no_result(sheets):
    """The pairs are remembered for the last state only as a function of it: a value asked for
    after another state's is the same as a fresh term's, to the bit, and a moved state finds its
    own pairs (the memo is keyed by the positions themselves, not by the call)."""
    c, X, j = sheets
    q = Inputs(j=j)
    fresh = BarrierContact([c.faces[c.patch[c.faces[:, 0]] == 0], c.faces[c.patch[c.faces[:, 0]] == 1]],
                           c.n_flesh, c._eps_rest[:c.n_flesh], [Obstacle(*grid(4, -0.5), bone=1)],
                           pivot=np.array([0.5, 0.5, -2.0]), dhat=0.1)
    moved = X.copy()
    moved[:36, 2] += 0.3  # the lower sheet lifted off the jaw's: fewer pairs
    for state in (X, moved, X):
        assert c.energy(state, q) == fresh.energy(state, q) and fresh._last is not None
        fresh._last = None  # the fresh one finds its pairs anew every time
    assert np.array_equal(c.forces(X, q), fresh.forces(X, q))
    assert len(c._pairs(c.positions(moved, j))[0]) < len(c._pairs(c.positions(X, j))[0])


def test_the_jaw_derivative_by_differences(sheets):
    c, X, j0 = sheets

    def f(j):
        return c.forces(X, Inputs(j=j)).reshape(-1)

    # the jaw is read from q.j: it moves the lower sheet, and the forces with it
    assert c.energy(X, Inputs(j=j0)) != c.energy(X, Inputs(j=np.zeros(6)))
    D = c.jaw_force_derivative(X, j0)
    assert gc.check_jacobian(f, D, j0, tol=1e-6)
    np.testing.assert_array_equal(c.force_derivatives(X, Inputs(j=j0))["j"], D)


def test_against_ipc_toolkit(sheets):
    c, X, j = sheets
    ours, theirs, n = against_ipc_toolkit(c, X, j)
    assert n > 50 and ours[0] > 0
    assert ours[0] == pytest.approx(theirs[0], rel=1e-12)
    for a, b in zip(ours[1:], theirs[1:]):
        assert abs(a - b).max() <= 1e-12 * abs(b).max()


def test_nearly_parallel_edges_are_mollified():
    # two triangles whose near edges are almost parallel and 0.02 apart: the edge-edge pair's
    # barrier is multiplied by the mollifier, and the derivatives still match differences
    rest = np.array([[0, 0, 0], [1, 0, 0], [0.5, -1, 0], [0.1, 0.02, 0.3], [1.1, 0.02, 0.3], [0.6, 1, 0.3]], float)
    c = BarrierContact([[[0, 1, 2]], [[3, 4, 5]]], 6, rest, dhat=0.05)
    X = rest.copy()
    X[3:, 2] -= 0.295
    X[4] += [0.0, 0.001, 0.0005]
    q = Inputs()
    V = c.positions(X, q.j)
    _, ee, _, _ = c._pairs(V)
    from reference import barrier as bar

    st = c._ee_stencil(ee)
    x = bar.edge_cross(V[st])[0]
    assert (x < bar.mollifier_threshold(c._eps_rest[st])).any()  # a pair in the mollifier's range
    assert gc.check_jacobian(lambda v: c.energy(v.reshape(-1, 3), q), -c.forces(X, q).reshape(1, -1),
                             X.reshape(-1), tol=1e-7)
    assert gc.check_jacobian(lambda v: -c.forces(v.reshape(-1, 3), q).reshape(-1), c.hessian(X, q), X.reshape(-1),
                             tol=1e-6)
    ours, theirs, _ = against_ipc_toolkit(c, X, q.j)
    assert ours[0] == pytest.approx(theirs[0], rel=1e-12)
    assert abs(ours[2] - theirs[2]).max() <= 1e-12 * abs(theirs[2]).max()


def test_the_force_at_half_dhat():
    from reference import barrier as bar

    for dhat in (0.01, 0.05, 0.2):
        k = stiffness_for(dhat, 2.0)
        d = dhat / 2
        assert k * abs(bar.barrier(d * d, dhat * dhat, 1)[1]) * 2 * d == pytest.approx(2.0, rel=1e-12)


def test_a_step_through_the_other_sheet_is_cut(sheets):
    c, X, j = sheets
    q = Inputs(j=j)
    dX = np.zeros_like(X)
    dX[36:, 2] = -0.5  # the upper sheet down through the lower one
    assert c.crossings(X, q) == 0 and c.crossings(X + dX, q) > 0
    alpha = c.max_step(X, dX, q)
    assert 0 < alpha < 1
    assert c.crossings(X + alpha * dX, q) == 0 and np.isfinite(c.energy(X + alpha * dX, q))


def test_bad_arguments_are_refused():
    from reference.errors import InputError

    rest = np.zeros((3, 3))
    with pytest.raises(InputError, match="dhat"):
        BarrierContact([[[0, 1, 2]]], 3, rest, dhat=-1)
    with pytest.raises(InputError, match="force"):
        BarrierContact([[[0, 1, 2]]], 3, rest, force=float("nan"))
    with pytest.raises(InputError, match="rest must have shape"):
        BarrierContact([[[0, 1, 2]]], 4, rest)
    with pytest.raises(InputError, match="outside"):
        BarrierContact([[[0, 1, 5]]], 3, rest)
    with pytest.raises(InputError, match="shares vertices"):
        BarrierContact([[[0, 1, 2]], [[2, 1, 0]]], 3, rest)
    with pytest.raises(InputError, match="bone"):
        Obstacle(rest, [[0, 1, 2]], bone=2)


# ----------------------------------------------------------------------------- on the faces
@pytest.fixture(scope="module")
def barrier_sim(tiny):
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    return qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, tiny))


PRESSED = {"AU24": 1.0}


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_the_rest_shape_is_free_of_contact(name, request):
    model = request.getfixturevalue(name)
    a = anatomy.Anatomy.from_model(model)
    c = qs.default_contacts(a, model).terms[0]
    q = Inputs()
    assert c.crossings(a.X, q) == 0
    assert c.energy(a.X, q) == 0 and not c.forces(a.X, q).any()
    # the lips nearly close at rest: pairs close at rest start pushing closer than dhat
    V = c._eps_rest
    free = BarrierContact.__new__(BarrierContact)
    free.__dict__.update(c.__dict__, rest_fraction=np.inf)
    assert len(free._pairs(V)[0]) > 0  # within dhat at rest ...
    assert free.energy(a.X, q) > 0  # ... which would push the rest shape apart without the rule


def test_the_face_against_ipc_toolkit(barrier_sim):
    """The barrier on a face state (the lips pressed), with every pair at the global dhat (the
    activation rule off) so that IPC Toolkit computes the same function."""
    sim = barrier_sim
    r = sim.rig
    res = sim.solve(r.weights(**PRESSED), np.zeros(6), tol=1e-9)
    c = sim.contacts.terms[0]
    free = BarrierContact.__new__(BarrierContact)
    free.__dict__.update(c.__dict__, rest_fraction=np.inf, _mesh=None)
    ours, theirs, n = against_ipc_toolkit(free, res.X, np.zeros(6))
    assert n > 10 and ours[0] > 0
    assert ours[0] == pytest.approx(theirs[0], rel=1e-11)
    for a, b in zip(ours[1:], theirs[1:]):
        assert abs(a - b).max() <= 1e-11 * abs(b).max()


def test_pressed_lips_do_not_cross(barrier_sim, tiny):
    sim = barrier_sim
    r = sim.rig
    b, j = r.weights(**PRESSED), np.zeros(6)
    c = sim.contacts.terms[0]
    q = Inputs(j=j)
    assert c.crossings(sim.warm_start(b, j), q) > 0  # the rig's own pressed lips cross
    res = sim.solve(b, j, tol=1e-9)
    assert res.converged and res.crossings == 0 and c.crossings(res.X, q) == 0
    assert 0 < res.start_fraction < 1 and "warm start crossed" in res.message
    assert c.energy(res.X, q) > 0 and 0 < c.min_distance(res.X, j) < c.dhat  # in contact, apart


def test_every_accepted_state_is_free_of_crossings(barrier_sim, monkeypatch):
    sim = barrier_sim
    c = sim.contacts.terms[0]
    seen = []
    original = qs.QuasistaticProblem._line_search

    def watched(self, X, E, g, r, p, q):
        step = original(self, X, E, g, r, p, q)
        if step is not None:
            seen.append(c.crossings(step[0], q))
        return step

    monkeypatch.setattr(qs.QuasistaticProblem, "_line_search", watched)
    res = sim.solve(sim.rig.weights(AU24=1.0, AU12_L=0.3), np.zeros(6), tol=1e-9, warm="rig")
    assert res.converged and len(seen) == res.iterations >= 3
    assert max(seen) == 0


def test_the_answer_is_a_function_of_the_inputs(barrier_sim, tiny):
    """A, then B, then A from B's state; a fresh simulation's A; A from a nearby answer: the same
    state to 1e-8 of its size, with the lips pressed."""
    sim = barrier_sim
    r = sim.rig
    A = (r.weights(AU24=1.0, AU12_L=0.3), np.zeros(6))
    B = (r.weights(AU12_L=1.0, AU12_R=0.6, AU26=0.5), np.array([0.05, 0, 0, 0, 0, 0]))
    near = (r.weights(AU24=0.9, AU12_L=0.35), np.zeros(6))
    first = sim.solve(*A, tol=1e-10)
    assert sim.contacts.energy(first.X, Inputs(j=A[1])) > 0  # the lips are in contact at A
    scale = np.abs(first.X).max()
    sim.solve(*B, tol=1e-10, warm="last")
    again = sim.solve(*A, tol=1e-10, warm="last")
    assert np.abs(again.X - first.X).max() <= 1e-8 * scale
    a2, r2 = anatomy.Anatomy.from_model(tiny), rig.Rig.from_model(tiny)
    fresh = qs.MuscleSimulation(a2, r2, collisions=qs.default_contacts(a2, tiny)).solve(*A, tol=1e-10)
    assert np.abs(fresh.X - first.X).max() <= 1e-8 * scale
    sim.solve(*near, tol=1e-10)
    from_near = sim.solve(*A, tol=1e-10, warm="last")
    assert np.abs(from_near.X - first.X).max() <= 1e-8 * scale


def test_a_start_with_no_uncrossed_state_to_begin_from_is_not_started(barrier_sim):
    """Where the warm start crosses, the first state offered that does not cross is the start, and
    after them the rest shape with the bones moved, unless that inverts a tet; where none will do,
    the solve does not start (a result that says so, or NotConvergedError)."""
    sim = barrier_sim
    b = sim.rig.weights(**PRESSED)
    W = sim.warm_start(b, np.zeros(6))  # crosses
    q = sim.inputs(b, np.zeros(6))
    from_rest = sim.problem.solve(q, X0=W, anchor=[lambda: W], tol=1e-9)
    assert from_rest.converged and from_rest.crossings == 0 and 0 < from_rest.start_fraction < 1
    # the jaw opened by 0.2 rad: the rest shape with its bones moved inverts tets, so it will not do
    q = sim.inputs(b, np.array([0.2, 0, 0, 0, 0, 0]))
    res = sim.problem.solve(q, X0=W, anchor=[lambda: W], raise_on_failure=False)
    assert not res.converged and res.iterations == 0 and res.start_fraction == 0.0
    assert "not started" in res.message and "start 0 crosses" in res.message and "inverts" in res.message
    with pytest.raises(qs.NotConvergedError, match="no state to start from"):
        sim.problem.solve(q, X0=W, anchor=[lambda: W])


def test_the_walks_anchor_carries_the_last_answer_by_the_jaw(barrier_sim):
    """A continuation step's anchor: the last answer's skin moved by the rig's jaw from its own
    controls to the step's, the flesh filled behind it; the neutral at the step's jaw after it."""
    sim = barrier_sim
    b0, j0 = sim.rig.weights(AU26=0.3), np.array([0.02, 0, 0, 0, 0, 0])
    j1 = np.array([0.05, 0, 0, 0, 0, 0])
    last = sim.warm_start(b0, j0)
    carried, neutral, rest_skin = sim._anchor(j1, (last, b0, j0))
    n = sim.anatomy.n_skin
    expected = last[:n] + sim.rig.evaluate(b0, j1) - sim.rig.evaluate(b0, j0)
    np.testing.assert_allclose(carried()[:n], expected, atol=1e-12)
    np.testing.assert_allclose(carried(), sim.harmonic_fill(expected, j1), atol=1e-12)
    assert np.abs(carried()[:n] - last[:n]).max() > 1e-3  # the jaw moved the skin
    np.testing.assert_allclose(neutral(), sim.warm_start(np.zeros(sim.rig.n_shapes), j1))
    # last, the rest skin itself with the bones moved to the jaw, filled in: it never crosses
    np.testing.assert_allclose(rest_skin()[:n], sim.anatomy.X[:n], atol=1e-12)
    np.testing.assert_allclose(rest_skin()[sim.anatomy.constrained], sim.anatomy.constrained_positions(j1), atol=1e-12)
    assert len(sim._anchor(j1)) == 2  # without a last answer: the neutral, then the rest skin


@pytest.fixture(scope="module")
def chain(barrier_sim):
    sim = barrier_sim
    r = sim.rig
    b = r.weights(AU24=1.0, AU12_L=0.4, AU17=0.5)
    j = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02])
    res = sim.solve(b, j, tol=1e-11)
    return sim, b, j, res, sens.Sensitivity(sim, res, b, j)


def test_dX_dp_through_contact_against_full_solves(chain):
    sim, b, j, res, S = chain
    c = sim.contacts.terms[0]
    H = c.hessian(res.X, sim.inputs(b, j))
    assert abs(H).max() > 100.0  # the barrier acts at the answer
    K = sim.rig.n_shapes
    D = S.dX_dp()
    h = 1e-6
    names = sim.rig.names
    for k in [names.index("AU24"), names.index("AU12_L"), K, K + 5]:
        dp = np.zeros(K + 6)
        dp[k] = h
        Xp = sim.solve(b + dp[:K], j + dp[K:], X0=res.X, tol=1e-11).X.reshape(-1)
        Xm = sim.solve(b - dp[:K], j - dp[K:], X0=res.X, tol=1e-11).X.reshape(-1)
        fd = (Xp - Xm) / (2 * h)
        err = np.abs(fd - D[:, k]).max() / np.abs(D[:, k]).max()
        assert err < 1e-5, f"control {k}: relative error {err:.2e}"


def test_the_whole_chain_taylor_test_through_contact(chain):
    sim, b, j, res, S = chain
    K = sim.rig.n_shapes
    p0 = np.concatenate([b, j])
    rng = np.random.default_rng(2)
    dp = np.zeros(K + 6)
    dp[[sim.rig.names.index("AU24"), sim.rig.names.index("AU12_L")]] = rng.uniform(0.5, 1.0, 2)
    dp[K:] = rng.normal(scale=0.1, size=6) * [1, 1, 1, 0, 0, 1]

    def X_of(p):
        return sim.solve(p[:K], p[K:], X0=res.X, tol=1e-11).X.reshape(-1)

    t = gc.taylor_test(X_of, None, p0, dx=dp, eps0=1e-2, n=5, jvp=lambda x, d: S.jvp(d))
    assert 1.8 < t.order < 2.3, str(t)


def test_without_the_barriers_hessian_dX_dp_is_wrong(chain, monkeypatch):
    """The mutation that shows the term matters: dX/dp with the barrier's Hessian left out of
    H_UU (the solve unchanged) misses the full solves' differences by far more than round-off."""
    sim, b, j, res, S = chain
    K = sim.rig.n_shapes
    k = sim.rig.names.index("AU24")
    good = S.dX_dp()[:, k]
    monkeypatch.setattr(BarrierContact, "hessian", lambda self, X, q, psd=False: _zero(self))
    import dataclasses

    bare = dataclasses.replace(res, factorisation=None, hessian=None)
    wrong = sens.Sensitivity(sim, bare, b, j).dX_dp()[:, k]
    assert np.abs(wrong - good).max() > 1e-2 * np.abs(good).max()


def _zero(term):
    import scipy.sparse as sp

    return sp.csr_matrix((3 * term.N, 3 * term.N))


# ----------------------------------------------------------------------------- the real rig's teeth
def test_the_ict_teeth_are_closed_outward_surfaces_clear_of_the_lips(ict):
    P, F, bone = (ict.arrays[k] for k in ("teeth_vertices", "teeth_triangles", "teeth_bone"))
    for b in (0, 1):
        t = F[(bone[F] == b).all(axis=1)]
        assert len(t) > 100
        # closed: every edge in exactly two triangles; outward: a positive enclosed volume
        e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        assert (np.unique(e, axis=0, return_counts=True)[1] == 2).all()
        assert np.einsum("fd,fd->f", P[t[:, 0]], np.cross(P[t[:, 1]], P[t[:, 2]])).sum() / 6 > 1.0
    assert ((bone[F] == 0).all(axis=1) | (bone[F] == 1).all(axis=1)).all()  # no triangle spans two bones
    c = qs.default_contacts(_surface_anatomy(ict), ict, teeth="model").terms[0]
    assert [o.name for o in c.obstacles] == ["upper teeth", "lower teeth"]
    assert [len(o.points) for o in c.obstacles] == [(bone == 0).sum(), (bone == 1).sum()]  # the hulls, not proxies
    # at rest: no crossing, and no pair within its activation distance (the lips' corners meet)
    assert c.crossings(ict.neutral, Inputs()) == 0 and c.min_distance(ict.neutral, np.zeros(6)) == np.inf


def _surface_anatomy(model):
    """Just what default_contacts reads of an anatomy, for a surface-only model."""
    from types import SimpleNamespace

    return SimpleNamespace(X=model.neutral, constrained=np.zeros(0, np.int64), jaw_pivot=model.jaw_pivot,
                           n_skin=len(model.neutral))


@pytest.mark.parametrize("change,message", [
    (lambda a: a.pop("teeth_bone"), "together"),
    (lambda a: a.__setitem__("teeth_triangles", a["teeth_triangles"] + 10_000), "outside"),
    (lambda a: a.__setitem__("teeth_bone", a["teeth_bone"] + 2), "0 \\(cranium\\) or 1"),
])
def test_a_model_with_bad_teeth_is_refused(ict, change, message):
    from reference import io

    arrays = dict(ict.arrays)
    change(arrays)
    with pytest.raises(io.ModelFormatError, match=message):
        io.validate(arrays, source="test")


def test_pressed_lips_over_a_clenched_jaw_start_from_the_rest_skin(small):
    """On the small face the jaw closed by 0.03 rad carries the rig's neutral lips through each
    other (and its rest shape with the bones moved inverts tets): the rest skin with the bones
    moved is the start that is left, and the pressed lips converge without crossing."""
    r, a = rig.Rig.from_model(small), anatomy.Anatomy.from_model(small)
    sim = qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, small))
    b, j = r.weights(AU24=1.0), np.array([-0.03, 0, 0, 0, 0, 0])
    c = sim.contacts.barrier
    q = Inputs(j=j)
    assert c.crossings(sim.warm_start(np.zeros(r.n_shapes), j), q) > 0  # the neutral at this jaw crosses
    res = sim.solve(b, j, continuation=0, raise_on_failure=False)
    assert res.converged and c.crossings(res.X, q) == 0 and 0 < res.start_fraction < 1, res.message
