"""The volumetric flesh: soft-tissue depths, the closed boundary, TetGen's mesh, solid lips."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reference import anatomy, builder, io, volumetric
from reference import quasistatics as qs
from reference.errors import InputError
from reference.rig import Rig

pytest.importorskip("tetgen")


@pytest.fixture(scope="module")
def vol_tiny(tiny):
    return volumetric.build_volumetric(tiny, volumetric.VolumetricOptions(max_volume=0.05))


@pytest.mark.parametrize("field, value", [("max_volume", 0.0), ("radius_edge", -1.6), ("min_dihedral", np.nan),
                                          ("max_dihedral", np.inf), ("depth_scale", -1.0), ("bone_margin", -0.1),
                                          ("normal_smoothing", 2.5), ("hung_floor", "yes")])
def test_a_bad_volumetric_option_is_refused_by_name(tiny, field, value):
    volumetric.VolumetricOptions()  # the defaults are fine
    with pytest.raises(InputError, match=rf"VolumetricOptions\.{field}"):
        volumetric.VolumetricOptions(**{field: value})
    with pytest.raises(InputError, match="options: expected a VolumetricOptions"):
        volumetric.build_volumetric(tiny, {field: value})


def test_depth_field_takes_the_table_at_its_points(tiny):
    h = volumetric.soft_tissue_depth(tiny)
    table = np.array([v for _, v in volumetric.SOFT_TISSUE_DEPTH.values()])
    assert h.min() >= table.min() - 1e-12 and h.max() <= table.max() + 1e-12  # harmonic: no new extremes
    lm = tiny.landmarks
    assert h[lm["nose_tip"]] == pytest.approx(0.3) and h[lm["chin"]] == pytest.approx(1.1)


def test_mesh_is_valid_and_keeps_the_skin(tiny, vol_tiny):
    a = vol_tiny
    V = len(tiny.neutral)
    assert a.n_skin == V and np.array_equal(a.X[:V], tiny.neutral)
    q = a.quality()
    assert q.min_volume > 0 and q.min_dihedral > 0.1 and q.mean_aspect < 3.0
    assert len(a.tets) > 2 * len(builder.build(tiny).tets) / 3  # a filled volume, not a shell
    assert np.all(a.constrained >= V)  # bones only on the bone surface
    assert set(np.unique(a.bone)) == {0, 1}
    lips = np.concatenate([tiny.groups["lip_upper"], tiny.groups["lip_lower"]])
    # every tet vertex is used, and the lips' skin is free
    assert np.unique(a.tets).size == len(a.X) and not np.isin(lips, a.constrained).any()


def test_lips_are_solid(tiny, vol_tiny):
    # points just inside the upper and lower lip, behind their middle, lie in the flesh
    x, lm = tiny.neutral, tiny.landmarks
    for name in ("upper_lip_top", "lower_lip_bottom"):
        p = x[lm[name]] + np.array([[0.0, 0.0, -t] for t in (0.1, 0.2, 0.3)])
        tet, bary = anatomy.locate_points(vol_tiny.X, vol_tiny.tets, p, k=64, tol=1e-9)
        assert np.all(bary >= 0)


def test_simulation_runs_on_the_volumetric_flesh(tiny, vol_tiny):
    rig = Rig.from_model(tiny)
    contacts = qs.default_contacts(vol_tiny, tiny)
    sim = qs.MuscleSimulation(vol_tiny, rig, collisions=contacts)
    r = sim.solve(rig.weights(AU12_L=1.0, AU26=0.5), np.array([0.2, 0, 0, 0, 0, 0]))
    assert r.converged and r.inverted == 0
    moved = np.linalg.norm(r.X[:rig.n_vertices] - tiny.neutral, axis=1)
    assert moved.max() > 0.3  # the face moves


def test_a_self_intersecting_skin_is_refused_with_the_place(tiny):
    arrays = {k: v for k, v in tiny.arrays.items() if k not in {f.name for f in io.VOLUME_SCHEMA}}
    x = arrays["neutral"].copy()
    v = tiny.landmarks["nose_tip"]
    x[v] = x[v] - [0.0, 0.0, 2.5]  # the nose tip pushed back through the face
    arrays["neutral"] = x
    bad = io.FaceModel(arrays, source="pushed")
    with pytest.raises(ValueError, match="cuts"):
        volumetric.build_volumetric(bad)


def test_the_shipped_ict_skin_cuts_itself_and_is_refused(ict_path):
    from reference.ict import from_ict

    with pytest.raises(ValueError, match=r"the skin cuts itself at 124 pairs of triangles, first near \[-?2\."):
        volumetric.build_volumetric(from_ict(ict_path, untangle=False))


def test_ict_volumetric_flesh(ict):
    a = volumetric.build_volumetric(ict)
    q = a.quality()
    assert len(a.tets) > 50_000 and q.min_volume > 0 and np.array_equal(a.X[:a.n_skin], ict.neutral)
    # the floor of the mouth: the band's bone vertices below the chin follow both bones, their
    # share of the jaw the skin's jaw weight above them (the bone surface is the skin moved in)
    V, x, w = a.n_skin, ict.neutral, ict.jaw_weights
    hung = (a.bone > 0) & (a.bone < 1)
    assert hung.sum() > 50
    skin = cKDTree(x)
    above = skin.query(a.X[a.constrained[hung]])[1]  # about the skin vertex over each
    assert np.mean(x[above, 1] < x[ict.landmarks["chin"], 1]) > 0.95
    assert np.mean(np.abs(w[above] - 0.5) < 0.3) > 0.95 and np.corrcoef(a.bone[hung], w[above])[0, 1] > 0.8
    j = np.array([0.3, 0, 0, 0, 0, 0])
    moved = np.linalg.norm(a.constrained_positions(j) - a.X[a.constrained], axis=1)
    jaw = a.bone == 1
    assert 0 < moved[hung].mean() < moved[jaw].mean()  # moved, and less than the mandible
    # the rest of the band, beside the mouth, stays free
    free = np.setdiff1d(np.arange(V, len(a.X)), a.constrained)
    assert np.sum(np.abs(w[skin.query(a.X[free])[1]] - 0.5) < 0.3) > 100
    plain = volumetric.build_volumetric(ict, volumetric.VolumetricOptions(hung_floor=False))
    assert set(np.unique(plain.bone)) == {0, 1} and len(plain.constrained) == len(a.constrained) - hung.sum()


def test_volumetric_anatomy_saves_and_loads(tiny, vol_tiny, tmp_path):
    surface = {k: v for k, v in tiny.arrays.items() if k not in {f.name for f in io.VOLUME_SCHEMA}}
    path = io.save(tmp_path / "vol.npz", {**surface, **vol_tiny.to_arrays()})
    back = anatomy.Anatomy.from_model(io.load(path))
    assert np.array_equal(back.tets, vol_tiny.tets) and np.array_equal(back.X, vol_tiny.X)
    assert back.layers == 0 and back.muscle_names == vol_tiny.muscle_names
