"""The IPC barrier on true distances: point-triangle and edge-edge, every closest-feature case.

The paper pushes colliding surfaces apart with "collision penalty forces" (Eq. 3).  This room
writes that force field as the Incremental Potential Contact barrier (Li, Ferguson, Schneider,
Langlois, Zorin, Panozzo, Jiang and Kaufman, "Incremental Potential Contact", SIGGRAPH 2020):
one smooth energy of the positions, with no pairs to choose, that grows without bound as two
surfaces touch.  For every pair of primitives closer than ``dhat`` (a point and a triangle, or
two edges) the energy is

    E = kappa * sum_pt b(d_pt^2) + kappa * sum_ee m(x_ee) b(d_ee^2),                     (IPC Eq. 4, 10)

    b(s) = -(s - s^)^2 ln(s / s^)   for 0 < s < s^ = dhat^2,   0 beyond,

on the *squared* unsigned distance ``s = d^2`` (as IPC Toolkit does, so that no square root
is differentiated): ``b`` and its first two derivatives vanish at ``s^``, so the energy is C2
where pairs enter and leave.  ``d`` is the true distance between the two primitives: the
closest point may lie inside the triangle (point-plane), on one of its edges (point-line) or at
a corner (point-point); between two edges it may be inside both (line-line) or at an end of
either.  Each case is a smooth function of the 12 coordinates, and the distance is C1 across the
boundaries between them (:func:`point_triangle_distance`, :func:`edge_edge_distance`).

Nearly parallel edges.  The line-line distance is singular when the edges are parallel, where
the closest feature jumps; IPC multiplies the edge-edge barrier by a mollifier of the edges'
cross product ``x = |e_a x e_b|^2``,

    m(x) = (2 - x / eps_x) x / eps_x   for x < eps_x,   1 beyond,   eps_x = 1e-3 |e_a^0|^2 |e_b^0|^2,

(``e^0`` the edges at rest; IPC Eq. 11) so that the energy stays C1 as edges turn parallel.

Shapes: the coordinates of one pair are ``z = (z_0, z_1, z_2, z_3)``, each a point in 3D, in the
order (point, triangle corners 0, 1, 2) or (edge a's ends 0, 1, edge b's ends 0, 1); every function
is batched over ``P`` pairs: values ``(P,)``, gradients ``(P, 12)``, Hessians ``(P, 12, 12)``.
Case codes follow IPC Toolkit's (``PT_CASES``, ``EE_CASES``).
"""

from __future__ import annotations

import numpy as np

from .geometry import skew

__all__ = ["PT_CASES", "EE_CASES", "point_triangle_case", "edge_edge_case", "point_triangle_distance",
           "edge_edge_distance", "barrier", "mollifier", "mollifier_threshold", "edge_cross", "project_psd"]

_I3 = np.eye(3)


def _select(i: int) -> np.ndarray:
    """``dz_i/dz``: the (3, 12) matrix that picks point ``i`` of a pair's 12 coordinates."""
    S = np.zeros((3, 12))
    S[:, 3 * i:3 * i + 3] = _I3
    return S


_S = [_select(i) for i in range(4)]
_EPS = np.zeros((3, 3, 3))  # Levi-Civita symbol
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0

# The cases: which points make the vector u (from one feature to the other) and the edges e1, e2
# of each distance's formula.  Point-triangle: P_T0..2 (a corner), P_E0..2 (the edge from corner
# k to corner k+1), P_T (inside).  Edge-edge: EA<i>_EB<j> (two ends), EA_EB<j> (end j of b against
# edge a), EA<i>_EB (end i of a against edge b), EA_EB (inside both).
PT_CASES = {"P_T0": 0, "P_T1": 1, "P_T2": 2, "P_E0": 3, "P_E1": 4, "P_E2": 5, "P_T": 6}
EE_CASES = {"EA0_EB0": 0, "EA0_EB1": 1, "EA1_EB0": 2, "EA1_EB1": 3, "EA_EB0": 4, "EA_EB1": 5, "EA0_EB": 6,
            "EA1_EB": 7, "EA_EB": 8}


def _point_point(a, b):
    return ("pp", _S[a] - _S[b], None, None)


def _point_line(p, e0, e1):
    return ("pl", _S[p] - _S[e0], _S[e1] - _S[e0], None)


_PT_FORMS = [_point_point(0, 1), _point_point(0, 2), _point_point(0, 3),
             _point_line(0, 1, 2), _point_line(0, 2, 3), _point_line(0, 3, 1),
             ("plane", _S[0] - _S[1], _S[2] - _S[1], _S[3] - _S[1])]
