"""Contact that cannot cross: the lips and the teeth as surfaces under IPC's barrier (Eq. 3).

The collision surface is a few patches of triangles: the skin of the upper lip, the skin of the
lower lip (both moving with the flesh ``X``), and the teeth (obstacles carried rigidly by their
bone: the upper teeth by the cranium, the lower by the jaw ``T(j)``).  Every pair of primitives
from two different patches (a point and a triangle, or two edges; never two obstacles) closer than
``dhat`` adds IPC's barrier on its true distance (:mod:`reference.barrier`),

    E_c(X) = kappa sum_pt b(d_pt^2) + kappa sum_ee m(x_ee) b(d_ee^2).

There are no pairs to choose: the sum runs over whatever is within ``dhat`` at ``X``, and each
term vanishes to second order as its pair leaves, so ``E_c`` is one C1 function of the positions
(C2 away from the boundaries between closest-feature cases), infinite where two patches touch.
A solve that keeps every accepted state finite never lets the lips cross; the quasistatic solve
guarantees it by cutting each step to the collision-free length found by continuous collision
detection (:meth:`BarrierContact.max_step`, IPC Toolkit's ``compute_collision_free_stepsize``).

Units and their rule.  ``dhat`` is a length (cm): the barrier acts on pairs closer than it, so the
lips keep a gap of a fraction of ``dhat`` when pressed.  The default, 0.05 cm (half a millimetre),
is a third of the ICT face's median lip edge and a sixth of the stylised face's: on a new rig, take
``dhat`` below its median lip edge so that a vertex feels only the triangles next to it.  The
stiffness is given as a force (kPa cm^2, as every force here; 1 kPa cm^2 = 0.1 N): ``force`` is
what one pair pushes with when its distance is ``dhat / 2``, so ``kappa = force / |dE/dd|`` there
(``kappa`` in kPa cm^-1, since ``b`` is in cm^4).  The default, 1 kPa cm^2, is a third of what the
lips' old penalty pushed with at its contact depth; on a new rig, take it near the largest track
force on a lip vertex (``K_m`` times the lips' motion), so that pressed lips stop within ``dhat``.

Where the lips meet.  At the corners of the mouth the two lips' skins run into each other, and
every rig here nearly closes its lips at rest: the smallest gap between the two lips' surfaces in
the rest shape is 0.25 mm on the tiny face, 0.058 mm on the small one and 0.034 mm on the ICT
face, below any useful ``dhat``.  So each pair's activation distance is ``min(dhat,
rest_fraction * d_rest)``, ``d_rest`` that pair's own distance in the rest shape
(:meth:`BarrierContact.activation`, ``rest_fraction = 0.5``): a pair that is close at rest pushes
once it has come half of the way closer.  The rest shape is free of contact forces, and the
energy is still a function of the positions alone (``d_rest`` is a constant of each pair).  The
rest shape itself must be free of crossings (:meth:`BarrierContact.crossings`; every rig here is).

Candidates (the broad phase) come from k-d trees of the triangles' and edges' centres, vectorised
over pairs (IPC Toolkit's Python broad phase hands back one object per candidate, a loop over
pairs: 0.22 s for 146k of them); IPC Toolkit serves for continuous collision detection, for intersection tests and as
the independent check of the energy, gradient and Hessian (``tests/test_contact.py``).

Shapes: ``X (N, 3)`` flesh positions; forces ``(N, 3)``; Hessians ``(3N, 3N)`` CSR.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import barrier as bar
from .energy import EnergyTerm, Inputs
from .errors import InputError, as_array
from .geometry import mesh_edges, self_intersections, vertex_dofs
from .rig import jaw_transform, jaw_transform_derivative

__all__ = ["Obstacle", "ellipsoid_obstacle", "BarrierContact", "DHAT", "FORCE", "stiffness_for"]

DHAT = 0.05  # cm: see the module docstring
FORCE = 1.0  # kPa cm^2: the force of one pair at dhat / 2
REST_FRACTION = 0.5  # a pair closer than dhat / REST_FRACTION at rest activates at this fraction of its rest distance


def stiffness_for(dhat, force: float):
    """``kappa`` such that one pair at distance ``dhat / 2`` pushes with ``force``.  With
    ``s^ = dhat^2``, at ``s = s^ / 4`` the barrier's slope is ``b'(s) = -c s^``, ``c = 3 ln 4 / 2 +
    9 / 4``, and the force ``kappa |b'(s)| 2 d = kappa c dhat^3``; so ``kappa = force / (c dhat^3)``
    (``b`` scales as ``dhat^4``: a shorter reach needs a stiffer barrier for the same force)."""
    return force / (_C_HALF * np.asarray(dhat, dtype=float) ** 3)


_C_HALF = 1.5 * np.log(4.0) + 2.25  # -b'(s^/4) / s^: see stiffness_for


class Obstacle:
    """A rigid surface carried by a bone: ``points`` (n, 3) in the bone's rest frame, ``triangles``
    (m, 3) wound outward, ``bone`` 0 (cranium, never moves) or 1 (jaw: ``x = T(j) y``)."""

    def __init__(self, points, triangles, bone: int, name: str = "teeth"):
        self.points = np.asarray(points, dtype=float).reshape(-1, 3)
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if bone not in (0, 1):
            raise InputError(f"Obstacle {name!r}: bone must be 0 (cranium) or 1 (jaw), got {bone!r}")
        if not np.isfinite(self.points).all():
            raise InputError(f"Obstacle {name!r}: its points hold NaN or inf")
        if len(self.triangles) and (self.triangles.min() < 0 or self.triangles.max() >= len(self.points)):
            raise InputError(f"Obstacle {name!r}: a triangle names a point outside 0..{len(self.points) - 1}")
        self.bone, self.name = int(bone), name


def ellipsoid_obstacle(centre, radii, bone: int, subdivisions: int = 2) -> Obstacle:
    """An ellipsoid's surface as an obstacle: an icosphere (``subdivisions`` times refined: 320
    triangles at 2, facets of about a fifth of a radius) scaled by ``radii`` about ``centre``, in
    the bone's rest frame."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return Obstacle(np.asarray(s.vertices) * np.asarray(radii, float) + np.asarray(centre, float), s.faces, bone,
                    "upper teeth" if bone == 0 else "lower teeth")


