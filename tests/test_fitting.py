"""The fits of Eq. 12-16 through the one face interface."""

import numpy as np
import pytest

from reference import anatomy, face, fitting, geometry, render, rig
from reference import gradcheck as gc
from reference import quasistatics as qs


@pytest.fixture(scope="module")
def bf(tiny):
    return face.BlendshapeFace(rig.Rig.from_model(tiny))


@pytest.fixture(scope="module")
def mf(tiny):
    r = rig.Rig.from_model(tiny)
    return face.MuscleFace(qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), r))


@pytest.fixture(scope="module")
def scene(tiny):
    camera = render.Camera.facing(tiny.neutral, 160, 120)
    return camera, render.Renderer(camera, tiny.triangles, len(tiny.neutral), background=(0.1, 0.1, 0.12))


THETA, T = np.array([0.05, -0.08, 0.03]), np.array([0.3, -0.2, 0.5])


def controls(f, **values):
    w = np.zeros(f.n_controls)
    for name, v in values.items():
        w[f.names.index(name)] = v
    return w


def test_pose_packs_and_unpacks():
    p = fitting.Pose(np.arange(4.0), np.array([1.0, 2, 3]), np.array([4.0, 5, 6]))
    q = fitting.Pose.unpack(p.pack(), 4)
    assert np.array_equal(q.w, p.w) and np.array_equal(q.theta, p.theta) and np.array_equal(q.t, p.t)


def test_geometry_fit_recovers_rig_controls_and_head_motion(bf):
    w_true = controls(bf, AU12_L=0.6, AU18=0.4, AU1=0.3, jaw_rx=0.05)
    target = face.rigid_transform(bf.evaluate(w_true), THETA, T)
    fit = fitting.fit_geometry(bf, target, lam=0.0)
    assert fit.result.success
    assert np.abs(fit.pose.w - w_true).max() < 1e-6
    assert np.abs(fit.pose.theta - THETA).max() < 1e-6 and np.abs(fit.pose.t - T).max() < 1e-6
    assert fit.report["rms_error"] < 1e-6
    # with the paper's lambda = 1e-6 the answer moves by about lambda
    reg = fitting.fit_geometry(bf, target, lam=1e-6)
    assert 1e-9 < np.abs(reg.pose.w - w_true).max() < 1e-4
    # a subset of vertices in correspondence suffices here
    sub = fitting.fit_geometry(bf, target, lam=0.0, vertices=np.arange(0, len(target), 2))
    assert np.abs(sub.pose.w - w_true).max() < 1e-6


def test_geometry_fit_recovers_muscle_controls(mf, caplog):
    w_true = controls(mf, AU12_L=0.5, AU18=0.3, jaw_rx=0.03)
    target = face.rigid_transform(mf.evaluate(w_true), THETA, T)
    with caplog.at_level("INFO", logger="reference"):
        fit = fitting.fit_geometry(mf, target, lam=0.0)
    lines = [r.getMessage() for r in caplog.records if r.name == "reference.optimize"]
    assert lines and lines[0].startswith("dogleg")  # one logged line per iteration
    assert np.abs(fit.pose.w - w_true).max() < 1e-6
    assert np.abs(fit.pose.t - T).max() < 1e-6
    assert fit.report["rms_error"] < 1e-6


def test_bounded_geometry_fit(bf):
    """nlopt with the adjoint gradient: bounds hold, and where they are inactive it reaches the
    dogleg's answer."""
    n = bf.n_controls
    lower = np.r_[np.zeros(n - 6), np.full(6, -0.5), np.full(6, -np.inf)]
    upper = np.r_[np.ones(n - 6), np.full(6, 0.5), np.full(6, np.inf)]
    w_inside = controls(bf, AU12_L=0.6, AU18=0.4, jaw_rx=0.05)
    target = face.rigid_transform(bf.evaluate(w_inside), THETA, T)
    bounded = fitting.fit_geometry(bf, target, lam=0.0, method="nlopt", bounds=(lower, upper))
    free = fitting.fit_geometry(bf, target, lam=0.0)
    assert np.abs(bounded.pose.w - free.pose.w).max() < 1e-5
    w_outside = controls(bf, AU12_L=1.4, AU18=0.4)  # beyond the upper bound
    target = face.rigid_transform(bf.evaluate(w_outside), THETA, T)
    clipped = fitting.fit_geometry(bf, target, lam=0.0, method="nlopt", bounds=(lower, upper))
    assert np.all(clipped.pose.pack() >= lower - 1e-12) and np.all(clipped.pose.pack() <= upper + 1e-12)
    assert clipped.pose.w[bf.names.index("AU12_L")] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs bounds"):
        fitting.fit_geometry(bf, target, method="nlopt")