_EE_FORMS = [_point_point(0, 2), _point_point(0, 3), _point_point(1, 2), _point_point(1, 3),
             _point_line(2, 0, 1), _point_line(3, 0, 1), _point_line(0, 2, 3), _point_line(1, 2, 3),
             ("plane", _S[0] - _S[2], _S[1] - _S[0], _S[3] - _S[2])]


def _cross_hessian(DA, DB) -> np.ndarray:
    """``d^2 (a x b)_c / dz_i dz_j`` for ``a = DA z``, ``b = DB z``: constant, (3, 12, 12)."""
    H = np.einsum("cab,ai,bj->cij", _EPS, DA, DB)
    return H + np.transpose(H, (0, 2, 1))


# ----------------------------------------------------------------------------- the three forms
def _pp(z, derivatives, DU):
    """``|u|^2`` with ``u = DU z``: value, gradient, Hessian (as many as ``derivatives`` asks)."""
    u = z @ DU.T
    out = [np.einsum("pd,pd->p", u, u)]
    if derivatives >= 1:
        out.append(2.0 * u @ DU)
    if derivatives >= 2:
        out.append(np.broadcast_to(2.0 * DU.T @ DU, (len(z), 12, 12)))
    return out


def _quotient(f, g, derivatives):
    """``q = f / g`` from ``(f, grad f, Hess f)`` and ``(g, grad g, Hess g)``."""
    q = f[0] / g[0]
    out = [q]
    if derivatives >= 1:
        out.append((f[1] - q[:, None] * g[1]) / g[0][:, None])
    if derivatives >= 2:
        outer = np.einsum("pi,pj->pij", f[1], g[1])
        out.append((f[2] - (outer + np.transpose(outer, (0, 2, 1))) / g[0][:, None, None]
                    + 2.0 * q[:, None, None] * np.einsum("pi,pj->pij", g[1], g[1]) / g[0][:, None, None]
                    - q[:, None, None] * g[2]) / g[0][:, None, None])
    return out


def _cross_form(a, b, DA, DB, derivatives):
    """``c = a x b`` with ``a = DA z``, ``b = DB z``: ``c`` (P, 3), ``dc/dz`` (P, 3, 12) when asked."""
    c = np.cross(a, b)
    if derivatives == 0:
        return c, None
    return c, np.einsum("pab,bi->pai", -skew(b), DA) + np.einsum("pab,bi->pai", skew(a), DB)


def _squared_norm(c, Jc, DA, DB, derivatives):
    """``|c|^2`` of a cross product ``c = a x b`` and its derivatives."""
    out = [np.einsum("pd,pd->p", c, c)]
    if derivatives >= 1:
        out.append(2.0 * np.einsum("pa,pai->pi", c, Jc))
    if derivatives >= 2:
        out.append(2.0 * np.einsum("pai,paj->pij", Jc, Jc) + 2.0 * np.einsum("pc,cij->pij", c, _cross_hessian(DA, DB)))
    return out


def _pl(z, derivatives, DU, DE):
    """``|u x e|^2 / |e|^2`` (the squared distance of a point to a line), ``u = DU z``, ``e = DE z``."""
    u, e = z @ DU.T, z @ DE.T
    c, Jc = _cross_form(u, e, DU, DE, derivatives)
    g = [np.einsum("pd,pd->p", e, e), 2.0 * e @ DE, 2.0 * DE.T @ DE]
    return _quotient(_squared_norm(c, Jc, DU, DE, derivatives), g, derivatives)


def _plane(z, derivatives, DU, D1, D2):
    """``(u . n)^2 / |n|^2`` with ``n = e1 x e2`` (a point to a plane, or a line to a line)."""
    u, e1, e2 = z @ DU.T, z @ D1.T, z @ D2.T
    n, Jn = _cross_form(e1, e2, D1, D2, derivatives)
    t = np.einsum("pd,pd->p", u, n)  # u . n, and f = t^2
    f = [t * t]
    if derivatives >= 1:
        gt = n @ DU + np.einsum("pa,pai->pi", u, Jn)
        f.append(2.0 * t[:, None] * gt)
    if derivatives >= 2:
        UN = np.einsum("ai,paj->pij", DU, Jn)
        Ht = UN + np.transpose(UN, (0, 2, 1)) + np.einsum("pc,cij->pij", u, _cross_hessian(D1, D2))
        f.append(2.0 * np.einsum("pi,pj->pij", gt, gt) + 2.0 * t[:, None, None] * Ht)
    return _quotient(f, _squared_norm(n, Jn, D1, D2, derivatives), derivatives)


