"""Contact: lips against each other, flesh against the teeth proxies."""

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
    contacts = qs.default_contacts(a, tiny)
    return r, a, contacts


def pressed(r, a, j=np.array([-0.04, 0, 0, 0, 0, 0])):
    """Flesh with the skin where the rig puts it when the jaw clenches: the lips overlap."""
    X = a.X.copy()
    X[:a.n_skin] = r.evaluate(r.weights(), j)
    return X


def test_signed_distance_and_barycentrics():
    x0, x1, x2 = np.array([[0, 0, 0.0]]), np.array([[1, 0, 0.0]]), np.array([[0, 1, 0.0]])
    s, bary, grad = col.signed_distance(np.array([[0.25, 0.5, -0.3]]), x0, x1, x2, derivatives=1)
    assert s[0] == pytest.approx(-0.3)
    np.testing.assert_allclose(bary[0], [0.25, 0.25, 0.5])
    np.testing.assert_allclose(grad[0, :3], [0, 0, 1])  # ds/dp is the unit normal


def test_signed_distance_gradient_and_hessian_fd():
    z = np.random.default_rng(0).standard_normal(12)

    def s(v):
        return col.signed_distance(*v.reshape(4, 1, 3))[0]

    def grad(v):
        return col.signed_distance(*v.reshape(4, 1, 3), derivatives=1)[2][0]

    _, _, g, H = col.signed_distance(*z.reshape(4, 1, 3), derivatives=2)
    assert gc.check_jacobian(s, g, z, tol=1e-8).ok
    res = gc.check_jacobian(grad, H[0], z, tol=1e-7)
    assert res.ok, str(res)
    np.testing.assert_allclose(H[0], H[0].T, atol=1e-12)


def test_lip_contact_derivatives_with_contacts_active(setup):
    r, a, contacts = setup
    lips = contacts.lips
    X = pressed(r, a)
    lips.update(X)
    pairs, s = lips.active_pairs(X)
    assert len(pairs) >= 3 and s.min() < -0.05  # contacts are active (and deep) before checking
    x = X.reshape(-1)
    dirs = np.random.default_rng(0).standard_normal((3, x.size)) * 1e-3
    res = gc.check_jacobian(lambda y: lips.energy(y.reshape(-1, 3)), -lips.forces(X).reshape(1, -1), x,
                            tol=1e-6, directions=dirs, steps=(1e-3, 1e-4, 1e-5, 1e-6))
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda y: lips.forces(y.reshape(-1, 3)), -lips.hessian(X), x, tol=1e-6,
                            directions=dirs, steps=(1e-3, 1e-4, 1e-5, 1e-6))
    assert res.ok, str(res)
    f = lips.forces(X)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-10)  # action = reaction
    # upper-lip vertices are pushed up, lower-lip vertices down
    up, lo = lips.verts
    assert f[up, 1].sum() > 0 > f[lo, 1].sum()


def test_teeth_proxy_derivatives_and_motion(setup):
    r, a, contacts = setup
    teeth = contacts.teeth[1]  # lower teeth, on the jaw
    X = a.X.copy()
    assert teeth.energy(X) == 0.0  # nothing inside at rest
    inside = teeth.vertices[:5]
    X[inside] = teeth.c + 0.1 * np.random.default_rng(3).standard_normal((5, 3))  # five vertices in the teeth
    phi, _, _ = teeth.level(X)
    assert np.sum(phi > 0) == 5
    x = X.reshape(-1)
    res = gc.check_jacobian(lambda y: teeth.energy(y.reshape(-1, 3)), -teeth.forces(X).reshape(1, -1), x, tol=1e-6,
                            directions=np.random.default_rng(1).standard_normal((3, x.size)))
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda y: teeth.forces(y.reshape(-1, 3)), -teeth.hessian(X), x, tol=1e-6,
                            directions=np.random.default_rng(2).standard_normal((3, x.size)))
    assert res.ok, str(res)
    # the jaw's teeth follow the jaw: a point fixed to the jaw keeps its level value
    j = np.array([0.2, 0, 0, 0, 0.1, 0])
    Rj, tj = rig.jaw_transform(j, teeth.pivot)
    teeth.set_jaw(j)
    moved = X.copy()
    moved[teeth.vertices] = X[teeth.vertices] @ Rj.T + tj
    np.testing.assert_allclose(teeth.level(moved)[0], phi, atol=1e-12)
    teeth.set_jaw(np.zeros(6))


