"""The gradient-check helpers themselves: they pass correct derivatives and fail wrong ones."""

import numpy as np
import pytest

from reference import gradcheck as gc


def f(x):
    """A smooth nonlinear map R^3 -> R^4 with an exact Jacobian below."""
    return np.array([np.sin(x[0]) * x[1], x[1] ** 2 * x[2], np.exp(0.3 * x[2]), x[0] * x[1] * x[2]])


def df(x):
    return np.array([
        [np.cos(x[0]) * x[1], np.sin(x[0]), 0.0],
        [0.0, 2 * x[1] * x[2], x[1] ** 2],
        [0.0, 0.0, 0.3 * np.exp(0.3 * x[2])],
        [x[1] * x[2], x[0] * x[2], x[0] * x[1]],
    ])


X = np.array([0.7, -1.3, 2.1])


def test_numerical_jacobian_matches_exact():
    assert gc.relative_error(gc.numerical_jacobian(f, X), df(X)) < 1e-9


def test_relative_error_rule():
    # max |a - b| / max(max |a|, max |b|): relative at every scale, against the largest entry
    assert gc.relative_error(np.array([1e-3]), np.array([2e-3])) == pytest.approx(0.5)
    assert gc.relative_error(np.array([1e-3, 1e-9]), np.array([1e-3, 2e-9])) == pytest.approx(1e-6)
    assert gc.relative_error(np.array([1e3]), np.array([1e3 + 1])) == pytest.approx(1 / (1e3 + 1))
    assert gc.relative_error(np.array([1e-12]), np.array([0.0]), floor=1e-6) == pytest.approx(1e-6)
    assert gc.relative_error(np.zeros(3), np.zeros(3)) == 0.0
    assert gc.allclose(np.array([5.0]), np.array([5.0 + 4e-6]), 1e-6)
    assert not gc.allclose(np.array([5.0]), np.array([5.0 + 6e-6]), 1e-6)
    with pytest.raises(ValueError, match="shapes differ"):
        gc.relative_error(np.zeros(2), np.zeros(3))


def test_check_jacobian_passes_correct_derivative():
    result = gc.check_jacobian(f, df, X, tol=1e-8)
    assert result.ok, str(result)
    assert len(result.errors) == len(gc.DEFAULT_STEPS)


@pytest.mark.parametrize("directions", [None, np.random.default_rng(1).standard_normal((3, 3))])
def test_check_jacobian_fails_derivative_wrong_by_1e_3(directions):
    wrong = df(X) * (1 + 1e-3)
    result = gc.check_jacobian(f, wrong, X, tol=1e-6, directions=directions)
    assert not result.ok
    assert 5e-4 < result.error < 1e-2, str(result)


def test_check_jacobian_fails_single_wrong_entry():
    wrong = df(X)
    wrong[2, 2] *= 1 + 1e-3
    assert not gc.check_jacobian(f, wrong, X, tol=1e-6)


def test_check_jacobian_takes_a_sparse_jacobian_both_ways():
    """A sparse Jacobian is checked like the dense one: densified for the full comparison, used as
    ``J @ d`` (never densified: the stiffness of a mesh) along directions; wrong is caught both ways."""
    import scipy.sparse as sp

    D = np.random.default_rng(2).standard_normal((2, 3))
    for directions in (None, D):
        dense = gc.check_jacobian(f, df(X), X, tol=1e-8, directions=directions)
        sparse = gc.check_jacobian(f, sp.csr_matrix(df(X)), X, tol=1e-8, directions=directions)
        assert sparse.ok and sparse.errors == dense.errors
        wrong = sp.csr_matrix(df(X) * (1 + 1e-3))
        assert not gc.check_jacobian(f, wrong, X, tol=1e-6, directions=directions)


def test_check_jacobian_rejects_wrong_shape():
    with pytest.raises(ValueError, match="expected"):
        gc.check_jacobian(f, df(X)[:, :2], X)


def test_taylor_order_two_for_correct_and_about_one_for_wrong():
    good = gc.taylor_test(f, df, X)
    assert abs(good.order - 2) < 0.1, str(good)
    assert np.all(good.r1 < good.r0)
    bad = gc.taylor_test(f, df(X) * (1 + 1e-3), X)
    assert bad.order < 1.6, str(bad)


def test_taylor_with_jvp_matches_matrix_form():
    a = gc.taylor_test(f, df, X)
    b = gc.taylor_test(f, None, X, jvp=lambda x, d: df(x) @ d)
    np.testing.assert_allclose(a.r1, b.r1)


def test_taylor_linear_function_has_no_remainder():
    A = np.random.default_rng(0).standard_normal((5, 3))
    with pytest.warns(RuntimeWarning, match="round-off"):
        res = gc.taylor_test(lambda x: A @ x, A, X)
    assert res.roundoff
