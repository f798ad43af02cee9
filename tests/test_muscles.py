"""Eq. 7-9: muscle blendshapes, curves, lengths and activations as functions of (b, j)."""

import numpy as np
import pytest

from reference import anatomy, muscles, rig
from reference import gradcheck as gc
from reference.errors import InputError


@pytest.fixture(scope="module")
def tiny_muscles(tiny):
    r = rig.Rig.from_model(tiny)
    a = anatomy.Anatomy.from_model(tiny)
    return r, a, a.muscle_model(r)


def states(K):
    rng = np.random.default_rng(3)
    return {
        "rest_jaw": (np.zeros(K), np.array([0.2, 0, 0, 0, 0, 0.0])),
        "random": (rng.uniform(0, 1, K), np.array([0.25, 0.08, -0.06, 0.1, -0.15, 0.2])),
        "thirty_degrees": (rng.uniform(0, 0.5, K),
                           np.concatenate([np.deg2rad(30) * np.array([0.8, 0.36, 0.48]), [0, 0, 0]])),
    }


def test_curve_length_closed_form():
    C = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12.0], [1, 1, 1], [1, 1, 2.0]])
    np.testing.assert_allclose(muscles.curve_lengths(C, [0, 3, 5]), [5 + 12, 1])
    J = muscles.curve_lengths_jacobian(C, [0, 3, 5])
    res = gc.check_jacobian(lambda c: muscles.curve_lengths(c.reshape(-1, 3), [0, 3, 5]), J, C.reshape(-1), tol=1e-8)
    assert res.ok, str(res)


@pytest.mark.parametrize("what", ["targets", "curves", "lengths", "activations"])
@pytest.mark.parametrize("state", ["rest_jaw", "random", "thirty_degrees"])
def test_jacobians_fd(tiny_muscles, what, state):
    r, _, mus = tiny_muscles
    K = r.n_shapes
    b, j = states(K)[state]
    f = getattr(mus, what)
    J = getattr(mus, f"{what}_jacobian")(b, j)
    res = gc.check_jacobian(lambda w: f(w[:K], w[K:]), J, np.concatenate([b, j]), tol=1e-6)
    assert res.ok, f"{what}: {res}"


def test_activations_are_active_at_the_random_state(tiny_muscles):
    # so that the activation check above did not pass on all-zero activations
    r, _, mus = tiny_muscles
    b, j = states(r.n_shapes)["random"]
    a = mus.activations(b, j)
    assert np.sum((a > 0.01) & (a < 0.99)) >= 3


def test_taylor_of_lengths(tiny_muscles):
    r, _, mus = tiny_muscles
    K = r.n_shapes
    b, j = states(K)["random"]
    res = gc.taylor_test(lambda w: mus.lengths(w[:K], w[K:]), lambda w: mus.lengths_jacobian(w[:K], w[K:]),
                         np.concatenate([b, j]), eps0=1e-2)
    assert abs(res.order - 2) < 0.15, str(res)


def test_rest_state(tiny_muscles):
    r, a, mus = tiny_muscles
    zero_b, zero_j = np.zeros(r.n_shapes), np.zeros(6)
    np.testing.assert_array_equal(mus.targets(zero_b, zero_j), a.X[a.muscles.vertices])
    np.testing.assert_allclose(mus.lengths(zero_b, zero_j), mus.rest_length, rtol=1e-12)
    np.testing.assert_allclose(mus.activations(zero_b, zero_j), 0.0, atol=1e-20)


def test_eq7_is_the_volume_basis_at_the_muscle_vertices(tiny_muscles):
    r, a, mus = tiny_muscles
    b = np.random.default_rng(0).uniform(0, 1, r.n_shapes)
    dX = a.volume_basis(r.deltas)
    I = a.muscles.vertices
    np.testing.assert_allclose(mus.targets(b, np.zeros(6)), a.X[I] + np.einsum("k,knd->nd", b, dX[:, I]), atol=1e-12)
    # linearity of the precompute on the real model
    combined = a.volume_basis(np.einsum("k,kvd->vd", b, r.deltas)[None])[0]
    np.testing.assert_allclose(combined, np.einsum("k,knd->nd", b, dX), atol=1e-12)


