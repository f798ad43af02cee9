"""Penalty contact: the lips against each other, the mouth's flesh against the teeth (Eq. 3).

Lips.  Every skin vertex ``p`` of one lip is tested against the skin of the other.  At
:meth:`LipContact.update` each vertex is paired with one triangle ``(x0, x1, x2)`` of the other
lip: among those within ``reach`` whose plane it projects into, the nearest (``|s|`` smallest,
``s > -depth``); a vertex keeps its previous triangle while it projects nearly into it, so that
it does not flip between two triangles at an edge.  Between updates the pairs are fixed and the
distance is the exact signed distance to the triangle's current plane,

    s = (p - x0) . n^,   n = (x1 - x0) x (x2 - x0),   g = s_on - s,   s_on = min(delta, s_rest),
    E(g) = 0 for g <= 0,   k g^3 / (6 delta) for 0 < g < delta,   k (g^2/2 - delta g/2 + delta^2/6) beyond,

negative ``s`` meaning ``p`` has gone through the other lip's skin (outward normals: the skin is
wound counter-clockwise seen from outside); ``delta`` is a small contact thickness, and ``s_rest``
the pair's distance in the rest shape (when the contact is given it): at the lip corners, where
the two lips meet, and on a rig whose neutral has the lips touching, pairs are closer than
``delta`` at rest, and a plain ``g = delta - s`` would push the rest shape apart (on the ICT face
40 pairs, a force of 3.7 at rest); with the onset at ``s_rest`` the rest shape is free of
contact forces and contact resists the lips coming closer than they are at rest.  The cubic
onset makes the penalty C2, so that contacts switching on and off near ``s = delta`` do not
make Newton chatter (with a plain ``k/2 g^2`` it crawled on the pressed lips of the small face);
past ``delta`` it is the usual quadratic penalty.  The
gradient and the exact Hessian of ``s`` in the 12 coordinates come from ``s = f(u, n)``,
``u = p - x0``:

    f_u = n^,   f_n = P u / |n|,   f_un = P / |n|,
    f_nn = -(s P + n^ (P u)^T + (P u) n^T) / |n|^2,     P = I - n^ n^T,

chained through ``u`` (linear in the coordinates) and ``n`` (bilinear in the edges, which adds
``sum_c f_n,c d^2 n_c``).  With the pairs fixed the energy is one C1, piecewise smooth function
of the positions, and its Hessian is exact, so the quasistatic derivatives of
:mod:`reference.sensitivities` are exact while the same pairs stay in contact.

Lips without pairs.  :class:`SmoothLipContact` pushes each lip vertex out of a smooth implicit
surface of the other lip (a moving-least-squares mean of its triangles' planes within a radius
``h``) instead of out of one paired triangle's plane: its energy is one C2 function of the
positions, with nothing to choose, freeze or drop, at the price of a distance averaged over
``h`` (``default_contacts(..., lips="smooth")``; the pairs stay the default).

Teeth.  Each set of teeth is a smooth proxy, an ellipsoid carried by its bone (upper teeth:
cranium, lower teeth: jaw).  In the bone's rest frame ``y = R^T (x - t)`` (``(R, t)`` the bone's
transform), ``phi(x) = 1 - |A (y - c)|^2`` is positive inside; a flesh vertex inside pays
``k / 2 phi^2``.

When pairs are found.  Candidate triangles come from a k-d tree of triangle centroids, queried
at :meth:`LipContact.update` (within ``reach`` of each vertex).  The quasistatic solver calls
``update`` at the start of each of its first Newton iterations and keeps the pairs fixed during
the line search and after that, so that the energy it minimises is one smooth function, except
that a pair gone stale (its vertex slid far off its triangle, or the triangle crushed flat) is
dropped (:meth:`LipContact.refresh`), which can only lower the energy; a crushed triangle is
never paired.  Which pairs are *active* (``s < delta``) is decided at every evaluation.  The
teeth need no pairs.
A ``LipContact`` keeps its pairs from one solve to the next (that is what the hysteresis
compares against), so near a triangle edge the answer of a solve can depend on the previous
solve's pairing; finite differences and warm starts from one state see the same pairs.

Shapes: ``X (N, 3)`` flesh positions (skin vertices first); forces ``(N, 3)``; Hessians
``(3N, 3N)`` sparse.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import InputError
from .geometry import skew
from .rig import jaw_transform, jaw_transform_derivative

__all__ = ["ContactTerm", "LipContact", "SmoothLipContact", "TeethProxy", "Contacts", "lip_triangles",
           "signed_distance"]

_I3 = np.eye(3)
_Z3 = np.zeros((3, 3))
# d(u, e1, e2)/dz for z = (p, x0, x1, x2): each (3, 12)
_DU = np.concatenate([_I3, -_I3, _Z3, _Z3], axis=1)
_DE1 = np.concatenate([_Z3, -_I3, _I3, _Z3], axis=1)
_DE2 = np.concatenate([_Z3, -_I3, _Z3, _I3], axis=1)
_EPS = np.zeros((3, 3, 3))  # Levi-Civita symbol
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
# d^2 n_c / dz_i dz_j = eps_cab (E1_ai E2_bj + E1_aj E2_bi): constant, (3, 12, 12)
_DDN = np.einsum("cab,ai,bj->cij", _EPS, _DE1, _DE2)
_DDN = _DDN + np.transpose(_DDN, (0, 2, 1))
# d(p - centroid)/dz: (3, 12)
_DUC = np.concatenate([_I3, -_I3 / 3, -_I3 / 3, -_I3 / 3], axis=1)

def lip_triangles(triangles: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The triangles whose three vertices all belong to ``group`` (indices of a lip's vertices)."""
    inside = np.zeros(int(max(triangles.max(), np.max(group))) + 1, bool)
    inside[group] = True
    return triangles[inside[triangles].all(axis=1)]