def test_teeth_jaw_force_derivative(setup):
    """df/dj of the jaw's teeth at fixed flesh, against central differences, with vertices inside."""
    r, a, contacts = setup
    teeth = contacts.teeth[1]
    j0 = np.array([0.1, 0.02, -0.01, 0.05, 0.0, 0.03])
    R, t = rig.jaw_transform(j0, teeth.pivot)
    X = a.X.copy()
    X[teeth.vertices[:6]] = (teeth.c + 0.1 * np.random.default_rng(0).standard_normal((6, 3))) @ R.T + t
    teeth.set_jaw(j0)
    assert np.sum(teeth.level(X)[0] > 0) == 6
    J = contacts.jaw_force_derivative(X)

    def f(j):
        teeth.set_jaw(j)
        return teeth.forces(X).reshape(-1)

    res = gc.check_jacobian(f, J, j0, tol=1e-7)
    teeth.set_jaw(np.zeros(6))
    assert res.ok, str(res)
    assert np.abs(J).max() > 1.0
    np.testing.assert_array_equal(contacts.teeth[0].jaw_force_derivative(X), 0.0)  # cranium: fixed


@pytest.fixture(scope="module")
def sim(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    contacts = qs.default_contacts(a, tiny)
    return qs.MuscleSimulation(a, r, collisions=contacts)


@pytest.mark.parametrize("pose", ["press", "clench", "jaw_open_pressed"])
def test_solve_keeps_the_lips_apart(sim, pose):
    r = sim.rig
    b, j = {"press": (r.weights(AU24=1.0), np.zeros(6)),
            "clench": (r.weights(), np.array([-0.04, 0, 0, 0, 0, 0])),
            # the jaw opened a little while the lips press and the chin pushes the lower lip up
            "jaw_open_pressed": (r.weights(AU24=2.0, AU17=1.0), np.array([0.02, 0, 0, 0, 0, 0]))}[pose]
    lips = sim.problem.collisions.lips
    rig_skin = sim.anatomy.X.copy()
    rig_skin[:sim.anatomy.n_skin] = r.evaluate(b, j)
    lips.update(rig_skin)
    rig_depth = -lips.active_pairs(rig_skin)[1].min()
    res = sim.solve(b, j, tol=1e-8)
    assert res.converged
    lips.update(res.X)
    pairs, s = lips.active_pairs(res.X)
    assert len(pairs) >= 3  # the lips are in contact ...
    assert -s.min() < 0.03 and -s.min() < 0.5 * rig_depth  # ... and do not pass through each other


def test_jaw_open_with_contacts_converges(sim):
    r = sim.rig
    res = sim.solve(r.weights(AU26=1.0), np.array([0.3, 0, 0, 0, 0, 0]))
    assert res.converged
    up, lo = sim.problem.collisions.lips.verts  # the mouth is open: the lips far apart
    assert res.X[up, 1].mean() > res.X[lo, 1].mean() + 1.0


@pytest.mark.parametrize("band, s", [("onset (cubic)", 0.012), ("past the onset (quadratic)", -0.02),
                                     ("apart", 0.05)])
def test_lip_penalty_derivatives_in_each_band(band, s):
    """One vertex over one triangle at a height s in each band of the C2 penalty: energy, force
    and Hessian by central differences (the onset band 0 < s < delta is the cubic part)."""
    lips = col.LipContact(np.array([[3, 4, 5]]), np.array([[0, 1, 2]]), stiffness=200.0, delta=0.03)
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.25, s], [5, 5, 5], [6, 5, 5]], dtype=float)
    X[:3] += 0.01 * np.random.default_rng(4).standard_normal((3, 3))  # a tilted triangle
    lips.pairs = np.array([[3, 0, 1, 2]])
    d = lips.distances(X)[0]
    g = lips.delta - d
    if band.startswith("onset"):
        assert 0 < g < lips.delta  # the cubic part is what this case exercises
    elif band.startswith("past"):
        assert g > lips.delta
    else:
        assert g < 0
    f = lips.forces(X)
    x = X.reshape(-1)
    res = gc.check_jacobian(lambda v: lips.energy(v.reshape(-1, 3)), -f.reshape(1, -1), x, tol=1e-6,
                            steps=(1e-5, 1e-6))
    assert res.ok, f"{band}: forces {res}"
    H = lips.hessian(X).toarray()
    res = gc.check_jacobian(lambda v: lips.forces(v.reshape(-1, 3)).reshape(-1), -H, x, tol=1e-6, steps=(1e-5, 1e-6))
    assert res.ok, f"{band}: Hessian {res}"
    if g > 0:
        assert np.abs(f).max() > 1e-3 and np.abs(H).max() > 1e-2  # the penalty acts
    else:
        assert np.abs(f).max() == 0 and np.abs(H).max() == 0