def test_skin_vertices_follow_the_surface_rig(tiny_muscles):
    """At the skin, dX_k = B_k and the volume weights are the surface weights, so a muscle
    vertex on the skin moves exactly like the blendshape rig's surface."""
    r, a, mus = tiny_muscles
    I = a.muscles.vertices
    on_skin = I < a.n_skin
    assert on_skin.sum() > 10
    b, j = states(r.n_shapes)["random"]
    np.testing.assert_allclose(mus.targets(b, j)[on_skin], r.evaluate(b, j)[I[on_skin]], atol=1e-8)


def test_expressions_activate_the_right_muscles(small):
    r = rig.Rig.from_model(small)
    mus = anatomy.Anatomy.from_model(small).muscle_model(r)
    zero_j = np.zeros(6)

    def act(**w):
        return dict(zip(mus.names, mus.activations(r.weights(**w), zero_j)))

    smile = act(AU12_L=1.0)
    assert smile["zygomaticus_major_L"] > 0.3 and smile["zygomaticus_major_R"] < 0.05
    pucker = act(AU18=1.0)
    assert pucker["orbicularis_oris_upper"] > 0.3 and pucker["orbicularis_oris_lower"] > 0.3
    assert act(AU4=1.0)["corrugator_supercilii_L"] > 0.3
    assert act(AU15_R=1.0)["depressor_anguli_oris_R"] > 0.15
    # opening the jaw alone stretches the lip sphincter: no activation
    opened = mus.activations(r.weights(), np.array([0.3, 0, 0, 0, 0, 0]))
    assert opened[mus.index("orbicularis_oris_upper")] == 0.0


def test_unknown_muscle(tiny_muscles):
    with pytest.raises(KeyError, match="unknown muscle 'nasalis'"):
        tiny_muscles[2].index("nasalis")


def _points(mus, **change):
    """The muscle model's curve points as a :class:`~reference.muscles.MusclePoints`, with ``change``."""
    r = mus.curves_rig
    fields = dict(offsets=mus.curve_offsets, rest=r.neutral, basis=r.deltas, weights=r.jaw_weights)
    return muscles.MusclePoints(**{**fields, **change})


@pytest.mark.parametrize("field, value, phrase", [
    ("offsets", lambda m: m.curve_offsets[::-1], "offsets from 0"),
    ("offsets", lambda m: m.curve_offsets[:-1], "offsets from 0"),
    ("offsets", lambda m: m.curve_offsets.astype(float), "integers"),
    ("rest", lambda m: m.curves_rig.neutral[:, :2], "shape"),
    ("basis", lambda m: m.curves_rig.deltas[:, 1:], "shape"),
    ("weights", lambda m: np.full(len(m.curves_rig.jaw_weights), np.nan), "finite"),
])
def test_bad_muscle_points_are_refused_by_name(tiny_muscles, field, value, phrase):
    mus = tiny_muscles[2]
    points = _points(mus)  # the model's own are fine, and give the same model
    again = muscles.MuscleModel(mus.names, mus.curves_rig.jaw_pivot, _points(mus, offsets=mus.vertex_offsets,
                                rest=mus.targets_rig.neutral, basis=mus.targets_rig.deltas,
                                weights=mus.targets_rig.jaw_weights), points, mus.rest_length, mus.full_length)
    b, j = states(mus.targets_rig.n_shapes)["random"]
    assert np.array_equal(again.activations(b, j), mus.activations(b, j))
    with pytest.raises(InputError, match=rf"MusclePoints\.{field}: .*{phrase}"):
        _points(mus, **{field: value(mus)})
    with pytest.raises(InputError, match="curves: expected a MusclePoints"):
        muscles.MuscleModel(mus.names, mus.curves_rig.jaw_pivot, points, {field: value(mus)}, mus.rest_length,
                            mus.full_length)
