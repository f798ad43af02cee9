"""Powell's dogleg and the bounded nlopt path."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from reference import optimize as opt


def rosenbrock(x):
    return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])


def rosenbrock_jac(x):
    return np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])


def test_rosenbrock_from_the_classic_start():
    res = opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], gtol=1e-14, xtol=1e-15)
    assert res.success, res.message
    assert np.abs(res.x - 1).max() < 1e-8
    assert res.nit < 60
    assert np.all(np.diff(res.history) <= 0)  # a trust-region method never goes uphill


def test_madsen_problem_agrees_with_scipy():
    """Madsen's test problem (as in Lourakis' levmar suite): a minimum with non-zero residual."""
    f = lambda x: np.array([x[0] ** 2 + x[1] ** 2 + x[0] * x[1], np.sin(x[0]), np.cos(x[1])])
    jac = lambda x: np.array([[2 * x[0] + x[1], 2 * x[1] + x[0]], [np.cos(x[0]), 0], [0, -np.sin(x[1])]])
    res = opt.dogleg(f, jac, [3.0, 1.0], gtol=1e-12)
    ref = least_squares(f, [3.0, 1.0], jac=jac, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert res.success
    assert np.abs(res.x - ref.x).max() < 1e-7
    assert abs(res.cost - ref.cost) < 1e-12
    assert res.cost > 0.1  # the residual does not vanish at the minimum


def test_linear_least_squares_gives_the_normal_equations_answer():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((30, 6))
    b = rng.standard_normal(30)
    res = opt.dogleg(lambda x: A @ x - b, lambda x: A, np.zeros(6), radius=0.1)  # a small radius first
    normal = np.linalg.solve(A.T @ A, A.T @ b)
    assert np.abs(res.x - normal).max() < 1e-10
    assert res.status in (1, 2)


def test_exponential_fit_agrees_with_scipy():
    t = np.linspace(0, 3, 25)
    y = 2.0 * np.exp(-1.3 * t) + 0.5 + 0.01 * np.sin(7 * t)
    f = lambda p: p[0] * np.exp(-p[1] * t) + p[2] - y
    jac = lambda p: np.stack([np.exp(-p[1] * t), -p[0] * t * np.exp(-p[1] * t), np.ones_like(t)], 1)
    res = opt.dogleg(f, jac, [1.0, 0.5, 0.0])
    ref = least_squares(f, [1.0, 0.5, 0.0], jac=jac, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert np.abs(res.x - ref.x).max() < 1e-8


def test_dogleg_step_kinds_and_radius():
    J = np.diag([1.0, 10.0])
    r = np.array([1.0, 1.0])
    g = J.T @ r
    h, kind = opt.dogleg_step(J, r, g, 10.0)
    assert kind == "gauss-newton" and np.allclose(J @ h, -r)
    for radius in (1e-3, 0.5):
        h, kind = opt.dogleg_step(J, r, g, radius)
        assert kind in ("steepest", "dogleg") and abs(np.linalg.norm(h) - radius) < 1e-12


def _logged(caplog, call):
    caplog.clear()
    with caplog.at_level("INFO", logger="reference.optimize"):
        out = call()
    return out, [r.getMessage() for r in caplog.records if r.name == "reference.optimize"]


def test_progress_and_bad_input(caplog):
    _, lines = _logged(caplog, lambda: opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], max_iter=3))
    assert len(lines) == 3 and lines[0].startswith("dogleg")
    with pytest.raises(ValueError, match="Jacobian has shape"):
        opt.dogleg(rosenbrock, lambda x: np.zeros((3, 2)), [0.0, 0.0])
    with pytest.raises(ValueError, match="not finite"):
        opt.dogleg(lambda x: np.array([np.nan]), lambda x: np.zeros((1, 2)), [0.0, 0.0])


def test_bounded_path_respects_bounds_and_matches_dogleg_when_inactive():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((20, 5))
    target = np.array([0.2, 0.5, 0.8, 1.6, -0.4])  # the last two outside [0, 1]
    b = A @ target
    fg = lambda x: (0.5 * np.sum((A @ x - b) ** 2), A.T @ (A @ x - b))
    lower, upper = np.zeros(5), np.ones(5)
    res = opt.minimize_bounded(fg, np.full(5, 0.5), lower, upper)
    assert res.success
    assert np.all(res.x >= lower) and np.all(res.x <= upper)
    assert res.x[3] == pytest.approx(1.0) and res.x[4] == pytest.approx(0.0)  # active bounds
    # KKT: the gradient points out of the box at active bounds, vanishes at free entries
    free = (res.x > 1e-8) & (res.x < 1 - 1e-8)
    assert np.abs(res.jac[free]).max() < 1e-5
    # with wide bounds it finds the unconstrained answer, as the dogleg does
    wide = opt.minimize_bounded(fg, np.zeros(5), np.full(5, -5.0), np.full(5, 5.0))
    free_fit = opt.dogleg(lambda x: A @ x - b, lambda x: A, np.zeros(5))
    assert np.abs(wide.x - free_fit.x).max() < 1e-6
    assert np.abs(free_fit.x - target).max() < 1e-8
    with pytest.raises(ValueError, match="lower bound above upper"):
        opt.minimize_bounded(fg, np.zeros(5), upper, lower)


def test_trial_points_stay_in_the_domain_where_the_function_is_defined():
    # r(x) = x - (10, 0): the minimiser lies outside |x_0| <= 1, where fun refuses to go; the
    # dogleg stops on the domain's edge, having evaluated nothing outside it
    seen = []

    def fun(x):
        seen.append(np.array(x))
        if abs(x[0]) > 1:
            raise ValueError(f"x_0 = {x[0]} outside [-1, 1]")
        return x - [10.0, 0.0]

    lower, upper = np.array([-1.0, -np.inf]), np.array([1.0, np.inf])
    res = opt.dogleg(fun, lambda x: np.eye(2), [0.0, 3.0], domain=(lower, upper))
    assert res.success and np.all(np.abs(np.array(seen)[:, 0]) <= 1)
    assert res.x == pytest.approx([1.0, 0.0])
    with pytest.raises(ValueError, match="outside"):  # without it the first step leaves the domain
        opt.dogleg(fun, lambda x: np.eye(2), [0.0, 3.0])
    with pytest.raises(ValueError, match="start lies outside the domain"):
        opt.dogleg(lambda x: x - [10.0, 0.0], lambda x: np.eye(2), [2.0, 0.0], domain=(lower, upper))
    # with caller's bounds as well, the step keeps to both boxes
    both = opt.dogleg(fun, lambda x: np.eye(2), [0.0, 3.0], domain=(lower, upper), bounds=([-5, 1], [5, 5]))
    assert both.x == pytest.approx([1.0, 1.0])


def test_a_domain_the_steps_stay_inside_changes_nothing():
    plain = opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], gtol=1e-14, xtol=1e-15)
    wide = opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], gtol=1e-14, xtol=1e-15,
                      domain=([-10.0, -10.0], [10.0, 10.0]))
    assert np.array_equal(plain.x, wide.x) and np.array_equal(plain.history, wide.history)


def _tanh_problem():
    rng = np.random.default_rng(0)
    A, b = rng.standard_normal((60, 6)), rng.standard_normal(60)
    return (lambda x: np.tanh(A @ x) - 0.5 * b), (lambda x: (1 - np.tanh(A @ x) ** 2)[:, None] * A)


def test_no_evaluations_wasted_at_convergence():
    # before the relative rule and the shrinking radius, this problem took 54 evaluations, 45 of
    # them rejected while the radius halved from 3 to 1e-12 around an unchanging Gauss-Newton step
    f, jac = _tanh_problem()
    res = opt.dogleg(f, jac, np.zeros(6))
    ref = least_squares(f, np.zeros(6), jac=jac, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert res.success and res.status == 4
    assert abs(res.cost - ref.cost) <= 1e-13 * ref.cost and np.abs(res.x - ref.x).max() < 1e-6
    assert res.nfev <= 10 and res.rejected <= 1


def test_a_rejected_step_shrinks_the_radius_below_its_length(caplog):
    f, jac = _tanh_problem()
    lines, calls = [], [0]

    def failing_once(x):
        calls[0] += 1
        if calls[0] == 2:  # the first trial point: the model "fails" there
            raise RuntimeError("no answer here")
        return f(x)

    res, lines = _logged(caplog, lambda: opt.dogleg(failing_once, jac, np.zeros(6), radius=100.0))
    assert res.rejected == 1 and res.failed == 1 and "no answer here" in lines[0]
    radius_after = float(lines[1].split("radius ")[1].split()[0])
    first_step = float(lines[1].split("step ")[1].split()[0])
    assert radius_after <= 0.5 * first_step + 1e-12  # not the old radius / 2 = 50
    assert res.success


def test_interrupted_fit_returns_the_best_point_so_far():
    f, jac = _tanh_problem()
    seen, calls = [], [0]

    def interrupted(x):
        calls[0] += 1
        if calls[0] == 4:
            raise KeyboardInterrupt
        return f(x)

    res = opt.dogleg(interrupted, jac, np.zeros(6), callback=lambda x, c: seen.append(c))
    assert res.status == -1 and not res.success and "interrupted" in res.message
    assert res.cost == min(seen) < seen[0]  # the best accepted point, below the start
    assert np.abs(0.5 * f(res.x) @ f(res.x) - res.cost) < 1e-12


def test_bounded_dogleg_on_a_linear_problem_matches_bvls():
    """With bounds, the fit of a linear model is a bounded linear least-squares problem: the
    bounded dogleg must land on SciPy's BVLS answer, with some bounds active there."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    A, b = rng.standard_normal((40, 7)), rng.standard_normal(40)
    lower, upper = np.zeros(7), np.ones(7)
    lower[6] = upper[6] = 0.3  # a control pinned by its bounds
    ref = lsq_linear(A[:, :6], b - 0.3 * A[:, 6], bounds=(lower[:6], upper[:6]), method="bvls")
    seen = []
    res = opt.dogleg(lambda x: A @ x - b, lambda x: A, np.full(7, 0.5), bounds=(lower, upper), gtol=1e-12,
                     callback=lambda x, c: seen.append(x))
    assert res.success, res.message
    active = (ref.x <= 1e-12) | (ref.x >= 1 - 1e-12)
    assert active.sum() >= 2  # the bounds matter at the answer
    assert np.abs(res.x[:6] - ref.x).max() < 1e-9 and res.x[6] == 0.3
    assert all(np.all(x >= lower) and np.all(x <= upper) for x in seen)
    # the unbounded answer is elsewhere (so the test is not passing by accident)
    assert np.abs(np.linalg.lstsq(A[:, :6], b - 0.3 * A[:, 6], rcond=None)[0] - ref.x).max() > 0.1