def test_rest_shape_is_free_of_contact_forces(ict, ict_anatomy):
    """On the ICT face the lips touch at rest (closer than delta at the corners): those pairs push
    only when the lips come closer than at rest, so the rest shape is free of contact forces."""
    contacts = qs.default_contacts(ict_anatomy, ict)
    lips = contacts.lips
    X = ict_anatomy.X
    lips.update(X, hysteresis=False)
    s = lips.distances(X)
    assert (s < lips.delta).sum() >= 10  # pairs inside the contact thickness at rest ...
    assert np.all(lips.onset <= lips.delta) and (lips.onset < lips.delta).sum() >= 10
    assert np.abs(contacts.forces(X)).max() == 0.0  # ... that do not push there
    plain = col.LipContact(*lips.tri, stiffness=lips.k, delta=lips.delta)  # without the rest shape
    plain.update(X)
    assert np.abs(plain.forces(X)).max() > 1.0  # which the plain onset would (3.7 on this face)


def test_lip_penalty_derivatives_with_a_rest_onset():
    """A pair 0.01 apart at rest (inside delta): its onset is 0.01, and the cubic band below it
    has exact derivatives."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.25, 0.01]], dtype=float)
    lips = col.LipContact(np.array([[3, 0, 1]])[:0], np.array([[0, 1, 2]]), stiffness=200.0, delta=0.03,
                          rest=rest)
    lips.pairs = np.array([[3, 0, 1, 2]])
    assert lips.onset[0] == pytest.approx(0.01)
    X = rest.copy()
    X[3, 2] = 0.004  # 0.006 into the onset band of this pair
    X[:3] += 0.01 * np.random.default_rng(5).standard_normal((3, 3))
    f, H = lips.forces(X), lips.hessian(X).toarray()
    assert np.abs(f).max() > 1e-3 and np.abs(H).max() > 1e-2
    x = X.reshape(-1)
    assert gc.check_jacobian(lambda v: lips.energy(v.reshape(-1, 3)), -f.reshape(1, -1), x, tol=1e-6,
                             steps=(1e-5, 1e-6)).ok
    assert gc.check_jacobian(lambda v: lips.forces(v.reshape(-1, 3)).reshape(-1), -H, x, tol=1e-6,
                             steps=(1e-5, 1e-6)).ok
    assert np.abs(lips.forces(rest)).max() == 0.0


def test_teeth_stay_out_of_the_rigs_own_shapes(tiny):
    """A rig whose lips roll back over the teeth in one of its shapes (the ICT face's do): the
    proxies must move back until that shape's skin is outside them, not fight the rig."""
    from reference import io

    a = anatomy.Anatomy.from_model(tiny)
    plain = qs.default_contacts(a, tiny)
    lips = np.concatenate([tiny.groups["lip_upper"], tiny.groups["lip_lower"]])
    delta = np.zeros_like(tiny.neutral)
    delta[lips] = [0.0, 0.0, -1.5]  # the lips pulled 1.5 cm into the mouth
    arrays = dict(tiny.arrays, blendshape_names=np.append(tiny.blendshape_names, "lips_back"),
                  blendshape_deltas=np.concatenate([tiny.blendshape_deltas, delta[None]]))
    rolled = io.FaceModel(arrays)
    contacts = qs.default_contacts(a, rolled)
    X = a.X.copy()
    X[:a.n_skin] = tiny.neutral + delta
    for before, after in zip(plain.teeth, contacts.teeth):
        assert before.level(X)[0].max() > 0  # the proxy placed from the rest shape: the shape enters it
        assert after.level(X)[0].max() < 0 and after.c[2] < before.c[2]  # moved back, out of the shape
        assert after.level(a.X)[0].max() < 0 and np.array_equal(after.j, np.zeros(6))


def test_pair_keys_are_equal_exactly_for_equal_rows():
    """The hysteresis compares candidate pairs with the kept ones by integer keys: the same key
    for the same row (vertex, triangle in its order), different ones otherwise (one row here with
    a triangle that is not a lip's), the same answer as comparing the rows themselves."""
    upper = np.array([[0, 1, 2], [1, 3, 2]])
    lower = np.array([[4, 5, 6], [5, 7, 6]])
    lips = col.LipContact(upper, lower)
    rows = np.array([[4, 0, 1, 2], [4, 1, 3, 2], [0, 4, 5, 6], [0, 5, 7, 6],
                     [4, 1, 2, 0],  # a triangle's vertices rotated: not a lip triangle's row
                     [5, 0, 1, 2], [4, 0, 1, 2]])  # another vertex; the first row again
    keys = lips._row_keys(rows)
    same_row = (rows[:, None, :] == rows[None, :, :]).all(axis=2)
    np.testing.assert_array_equal(keys[:, None] == keys[None, :], same_row)


def test_stale_pairs_are_dropped_and_crushed_triangles_never_paired():
    """A frozen pair whose vertex has slid far off its triangle (or whose triangle is crushed)
    pushes along a plane that means nothing: ``refresh`` drops it, which cannot raise the
    energy; a pair still over its triangle stays; a crushed triangle is not paired."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 0.01], [0.3, 0.3, 0.01]], dtype=float)
    lips = col.LipContact(np.zeros((0, 3), np.int64), np.array([[0, 1, 2]]), stiffness=200.0, delta=0.03,
                          rest=rest)
    lips.verts = (np.array([3, 4]), np.zeros(0, np.int64))  # two vertices of the "upper lip" over the triangle
    X = rest.copy()
    X[3:, 2] = -0.02  # both pushed through the triangle
    lips.update(X)
    assert len(lips.pairs) == 2 and not lips.refresh(X)  # both over their triangle: nothing stale
    X[4, :2] = [3.0, 3.0]  # one slides far off (barycentric -5): its plane is meaningless there
    E = lips.energy(X)
    assert E > 0 and lips.refresh(X)
    np.testing.assert_array_equal(lips.pairs[:, 0], [3])
    assert lips.energy(X) <= E and lips.energy(X) > 0  # the pair still over its triangle still pushes
    crushed = X.copy()
    crushed[2] = [0.5, 1e-3, 0]  # the triangle folded to a needle (area 1/1000 of its rest)
    assert lips.refresh(crushed) and len(lips.pairs) == 0
    lips.update(crushed)
    assert len(lips.pairs) == 0  # and never paired again while crushed
