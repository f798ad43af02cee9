"""Activation-length curves and their slopes, against finite differences (also at the kinks)."""

import numpy as np
import pytest

from reference import activation as act
from reference import gradcheck as gc

L0 = np.array([4.0, 2.5, 6.0])
L1 = np.array([3.0, 2.0, 4.8])


@pytest.mark.parametrize("kind", act.KINDS)
def test_range_and_endpoints(kind):
    L = np.linspace(0.5, 8.0, 200)[:, None] * np.ones(3)
    a = act.activation(L, L0, L1, kind)
    assert a.min() == 0.0 and a.max() == 1.0
    np.testing.assert_array_equal(act.activation(L0, L0, L1, kind), 0.0)
    np.testing.assert_array_equal(act.activation(L1, L0, L1, kind), 1.0)
    assert np.all(np.diff(a, axis=0) <= 0)  # shorter curve, more activation
    assert np.all(act.activation_slope(L, L0, L1, kind) <= 0)


@pytest.mark.parametrize("kind", act.KINDS)
def test_slope_fd_at_random_lengths(kind):
    L = np.random.default_rng(0).uniform(L1 + 0.01, L0 - 0.01)
    res = gc.check_jacobian(lambda x: act.activation(x, L0, L1, kind),
                            np.diag(act.activation_slope(L, L0, L1, kind)), L, tol=1e-7)
    assert res.ok, str(res)


@pytest.mark.parametrize("kind", act.KINDS)
@pytest.mark.parametrize("where", ["rest", "full"])
@pytest.mark.parametrize("side", [-1, 1])
def test_slope_fd_on_each_side_of_the_kinks(kind, where, side):
    kink = L0 if where == "rest" else L1
    L = kink + side * 1e-3  # FD steps below stay on this side of the kink
    res = gc.check_jacobian(lambda x: act.activation(x, L0, L1, kind),
                            np.diag(act.activation_slope(L, L0, L1, kind)), L, tol=1e-7,
                            steps=(1e-5, 1e-6, 1e-7))
    assert res.ok, str(res)


def test_linear_slope_value_and_smooth_continuity():
    mid = 0.5 * (L0 + L1)
    np.testing.assert_allclose(act.activation_slope(mid, L0, L1, "linear"), -1 / (L0 - L1))
    np.testing.assert_allclose(act.activation(mid, L0, L1, "smooth"), 0.5)
    # the smooth slope vanishes at both ends (C1), the linear one jumps
    for end in (L0, L1):
        assert np.abs(act.activation_slope(end + 1e-9 * np.sign(mid - end), L0, L1, "smooth")).max() < 1e-6


def test_bad_parameters():
    with pytest.raises(ValueError, match="L1 < rest length L0"):
        act.activation(L0, L0, L0 + 1)
    with pytest.raises(ValueError, match="unknown activation curve kind 'cubic'"):
        act.activation(L0, L0, L1, "cubic")