class BarrierContact(EnergyTerm):
    """IPC's barrier between patches of skin triangles and rigid obstacles (module docstring).

    Parameters
    ----------
    patches : sequence of ndarray (F_k, 3)
        Skin triangles of each patch (flesh indices), e.g. ``(upper lip, lower lip)``; a vertex
        belongs to one patch only.
    n_vertices : int
        ``N``, the flesh's vertex count.
    rest : ndarray (N, 3)
        The rest positions: the edges' mollifier thresholds and the pairs left out at rest.
    obstacles : sequence of :class:`Obstacle`
    pivot : ndarray (3,)
        The jaw's pivot (for obstacles on the jaw).
    dhat : float
        Activation distance (cm).
    force : float
        The force of one pair at ``dhat / 2`` (kPa cm^2); ``kappa = stiffness_for(dhat, force)``.
    """

    stops_crossings = True

    def __init__(self, patches, n_vertices: int, rest, obstacles=(), pivot=None, dhat: float = DHAT,
                 force: float = FORCE, rest_fraction: float = REST_FRACTION):
        if not (np.isfinite(dhat) and dhat > 0):
            raise InputError(f"BarrierContact: dhat must be a positive length (cm), got {dhat!r}")
        if not (np.isfinite(force) and force > 0):
            raise InputError(f"BarrierContact: force must be positive (kPa cm^2), got {force!r}")
        self.dhat, self.force = float(dhat), float(force)
        self.kappa = float(stiffness_for(self.dhat, self.force))  # of a pair that is not close at rest
        self.rest_fraction = float(rest_fraction)
        self.N = int(n_vertices)
        rest = np.asarray(rest, dtype=float)
        if rest.shape != (self.N, 3):
            raise InputError(f"BarrierContact: rest must have shape ({self.N}, 3), got {rest.shape}")
        patches = [np.asarray(t, np.int64).reshape(-1, 3) for t in patches]
        tri = np.concatenate(patches) if patches else np.zeros((0, 3), np.int64)
        if len(tri) and (tri.min() < 0 or tri.max() >= self.N):
            raise InputError(f"BarrierContact: a patch triangle names a vertex outside 0..{self.N - 1}")
        self.flesh = np.unique(tri)  # the flesh vertices on the collision surface
        label = np.full(self.N, -1)
        for k, t in enumerate(patches):
            v = np.unique(t)
            if (label[v] >= 0).any():
                raise InputError(f"BarrierContact: patch {k} shares vertices with an earlier patch; a vertex "
                                 f"belongs to one patch")
            label[v] = k
        local = np.full(self.N, -1, np.int64)
        local[self.flesh] = np.arange(len(self.flesh))
        self.obstacles = list(obstacles)
        self.pivot = np.zeros(3) if pivot is None else np.asarray(pivot, dtype=float)
        faces, patch, bone = [local[tri]], [label[self.flesh]], [np.full(len(self.flesh), -1)]
        n = len(self.flesh)
        for k, ob in enumerate(self.obstacles):  # obstacle vertices after the flesh's
            faces.append(ob.triangles + n)
            patch.append(np.full(len(ob.points), len(patches) + k))
            bone.append(np.full(len(ob.points), ob.bone))
            n += len(ob.points)
        self.faces = np.concatenate(faces)
        self.patch = np.concatenate(patch)
        self.bone = np.concatenate(bone)  # -1 flesh, 0 cranium, 1 jaw
        self.n_flesh = len(self.flesh)
        self.edges = mesh_edges(self.faces) if len(self.faces) else np.zeros((0, 2), np.int64)
        self._obstacle_rest = (np.concatenate([ob.points for ob in self.obstacles])
                               if self.obstacles else np.zeros((0, 3)))
        self._mesh = None  # IPC Toolkit's collision mesh, built at the first CCD or intersection test
        self._last = None  # (V, pairs) of the last broad phase: a memo of a function of V alone
        # the surface at rest: the pairs' activation distances and the edges' mollifier thresholds
        self._eps_rest = self.positions(rest, np.zeros(6))

    # ------------------------------------------------------------------ the collision surface
    def positions(self, X, j) -> np.ndarray:
        """The collision surface's vertices at ``X`` (flesh first, then the obstacles, those on the
        jaw carried to ``T(j)``), (V, 3)."""
        X = np.asarray(X, dtype=float)
        V = np.empty((len(self.patch), 3))
        V[:self.n_flesh] = X[self.flesh]
        if len(self._obstacle_rest):
            R, t = jaw_transform(as_array("j", j, (6,)), self.pivot)
            Y = self._obstacle_rest
            jaw = self.bone[self.n_flesh:] == 1
            V[self.n_flesh:] = np.where(jaw[:, None], Y @ R.T + t, Y)
        return V

    def _pairs(self, V):
        """:meth:`_find_pairs` at ``V``, remembered for the last ``V``: a Newton step asks for the
        pairs at one state three times (its force, its Hessian, and the line search's energy that
        the next step's force repeats); the same ``V`` gives the same pairs, so the memo changes no
        result (on the small face's pressed lips it halves the broad phase's share of a solve)."""
        key = (self.dhat, self.rest_fraction)  # what the pairs depend on besides V (fixed when made)
        if self._last is not None and self._last[1] == key and np.array_equal(self._last[0], V):
            return self._last[2]
        found = self._find_pairs(V)
        for a in found:
            a.setflags(write=False)  # shared by the calls at this V: none may change them
        self._last = (np.array(V, copy=True), key, found)
        return found

    def _find_pairs(self, V):
        """The pairs of different patches (not both on obstacles) closer than their activation
        distance: point-triangle pairs ``(vertex, face)`` (A, 2), edge-edge pairs ``(edge, edge)``
        (B, 2), and each pair's squared activation distance (:meth:`activation`), ``(A,)``, ``(B,)``.
        Candidates: the flesh's points against every triangle and the obstacles' points against
        the flesh's triangles, the flesh's edges against every edge, each by k-d trees of the
        primitives' centres in classes of their size (:func:`_near_balls`), so that a few large
        triangles (a convex hull's) do not widen every query."""
        F, Ed, h, nf = self.faces, self.edges, self.dhat, self.n_flesh
        none = np.zeros((0, 2), np.int64)
        if not len(F):
            return none, none, np.zeros(0), np.zeros(0)
        c = V[F].mean(axis=1)
        r = np.linalg.norm(V[F] - c[:, None], axis=2).max(axis=1)  # a point within dhat lies in r + dhat
        flesh_f = self.bone[F[:, 0]] < 0
        pt = np.concatenate([_near_balls(V[:nf], np.zeros(nf), np.arange(nf), c, r, np.arange(len(F)), h),
                             _near_balls(V[nf:], np.zeros(len(V) - nf), np.arange(nf, len(V)), c[flesh_f],
                                         r[flesh_f], np.flatnonzero(flesh_f), h)])
        pt = pt[self.patch[pt[:, 0]] != self.patch[F[pt[:, 1], 0]]]
        mid = V[Ed].mean(axis=1)
        half = 0.5 * np.linalg.norm(V[Ed[:, 1]] - V[Ed[:, 0]], axis=1)
        fl_e = np.flatnonzero(self.bone[Ed[:, 0]] < 0)
        ee = _near_balls(mid[fl_e], half[fl_e], fl_e, mid, half, np.arange(len(Ed)), h)
        pe = self.patch[Ed[:, 0]]
        ee = ee[(pe[ee[:, 0]] != pe[ee[:, 1]]) & ((self.bone[Ed[ee[:, 1], 0]] < 0) <= (ee[:, 0] < ee[:, 1]))]
        # (a pair of flesh edges is found from both sides: kept once, with the lower index first)
        keep_pt, s_pt = self._active(V, self._pt_stencil(pt), bar.point_triangle_distance)
        keep_ee, s_ee = self._active(V, self._ee_stencil(ee), bar.edge_edge_distance)
        return pt[keep_pt], ee[keep_ee], s_pt, s_ee

    def _active(self, V, stencil, distance):
        """Which pairs of ``stencil`` (P, 4) are within their activation distance at ``V``, and the
        squared activation distances of those."""
        if not len(stencil):
            return np.zeros(0, np.int64), np.zeros(0)
        near = np.flatnonzero(distance(V[stencil])[0] < self.dhat ** 2)  # no activation exceeds dhat
        s = distance(V[stencil[near]])[0]
        s_hat = self.activation(distance(self._eps_rest[stencil[near]])[0])
        on = s < s_hat
        return near[on], s_hat[on]

    def activation(self, s_rest) -> np.ndarray:
        """A pair's squared activation distance from its squared rest distance: ``dhat^2``, or
        ``(rest_fraction d_rest)^2`` where that is smaller (the lips meet at the corners of the
        mouth and nearly close at rest on every rig here, so a pair that is close at rest starts
        pushing only once it has come ``rest_fraction`` of the way closer; the rest shape is
        free of contact forces)."""
        return np.minimum(self.dhat ** 2, self.rest_fraction ** 2 * np.asarray(s_rest, dtype=float))

    def _pt_stencil(self, pt):
        return np.column_stack([pt[:, 0], self.faces[pt[:, 1]]])  # (A, 4) surface vertices

    def _ee_stencil(self, ee):
        return np.column_stack([self.edges[ee[:, 0]], self.edges[ee[:, 1]]])  # (B, 4)

    # ------------------------------------------------------------------ the energy and its derivatives
    def _local(self, V, derivatives: int):
        """Per pair: its stencil (P, 4) and ``kappa`` times its energy, gradient (P, 12) and
        Hessian (P, 12, 12)."""
        pt, ee, h_pt, h_ee = self._pairs(V)
        out = []
        if len(pt):
            st = self._pt_stencil(pt)
            d = bar.point_triangle_distance(V[st], derivatives)
            out.append((st, _scaled(self._chain(bar.barrier(d[0], h_pt, derivatives), d), self.stiffness(h_pt))))
        if len(ee):
            st = self._ee_stencil(ee)
            d = bar.edge_edge_distance(V[st], derivatives)
            b = self._chain(bar.barrier(d[0], h_ee, derivatives), d)
            x = bar.edge_cross(V[st], derivatives)
            m = self._chain(bar.mollifier(x[0], bar.mollifier_threshold(self._eps_rest[st]), derivatives), x)
            out.append((st, _scaled(_product(m, b), self.stiffness(h_ee))))
        return out

    def stiffness(self, s_hat) -> np.ndarray:
        """``kappa`` of pairs whose squared activation distance is ``s_hat``: each pushes with
        ``force`` at half its activation distance (:func:`stiffness_for`)."""
        return stiffness_for(np.sqrt(s_hat), self.force)

    @staticmethod
    def _chain(f, d):
        """``phi(s(z))``: value, gradient and Hessian from ``phi, phi', phi''`` and ``s, ds, d2s``."""
        f = f if isinstance(f, tuple) else (f,)
        res = [f[0]]
        if len(d) > 1:
            res.append(f[1][:, None] * d[1])
        if len(d) > 2:
            res.append(f[2][:, None, None] * np.einsum("pi,pj->pij", d[1], d[1]) + f[1][:, None, None] * d[2])
        return res

    def energy(self, X, q: Inputs) -> float:
        V = self.positions(X, q.j)
        return float(sum(e[0].sum() for _, e in self._local(V, 0)))

    def surface_gradient(self, X, j) -> np.ndarray:
        """``dE_c/dV`` on the collision surface's vertices (obstacles included, at the jaw ``j``), (V, 3)."""
        V = self.positions(X, j)
        g = np.zeros_like(V)
        for st, e in self._local(V, 1):
            np.add.at(g, st, e[1].reshape(-1, 4, 3))
        return g

    def forces(self, X, q: Inputs) -> np.ndarray:
        f = np.zeros((self.N, 3))
        f[self.flesh] = -self.surface_gradient(X, q.j)[:self.n_flesh]
        return f

    def surface_hessian(self, X, j, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E_c/dV^2`` on the collision surface (3V, 3V) at the jaw ``j``; ``psd``: each
        pair's 12 x 12 block projected to positive semi-definite (:func:`reference.barrier.project_psd`)."""
        V = self.positions(X, j)
        n = 3 * len(V)
        rows, cols, vals = [], [], []
        for st, e in self._local(V, 2):
            H = e[2]
            if psd:
                H = bar.project_psd(H)
            dof = vertex_dofs(st).reshape(-1, 12)
            rows.append(np.repeat(dof, 12, axis=1).reshape(-1))
            cols.append(np.tile(dof, (1, 12)).reshape(-1))
            vals.append(H.reshape(-1))
        if not vals:
            return sp.csr_matrix((n, n))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))

    def _flesh_dofs(self) -> np.ndarray:
        return vertex_dofs(self.flesh)

    def hessian(self, X, q: Inputs, psd: bool = False) -> sp.csr_matrix:
        Hs = self.surface_hessian(X, q.j, psd)
        k = 3 * self.n_flesh
        P = sp.csr_matrix((np.ones(k), (self._flesh_dofs(), np.arange(k))), shape=(3 * self.N, k))
        return (P @ Hs[:k][:, :k] @ P.T).tocsr()

    def force_derivatives(self, X, q: Inputs) -> dict:
        """``{"j": df/dj}`` where an obstacle rides on the jaw (the lower teeth); nothing otherwise."""
        return {"j": self.jaw_force_derivative(X, q.j)} if (self.bone == 1).any() else {}

    def jaw_force_derivative(self, X, j) -> np.ndarray:
        """``df/dj`` at fixed ``X`` (3N, 6): the lower teeth move with the jaw, so
        ``df_flesh/dj = -H[flesh, teeth] dV_teeth/dj`` with ``dV/dj_k = dR_k y + dt_k``."""
        out = np.zeros((3 * self.N, 6))
        jaw = np.flatnonzero(self.bone == 1)
        if not len(jaw):
            return out
        j = as_array("j", j, (6,))
        dR, dt = jaw_transform_derivative(j, self.pivot)
        Y = self._obstacle_rest[jaw - self.n_flesh]
        dV = np.einsum("kab,nb->nak", dR, Y) + dt.T[None]  # (n, 3, 6)
        Hs = self.surface_hessian(X, j)
        jdofs = vertex_dofs(jaw)
        out[self._flesh_dofs()] = -(Hs[:3 * self.n_flesh][:, jdofs] @ dV.reshape(-1, 6))
        return out

    # ------------------------------------------------------------------ no crossing
    def _ipc_mesh(self):
        """IPC Toolkit's collision mesh of the surface: patches may not touch themselves, obstacles
        not each other."""
        if self._mesh is None:
            import ipctk

            V0 = np.asfortranarray(self._eps_rest)
            self._mesh = ipctk.CollisionMesh(V0, np.asfortranarray(self.edges, dtype=np.int32),
                                             np.asfortranarray(self.faces, dtype=np.int32))
            self._mesh.can_collide = (ipctk.make_vertex_patches_filter(self.patch.astype(np.int32))
                                      & ipctk.make_static_obstacle_filter(self.n_flesh))
        return self._mesh

    def max_step(self, X, dX, q: Inputs) -> float:
        """The largest ``alpha`` in [0, 1] such that the straight path from ``X`` to ``X + alpha dX``
        crosses no two patches (continuous collision detection; the obstacles stand still at ``q.j``)."""
        import ipctk

        V0 = self.positions(X, q.j)
        V1 = self.positions(np.asarray(X) + np.asarray(dX), q.j)
        return float(ipctk.compute_collision_free_stepsize(self._ipc_mesh(), np.asfortranarray(V0),
                                                           np.asfortranarray(V1)))

    def crossings(self, X, q: Inputs) -> int:
        """How many pairs of triangles of different patches cut each other at ``X`` (0 for a state
        the solve may accept)."""
        V = self.positions(X, q.j)
        i, j = self_intersections(V, self.faces)
        p, ob = self.patch[self.faces[:, 0]], self.bone[self.faces[:, 0]] >= 0
        return int(((p[i] != p[j]) & ~(ob[i] & ob[j])).sum())

    def surface_distances(self, X, j, reach: float = 0.5) -> np.ndarray:
        """Per flesh vertex of the collision surface (``flesh``), its distance (cm) to the nearest
        triangle of another patch (the other lip or the teeth at the jaw ``j``), up to ``reach``
        (``reach`` where nothing is nearer): the map a picture of contact colours the lips by."""
        V = self.positions(X, j)
        F = self.faces
        c = V[F].mean(axis=1)
        r = np.linalg.norm(V[F] - c[:, None], axis=2).max(axis=1)
        pt = _near(V[:self.n_flesh], c, reach + r.max(), np.arange(self.n_flesh), np.arange(len(F)))
        pt = pt[self.patch[pt[:, 0]] != self.patch[F[pt[:, 1], 0]]]
        out = np.full(self.n_flesh, reach ** 2)
        if len(pt):
            np.minimum.at(out, pt[:, 0], bar.point_triangle_distance(V[self._pt_stencil(pt)])[0])
        return np.sqrt(out)

    def min_distance(self, X, j) -> float:
        """The smallest distance between two patches (the teeth at the jaw ``j``) among the pairs
        within ``dhat`` (``inf`` where none is), cm."""
        V = self.positions(X, j)
        pt, ee, _, _ = self._pairs(V)
        s = [bar.point_triangle_distance(V[self._pt_stencil(pt)])[0], bar.edge_edge_distance(V[self._ee_stencil(ee)])[0]]
        s = np.concatenate(s)
        return float(np.sqrt(s.min())) if len(s) else np.inf