@pytest.mark.parametrize("fit_rigid, max_iter", [(False, 5), (True, 40)])
def test_geometry_fit_to_a_far_target_keeps_its_trial_jaw_in_the_rigs_range(bf, tiny, fit_rigid, max_iter):
    # the neutral 10 m up: the dogleg's steps push the jaw rotation past what the rig accepts
    # (+-pi rad, +-100 cm); the fit keeps its trial points inside that box instead of stopping
    # with an error about a j the caller never passed
    seen = []
    evaluate = bf.evaluate

    class Watched:
        rig, n_controls, names = bf.rig, bf.n_controls, bf.names
        jacobian, vjp = bf.jacobian, bf.vjp

        def evaluate(self, w):
            seen.append(np.array(w))
            return evaluate(w)

    fit = fitting.fit_geometry(Watched(), tiny.neutral + [0.0, 1000.0, 0.0], fit_rigid=fit_rigid, max_iter=max_iter)
    j = np.array(seen)[:, -6:]
    assert np.all(np.abs(j) <= rig.JAW_LIMITS)
    assert np.abs(j[:, 0]).max() > 2.0  # the fit did go far: the rotation reached toward its limit
    assert fit.result.history[-1] < fit.result.history[0]


@pytest.mark.parametrize("which", ["bf", "mf"])
def test_geometry_objective_gradient(which, request):
    """The nlopt path's gradient (by face.vjp: an adjoint solve for the muscle face) equals
    J^T r and central differences of F, with and without the rigid part."""
    f = request.getfixturevalue(which)
    target = face.rigid_transform(f.evaluate(controls(f, AU12_L=0.5, AU18=0.3)), THETA, T)
    p = fitting.Pose(controls(f, AU12_L=0.3, AU1=0.2, jaw_rx=0.02), THETA * 0.5, T * 0.5).pack()
    n_w = f.n_controls
    for fixed, q in ((None, p), (p[n_w:], p[:n_w])):
        fun, jac, fun_and_grad = fitting.geometry_objective(f, target, 1e-3, np.arange(0, len(target), 3), fixed)
        F, g = fun_and_grad(q)
        r = fun(q)
        assert F == pytest.approx(0.5 * r @ r, rel=1e-12) and F > 1e-3
        assert np.abs(g - jac(q).T @ r).max() < 1e-9 * np.abs(g).max()
        dirs = np.random.default_rng(9).standard_normal((2, len(q))) * 0.3
        res = gc.check_jacobian(lambda v: fun_and_grad(v)[0], g[None], q, tol=1e-6, directions=dirs,
                                steps=(1e-4, 1e-5))
        assert res.ok, str(res)


def test_smoothness_matrix_is_the_sum_over_edges(tiny):
    L = fitting.smoothness_matrix(tiny.triangles, len(tiny.neutral))
    c = np.random.default_rng(0).random((len(tiny.neutral), 3))
    e = geometry.mesh_edges(tiny.triangles)
    assert len(e) > len(tiny.neutral)
    assert c.reshape(-1) @ (L @ c.reshape(-1)) == pytest.approx(np.sum((c[e[:, 0]] - c[e[:, 1]]) ** 2))


def test_light_and_albedo_from_a_neutral_image(tiny, scene):
    _, renderer = scene
    true_light = render.default_light()
    image = renderer.render(tiny.neutral, tiny.albedo, true_light).image
    flat = np.zeros((9, 3))
    flat[0] = 0.8 / render.SH_CONSTANTS[0]
    start = renderer.render(tiny.neutral, np.full((len(tiny.neutral), 3), 0.6), flat)
    start_rms = np.sqrt(np.mean((start.image - image)[start.covered] ** 2))
    out = fitting.fit_light_albedo(renderer, tiny.neutral, image, np.full((len(tiny.neutral), 3), 0.6), flat)
    assert np.all(np.diff(out["energy"]) <= 1e-12 * out["energy"][0])  # alternating solves never go uphill
    assert out["rms"] < 0.02 < start_rms
    assert np.corrcoef(out["albedo"].ravel(), tiny.albedo.ravel())[0, 1] > 0.9
    # a light smoothness reproduces the image closely (the albedo absorbs what the light misses)
    grey = np.full((len(tiny.neutral), 3), 0.6)
    loose = fitting.fit_light_albedo(renderer, tiny.neutral, image, grey, flat, lam=1e-3)
    assert loose["rms"] < 0.003
    with pytest.raises(ValueError, match=r"image: expected shape"):
        fitting.fit_light_albedo(renderer, tiny.neutral, image[:10], tiny.albedo, flat)


