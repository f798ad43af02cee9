"""IPC's barrier on true distances (reference.barrier): every closest-feature case, the barrier,
the mollifier, by finite differences, by brute force, and against IPC Toolkit."""

import numpy as np
import pytest

from reference import barrier as bar
from reference import gradcheck as gc

ipctk = pytest.importorskip("ipctk")

TRIANGLE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.9, 0.0]])
# one point per point-triangle case, above (z != 0) the triangle's plane
PT_POINTS = {"P_T0": [-0.3, -0.2, 0.3], "P_T1": [1.4, -0.2, 0.2], "P_T2": [0.2, 1.3, -0.25],
             "P_E0": [0.5, -0.4, 0.3], "P_E1": [0.8, 0.7, 0.2], "P_E2": [-0.2, 0.5, -0.3], "P_T": [0.35, 0.3, 0.4]}
EDGE_A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
# edge b per edge-edge case, at a height above edge a
EE_EDGES = {"EA0_EB0": [[-0.3, 0.2, 0.3], [-0.4, 1.0, 0.5]], "EA0_EB1": [[-0.4, 1.0, 0.5], [-0.3, 0.2, 0.3]],
            "EA1_EB0": [[1.3, 0.2, 0.3], [1.4, 1.0, 0.5]], "EA1_EB1": [[1.4, 1.0, 0.5], [1.3, 0.2, 0.3]],
            "EA_EB0": [[0.4, 0.3, 0.2], [0.6, 1.0, 0.4]], "EA_EB1": [[0.6, 1.0, 0.4], [0.4, 0.3, 0.2]],
            "EA0_EB": [[-0.3, -0.5, 0.3], [-0.3, 0.5, 0.3]], "EA1_EB": [[1.2, -0.5, 0.3], [1.2, 0.5, 0.3]],
            "EA_EB": [[0.5, -0.5, 0.3], [0.3, 0.5, 0.4]]}


def pt_state(case):
    return np.vstack([PT_POINTS[case], TRIANGLE]).reshape(-1)


def ee_state(case):
    return np.vstack([EDGE_A, EE_EDGES[case]]).reshape(-1)


def brute_force_pt(z, n=400):
    """The point's distance to a dense sample of the triangle (an upper bound, close from above)."""
    p, a, b, c = z.reshape(4, 3)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = u + v <= 1
    Q = a + u[keep, None] * (b - a) + v[keep, None] * (c - a)
    return np.min(np.sum((Q - p) ** 2, axis=1))


def brute_force_ee(z, n=1001):
    a0, a1, b0, b1 = z.reshape(4, 3)
    t = np.linspace(0, 1, n)
    A, B = a0 + t[:, None] * (a1 - a0), b0 + t[:, None] * (b1 - b0)
    return np.min(np.sum((A[:, None] - B[None]) ** 2, axis=2))


@pytest.mark.parametrize("case", list(bar.PT_CASES))
def test_each_point_triangle_case_is_found_and_is_the_true_distance(case):
    z = pt_state(case)
    assert bar.point_triangle_case(*z.reshape(4, 1, 3))[0] == bar.PT_CASES[case]
    s = bar.point_triangle_distance(z)[0][0]
    exact = brute_force_pt(z)
    assert s <= exact + 1e-12 and exact - s < 2e-5  # the sampled minimum approaches it from above


@pytest.mark.parametrize("case", list(bar.EE_CASES))
def test_each_edge_edge_case_is_found_and_is_the_true_distance(case):
    z = ee_state(case)
    assert bar.edge_edge_case(*z.reshape(4, 1, 3))[0] == bar.EE_CASES[case]
    s = bar.edge_edge_distance(z)[0][0]
    exact = brute_force_ee(z)
    assert s <= exact + 1e-12 and exact - s < 2e-5


@pytest.mark.parametrize("kind,case", [("pt", c) for c in bar.PT_CASES] + [("ee", c) for c in bar.EE_CASES])
def test_each_case_gradient_and_hessian_by_differences(kind, case):
    z = pt_state(case) if kind == "pt" else ee_state(case)
    fn = bar.point_triangle_distance if kind == "pt" else bar.edge_edge_distance
    code = bar.PT_CASES[case] if kind == "pt" else bar.EE_CASES[case]
    cases = np.array([code])  # held, so that the difference stencil stays in the case

    def s(v):
        return fn(v, 0, cases)[0]

    def g(v):
        return fn(v, 1, cases)[1][0]

    _, grad, hess = fn(z, 2, cases)
    assert np.abs(grad).max() > 0.1 and np.abs(hess).max() > 0.1  # the state exercises both
    assert gc.check_jacobian(s, grad, z, tol=1e-8)
    assert gc.check_jacobian(g, hess[0], z, tol=1e-7)
    np.testing.assert_allclose(hess[0], hess[0].T, atol=1e-12)


