"""Held-out validation on the ICT rig: fits of expressions the rig was not built from."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reference import fitting, heldout, ict
from reference.errors import FaceEvaluationError, InputError

pytest.importorskip("tetgen")


@pytest.fixture(scope="module")
def held(ict_path):
    return heldout.make_heldout(ict_path, names=("mouthSmile_L", "mouthStretch_R"))


def _neutral_mouth_rms(h, target):
    return np.sqrt(np.mean(np.sum((h.model.neutral - target) ** 2, axis=1)[h.mouth]))


@pytest.mark.parametrize("field, value", [("max_iter", 0), ("muscle_max_iter", 2.0), ("muscle_start", "bounded"),
                                          ("muscle_radius", -0.1), ("muscle_radius", np.nan), ("lip_fill", "tetgen")])
def test_a_bad_heldout_option_is_refused_by_name(ict_path, field, value):
    heldout.HeldoutOptions()  # the defaults are fine
    with pytest.raises(InputError, match=rf"HeldoutOptions\.{field}"):
        heldout.HeldoutOptions(**{field: value})
    with pytest.raises(InputError, match="options: expected a HeldoutOptions"):  # before any work
        heldout.heldout_fits(ict_path, names=("mouthSmile_L",), options={field: value})


def test_the_floor_of_the_mouth_has_its_muscles_under_the_chin(held):
    """``builder.FLOOR_OF_MOUTH``, placed on the ICT rig by the held-out path: a muscle on each
    side, under the chin and behind it, in the tissue that hangs between the two bones."""
    from reference import builder

    a, m = held.simulation.anatomy, held.model
    assert a.muscle_names[-2:] == list(builder.FLOOR_OF_MOUTH)
    chin = m.neutral[m.landmarks["chin"]]
    skin = cKDTree(m.neutral)
    for name, side in (("floor_of_mouth_L", 1.0), ("floor_of_mouth_R", -1.0)):
        V = a.X[a.muscle(name)["vertices"]]
        assert len(V) > 100
        # from the hyoid to the inside of the mandible behind the chin: most of it below the chin's
        # lowest point (the chin landmark), nearly all of it behind the chin
        assert np.mean(V[:, 1] < chin[1]) > 0.6
        assert np.mean(V[:, 2] < chin[2]) > 0.9 and np.median(V[:, 2]) < chin[2] - 1.0
        assert np.mean(side * V[:, 0] > 0) > 0.9  # on its own side
        w = m.jaw_weights[skin.query(V)[1]]  # the skin's jaw weight over it: between the bones, and
        assert np.mean((w > 0.1) & (w < 0.9)) > 0.5 and np.mean(w < 0.1) < 0.05  # the jaw near the chin


def test_blendshape_fits_of_held_out_shapes(ict_path, held):
    assert "mouthSmile_L" not in held.rig.names and "mouthSmile_R" in held.rig.names
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(0.5,), setup=held,
                                   models=("free", "bounded"))
    free, bounded = rows
    target = ict.expression(ict_path, "mouthSmile_L", 0.5)
    neutral = _neutral_mouth_rms(held, target)
    assert free.mouth_rms < 0.5 * neutral and bounded.mouth_rms < 0.5 * neutral
    assert free.mouth_rms <= bounded.mouth_rms + 1e-9  # the bounds can only cost accuracy
    assert bounded.outside == 0 and free.outside > 0  # the free fit leaves [0, 1]
    assert free.failed == bounded.failed == 0
    table = heldout.format_table(rows)
    assert "| mouthSmile_L 0.5 | free |" in table and table.count("\n") == 3


def test_a_shape_sculpted_on_the_open_jaw_is_fitted_with_it(ict_path, held):
    # ICT's mouthClose closes the lips of an open jaw (heldout.POSED_ON): its target is
    # mouthClose+jawOpen, its jaw jawOpen's pose, and its row is named after what was fitted
    assert heldout.target_expression("mouthClose") == "mouthClose+jawOpen"
    assert heldout.target_expression("mouthSmile_L") == "mouthSmile_L"
    assert np.array_equal(heldout.target(ict_path, "mouthClose", 0.5),
                          ict.expression(ict_path, "mouthClose+jawOpen", 0.5))
    j = heldout.target_jaw(held.model, "mouthClose", 0.5)
    assert np.array_equal(j, ict.controls(held.model, jawOpen=0.5)[1]) and abs(j[0]) > 0.05
    assert not heldout.target_jaw(held.model, "mouthSmile_L").any()
    # this rig holds both shapes: the free rig fits the pair (half a jaw rotation is not half
    # jawOpen's delta: the chord's sag, about 1.5 mm at the chin, is what is left)
    (row,), _ = heldout.heldout_fits(ict_path, names=("mouthClose",), strengths=(0.5,), setup=held,
                                     models=("free",))
    target = heldout.target(ict_path, "mouthClose", 0.5)
    assert row.target == "mouthClose+jawOpen"
    assert row.mouth_rms < 0.1 * _neutral_mouth_rms(held, target)


def test_bounded_fits_keep_the_jaw_in_the_range_of_its_shapes(ict_path, held):
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(1.0,), setup=held,
                                   models=("bounded",))
    lo, hi = ict.jaw_range(held.model)
    K = held.rig.n_shapes
    box = heldout.bounds(held)  # the box the bounded fits are held to
    assert np.array_equal(box[0], np.r_[np.zeros(K), lo]) and np.array_equal(box[1], np.r_[np.ones(K), hi])
    j = rows[0].w[K:]
    assert np.all(j >= lo - 1e-12) and np.all(j <= hi + 1e-12)
    assert np.any(np.isclose(j, lo) | np.isclose(j, hi))  # the range binds: the smile pulls the jaw aside
    with pytest.raises(ValueError, match="muscle_start"):
        heldout.HeldoutOptions(muscle_start="bounded")
    with pytest.raises(ValueError, match="lip_fill: expected 'harmonic' or 'elastic'"):
        heldout.HeldoutOptions(lip_fill="tetgen")


def test_the_lips_volume_of_every_surface_by_one_fill(ict_path, held, monkeypatch):
    # lip_fill="elastic": the target and the fit both get elastic_fill's flesh (here a stand-in:
    # the harmonic fill scaled by 1.01 about the origin, so that its lips' volume is 1.01^3 times)
    filled, harmonic_fill = [], held.simulation.harmonic_fill

    class Filled:  # what elastic_fill returns, as far as heldout_fits reads it
        converged = True

        def __init__(self, X):
            self.X = X

    def spy(skin, j, **kw):
        filled.append(np.array(skin))
        return Filled(1.01 * harmonic_fill(skin, j))
    monkeypatch.setattr(held.simulation, "elastic_fill", spy)
    (row,), _ = heldout.heldout_fits(ict_path, names=("mouthStretch_R",), strengths=(0.5,), setup=held,
                                     models=("bounded",), options=heldout.HeldoutOptions(lip_fill="elastic"))
    target = ict.expression(ict_path, "mouthStretch_R", 0.5)
    assert len(filled) == 2 and np.array_equal(filled[0], target) and np.array_equal(filled[1], row.x)
    v0 = heldout.lip_volume(held.simulation, held.simulation.anatomy.X)
    harmonic = heldout.lip_volume(held.simulation, harmonic_fill(target, np.zeros(6))) / v0
    assert np.isclose(row.target_lip_volume_change + 1, 1.01 ** 3 * harmonic, rtol=1e-9)


def test_each_muscle_fit_starts_from_the_rig_fit_with_its_bounds(ict_path, held, monkeypatch):
    # muscle from the bounded rig's answer, muscle_free from the free rig's; stopped at the start
    fit_geometry, starts = fitting.fit_geometry, {}

    def spy(face, target, pose0=None, bounds=None, **kw):
        if face is held.muscle:
            starts["muscle" if bounds is not None else "muscle_free"] = np.array(pose0, dtype=float)
            raise FaceEvaluationError("stopped at the start (test)")
        return fit_geometry(face, target, bounds=bounds, **kw)
    monkeypatch.setattr(fitting, "fit_geometry", spy)
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(0.5,), setup=held,
                                   models=("free", "bounded", "muscle", "muscle_free"))
    free, bounded = rows[:2]
    assert np.array_equal(starts["muscle"], bounded.w) and np.array_equal(starts["muscle_free"], free.w)
    assert not np.allclose(free.w, bounded.w)  # two different starts
    assert [r.model for r in rows[2:]] == ["muscle", "muscle_free"] and all(r.failed == 1 for r in rows[2:])


def test_a_muscle_fit_that_cannot_start_is_a_failed_row(ict_path, held, monkeypatch):
    # the simulation fails at the fit's first point: the table records it and goes on
    def fail(w):
        raise FaceEvaluationError("the simulation did not converge at the start (forced)")
    monkeypatch.setattr(held.muscle, "evaluate", fail)
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(0.5,), setup=held,
                                   models=("muscle", "bounded"), options=heldout.HeldoutOptions(muscle_start="zero"))
    muscle, bounded = rows  # the failed fit first: the bounded one after it still ran
    assert bounded.message == "" and np.isfinite(bounded.mouth_rms) and bounded.model == "bounded"
    assert muscle.failed == 1 and muscle.iterations == 0 and np.isnan(muscle.mouth_rms)
    assert "forced" in muscle.message and muscle.of == len(held.simulation.anatomy.muscle_names) == 19  # activations
    assert muscle.target_lip_volume_change == bounded.target_lip_volume_change
    table = heldout.format_table(rows)
    assert table.count("could not start") == 1 and "nan" not in table


def test_mouth_region_is_around_the_lips(held):
    x = held.model.neutral
    lips = np.concatenate([held.model.groups["lip_upper"], held.model.groups["lip_lower"]])
    assert np.isin(lips, held.mouth).all() and len(held.mouth) < len(x) / 3


@pytest.mark.slow
def test_muscle_fit_of_a_held_out_shape(ict_path, held):
    # the simulated face, its controls held to [0, 1] like the bounded rig's, fits an expression
    # its basis does not hold better than the bounded blendshapes, with few activations and no
    # failed evaluation (measured with 5 iterations: mouth RMS 0.44 mm against 0.47 bounded, 0.44
    # free and 1.98 for the neutral; 3 of 17 activations; about 2 minutes)
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthStretch_R",), strengths=(0.5,), setup=held,
                                   options=heldout.HeldoutOptions(muscle_max_iter=3))
    free, bounded, muscle = rows
    target = ict.expression(ict_path, "mouthStretch_R", 0.5)
    assert muscle.failed == 0
    assert muscle.mouth_rms < 0.3 * _neutral_mouth_rms(held, target)
    assert muscle.mouth_rms < bounded.mouth_rms and muscle.used <= 6
    assert muscle.outside == 0  # the bounded dogleg kept the weights in [0, 1]


@pytest.mark.slow
def test_full_smile_solves_from_the_rig_warm_start(ict_path, held):
    # the controls of the bounded rig fit of mouthSmile_L at full strength: a whole expression
    # whose rig warm start inverts hundreds of tets and crushes mouth-corner skin triangles (the
    # frozen lip pairs on them pushed with forces of 1e3-1e9 and Newton never converged, before
    # stale pairs were dropped); it converges now, about 40 Newton steps
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(1.0,), setup=held,
                                   models=("bounded",))
    b, j = held.muscle.split(rows[0].w)
    fvm = held.simulation.fvm
    assert (np.linalg.det(fvm.deformation_gradients(held.simulation.warm_start(b, j))) <= 0).sum() > 100
    res = held.simulation.solve(b, j, warm="rig", raise_on_failure=False, max_iter=60, tol=1e-9)
    assert res.converged, res.message


@pytest.mark.slow
def test_the_floor_of_the_mouth_carries_the_skin_under_the_chin_with_the_jaw(ict_path, held):
    # at the rig's own jawOpen 0.5 (docs/real_rig.md, "The volumetric flesh" and "The choices on this
    # path"; the band of jaw weight 0.1-0.9 3.20 mm from the rig with the floor free, 2.16 with it
    # hung, 1.49 with its muscles too; under the chin 4.85 mm hung, 2.25 with the muscles; the
    # mouth 0.34, 0.34, 0.33 mm)
    names = ("mouthSmile_L", "mouthStretch_R")
    hung = heldout.make_heldout(ict_path, names=names, floor_muscles=False)
    free = heldout.make_heldout(ict_path, names=names, hung_floor=False, floor_muscles=False)
    assert len(held.simulation.anatomy.muscle_names) == len(hung.simulation.anatomy.muscle_names) + 2
    b, j = ict.controls(held.model, jawOpen=0.5)
    w, y = held.model.jaw_weights, held.model.neutral[:, 1]
    band = (w >= 0.1) & (w < 0.9)
    under = band & (y < y[held.model.landmarks["chin"]])
    err = {}
    for name, h in (("muscles", held), ("hung", hung), ("free", free)):
        res = h.simulation.solve(b, j, raise_on_failure=False, max_iter=60)
        assert res.converged, res.message
        e = np.sum((res.X[:h.rig.n_vertices] - h.rig.evaluate(b, j)) ** 2, axis=1)
        err[name] = np.sqrt(e[band].mean()), np.sqrt(e[h.mouth].mean()), np.sqrt(e[under].mean())
    assert err["hung"][0] < 0.8 * err["free"][0], err  # the hung floor: the band follows the jaw closer
    assert err["hung"][1] < err["free"][1] + 0.005, err  # and the mouth is no worse (0.05 mm)
    assert err["muscles"][2] < 0.7 * err["hung"][2], err  # its muscles' tracks: the skin under the chin
    assert err["muscles"][1] < err["hung"][1] + 0.005, err  # and the mouth no worse


@pytest.mark.slow
def test_the_skin_plate_keeps_the_simulated_skin_as_smooth_as_the_rigs(ict_path, held):
    # at the bounded rig fit's controls of the full smile (measured with only mouthSmile_L held
    # out: the rig's mouth crease 0.116 mm, the simulated face's 0.111 with a plate of D = 1,
    # 0.092 with D = 10 and 0.230 with the paper's one flesh; about 4 minutes)
    from reference import quasistatics

    rows, _ = heldout.heldout_fits(ict_path, names=("mouthSmile_L",), strengths=(1.0,), setup=held,
                                   models=("bounded",))
    b, j = held.muscle.split(rows[0].w)
    target, tri, mouth = ict.expression(ict_path, "mouthSmile_L", 1.0), held.model.triangles, held.mouth
    sim = held.simulation
    assert sim.skin_bending == heldout.SKIN_BENDING > 0  # the real-rig path's default
    plate = sim.solve(b, j, max_iter=80)
    one = quasistatics.MuscleSimulation(sim.anatomy, sim.rig, quasistatics.SimulationOptions(skin_bending=0.0),
                                        collisions=sim.contacts)
    flesh = one.solve(b, j, max_iter=80)
    c_rig = heldout.crease(rows[0].x, target, tri, mouth)
    c_plate = heldout.crease(plate.X[:len(target)], target, tri, mouth)
    c_one = heldout.crease(flesh.X[:len(target)], target, tri, mouth)
    assert c_one > 1.5 * c_rig  # the paper's one flesh creases here: the state tests the plate
    assert c_plate < 1.1 * c_rig


@pytest.mark.slow
def test_with_free_controls_the_muscle_fit_is_at_or_below_the_free_rigs(ict_path, held):
    # like for like (docs/real_rig.md, "What more controls could add"): both with
    # unbounded controls, the muscle model from the free rig's answer
    rows, _ = heldout.heldout_fits(ict_path, names=("mouthStretch_R",), strengths=(0.5,), setup=held,
                                   models=("free", "muscle_free"), options=heldout.HeldoutOptions(muscle_max_iter=3))
    free, muscle = rows
    assert muscle.model == "muscle_free" and muscle.failed == 0 and muscle.outside > 0  # free controls, used
    assert muscle.mouth_rms < 0.95 * free.mouth_rms  # measured 0.37 against 0.44 mm


def test_crease_measures_waves_at_the_scale_of_the_mesh_not_smooth_errors(small):
    x0, tri = small.neutral, small.triangles
    rng = np.random.default_rng(3)
    assert heldout.crease(x0 + [0.3, -0.1, 0.2], x0, tri) < 1e-12  # a rigid shift has no crease
    # a smooth error (a shape of the rig) has little; the same size of error as a wave across edges, much
    smooth = 0.5 * small.blendshape_deltas[0] / np.abs(small.blendshape_deltas[0]).max()
    wave = np.where((np.arange(len(x0)) % 2 == 0)[:, None], 1.0, -1.0) * np.abs(smooth)
    assert np.linalg.norm(wave) == pytest.approx(np.linalg.norm(smooth))
    c_smooth, c_wave = heldout.crease(x0 + smooth, x0, tri), heldout.crease(x0 + wave, x0, tri)
    assert c_smooth > 0 and c_wave > 3 * c_smooth
    # noise of depth 1 mm on some vertices: a crease of that order where it is
    noisy = rng.choice(len(x0), 20, replace=False)
    bump = np.zeros_like(x0)
    bump[noisy, 2] = 0.1
    assert 0.05 < heldout.crease(x0 + bump, x0, tri, noisy) <= 0.1
    with pytest.raises(ValueError, match="differ in shape"):
        heldout.crease(x0[:-1], x0, tri)