def test_curve_residual_jacobian(tiny, bf, scene):
    camera, _ = scene
    w = controls(bf, AU12_L=0.5, AU26=0.2)
    target = face.rigid_transform(bf.evaluate(controls(bf, AU12_L=0.8, AU18=0.2)), THETA, T)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    p = fitting.Pose(w, THETA * 0.5, T * 0.5).pack()

    def residual(q):
        x, _ = fitting._posed(bf, q)
        return fitting.curve_residuals(camera, x, tiny.curves, drawn)

    x, dx_dp = fitting._posed(bf, p)
    r, J = fitting.curve_residuals(camera, x, tiny.curves, drawn, dx_dp)
    assert np.abs(r).max() > 0.5  # pixels apart: not a vacuous check
    res = gc.check_jacobian(residual, J, p, tol=1e-6, steps=(1e-6, 1e-7))
    assert res.ok, str(res)
    with pytest.raises(KeyError, match="no model curve"):
        fitting.curve_residuals(camera, x, tiny.curves, {"nose": drawn["eye_upper_L"]})


@pytest.mark.parametrize("which", ["bf", "mf"])
def test_curves_objective_full_jacobian(tiny, scene, which, request):
    """Eq. 15's whole residual (curve rows and the regulariser rows) by central differences,
    and the nlopt gradient against J^T r, for both faces."""
    f = request.getfixturevalue(which)
    camera, _ = scene
    target = face.rigid_transform(f.evaluate(controls(f, AU12_L=0.8, AU18=0.2)), THETA, T)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    p = fitting.Pose(controls(f, AU12_L=0.5, AU1=0.3, jaw_rx=0.02), THETA * 0.5, T * 0.5).pack()
    fun, jac, fun_and_grad = fitting.curves_objective(f, camera, fitting.DrawnCurves(tiny.curves, drawn), lam=0.7)
    r, J = fun(p), jac(p)
    n_w = f.n_controls
    assert np.abs(r[-n_w:]).max() > 0.1 and np.abs(r[:-n_w]).max() > 0.5  # both blocks act
    if which == "bf":  # every column
        res = gc.check_jacobian(fun, J, p, tol=1e-6, steps=(1e-6, 1e-7))
    else:  # the simulation converges to 1e-9: larger steps, along random directions
        dirs = np.random.default_rng(3).standard_normal((3, len(p))) * 0.3
        res = gc.check_jacobian(fun, J, p, tol=1e-6, directions=dirs, steps=(1e-4, 1e-5))
    assert res.ok, str(res)
    F, g = fun_and_grad(p)
    assert F == pytest.approx(0.5 * r @ r, rel=1e-12) and np.abs(g - J.T @ r).max() < 1e-12 * np.abs(g).max()


def test_curve_fit_reaches_the_drawn_curves(tiny, bf, scene):
    camera, _ = scene
    w_true = controls(bf, AU12_L=0.7, AU18=0.3)
    target = face.rigid_transform(bf.evaluate(w_true), THETA, T)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    start = fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), pose0=fitting.Pose(np.zeros(bf.n_controls)), max_iter=1)
    fit = fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), max_iter=30)
    assert fit.report["curve_rms_px"] < 0.25 * start.report["curve_rms_px"]
    assert fit.report["curve_rms_px"] < 0.5