def test_the_distance_is_continuous_across_the_cases():
    # a point swept along a line over the triangle's edge and corner: the squared distance and its
    # gradient have no jump where the case changes
    t = np.linspace(-0.5, 1.5, 2001)
    P = np.array([0.3, 0.2, 0.25]) + t[:, None] * np.array([0.8, -0.9, 0.1])
    z = np.concatenate([P[:, None], np.broadcast_to(TRIANGLE, (len(t), 3, 3))], axis=1)
    cases = bar.point_triangle_case(*(z[:, i] for i in range(4)))
    assert len(np.unique(cases)) >= 3
    s, g = bar.point_triangle_distance(z, 1)
    ds = np.diff(s)
    assert np.abs(ds).max() < 5e-3  # smooth: no jump larger than one step's change
    assert np.abs(np.diff(g[:, :3], axis=0)).max() < 2e-2


def test_against_ipc_toolkit_on_random_pairs():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(300, 4, 3))
    for fn, case_fn, ref, ref_case in (
            (bar.point_triangle_distance, bar.point_triangle_case, "point_triangle_distance",
             ipctk.point_triangle_distance_type),
            (bar.edge_edge_distance, bar.edge_edge_case, "edge_edge_distance", ipctk.edge_edge_distance_type)):
        s, g, h = fn(z, 2)
        cases = case_fn(*(z[:, i] for i in range(4)))
        want = np.array([getattr(ipctk, ref)(*z[k]) for k in range(len(z))])
        want_g = np.array([getattr(ipctk, ref + "_gradient")(*z[k]) for k in range(len(z))])
        want_h = np.array([getattr(ipctk, ref + "_hessian")(*z[k]) for k in range(len(z))])
        want_c = np.array([int(ref_case(*z[k])) for k in range(len(z))])
        assert len(np.unique(cases)) == len(np.unique(want_c)) >= 7  # the sample meets (nearly) every case
        np.testing.assert_array_equal(cases, want_c)
        np.testing.assert_allclose(s, want, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(g, want_g, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(h, want_h, rtol=1e-10, atol=1e-11)


def test_barrier_values_and_derivatives():
    s_hat = 0.04
    s = np.linspace(4e-3, 0.05, 37)
    b, db, ddb = bar.barrier(s, s_hat, 2)
    np.testing.assert_allclose(b, [ipctk.barrier(v, s_hat) for v in s], rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(db, [ipctk.barrier_first_derivative(v, s_hat) for v in s], rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(ddb, [ipctk.barrier_second_derivative(v, s_hat) for v in s], rtol=1e-12, atol=1e-14)
    inside = s < s_hat
    assert (b[inside] > 0).all() and (b[~inside] == 0).all()
    assert gc.check_jacobian(lambda v: bar.barrier(v, s_hat), np.diag(db[inside]), s[inside], tol=1e-8)
    assert gc.check_jacobian(lambda v: bar.barrier(v, s_hat, 1)[1], np.diag(ddb[inside]), s[inside], tol=1e-7)
    # C2 where pairs enter: the value and both derivatives vanish at s^
    edge = np.array(bar.barrier(s_hat * (1 - 1e-9), s_hat, 2))
    assert np.abs(edge).max() < 1e-8
    assert bar.barrier(0.0, s_hat) == np.inf and bar.barrier(-1e-3, s_hat) == np.inf


def test_mollifier_and_edge_cross_by_differences():
    z = ee_state("EA_EB")
    x, gx, Hx = bar.edge_cross(z, 2)
    assert gc.check_jacobian(lambda v: bar.edge_cross(v)[0], gx, z, tol=1e-8)
    assert gc.check_jacobian(lambda v: bar.edge_cross(v, 1)[1][0], Hx[0], z, tol=1e-8)
    eps = 2.0 * x  # the mollifier's curved part
    m, dm, ddm = bar.mollifier(x, eps, 2)
    assert 0 < m[0] < 1
    assert gc.check_jacobian(lambda v: bar.mollifier(v, eps), np.diag(dm), x, tol=1e-8)
    assert gc.check_jacobian(lambda v: bar.mollifier(v, eps, 1)[1], np.diag(ddm), x, tol=1e-8)
    assert bar.mollifier(eps, eps)[0] == 1.0 and bar.mollifier(eps * (1 - 1e-9), eps, 1)[1][0] < 1e-6  # C1 at eps
    zr = z.reshape(4, 3)
    assert bar.mollifier_threshold(z)[0] == pytest.approx(ipctk.edge_edge_mollifier_threshold(*zr), rel=1e-14)
    for fn, ref in ((bar.edge_cross(z, 2)[1][0], ipctk.edge_edge_cross_squarednorm_gradient(*zr)),
                    (bar.edge_cross(z, 2)[2][0], ipctk.edge_edge_cross_squarednorm_hessian(*zr))):
        np.testing.assert_allclose(fn, ref, rtol=1e-12, atol=1e-13)


def test_project_psd():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 6, 6))
    H = A + np.transpose(A, (0, 2, 1))
    P = bar.project_psd(H)
    assert (np.linalg.eigvalsh(P) > -1e-12).all()
    assert (np.linalg.eigvalsh(H) < -0.1).any()  # the sample was indefinite
    S = A @ np.transpose(A, (0, 2, 1))  # already semi-definite: unchanged
    np.testing.assert_allclose(bar.project_psd(S), S, atol=1e-12)
    np.testing.assert_allclose(P[0], ipctk.project_to_psd(H[0]), atol=1e-12)