def _evaluate(z, cases, forms, derivatives: int):
    """Each pair's squared distance by the formula of its case (one vectorised call per case)."""
    P = len(z)
    s = np.zeros(P)
    grad = np.zeros((P, 12)) if derivatives >= 1 else None
    hess = np.zeros((P, 12, 12)) if derivatives >= 2 else None
    for code, (kind, *D) in enumerate(forms):
        rows = np.flatnonzero(cases == code)
        if not len(rows):
            continue
        zr = z[rows]
        form = _pp if kind == "pp" else _pl if kind == "pl" else _plane
        parts = form(zr, derivatives, *(d for d in D if d is not None))
        s[rows] = parts[0]
        if derivatives >= 1:
            grad[rows] = parts[1]
        if derivatives >= 2:
            hess[rows] = parts[2]
    return (s,) if derivatives == 0 else (s, grad) if derivatives == 1 else (s, grad, hess)


# ----------------------------------------------------------------------------- which case
def _segment_parameter(p, a, b):
    """The parameter ``t`` in [0, 1] of the point of segment ``ab`` nearest ``p``, and that squared distance."""
    e = b - a
    t = np.clip(np.einsum("pd,pd->p", p - a, e) / np.einsum("pd,pd->p", e, e), 0.0, 1.0)
    r = p - a - t[:, None] * e
    return t, np.einsum("pd,pd->p", r, r)


def _point_segment_case(p, a, b, ends, line):
    """Per pair: the squared distance to segment ``ab`` and its case (``ends[0]``/``ends[1]`` at an
    end, ``line`` inside)."""
    t, s = _segment_parameter(p, a, b)
    case = np.where(t <= 0.0, ends[0], np.where(t >= 1.0, ends[1], line))
    return s, case


def point_triangle_case(p, t0, t1, t2) -> np.ndarray:
    """Which feature of triangle ``(t0, t1, t2)`` is nearest each point ``p``: a code of
    ``PT_CASES``, shape (P,).  Inside: the projection onto the plane has barycentric coordinates
    all >= 0.  Otherwise the nearest point is on the boundary, the nearest of the three edges'
    segments, and on that segment inside or at an end."""
    n = np.cross(t1 - t0, t2 - t0)
    nn = np.einsum("pd,pd->p", n, n)
    u = p - t0
    b1 = np.einsum("pd,pd->p", np.cross(u, t2 - t0), n) / nn
    b2 = np.einsum("pd,pd->p", np.cross(t1 - t0, u), n) / nn
    inside = (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1)
    corners = (t0, t1, t2)
    s, case = zip(*(_point_segment_case(p, corners[k], corners[(k + 1) % 3], (k, (k + 1) % 3), 3 + k)
                    for k in range(3)))
    nearest = np.argmin(np.stack(s), axis=0)
    boundary = np.choose(nearest, np.stack(case))
    return np.where(inside, PT_CASES["P_T"], boundary)


def edge_edge_case(a0, a1, b0, b1, parallel: float = 1e-20) -> np.ndarray:
    """Which features of segments ``a0a1`` and ``b0b1`` are nearest each other: a code of
    ``EE_CASES``, shape (P,).  Inside both: the closest points of the two lines lie within both
    segments (and the edges are not parallel: ``|e_a x e_b|^2 > parallel |e_a|^2 |e_b|^2``).
    Otherwise one of the four ends is involved (the squared distance is convex over the square of
    the two segments' parameters, so its minimum is inside or on the square's boundary): the
    nearest of the four point-segment distances."""
    ea, eb, r = a1 - a0, b1 - b0, a0 - b0
    A, B, C = (np.einsum("pd,pd->p", x, y) for x, y in ((ea, ea), (ea, eb), (eb, eb)))
    D, F = np.einsum("pd,pd->p", ea, r), np.einsum("pd,pd->p", eb, r)
    den = A * C - B * B
    ok = den > parallel * A * C
    safe = np.where(ok, den, 1.0)
    sa, sb = (B * F - C * D) / safe, (A * F - B * D) / safe
    inside = ok & (sa > 0) & (sa < 1) & (sb > 0) & (sb < 1)
    E = EE_CASES
    options = [_point_segment_case(a0, b0, b1, (E["EA0_EB0"], E["EA0_EB1"]), E["EA0_EB"]),
               _point_segment_case(a1, b0, b1, (E["EA1_EB0"], E["EA1_EB1"]), E["EA1_EB"]),
               _point_segment_case(b0, a0, a1, (E["EA0_EB0"], E["EA1_EB0"]), E["EA_EB0"]),
               _point_segment_case(b1, a0, a1, (E["EA0_EB1"], E["EA1_EB1"]), E["EA_EB1"])]
    s, case = zip(*options)
    nearest = np.argmin(np.stack(s), axis=0)
    return np.where(inside, E["EA_EB"], np.choose(nearest, np.stack(case)))


