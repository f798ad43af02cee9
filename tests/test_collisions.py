"""The contact terms' interface and the teeth proxies: their derivatives, their motion with the
jaw, their placement clear of the rig's own shapes; the default contact keeps the lips apart."""

import numpy as np
import pytest

from reference import anatomy, rig
from reference import collisions as col
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference.energy import Inputs


def _proxies(tiny, model=None):
    a = anatomy.Anatomy.from_model(tiny)
    groups = (tiny.groups["lip_upper"], tiny.groups["lip_lower"])
    return a, qs.teeth_proxies(a, tiny if model is None else model, groups)


@pytest.fixture(scope="module")
def setup(tiny):
    a, proxies = _proxies(tiny)
    return rig.Rig.from_model(tiny), a, col.Contacts(*proxies)


def test_teeth_proxy_derivatives_and_motion(setup):
    r, a, contacts = setup
    teeth = contacts.teeth[1]  # lower teeth, on the jaw
    X = a.X.copy()
    q0 = Inputs()  # the jaw at rest
    assert teeth.energy(X, q0) == 0.0  # nothing inside at rest
    inside = teeth.vertices[:5]
    X[inside] = teeth.c + 0.1 * np.random.default_rng(3).standard_normal((5, 3))  # five vertices in the teeth
    phi, _, _ = teeth.level(X, q0.j)
    assert np.sum(phi > 0) == 5
    x = X.reshape(-1)
    res = gc.check_jacobian(lambda y: teeth.energy(y.reshape(-1, 3), q0), -teeth.forces(X, q0).reshape(1, -1), x,
                            tol=1e-6, directions=np.random.default_rng(1).standard_normal((3, x.size)))
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda y: teeth.forces(y.reshape(-1, 3), q0), -teeth.hessian(X, q0), x, tol=1e-6,
                            directions=np.random.default_rng(2).standard_normal((3, x.size)))
    assert res.ok, str(res)
    # the jaw's teeth follow the jaw q.j: a point fixed to the jaw keeps its level value (and the energy)
    j = np.array([0.2, 0, 0, 0, 0.1, 0])
    Rj, tj = rig.jaw_transform(j, teeth.pivot)
    moved = X.copy()
    moved[teeth.vertices] = X[teeth.vertices] @ Rj.T + tj
    np.testing.assert_allclose(teeth.level(moved, j)[0], phi, atol=1e-12)
    assert teeth.energy(moved, Inputs(j=j)) == pytest.approx(teeth.energy(X, q0), rel=1e-10)
    assert teeth.energy(moved, Inputs(j=j)) != teeth.energy(moved, q0)  # the jaw in q moved the teeth


def test_teeth_jaw_force_derivative(setup):
    """df/dj of the jaw's teeth at fixed flesh, against central differences, with vertices inside."""
    r, a, contacts = setup
    teeth = contacts.teeth[1]
    j0 = np.array([0.1, 0.02, -0.01, 0.05, 0.0, 0.03])
    R, t = rig.jaw_transform(j0, teeth.pivot)
    X = a.X.copy()
    X[teeth.vertices[:6]] = (teeth.c + 0.1 * np.random.default_rng(0).standard_normal((6, 3))) @ R.T + t
    assert np.sum(teeth.level(X, j0)[0] > 0) == 6
    J = contacts.force_derivatives(X, Inputs(j=j0))["j"]

    def f(j):
        return teeth.forces(X, Inputs(j=j)).reshape(-1)

    res = gc.check_jacobian(f, J, j0, tol=1e-7)
    assert res.ok, str(res)
    assert np.abs(J).max() > 1.0
    np.testing.assert_array_equal(contacts.teeth[0].jaw_force_derivative(X, j0), 0.0)  # cranium: fixed


def test_teeth_stay_out_of_the_rigs_own_shapes(tiny):
    """A rig whose lips roll back over the teeth in one of its shapes (the ICT face's do): the
    proxies must move back until that shape's skin is outside them, not fight the rig."""
    from reference import io

    a = anatomy.Anatomy.from_model(tiny)
    groups = (tiny.groups["lip_upper"], tiny.groups["lip_lower"])
    plain = qs.teeth_proxies(a, tiny, groups)
    lips = np.concatenate([tiny.groups["lip_upper"], tiny.groups["lip_lower"]])
    delta = np.zeros_like(tiny.neutral)
    delta[lips] = [0.0, 0.0, -1.5]  # the lips pulled 1.5 cm into the mouth
    arrays = dict(tiny.arrays, blendshape_names=np.append(tiny.blendshape_names, "lips_back"),
                  blendshape_deltas=np.concatenate([tiny.blendshape_deltas, delta[None]]))
    rolled = io.FaceModel(arrays)
    moved = qs.teeth_proxies(a, rolled, groups)
    X = a.X.copy()
    X[:a.n_skin] = tiny.neutral + delta
    for before, after in zip(plain, moved):
        rest = np.zeros(6)  # the jaw at rest
        assert before.level(X, rest)[0].max() > 0  # the proxy placed from the rest shape: the shape enters it
        assert after.level(X, rest)[0].max() < 0 and after.c[2] < before.c[2]  # moved back, out of the shape
        # clear at rest, and no jaw pose of its own left behind (the jaw comes from q.j)
        assert after.level(a.X, rest)[0].max() < 0 and not hasattr(after, "j")


@pytest.fixture(scope="module")
def sim(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    return qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, tiny))


@pytest.mark.parametrize("pose", ["press", "clench", "jaw_open_pressed"])
def test_solve_keeps_the_lips_apart(sim, pose):
    """Where the rig's own skin puts the lips through each other, the simulated lips meet and stop:
    in contact (closer than the barrier's dhat) and crossing nowhere, by an intersection test."""
    r = sim.rig
    b, j = {"press": (r.weights(AU24=1.0), np.zeros(6)),
            "clench": (r.weights(), np.array([-0.04, 0, 0, 0, 0, 0])),
            # the jaw opened a little while the lips press and the chin pushes the lower lip up
            "jaw_open_pressed": (r.weights(AU24=2.0, AU17=1.0), np.array([0.02, 0, 0, 0, 0, 0]))}[pose]
    barrier = sim.contacts.barrier
    q = Inputs(j=j)
    rig_X = sim.warm_start(b, j)
    assert barrier.crossings(rig_X, q) > 0  # the rig's own lips go through each other ...
    res = sim.solve(b, j, tol=1e-8)
    assert res.converged and res.crossings == 0 and barrier.crossings(res.X, q) == 0  # ... the simulated ones do not
    assert barrier.min_distance(res.X, j) < barrier.dhat  # and they are in contact


def test_jaw_open_with_contacts_converges(sim, tiny):
    r = sim.rig
    res = sim.solve(r.weights(AU26=1.0), np.array([0.3, 0, 0, 0, 0, 0]))
    assert res.converged
    up, lo = tiny.groups["lip_upper"], tiny.groups["lip_lower"]  # the mouth is open: the lips far apart
    assert res.X[up, 1].mean() > res.X[lo, 1].mean() + 1.0