def test_shading_objective_full_jacobian(tiny, bf, scene):
    """Eq. 16's whole residual (pyramid, curve and prior rows) by central differences, on a target
    the model does not reproduce (other controls, other light, noise), where every block is
    non-zero.  The image rows are differentiable only while no pixel changes triangle: steps of
    1e-7 along random directions stay inside that (the check fails loudly if one does not)."""
    camera, renderer = scene
    rng = np.random.default_rng(7)
    w_true = controls(bf, AU12_L=0.6, AU18=0.4, jaw_rx=0.05)
    target = face.rigid_transform(bf.evaluate(w_true), THETA, T)
    image = renderer.render(target, tiny.albedo * 0.9, 1.1 * render.default_light()).image
    image = image + 0.01 * rng.standard_normal(image.shape)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    start = fitting.Pose(controls(bf, AU12_L=0.4, AU1=0.2, jaw_rx=0.03), THETA * 0.9, T * 0.9)
    fun, jac, fun_and_grad, _ = fitting.shading_objective(bf, renderer, image, tiny.albedo, render.default_light(),
                                                          np.zeros(bf.n_controls), fitting.DrawnCurves(tiny.curves, drawn),
                                                          shading=fitting.ShadingOptions(lam_curves=1e-3, lam_prior=0.5,
                                                                                         levels=3))
    p = start.pack()
    r, J = fun(p), jac(p)
    n_w = bf.n_controls
    n_curve = sum(2 * len(q) for q in drawn.values())
    image_rows = len(r) - n_curve - n_w
    assert np.abs(r[:image_rows]).max() > 0.05 and np.abs(r[image_rows:-n_w]).max() > 1e-3
    assert np.abs(r[-n_w:]).max() > 0.1  # the pyramid, curve and prior blocks all act
    assert np.abs(J[:image_rows]).max() > 0.1 and np.abs(J[image_rows:-n_w]).max() > 1e-2
    dirs = rng.standard_normal((4, len(p))) * np.concatenate([np.full(n_w, 0.3), np.full(6, 0.05)])
    res = gc.check_jacobian(fun, J, p, tol=1e-5, directions=dirs, steps=(1e-7, 1e-8))
    assert res.ok, str(res)
    F, g = fun_and_grad(p)
    assert F == pytest.approx(0.5 * r @ r, rel=1e-12) and np.abs(g - J.T @ r).max() < 1e-12 * np.abs(g).max()


def test_image_fits_recover_controls_from_an_image(tiny, bf, scene):
    """The paper's order, on an image the blendshape model made (true light and albedo, a head
    motion to undo): curves (Eq. 15), then shading (Eq. 16) from there.  The controls come back
    to 1e-4 (stated tolerance; measured 5e-8) when the prior towards the curve fit is negligible."""
    camera, renderer = scene
    light = render.default_light()
    w_true = controls(bf, AU12_L=0.6, AU18=0.4, AU1=0.3, jaw_rx=0.05)
    target = face.rigid_transform(bf.evaluate(w_true), THETA, T)
    image = renderer.render(target, tiny.albedo, light).image
    drawn = fitting.project_curves(camera, target, tiny.curves)
    curves = fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), max_iter=30)
    assert np.abs(curves.pose.w - w_true).max() > 1e-2  # curves alone do not pin the controls down
    fit = fitting.fit_shading(bf, renderer, image, tiny.albedo, light, curves.pose, fitting.DrawnCurves(tiny.curves, drawn),
                              shading=fitting.ShadingOptions(lam_prior=1e-8), max_iter=60)
    assert fit.result.success
    assert np.abs(fit.pose.w - w_true).max() < 1e-4
    assert np.abs(fit.pose.t - T).max() < 1e-4 and np.abs(fit.pose.theta - THETA).max() < 1e-4
    assert fit.report["image_rms"] < 1e-4
    with pytest.raises(ValueError, match=r"image: expected shape"):
        fitting.fit_shading(bf, renderer, image[:5], tiny.albedo, light, curves.pose)


def test_image_fits_bring_the_muscle_model_close(tiny, mf, scene):
    """The same pipeline with the muscle model on an image it made: closer to the true controls
    after shading than after the curves, and the image close (stated tolerance: image RMS 0.01;
    the simulated face answers some controls weakly, so the dogleg needs many more iterations
    to reach the blendshape test's 1e-4)."""
    camera, renderer = scene
    light = render.default_light()
    w_true = controls(mf, AU12_L=0.5, AU18=0.3, jaw_rx=0.03)
    target = face.rigid_transform(mf.evaluate(w_true), THETA, T)
    image = renderer.render(target, tiny.albedo, light).image
    drawn = fitting.project_curves(camera, target, tiny.curves)
    curves = fitting.fit_curves(mf, camera, fitting.DrawnCurves(tiny.curves, drawn), max_iter=20)
    fit = fitting.fit_shading(mf, renderer, image, tiny.albedo, light, curves.pose, fitting.DrawnCurves(tiny.curves, drawn),
                              shading=fitting.ShadingOptions(lam_prior=1e-8), max_iter=25)
    before, after = np.abs(curves.pose.w - w_true).max(), np.abs(fit.pose.w - w_true).max()
    assert after < 0.5 * before
    assert np.abs(fit.pose.t - T).max() < 0.02
    assert fit.report["image_rms"] < 0.01