def point_triangle_distance(z, derivatives: int = 0, cases=None):
    """The squared distance ``d^2`` of point ``z_0`` to triangle ``(z_1, z_2, z_3)``.

    ``z`` (P, 4, 3); ``cases`` (P,) codes of ``PT_CASES`` (default :func:`point_triangle_case`).
    Returns ``s`` (P,), with ``derivatives >= 1`` its gradient (P, 12), with 2 its Hessian
    (P, 12, 12), each by its case's formula: ``|u|^2`` (a corner), ``|u x e|^2 / |e|^2`` (an edge),
    ``(u . n)^2 / |n|^2`` with ``n = (z_2 - z_1) x (z_3 - z_1)`` (inside)."""
    z = np.asarray(z, dtype=float).reshape(-1, 4, 3)
    if cases is None:
        cases = point_triangle_case(*(z[:, i] for i in range(4)))
    return _evaluate(z.reshape(-1, 12), cases, _PT_FORMS, derivatives)


def edge_edge_distance(z, derivatives: int = 0, cases=None):
    """The squared distance ``d^2`` of segments ``z_0 z_1`` and ``z_2 z_3``, as
    :func:`point_triangle_distance` (cases of ``EE_CASES``: ``|u|^2`` between two ends, a point to a
    line, or ``(u . n)^2 / |n|^2`` with ``n = e_a x e_b`` between the two lines)."""
    z = np.asarray(z, dtype=float).reshape(-1, 4, 3)
    if cases is None:
        cases = edge_edge_case(*(z[:, i] for i in range(4)))
    return _evaluate(z.reshape(-1, 12), cases, _EE_FORMS, derivatives)


# ----------------------------------------------------------------------------- barrier, mollifier
def barrier(s, s_hat: float, derivatives: int = 0):
    """IPC's barrier ``b(s) = -(s - s^)^2 ln(s / s^)`` for ``0 < s < s^``, 0 beyond, and its first
    two derivatives in ``s`` (here ``s = d^2``, ``s^ = dhat^2``); ``inf`` at ``s <= 0`` (touching or
    through).  ``b(s^) = b'(s^) = b''(s^) = 0``, so pairs enter and leave smoothly (C2)."""
    s = np.asarray(s, dtype=float)
    on = s < s_hat
    with np.errstate(divide="ignore", invalid="ignore"):
        r = s - s_hat
        L = np.log(s / s_hat)
        b = np.where(on, -r * r * L, 0.0)
        b = np.where(s <= 0, np.inf, b)
        if derivatives == 0:
            return b
        db = np.where(on, -2.0 * r * L - r * r / s, 0.0)
        if derivatives == 1:
            return b, db
        ddb = np.where(on, -2.0 * L - 4.0 * r / s + r * r / (s * s), 0.0)
    return b, db, ddb


def mollifier_threshold(z_rest) -> np.ndarray:
    """``eps_x = 1e-3 |e_a|^2 |e_b|^2`` of each edge pair at rest, ``z_rest`` (P, 4, 3)."""
    z = np.asarray(z_rest, dtype=float).reshape(-1, 4, 3)
    ea, eb = z[:, 1] - z[:, 0], z[:, 3] - z[:, 2]
    return 1e-3 * np.einsum("pd,pd->p", ea, ea) * np.einsum("pd,pd->p", eb, eb)


_DEA, _DEB = _S[1] - _S[0], _S[3] - _S[2]


def edge_cross(z, derivatives: int = 0):
    """``x = |e_a x e_b|^2`` of each edge pair (P, 4, 3), with its gradient and Hessian."""
    z = np.asarray(z, dtype=float).reshape(-1, 12)
    c, Jc = _cross_form(z @ _DEA.T, z @ _DEB.T, _DEA, _DEB, derivatives)
    return tuple(_squared_norm(c, Jc, _DEA, _DEB, derivatives))


def mollifier(x, eps_x, derivatives: int = 0):
    """``m(x) = (2 - x / eps) x / eps`` below ``eps``, 1 beyond, and ``m'``, ``m''`` (C1 at ``eps``)."""
    x, eps_x = np.asarray(x, dtype=float), np.asarray(eps_x, dtype=float)
    on = x < eps_x
    t = x / eps_x
    m = np.where(on, (2.0 - t) * t, 1.0)
    if derivatives == 0:
        return m
    dm = np.where(on, (2.0 - 2.0 * t) / eps_x, 0.0)
    if derivatives == 1:
        return m, dm
    return m, dm, np.where(on, -2.0 / (eps_x * eps_x), 0.0)


def project_psd(H: np.ndarray) -> np.ndarray:
    """Each symmetric block of ``H`` (P, k, k) with its negative eigenvalues set to zero: the
    nearest positive semi-definite matrix, so that a Newton step on the sum is a descent direction."""
    lam, V = np.linalg.eigh(H)
    return (V * np.maximum(lam, 0.0)[:, None, :]) @ np.transpose(V, (0, 2, 1))