def _near_balls(a, ra, a_ids, b, rb, b_ids, gap: float, classes: int = 6) -> np.ndarray:
    """Rows ``(a id, b id)`` of every pair of balls (centres ``a``, ``b``; radii ``ra``, ``rb``)
    closer than ``gap``: ``|a - b| < ra + rb + gap``.  The balls of each side are put in classes
    of their radius (quantiles), and each pair of classes is one k-d tree query with the largest
    radii of the two, so a few large balls widen only their own class's query."""
    if not len(a) or not len(b):
        return np.zeros((0, 2), np.int64)
    out = []
    ca = _radius_classes(ra, classes)
    cb = _radius_classes(rb, classes)
    for ia in ca:
        for ib in cb:
            rows = _near(a[ia], b[ib], float(ra[ia].max() + rb[ib].max() + gap), ia, ib)
            i, k = rows[:, 0], rows[:, 1]
            close = np.linalg.norm(a[i] - b[k], axis=1) < ra[i] + rb[k] + gap  # each pair's own balls
            out.append(np.column_stack([a_ids[i[close]], b_ids[k[close]]]))
    return np.concatenate(out).astype(np.int64)


def _radius_classes(r, classes: int) -> list:
    """Index arrays of ``r`` split at its quantiles into at most ``classes`` groups."""
    if np.ptp(r) <= 1e-12 * max(float(r.max()), 1.0):
        return [np.arange(len(r))]
    edges = np.unique(np.quantile(r, np.linspace(0, 1, classes + 1)[1:-1]))
    label = np.searchsorted(edges, r)
    return [np.flatnonzero(label == k) for k in np.unique(label)]


def _near(points, centres, radius: float, point_ids, centre_ids) -> np.ndarray:
    """Rows ``(point id, centre id)`` of every point within ``radius`` of a centre (a k-d tree)."""
    if not len(points) or not len(centres):
        return np.zeros((0, 2), np.int64)
    near = cKDTree(points).sparse_distance_matrix(cKDTree(centres), radius, output_type="ndarray")
    return np.column_stack([point_ids[near["i"]], centre_ids[near["j"]]]).astype(np.int64)


def _scaled(parts, k):
    """Each of (value, gradient, Hessian) times the per-pair factor ``k`` (P,)."""
    return [p * k.reshape((-1,) + (1,) * (p.ndim - 1)) for p in parts]


def _product(m, b):
    """``m b`` of two chained functions (value, gradient, Hessian lists)."""
    out = [m[0] * b[0]]
    if len(m) > 1:
        out.append(m[1] * b[0][:, None] + m[0][:, None] * b[1])
    if len(m) > 2:
        cross = np.einsum("pi,pj->pij", m[1], b[1])
        out.append(m[2] * b[0][:, None, None] + cross + np.transpose(cross, (0, 2, 1)) + m[0][:, None, None] * b[2])
    return out