@pytest.mark.parametrize("stage", ["curves", "shading"])
def test_temporal_term_rows_and_jacobian(tiny, bf, scene, stage):
    """The temporal term of a performance, ``lambda_t |w - w_prev|^2``, as the last block of rows
    of the curve and the shading objectives: its rows equal ``sqrt(lambda_t) (w - w_prev)``, its
    Jacobian matches central differences (the block alone, whose entries the other blocks' would
    dwarf, and the whole residual), and it is absent when off."""
    camera, renderer = scene
    w_true = controls(bf, AU12_L=0.6, AU18=0.4, jaw_rx=0.05)
    target = face.rigid_transform(bf.evaluate(w_true), THETA, T)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    p = fitting.Pose(controls(bf, AU12_L=0.4, AU1=0.2, jaw_rx=0.03), THETA * 0.9, T * 0.9).pack()
    w_prev = controls(bf, AU12_L=0.2, AU26=0.5, jaw_rx=0.01)
    n_w, lam_t = bf.n_controls, 0.3

    def objective(temporal=None):
        drawn_curves = fitting.DrawnCurves(tiny.curves, drawn)
        if stage == "curves":
            return fitting.curves_objective(bf, camera, drawn_curves, lam=0.7, temporal=temporal)
        image = renderer.render(target, tiny.albedo, render.default_light()).image
        return fitting.shading_objective(bf, renderer, image, tiny.albedo, render.default_light(),
                                         np.zeros(n_w), drawn_curves, temporal,
                                         fitting.ShadingOptions(lam_curves=1e-3, lam_prior=0.5))

    fun, jac, fun_and_grad = objective(fitting.Temporal(w_prev, lam_t))[:3]
    off = objective()[0]
    r, J = fun(p), jac(p)
    assert len(r) == len(off(p)) + n_w and np.array_equal(r[:-n_w], off(p))  # one more block, at the end
    assert np.allclose(r[-n_w:], np.sqrt(lam_t) * (p[:n_w] - w_prev), rtol=0, atol=1e-15)
    assert np.abs(r[-n_w:]).max() > 0.1  # the block acts
    res = gc.check_jacobian(lambda q: fun(q)[-n_w:], J[-n_w:], p, tol=1e-9, steps=(1e-6,))
    assert res.ok, str(res)
    rng = np.random.default_rng(11)
    dirs = rng.standard_normal((3, len(p))) * np.concatenate([np.full(n_w, 0.3), np.full(6, 0.05)])
    res = gc.check_jacobian(fun, J, p, tol=1e-5, directions=dirs, steps=(1e-7, 1e-8))
    assert res.ok, str(res)
    F, g = fun_and_grad(p)
    assert F == pytest.approx(0.5 * r @ r, rel=1e-12)
    assert len(objective(fitting.Temporal(w_prev, 0.0))[0](p)) == len(off(p))  # lambda_t = 0: off


def test_temporal_term_pulls_a_fit_towards_the_previous_frame(tiny, bf, scene):
    """A strong temporal term keeps the curve fit's controls near the previous frame's and the
    report gives its value; without it the fit goes to the drawn curves."""
    camera, _ = scene
    target = face.rigid_transform(bf.evaluate(controls(bf, AU12_L=0.7, AU18=0.3)), THETA, T)
    drawn = fitting.project_curves(camera, target, tiny.curves)
    w_prev = np.zeros(bf.n_controls)
    free = fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), max_iter=20)
    held = fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), max_iter=20,
                              temporal=fitting.Temporal(w_prev, 1e4))
    assert "temporal" not in free.report and held.report["lam_temporal"] == 1e4
    assert np.abs(held.pose.w).max() < 0.2 * np.abs(free.pose.w).max()
    assert held.report["temporal"] == pytest.approx(1e4 * np.sum(held.pose.w ** 2), rel=1e-12)
    with pytest.raises(ValueError, match="w_previous"):
        fitting.fit_curves(bf, camera, fitting.DrawnCurves(tiny.curves, drawn), temporal=fitting.Temporal(np.zeros(3), 1.0))
