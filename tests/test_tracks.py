"""Eq. 5: zero-length track springs."""

import numpy as np
import pytest

from reference import gradcheck as gc
from reference.energy import Inputs
from reference.tracks import Tracks, TrackTerm


@pytest.fixture(params=[None, [0.5, 2.0, 1.0, 3.0, 0.25]], ids=["per vertex", "weighted"])
def tracks(request):
    # two muscles sharing vertex 2; unweighted (Eq. 5 as written) and with a weight per spring
    return Tracks([0, 3, 5], [0, 2, 4, 2, 5], [3.0, 7.0], 6, weights=request.param)


def test_energy_forces_hessian_fd(tracks):
    rng = np.random.default_rng(0)
    X, M = rng.standard_normal((6, 3)), rng.standard_normal((5, 3))
    f = tracks.forces(X, M)
    res = gc.check_jacobian(lambda x: tracks.energy(x.reshape(6, 3), M), -f.reshape(1, -1), X.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda x: tracks.forces(x.reshape(6, 3), M), -tracks.hessian(), X.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda m: tracks.forces(X, m.reshape(5, 3)), tracks.force_target_jacobian(),
                            M.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    w = np.ones(5) if np.allclose(tracks.k_point, [3, 3, 3, 7, 7]) else np.array([0.5, 2.0, 1.0, 3.0, 0.25])
    assert tracks.hessian().diagonal()[6] == pytest.approx(3.0 * w[1] + 7.0 * w[3])  # vertex 2 feels both springs


def test_the_track_term_is_the_tracks_in_the_energy_protocol(tracks):
    """TrackTerm (what the solve sums): the tracks' energy and forces at the targets ``q.M``, its
    element blocks on the tracked vertices the Hessian of its forces, its ``df/dM`` that of them."""
    rng = np.random.default_rng(1)
    X, M = rng.standard_normal((6, 3)), rng.standard_normal((5, 3))
    term, q = TrackTerm(tracks), Inputs(M=M)
    assert term.energy(X, q) == tracks.energy(X, M)
    np.testing.assert_array_equal(term.forces(X, q), tracks.forces(X, M))
    assert term.hessian(X, q).shape == (5, 3, 3, 1, 1) and np.array_equal(term.stencil[:, 0], tracks.vertices)
    H = term.hessian_matrix(X, q)
    res = gc.check_jacobian(lambda x: term.forces(x.reshape(6, 3), q), -H, X.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    assert abs(H - tracks.hessian()).max() < 1e-14
    res = gc.check_jacobian(lambda m: term.forces(X, Inputs(M=m.reshape(5, 3))), term.force_derivatives(X, q)["M"],
                            M.reshape(-1), tol=1e-8)
    assert res.ok, str(res)
    with pytest.raises(ValueError, match="Inputs.M"):
        term.forces(X, Inputs())


def test_single_spring_closed_form():
    """A vertex on a zero-length spring of stiffness k to M, pushed by a constant force g,
    rests at x = M + g / k (u = f / k)."""
    t = Tracks([0, 1], [0], 4.0, 1)
    M, g = np.array([[1.0, -2.0, 0.5]]), np.array([0.8, 0.4, -1.2])
    H = t.hessian().toarray()
    x = np.linalg.solve(H, (t.forces(np.zeros((1, 3)), M) + g).reshape(-1))  # forces are affine in x
    np.testing.assert_allclose(x, M[0] + g / 4.0)
    np.testing.assert_allclose(t.forces(x.reshape(1, 3), M).reshape(-1) + g, 0.0, atol=1e-14)


def test_negative_stiffness_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        Tracks([0, 1], [0], -1.0, 1)


def test_bad_track_weights_are_refused():
    from reference.errors import InputError

    with pytest.raises(InputError, match="one per spring"):
        Tracks([0, 3, 5], [0, 2, 4, 2, 5], [3.0, 7.0], 6, weights=np.ones(4))
    with pytest.raises(InputError, match="one per spring"):
        Tracks([0, 3, 5], [0, 2, 4, 2, 5], [3.0, 7.0], 6, weights=[1.0, -1.0, 1.0, 1.0, 1.0])


def test_volume_weighted_tracks_do_not_stiffen_as_the_mesh_is_refined():
    """The tracks' total stiffness on the stylised face built at two densities (about 2.6 times
    the vertices): per vertex it grows with the vertex count, weighted by volume it stays."""
    from data_small import make_face
    from reference import builder, io
    from reference import quasistatics as qs
    from reference.rig import Rig

    totals, vertices = {}, {}
    for columns in (15, 25):
        surface = io.FaceModel(make_face.make_face(columns), source=f"make_face({columns})")
        anat = builder.build(surface, layers=2)
        vertices[columns] = len(anat.X)
        for kind in ("vertex", "volume"):
            sim = qs.MuscleSimulation(anat, Rig.from_model(surface), qs.SimulationOptions(track_weighting=kind))
            totals[kind, columns] = sim.tracks.k_point.sum()
    assert vertices[25] > 2 * vertices[15]
    assert totals["vertex", 25] / totals["vertex", 15] > 2.0  # per-vertex springs: the total follows the count
    assert abs(totals["volume", 25] / totals["volume", 15] - 1.0) < 0.15  # by volume: the flesh's own
    with pytest.raises(Exception, match="track_weighting"):
        qs.SimulationOptions(track_weighting="area")