def _normal_jacobian(e1, e2) -> np.ndarray:
    """``dn/dz`` of ``n = e1 x e2`` for ``z = (p, x0, x1, x2)``: ``-[e2]x dE1 + [e1]x dE2``, (P, 3, 12)."""
    return np.einsum("pab,bi->pai", -skew(e2), _DE1) + np.einsum("pab,bi->pai", skew(e1), _DE2)


def signed_distance(p, x0, x1, x2, derivatives: int = 0):
    """Signed distances of points to triangle planes, with gradient and Hessian on request.

    Parameters
    ----------
    p, x0, x1, x2 : ndarray, shape (P, 3)
    derivatives : {0, 1, 2}

    Returns
    -------
    s : (P,)
        ``(p - x0) . n^`` with ``n = (x1 - x0) x (x2 - x0)``.
    bary : (P, 3)
        Barycentric coordinates of the projection of ``p`` onto the plane.
    grad : (P, 12), with ``derivatives >= 1``
        ``ds/dz`` for ``z = (p, x0, x1, x2)``.
    hess : (P, 12, 12), with ``derivatives == 2``
    """
    u, e1, e2 = p - x0, x1 - x0, x2 - x0
    n = np.cross(e1, e2)
    nn = np.einsum("pd,pd->p", n, n)
    nu = np.sqrt(nn)
    nh = n / nu[:, None]
    s = np.einsum("pd,pd->p", u, nh)
    # (u x e2) . n = b1 |n|^2 and (e1 x u) . n = b2 |n|^2: the normal part of u drops out
    b1 = np.einsum("pd,pd->p", np.cross(u, e2), n) / nn
    b2 = np.einsum("pd,pd->p", np.cross(e1, u), n) / nn
    bary = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    if derivatives == 0:
        return s, bary
    Pm = _I3[None] - np.einsum("pi,pj->pij", nh, nh)  # (P, 3, 3)
    Pu = np.einsum("pij,pj->pi", Pm, u)
    f_n = Pu / nu[:, None]
    N = _normal_jacobian(e1, e2)
    grad = nh @ _DU + np.einsum("pa,pai->pi", f_n, N)
    if derivatives == 1:
        return s, bary, grad
    f_un = Pm / nu[:, None, None]
    f_nn = -(s[:, None, None] * Pm + np.einsum("pi,pj->pij", nh, Pu)
             + np.einsum("pi,pj->pij", Pu, nh)) / nn[:, None, None]
    UN = np.einsum("ai,pab,pbj->pij", _DU, f_un, N)
    hess = (UN + np.transpose(UN, (0, 2, 1)) + np.einsum("pai,pab,pbj->pij", N, f_nn, N)
            + np.einsum("pc,cij->pij", f_n, _DDN))
    return s, bary, grad, hess


def _c2_penalty(g, k: float, delta: float):
    """``E(g)``, ``E'(g)``, ``E''(g)`` of the lips' C2 penalty (module docstring): 0 for
    ``g <= 0``, ``k g^3 / (6 delta)`` up to ``delta``, quadratic beyond."""
    g = np.maximum(g, 0.0)
    e = delta
    cubic = g < e
    E = np.where(cubic, g ** 3 / (6 * e), g * g / 2 - e * g / 2 + e * e / 6)
    dE = np.where(cubic, g * g / (2 * e), g - e / 2)
    ddE = np.where(cubic, g / e, 1.0)
    return k * E, k * dE, k * ddE


def _near_rows(X, verts, tris, radius: float):
    """For each side (0: the upper lip's vertices against the lower lip's triangles, 1: the
    reverse), every vertex and triangle of the other lip whose centroid is within ``radius``:
    yields ``(side, rows (R, 4) of (p, x0, x1, x2), each triangle's place in its lip (R,))``."""
    for side in (0, 1):
        v, t = verts[side], tris[1 - side]
        if not len(v) or not len(t):
            continue
        near = cKDTree(X[v]).sparse_distance_matrix(cKDTree(X[t].mean(axis=1)), radius, output_type="ndarray")
        yield side, np.column_stack([v[near["i"]], t[near["j"]]]), near["j"]


class ContactTerm:
    """The interface of a contact term, written once: every term (and their sum, :class:`Contacts`)
    has all of these, so the solver and the derivatives call them without asking.

    * ``energy(X) -> float``, ``forces(X) -> (N, 3)`` (``-dE/dX``), ``hessian(X, psd=False) ->
      (3N, 3N)`` sparse (``psd``: a positive semi-definite part for Newton steps);
    * ``update(X, hysteresis=True) -> bool``: choose the pairs at ``X`` (True if they changed);
      ``refresh(X) -> bool``: drop the pairs that have become meaningless at ``X`` (the solver
      calls it at every Newton step once the pairs are frozen);
      ``pairing()`` / ``restore(p)``: save and put back the pairs;
    * ``set_jaw(j)``: move with the jaw; ``jaw_force_derivative(X) -> (3N, 6)``: ``df/dj`` at fixed ``X``.

    The defaults here are those of a term with no pairs that does not move with the jaw.  The
    skin's thin plate (:class:`reference.bending.SkinBending`) is not a contact but has this
    interface too, so that the solve and the derivatives take it as one more term.
    """

    def energy(self, X) -> float:
        raise NotImplementedError

    def forces(self, X) -> np.ndarray:
        raise NotImplementedError

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        raise NotImplementedError

    def update(self, X, hysteresis: bool = True) -> bool:
        return False

    def refresh(self, X) -> bool:
        return False

    def pairing(self):
        return None

    def restore(self, pairing) -> None:
        pass

    def set_jaw(self, j) -> None:
        pass

    def jaw_force_derivative(self, X) -> np.ndarray:
        return np.zeros((3 * len(X), 6))

    def max_step(self, X, dX) -> float:
        """The largest fraction of the step ``dX`` that crosses no surfaces (1: a term that does not
        prevent crossing; :class:`reference.contact.BarrierContact` answers by continuous collision
        detection)."""
        return 1.0

    def crossings(self, X) -> int:
        """How many pairs of this term's triangles cut each other at ``X`` (0: none, or a term that
        does not look)."""
        return 0