def test_bounded_dogleg_on_a_nonlinear_problem_matches_scipy_trf():
    """Rosenbrock held to x_0 <= 0.8 (the minimum at (1, 1) out of reach): SciPy's bounded
    trust-region reflective method is the independent answer."""
    lower, upper = np.array([-2.0, -2.0]), np.array([0.8, 2.0])
    res = opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], bounds=(lower, upper), gtol=1e-12, max_iter=200)
    ref = least_squares(rosenbrock, [-1.2, 1.0], jac=rosenbrock_jac, bounds=(lower, upper), method="trf",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert res.success, res.message
    assert res.x[0] == 0.8  # on the bound
    assert np.abs(res.x - ref.x).max() < 1e-7 and abs(res.cost - ref.cost) < 1e-12
    assert np.abs(opt.projected_gradient(res.grad, res.x, lower, upper)).max() < 1e-10
    assert abs(res.grad[0]) > 0.1  # the plain gradient is not zero there: the bound holds it


def test_bounded_dogleg_refuses_crossed_bounds():
    with pytest.raises(opt.InputError, match="lower bound above upper"):
        opt.dogleg(rosenbrock, rosenbrock_jac, [0.0, 0.0], bounds=([1.0, 0.0], [0.0, 1.0]))


def test_reduced_model_is_the_same_linear_model_on_n_rows():
    """A tall (J, r) with zero rows (an image fit's uncovered pixels) and its reduced (R, c): the
    model |r + J h|^2 differs by one constant for every h, and the box step is the same."""
    rng = np.random.default_rng(4)
    J = rng.standard_normal((400, 6))
    J[rng.random(400) < 0.4] = 0.0  # rows that do not depend on x
    r = rng.standard_normal(400)
    R, c = opt.reduced_model(J, r)
    assert R.shape == (6, 6) and c.shape == (6,)
    H = rng.standard_normal((5, 6))
    full = np.array([np.sum((r + J @ h) ** 2) for h in H])
    small = np.array([np.sum((c + R @ h) ** 2) for h in H])
    assert np.ptp(full - small) < 1e-9 * full.max() and np.ptp(full) > 1.0  # one constant, and h matters
    x, lo, hi = np.zeros(6), np.full(6, -0.05), np.full(6, 0.08)
    h_full, kind_full = opt.box_step(J, r, x, lo, hi, 1.0)
    h_small, kind_small = opt.box_step(R, c, x, lo, hi, 1.0)
    assert kind_full == kind_small == "box" and np.abs(h_full - h_small).max() < 1e-12
    short = opt.reduced_model(J[:10], r[:10])  # not tall: returned as it is
    assert short[0] is not None and short[0].shape == (10, 6)


@pytest.mark.parametrize("settings, named", [
    ({"max_iter": -1}, "max_iter"), ({"max_iter": 2.5}, "max_iter"), ({"gtol": -1e-3}, "gtol"),
    ({"radius": 0.0}, "radius"), ({"ftol_rel": np.nan}, "ftol_rel"), ({"reject": "RuntimeError"}, "reject"),
    ({"maxiter": 3}, "maxiter"),
])
def test_dogleg_refuses_bad_settings_by_name(settings, named):
    """The settings are checked in one place (DoglegOptions), by keyword or as a record, and an
    unknown name (scipy's spelling) is refused rather than ignored."""
    with pytest.raises(ValueError, match=named):
        opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], **settings)
    if named != "maxiter":
        with pytest.raises(ValueError, match=named):
            opt.DoglegOptions(**settings)
    kept = opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0], options=opt.DoglegOptions(max_iter=3))
    assert kept.nit == 3 and opt.dogleg(rosenbrock, rosenbrock_jac, [-1.2, 1.0],
                                        options=opt.DoglegOptions(max_iter=3), max_iter=5).nit == 5