class LipContact(ContactTerm):
    """Penalty between the two lips' skins (vertex of one lip against the other's surface).

    Parameters
    ----------
    triangles_upper, triangles_lower : ndarray (F_u, 3), (F_l, 3)
        Skin triangles of each lip (vertex indices = flesh indices of the skin).
    stiffness : float
        ``k`` (kPa cm, like the tracks; past the onset the energy is about ``k/2 (delta - s)^2``).
    delta : float
        Contact thickness (cm): lips are pushed apart to at least about this distance.
    depth : float
        Planes further behind a vertex than this (cm) are ignored (the other side of the mouth).
    reach : float
        Radius (cm) of the candidate search around each vertex.
    rest : ndarray (N, 3), optional
        The rest positions: for each pair's onset (:meth:`_onsets`) and each triangle's rest area.
    min_area : float
        A triangle whose area has shrunk below this fraction of its rest area (a fold of the skin
        crushed to a needle) is no contact plane: its plane turns freely and ``ds/dz`` grows as
        ``1 / |n|`` (needs ``rest``).
    outside : float
        A pair whose vertex projects further than this (in barycentric coordinates) outside its
        triangle is stale (:meth:`refresh`).
    """

    def __init__(self, triangles_upper, triangles_lower, stiffness: float = 200.0, delta: float = 0.03,
                 depth: float = 0.4, reach: float = 1.0, rest=None, min_area: float = 0.05, outside: float = 0.5):
        self.tri = (np.asarray(triangles_upper, np.int64), np.asarray(triangles_lower, np.int64))
        self.verts = (np.unique(self.tri[0]), np.unique(self.tri[1]))
        self.k, self.delta, self.depth, self.reach = float(stiffness), float(delta), float(depth), float(reach)
        self.min_area, self.outside = float(min_area), float(outside)
        self.rest = None if rest is None else np.asarray(rest, dtype=float)
        self.pairs = np.zeros((0, 4), np.int64)  # rows (p, x0, x1, x2)
        self._onset = (None, None)  # (the pairs they belong to, the onsets)
        # each lip triangle as one integer, sorted: a pair row's key is (p, its triangle's place)
        tri = np.concatenate(self.tri)
        self._base = int(tri.max()) + 1 if len(tri) else 1
        code = self._triangle_codes(tri)
        self._code_order = np.argsort(code, kind="stable")
        self._codes = code[self._code_order]

    @property
    def onset(self) -> np.ndarray:
        """Per pair, the distance below which it pushes, shape (P,) (see :meth:`_onsets`)."""
        if self._onset[0] is not self.pairs:
            self._onset = (self.pairs, self._onsets(self.pairs))
        return self._onset[1]

    def _onsets(self, P: np.ndarray) -> np.ndarray:
        """Per pair, the distance ``s_on`` below which it pushes: ``delta``, or the pair's distance in
        the rest shape where that is smaller (at the lip corners the two lips meet, and on a rig
        whose neutral has the lips touching they are closer than ``delta`` at rest): so the rest
        shape is free of contact forces and contact only resists the lips moving closer."""
        if self.rest is None or not len(P):
            return np.full(len(P), self.delta)
        s_rest, bary = signed_distance(*(self.rest[P[:, i]] for i in range(4)))
        # only a pair that is close at rest (over its triangle, within delta of its plane): the
        # plane of a triangle far away says nothing
        close = np.all(bary >= -0.05, axis=1) & (np.abs(s_rest) < self.delta)
        return np.where(close, s_rest, self.delta)

    def update(self, X: np.ndarray, hysteresis: bool = True) -> bool:
        """Pair each lip vertex with a triangle of the other lip at ``X`` (module docstring);
        ``hysteresis=False`` chooses by the nearest-triangle rule alone (the pairs are then a
        function of ``X``, whatever they were before).  Returns whether the pairs changed."""
        before = self.pairs
        self._pair(X, hysteresis)
        return before.shape != self.pairs.shape or not np.array_equal(before, self.pairs)

    def refresh(self, X: np.ndarray) -> bool:
        """Drop the pairs that have gone stale at ``X``: whose vertex projects more than
        ``outside`` beyond its triangle, or whose triangle is crushed below ``min_area`` of its
        rest area.  Between updates a pair's plane is extended without limit; once a vertex has
        slid far off its triangle, or the triangle has folded flat, that plane means nothing (on
        the ICT face's full smile a mouth-corner triangle crushed to 1/600 of its area pushed
        with a force of 8,700 on a vertex 5,000 triangle widths away, and Newton's force rose to
        1e9).  Dropping a pair can only lower the energy (a penalty is never negative), so a
        descent method's energies still fall, where pairing such a vertex again changed the
        energy under Newton's feet at every step and it did not converge; the pairs at the
        answer are chosen afresh anyway.  Returns whether a pair was dropped."""
        if not len(self.pairs):
            return False
        _, bary = self._evaluate(X, 0)
        stale = (bary < -self.outside).any(axis=1) | self._crushed(X, self.pairs[:, 1:])
        if not stale.any():
            return False
        self.pairs = self.pairs[~stale]
        return True

    def _crushed(self, X: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Per triangle ``(F, 3)``, whether its area at ``X`` is below ``min_area`` of its rest area."""
        if self.rest is None or not len(tri):
            return np.zeros(len(tri), bool)

        def area2(Y):
            return np.linalg.norm(np.cross(Y[tri[:, 1]] - Y[tri[:, 0]], Y[tri[:, 2]] - Y[tri[:, 0]]), axis=1)
        return area2(X) < self.min_area * area2(self.rest)

    def pairing(self) -> np.ndarray:
        """A copy of the pairs (for :meth:`restore`)."""
        return self.pairs.copy()

    def restore(self, pairs: np.ndarray) -> None:
        self.pairs = np.array(pairs, dtype=np.int64).reshape(-1, 4)

    def _triangle_codes(self, tri: np.ndarray) -> np.ndarray:
        b = self._base
        return (tri[:, 0] * b + tri[:, 1]) * b + tri[:, 2]

    def _row_keys(self, rows: np.ndarray) -> np.ndarray:
        """One integer per pair row ``(p, x0, x1, x2)``: equal keys for equal rows, different
        keys for rows of different lip triangles or vertices (a row whose triangle is not one of
        the lips', possible in a restored pairing, gets its vertex's key with place 0, which no
        candidate row has).  Comparing rows by these keys is a sort of integers, not
        ``np.unique(rows, axis=0)`` (2 s per contact update at 500k tets)."""
        if not len(rows) or not len(self._codes):
            return np.zeros(len(rows), np.int64)
        code = self._triangle_codes(rows[:, 1:])
        pos = np.minimum(np.searchsorted(self._codes, code), len(self._codes) - 1)
        place = np.where(self._codes[pos] == code, self._code_order[pos], -1)
        return rows[:, 0] * (len(self._codes) + 1) + place + 1

    def _pair(self, X: np.ndarray, hysteresis: bool) -> None:
        rows, ranks = [], []
        for side, r, place in _near_rows(X, self.verts, self.tri, self.reach):
            rows.append(r)
            ranks.append(side * len(self.tri[0]) + place)  # ties go to the first triangle
        P = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 4), np.int64)
        if not len(P):
            self.pairs = P
            return
        rank = np.concatenate(ranks)
        s, bary = signed_distance(*(X[P[:, i]] for i in range(4)))
        valid = (s > -self.depth) & ~self._crushed(X, P[:, 1:])
        kept = np.zeros(len(P), bool)
        if hysteresis and len(self.pairs):  # the candidates that are pairs already
            kept = np.isin(self._row_keys(P), self._row_keys(self.pairs))
        kept &= np.all(bary >= -0.05, axis=1) & valid
        ok = (np.all(bary >= -1e-9, axis=1) & valid) | kept
        order = np.lexsort((rank, np.abs(s), ~kept, P[:, 0]))  # per vertex: a kept pair, else the nearest
        order = order[ok[order]]
        first = np.unique(P[order, 0], return_index=True)[1]
        self.pairs = P[order[first]]

    def _evaluate(self, X, derivatives):
        return signed_distance(*(X[self.pairs[:, i]] for i in range(4)), derivatives=derivatives)

    def distances(self, X) -> np.ndarray:
        """Signed distance of every paired vertex to its triangle's plane, shape (P,)."""
        return self._evaluate(X, 0)[0] if len(self.pairs) else np.zeros(0)

    def active_pairs(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Pairs in contact at ``X`` and their distances: ``(pairs (A, 4), s (A,))``."""
        s = self.distances(X)
        on = s < self.onset
        return self.pairs[on], s[on]

    def _penalty(self, s, onset=None):
        """``E(g)``, ``E'(g)``, ``E''(g)`` of the C2 penalty at ``g = s_on - s`` (module docstring;
        ``s_on`` is each pair's onset, ``delta`` away from the lip corners)."""
        return _c2_penalty((self.onset if onset is None else onset) - s, self.k, self.delta)

    def energy(self, X) -> float:
        return float(self._penalty(self.distances(X))[0].sum())

    def forces(self, X) -> np.ndarray:
        f = np.zeros_like(X)
        if not len(self.pairs):
            return f
        s, _, grad = self._evaluate(X, 1)
        push = self._penalty(s)[1]  # -dE/ds = E'(g)
        np.add.at(f, self.pairs, (push[:, None] * grad).reshape(-1, 4, 3))
        return f

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        """``E''(g) ds ds^T - E'(g) d^2 s`` on the active pairs; ``psd`` keeps the first
        (Gauss-Newton) part only."""
        n = 3 * len(X)
        if not len(self.pairs):
            return sp.csr_matrix((n, n))
        s, _, grad, hess = self._evaluate(X, 2)
        on = s < self.onset
        if not on.any():
            return sp.csr_matrix((n, n))
        _, dE, ddE = self._penalty(s[on], self.onset[on])
        g = grad[on]
        Ke = ddE[:, None, None] * np.einsum("pi,pj->pij", g, g)  # (A, 12, 12)
        if not psd:
            Ke = Ke - dE[:, None, None] * hess[on]
        dof = (3 * self.pairs[on][:, :, None] + np.arange(3)).reshape(-1, 12)
        rows = np.repeat(dof, 12, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 12)).reshape(-1)
        return sp.csr_matrix((Ke.reshape(-1), (rows, cols)), shape=(n, n))


class SmoothLipContact(ContactTerm):
    """Lip contact without pairs: each lip vertex against a smooth implicit surface of the other lip.

    The other lip's skin near a point ``p`` is replaced by a moving-least-squares implicit
    function: a weighted mean of the (scaled) signed distances to its triangles' planes,

        d(p) = sum_t psi_t (p - c_t) . m_t / 2  /  sum_t psi_t A_t,
        psi_t = (1 - |p - c_t|^2 / h^2)^3 within h of the centroid c_t, 0 beyond,

    with ``m_t = (x1 - x0) x (x2 - x0)`` (twice the area times the outward normal) and ``A_t`` the
    triangle's rest area.  On a flat patch ``d`` is the distance to the plane times the patch's
    area stretch (``|m_t| / 2A_t``), so its zero set is the skin and its sign says which side.
    (Implicit surfaces of this kind: Shen, O'Brien and Shewchuk, "Interpolating and
    approximating implicit surfaces from polygon soup", SIGGRAPH 2004; Kolluri, "Provably good
    moving least squares", 2008.)  Its coverage ``c(p) = sum_t psi_t A_t / (pi h^2 / 4)`` is
    about 1 on a flat patch, 1/2 at its border, and falls to 0 beyond the border and away from
    the skin; the penalty fades with it,

        E = sum_p k F(c(p)) P(s_on(p) - d(p)),

    ``P`` the C2 penalty of :class:`LipContact` (thickness ``delta``), ``F`` the C2 smoothstep from
    0 at ``c = fade[0]`` to 1 at ``c = fade[1]``, ``s_on`` the vertex's onset (``delta``, or its
    rest ``d`` where that is smaller, as for the pairs).  Every part is C2 in all the positions
    (``psi`` has zero value, slope and curvature at ``h``), so the energy is one function of
    ``X``: no pairs to choose, freeze or refresh, and the answer of a solve cannot depend on its
    path through them.  A triangle entering or leaving the radius ``h`` changes nothing, which
    is why the neighbours are looked up afresh at every evaluation.  The cost: ``d`` is an
    average over a radius ``h`` (the mean of the planes of a curved lip, not its closest point),
    and a vertex pushed deeper than about ``h/2`` into the other lip (``c`` below ``fade[1]``)
    is held less, until at about ``2h/3`` it is let go.

    The derivatives: per (vertex, triangle) the 12 coordinates ``z = (p, x0, x1, x2)``; the
    numerator's and denominator's terms ``N_t = psi_t sigma_t`` (``sigma = u . m / 2``,
    ``u = p - c``) and ``D_t = A_t psi_t`` have closed-form gradients and Hessians (``m`` is
    bilinear in the edges), and the quotient and the fade are chained per vertex over the union
    of its triangles' corners.  The Hessian of one vertex's term is dense over that union: a
    few dozen vertices.

    Parameters
    ----------
    triangles_upper, triangles_lower : ndarray (F_u, 3), (F_l, 3)
        Skin triangles of each lip (flesh indices).
    rest : ndarray (N, 3)
        The rest positions: the triangles' rest areas and each vertex's onset.
    stiffness, delta : float
        As :class:`LipContact`'s.
    radius : float, optional
        ``h`` (cm); default three times the median edge length of the lips' triangles.
    fade : (float, float)
        The coverage over which the penalty fades in.
    """

    def __init__(self, triangles_upper, triangles_lower, rest, stiffness: float = 200.0, delta: float = 0.03,
                 radius: float | None = None, fade=(0.1, 0.3)):
        self.tri = (np.asarray(triangles_upper, np.int64).reshape(-1, 3),
                    np.asarray(triangles_lower, np.int64).reshape(-1, 3))
        self.verts = (np.unique(self.tri[0]), np.unique(self.tri[1]))
        self.vertices = np.union1d(*self.verts)  # every lip vertex tested (both lips), sorted
        self.rest = np.asarray(rest, dtype=float)
        self.k, self.delta = float(stiffness), float(delta)
        lo, hi = (float(v) for v in fade)
        if not 0.0 <= lo < hi:
            raise InputError(f"SmoothLipContact: fade must be 0 <= fade[0] < fade[1], got {fade}")
        self.fade = (lo, hi)
        tri = np.concatenate(self.tri)
        if radius is None:
            if not len(tri):
                raise InputError("SmoothLipContact: no lip triangles, so no radius; pass radius")
            edges = self.rest[tri] - self.rest[np.roll(tri, 1, axis=1)]
            radius = 3.0 * float(np.median(np.linalg.norm(edges, axis=2)))
        if not radius > 0:
            raise InputError(f"SmoothLipContact: radius must be positive, got {radius}")
        self.h = float(radius)
        self.full = np.pi * self.h ** 2 / 4  # sum psi A of a point on a wide flat patch
        self.area = tuple(0.5 * np.linalg.norm(np.cross(self.rest[t[:, 1]] - self.rest[t[:, 0]],
                                                        self.rest[t[:, 2]] - self.rest[t[:, 0]]), axis=1)
                          for t in self.tri)
        self.onset = self._onsets()

    # ------------------------------------------------------------------ per (vertex, triangle)
    def _near(self, X):
        """Every (vertex of one lip, triangle of the other) within ``h``: rows ``(p, x0, x1, x2)``
        and the triangles' rest areas."""
        rows, areas = [], []
        for side, r, place in _near_rows(X, self.verts, self.tri, self.h):
            own = (r[:, 1:] == r[:, :1]).any(axis=1)  # a corner vertex in both lips: not its own triangles
            rows.append(r[~own])
            areas.append(self.area[1 - side][place][~own])
        if not rows:
            return np.zeros((0, 4), np.int64), np.zeros(0)
        return np.concatenate(rows).astype(np.int64), np.concatenate(areas)

    def _terms(self, X, P, A, derivatives: int):
        """``N_t``, ``D_t`` per row of ``P`` (and their gradients (R, 12), Hessians (R, 12, 12))."""
        p, x0, x1, x2 = (X[P[:, i]] for i in range(4))
        u = p - (x0 + x1 + x2) / 3
        e1, e2 = x1 - x0, x2 - x0
        m = np.cross(e1, e2)
        q = np.einsum("rd,rd->r", u, u) / self.h ** 2
        w = np.clip(1.0 - q, 0.0, None)
        psi = w ** 3
        sigma = 0.5 * np.einsum("rd,rd->r", u, m)
        N, D = psi * sigma, A * psi
        if derivatives == 0:
            return N, D
        dpsi, ddpsi = -3.0 * w ** 2, 6.0 * w  # d/dq, d^2/dq^2
        gq = 2.0 * u @ _DUC / self.h ** 2  # (R, 12)
        Dm = _normal_jacobian(e1, e2)
        gsig = 0.5 * (m @ _DUC + np.einsum("ra,rai->ri", u, Dm))
        gpsi = dpsi[:, None] * gq
        gN = sigma[:, None] * gpsi + psi[:, None] * gsig
        gD = A[:, None] * gpsi
        if derivatives == 1:
            return N, D, gN, gD
        hq = 2.0 * (_DUC.T @ _DUC) / self.h ** 2  # (12, 12), constant
        hpsi = ddpsi[:, None, None] * np.einsum("ri,rj->rij", gq, gq) + dpsi[:, None, None] * hq
        UM = np.einsum("ai,raj->rij", _DUC, Dm)
        hsig = 0.5 * (UM + np.transpose(UM, (0, 2, 1)) + np.einsum("rc,cij->rij", u, _DDN))
        cross = np.einsum("ri,rj->rij", gpsi, gsig)
        hN = sigma[:, None, None] * hpsi + cross + np.transpose(cross, (0, 2, 1)) + psi[:, None, None] * hsig
        hD = A[:, None, None] * hpsi
        return N, D, gN, gD, hN, hD

    # ------------------------------------------------------------------ per vertex
    def _sums(self, X):
        """The rows near ``X`` and, per lip vertex (``self.vertices``): ``d``, the coverage."""
        P, A = self._near(X)
        N, D = self._terms(X, P, A, 0)
        idx = np.searchsorted(self.vertices, P[:, 0])
        Ns = np.bincount(idx, N, len(self.vertices)).astype(float)  # (an empty bincount is of ints)
        Ds = np.bincount(idx, D, len(self.vertices)).astype(float)
        d = np.divide(Ns, Ds, out=np.zeros_like(Ns), where=Ds > 0)
        return P, A, idx, d, Ds / self.full

    def _onsets(self) -> np.ndarray:
        """Per vertex, the implicit distance below which it is pushed: ``delta``, or its rest
        distance where smaller (so that the rest shape is free of contact forces)."""
        _, _, _, d, cov = self._sums(self.rest)
        return np.where(cov > self.fade[0], np.minimum(d, self.delta), self.delta)

    def _fade(self, c):
        t = np.clip((c - self.fade[0]) / (self.fade[1] - self.fade[0]), 0.0, 1.0)
        s = 1.0 / (self.fade[1] - self.fade[0])
        F = t ** 3 * (10 - 15 * t + 6 * t * t)
        dF = 30 * t * t * (1 - t) ** 2 * s
        ddF = 60 * t * (1 - t) * (1 - 2 * t) * s * s
        return F, dF, ddF

    def _penalty(self, g):
        return _c2_penalty(g, self.k, self.delta)

    def distances(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Per lip vertex (``vertices``): the implicit distance ``d`` and the coverage ``c``."""
        _, _, _, d, cov = self._sums(X)
        return d, cov

    def active(self, X) -> tuple[np.ndarray, np.ndarray]:
        """The lip vertices that are pushed at ``X`` and their implicit distances."""
        d, cov = self.distances(X)
        on = (d < self.onset) & (cov > self.fade[0])
        return self.vertices[on], d[on]

    def energy(self, X) -> float:
        d, cov = self.distances(X)
        return float(np.sum(self._fade(cov)[0] * self._penalty(self.onset - d)[0]))

    def _coefficients(self, d, cov):
        """Per vertex: ``F, F', F''`` of the coverage and ``P, P', P''`` of ``g = s_on - d``."""
        return self._fade(cov), self._penalty(self.onset - d)

    def forces(self, X) -> np.ndarray:
        f = np.zeros_like(X)
        P, A, idx, d, cov = self._sums(X)
        if not len(P):
            return f
        Ds = cov * self.full
        (F, dF, _), (E, dE, _) = self._coefficients(d, cov)
        # dE_p = F' E dc - F E' dd,  dd = (dN - d dD) / Ds,  dc = dD / full: per row a combination
        safe = np.where(Ds > 0, Ds, 1.0)
        alpha = dF * E / self.full + F * dE * d / safe  # times dD_t
        beta = -F * dE / safe  # times dN_t
        _, _, gN, gD = self._terms(X, P, A, 1)
        grad = alpha[idx, None] * gD + beta[idx, None] * gN
        np.add.at(f, P, -grad.reshape(-1, 4, 3))
        return f

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        """The exact Hessian, per lip vertex dense over its triangles' corners; ``psd``: each
        vertex's block with its negative eigenvalues clamped to zero."""
        n = 3 * len(X)
        P, A, idx, d, cov = self._sums(X)
        (F, dF, ddF), (E, dE, ddE) = self._coefficients(d, cov)
        on = (F > 0) & (E > 0)  # vertices with a non-zero term (F = 0 and E = 0 carry no curvature)
        keep = on[idx]
        if not keep.any():
            return sp.csr_matrix((n, n))
        P, A, idx = P[keep], A[keep], idx[keep]
        _, _, gN, gD, hN, hD = self._terms(X, P, A, 2)
        # each active vertex's corners: local numbers within its own list
        q, qi = np.unique(idx, return_inverse=True)  # the active vertices, each row's vertex among them
        Q = len(q)
        key = qi[:, None] * len(X) + P  # (R, 4)
        uniq, local = np.unique(key, return_inverse=True)
        local = local.reshape(-1, 4)
        owner = uniq // len(X)
        start = np.searchsorted(owner, np.arange(Q))
        slot = local - start[qi][:, None]  # (R, 4) place in the vertex's own list
        L = int(np.bincount(owner, minlength=Q).max())
        verts = np.full((Q, L), -1, np.int64)
        verts[owner, np.arange(len(uniq)) - start[owner]] = uniq % len(X)
        # dof positions (R, 12) within each vertex's 3L
        pos = (3 * slot[:, :, None] + np.arange(3)).reshape(-1, 12)
        W = 3 * L
        GN = np.zeros((Q, W))
        GD = np.zeros((Q, W))
        np.add.at(GN, (qi[:, None], pos), gN)
        np.add.at(GD, (qi[:, None], pos), gD)
        flat = ((qi[:, None, None] * W + pos[:, :, None]) * W + pos[:, None, :]).reshape(-1)
        HN = np.bincount(flat, hN.reshape(-1), Q * W * W).reshape(Q, W, W)
        HD = np.bincount(flat, hD.reshape(-1), Q * W * W).reshape(Q, W, W)
        Ds = cov[q] * self.full
        dq = d[q]
        gd = (GN - dq[:, None] * GD) / Ds[:, None]
        F, dF, ddF, E, dE, ddE = (v[q] for v in (F, dF, ddF, E, dE, ddE))
        # the Hessian of F(c) P(s_on - d) with c = D / full and d = N / D (k is inside P):
        #   F'' P dc dc^T + F' P d2c - F' P' (dc dd^T + dd dc^T) + F P'' dd dd^T - F P' d2d,
        #   d2d = (HN - d HD - dd dD^T - dD dd^T) / D:
        # the outer products of (dc, dd) as one batched product, then the sums' Hessians
        G = np.stack([GD / self.full, gd], axis=2)  # (Q, W, 2)
        C = np.empty((Q, 2, 2))
        C[:, 0, 0], C[:, 1, 1] = ddF * E, F * ddE
        C[:, 0, 1] = C[:, 1, 0] = -dF * dE
        H = G @ C @ np.transpose(G, (0, 2, 1))
        fc = F * dE / Ds
        sym = gd[:, :, None] * GD[:, None, :]
        H += fc[:, None, None] * (sym + np.transpose(sym, (0, 2, 1)))
        H += (dF * E / self.full + fc * dq)[:, None, None] * HD - fc[:, None, None] * HN
        if psd:
            lam, V = np.linalg.eigh(H)
            H = (V * np.maximum(lam, 0.0)[:, None, :]) @ np.transpose(V, (0, 2, 1))  # (a batched product:
            # a three-operand einsum here was half of a Newton step on the ICT face's pressed lips)
        # only the real corners (a vertex's list is padded to the longest one's)
        dof = 3 * np.repeat(verts, 3, axis=1) + np.tile(np.arange(3), L)
        real = np.repeat(verts >= 0, 3, axis=1)
        mask = real[:, :, None] & real[:, None, :]
        rows = np.broadcast_to(dof[:, :, None], H.shape)[mask]
        cols = np.broadcast_to(dof[:, None, :], H.shape)[mask]
        return sp.csr_matrix((H[mask], (rows, cols)), shape=(n, n))


class TeethProxy(ContactTerm):
    """An ellipsoid carried by a bone that flesh vertices may not enter.

    Parameters
    ----------
    centre : ndarray (3,), radii : ndarray (3,)
        The ellipsoid in the bone's rest frame (axis-aligned).
    vertices : ndarray of int
        The flesh vertices that are tested (those of the mouth region).
    bone : {0, 1}
        0: cranium (does not move), 1: jaw (moves with ``T(j)``).
    pivot : ndarray (3,)
    stiffness : float
    """

    def __init__(self, centre, radii, vertices, bone: int, pivot, stiffness: float = 200.0):
        self.c = np.asarray(centre, dtype=float)
        self.A = np.diag(1.0 / np.asarray(radii, dtype=float))
        self.vertices = np.asarray(vertices, dtype=np.int64)
        self.bone, self.pivot, self.k = int(bone), np.asarray(pivot, float), float(stiffness)
        self.j = np.zeros(6)

    def set_jaw(self, j) -> None:
        """Move the proxy with its bone (the cranium's never moves)."""
        self.j = np.asarray(j, dtype=float)

    def _frame(self):
        if self.bone == 0:
            return np.eye(3), np.zeros(3)
        return jaw_transform(self.j, self.pivot)

    def level(self, X):
        """``phi`` (positive inside), its gradient ``(n, 3)`` and Hessian ``(3, 3)`` at the vertices."""
        R, t = self._frame()
        y = (X[self.vertices] - t) @ R  # R^T (x - t), row-wise
        Ay = (y - self.c) @ self.A.T
        phi = 1.0 - np.einsum("nd,nd->n", Ay, Ay)
        M = R @ self.A.T @ self.A @ R.T  # (3, 3)
        grad = -2.0 * (y - self.c) @ self.A.T @ self.A @ R.T
        return phi, grad, -2.0 * M

    def energy(self, X) -> float:
        phi, _, _ = self.level(X)
        return float(0.5 * self.k * np.sum(np.maximum(phi, 0.0) ** 2))

    def forces(self, X) -> np.ndarray:
        phi, grad, _ = self.level(X)
        f = np.zeros_like(X)
        f[self.vertices] = -self.k * np.maximum(phi, 0.0)[:, None] * grad
        return f

    def jaw_force_derivative(self, X) -> np.ndarray:
        """``df/dj`` at fixed ``X``, shape (3N, 6): the teeth move with the jaw (zero on the cranium).

        With ``y = R^T (x - t)``, ``dy/dj_k = dR_k^T (x - t) - R^T dt_k``; ``phi = 1 - |A (y - c)|^2``
        and ``grad phi = -2 R A^T A (y - c)`` give
        ``df/dj_k = -k (dphi/dj_k grad phi + phi d(grad phi)/dj_k)`` inside.
        """
        out = np.zeros((3 * len(X), 6))
        if self.bone == 0:
            return out
        R, t = self._frame()
        dR, dt = jaw_transform_derivative(self.j, self.pivot)
        x = X[self.vertices]
        y = (x - t) @ R
        phi, grad, _ = self.level(X)
        inside = phi > 0
        AtA = self.A.T @ self.A
        dy = np.einsum("kba,nb->nka", dR, x - t) - np.einsum("ba,kb->ka", R, dt)[None]  # (n, 6, 3)
        dphi = -2.0 * np.einsum("na,ab,nkb->nk", y - self.c, AtA, dy)  # (n, 6)
        dgrad = -2.0 * (np.einsum("kab,bc,nc->nka", dR, AtA, y - self.c)
                        + np.einsum("ab,bc,nkc->nka", R, AtA, dy))  # (n, 6, 3)
        df = -self.k * (dphi[:, :, None] * grad[:, None, :] + phi[:, None, None] * dgrad)  # (n, 6, 3)
        df[~inside] = 0.0
        rows = 3 * self.vertices[:, None] + np.arange(3)  # (n, 3)
        out[rows.reshape(-1)] = np.transpose(df, (0, 2, 1)).reshape(-1, 6)
        return out

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2 = k (grad phi grad phi^T + phi d^2 phi)`` inside; the second part is
        negative (the ellipsoid is convex), so ``psd`` drops it (Gauss-Newton) for Newton steps."""
        phi, grad, H = self.level(X)
        if psd:
            H = np.zeros_like(H)
        inside = phi > 0
        n = 3 * len(X)
        v, g, ph = self.vertices[inside], grad[inside], phi[inside]
        blocks = self.k * (np.einsum("ni,nj->nij", g, g) + ph[:, None, None] * H[None])  # (n, 3, 3)
        dof = 3 * v[:, None] + np.arange(3)
        rows = np.repeat(dof, 3, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 3)).reshape(-1)
        return sp.csr_matrix((blocks.reshape(-1), (rows, cols)), shape=(n, n))


class Contacts(ContactTerm):
    """Several contact terms summed, with one ``update`` and ``set_jaw`` for all.

    ``lips`` is the lip contact (the first :class:`LipContact` term, or None) and ``teeth`` the
    teeth proxies, so that callers name the term they mean instead of indexing ``terms``."""

    def __init__(self, *terms):
        for t in terms:
            if not isinstance(t, ContactTerm):
                raise InputError(f"Contacts: expected contact terms (reference.collisions.ContactTerm), got "
                                 f"{type(t).__name__}")
        self.terms = list(terms)

    @property
    def lips(self):
        return next((t for t in self.terms if isinstance(t, (LipContact, SmoothLipContact))), None)

    @property
    def teeth(self) -> list:
        return [t for t in self.terms if isinstance(t, TeethProxy)]

    def pairing(self) -> list:
        """The pairs of every term (for :meth:`restore`)."""
        return [t.pairing() for t in self.terms]

    def restore(self, pairing: list) -> None:
        for t, pairs in zip(self.terms, pairing):
            t.restore(pairs)

    def update(self, X, hysteresis: bool = True) -> bool:
        """Re-pair every term; True if any pair changed."""
        changed = [t.update(X, hysteresis) for t in self.terms]
        return any(changed)

    def refresh(self, X) -> bool:
        """Drop every term's pairs that have become meaningless; True if any was dropped."""
        changed = [t.refresh(X) for t in self.terms]
        return any(changed)

    def set_jaw(self, j) -> None:
        for t in self.terms:
            t.set_jaw(j)

    def energy(self, X) -> float:
        return sum(t.energy(X) for t in self.terms)

    def forces(self, X) -> np.ndarray:
        return sum(t.forces(X) for t in self.terms)

    def hessian(self, X, psd: bool = False):
        return sum(t.hessian(X, psd) for t in self.terms)

    def jaw_force_derivative(self, X) -> np.ndarray:
        """``df/dj`` at fixed ``X`` of the terms that move with the jaw, shape (3N, 6)."""
        out = np.zeros((3 * len(X), 6))
        for t in self.terms:
            out += t.jaw_force_derivative(X)
        return out

    def max_step(self, X, dX) -> float:
        return min((t.max_step(X, dX) for t in self.terms), default=1.0)

    def crossings(self, X) -> int:
        return sum(t.crossings(X) for t in self.terms)
