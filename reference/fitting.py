"""Fitting a face model to 3D geometry and to one RGB image (Sec. 8, Eq. 12-16).

Every fit works through the one face interface of :mod:`reference.face`: ``face.evaluate(w)``
gives the surface ``x(w) (V, 3)``, ``face.jacobian(w)`` its ``(3V, n_w)`` Jacobian and
``face.vjp(w, v)`` the product ``(dx/dw)^T v`` (one adjoint solve for the muscle face), so the
same code fits the blendshape rig and the muscle simulation.  The head moves rigidly,
``x_R = R(theta) x(w) + t`` (Euler angles ``theta``, translation ``t``), and the unknowns are
packed as ``p = (w, theta, t)``, ``n_w + 6`` entries (:class:`Pose`).

* Eq. 12-13, :func:`fit_geometry`: ``min |R x(w) + t - x_target|^2 + lambda |w|^2`` over
  vertices in correspondence (``lambda = 1e-6`` as in the paper).
* Eq. 14, :func:`fit_light_albedo`: the SH light ``gamma`` and per-vertex albedo ``c`` from an
  image of the neutral face, ``min |I(c, gamma) - I_target|^2 + lambda S(c)`` with the
  neighbour smoothness ``S(c) = sum_edges |c_i - c_k|^2``.  The image is linear in each of
  ``c`` and ``gamma``, so we alternate two linear least-squares solves.
* Eq. 15, :func:`fit_curves`: rotoscoped curves, 2D distances from points drawn on the image to
  the projected model curves (lips, eyes), ``+ lambda_1 |w|^2``.
* Eq. 16, :func:`fit_shading`: shape from shading, the three-level Gaussian pyramid of the image
  difference, plus the curve term and a prior towards the Eq. 15 result.

A performance (:mod:`reference.capture`) fits frame after frame; the curve and shading fits then
take an optional temporal term ``lambda_t |w - w_prev|^2`` towards the previous frame's controls,
one more block of rows ``sqrt(lambda_t) (w - w_prev)`` (:func:`temporal_residual`), off unless a
:class:`Temporal` with ``lam > 0`` is given.  The image fits' data and settings are records:
:class:`DrawnCurves` (the contours and the points drawn for them), :class:`ShadingOptions`.

Each fit runs Powell's dogleg (:func:`reference.optimize.dogleg`) or, given bounds, nlopt's
bounded L-BFGS with the adjoint gradient, logs one line per iteration (``reference.log_progress()``
shows them) and returns a :class:`Fit`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import optimize, render
from .errors import InputError, UnknownNameError, as_array, as_positive
from .face import euler_rotation, rigid_jacobian, rigid_transform
from .geometry import closest_on_polyline, graph_laplacian, vertex_dofs
from .pyramid import GaussianPyramid
from .rig import JAW_LIMITS, N_JAW

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["Pose", "Fit", "DrawnCurves", "Temporal", "ShadingOptions", "fit_geometry", "geometry_objective", "fit_light_albedo", "fit_curves", "curves_objective",
           "fit_shading", "shading_objective", "temporal_residual",
           "project_curves", "curve_residuals", "smoothness_matrix"]


@dataclass
class Pose:
    """Controls ``w`` and the rigid motion ``(theta, t)``; :meth:`pack` gives ``p = (w, theta, t)``."""

    w: np.ndarray
    theta: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def pack(self) -> np.ndarray:
        return np.concatenate([self.w, self.theta, self.t])

    @classmethod
    def unpack(cls, p, n_w: int) -> "Pose":
        p = np.asarray(p, dtype=float)
        return cls(p[:n_w].copy(), p[n_w:n_w + 3].copy(), p[n_w + 3:n_w + 6].copy())


@dataclass
class Fit:
    """The outcome of a fit: the pose, the fitted surface ``x (V, 3)`` (rigid motion applied),
    the optimiser's result, and numbers worth printing (``report``)."""

    pose: Pose
    x: np.ndarray
    result: object
    report: dict = field(default_factory=dict)


@dataclass(frozen=True)
class DrawnCurves:
    """Eq. 15's data on one image: the model's contours and the points drawn for them.

    curves : dict ``name -> (K,) int``
        The skin vertices along each contour, in order (a model's ``curves``: lips, eyes).
    drawn : dict ``name -> (P, 2)``
        The points an artist drew for some of those contours, in pixels (``x`` right, ``y``
        down).  At least one curve with at least one point; every name is one of ``curves``.
    """

    curves: dict
    drawn: dict

    def __post_init__(self):
        if not self.drawn:
            raise InputError("drawn: the curve fit needs at least one drawn curve, got none")
        checked = {}
        for name, q in self.drawn.items():
            if name not in self.curves:
                raise UnknownNameError(f"drawn curve {name!r} has no model curve; the model has {sorted(self.curves)}")
            q = as_array(f"drawn[{name!r}]", q, (None, 2))
            if len(q) == 0:
                raise InputError(f"drawn[{name!r}]: expected at least one point, got none")
            checked[name] = q
        object.__setattr__(self, "drawn", checked)

    def residuals(self, camera, x, dx_dp=None):
        """:func:`curve_residuals` of these curves at the surface ``x``."""
        return curve_residuals(camera, x, self.curves, self.drawn, dx_dp)


@dataclass(frozen=True)
class Temporal:
    """A performance's temporal term ``lam |w - w_previous|^2`` towards the previous frame's
    controls ``w_previous`` (:func:`temporal_residual`); ``lam = 0`` turns it off."""

    w_previous: np.ndarray
    lam: float

    def __post_init__(self):
        object.__setattr__(self, "lam", as_positive("lam_temporal", self.lam, allow_zero=True))
        object.__setattr__(self, "w_previous", as_array("w_previous", self.w_previous, (None,)))


@dataclass(frozen=True)
class ShadingOptions:
    """The weights and the image pyramid of the shape-from-shading fit (Eq. 16).

    Attributes
    ----------
    lam_curves : float
        Weight of the curve rows (squared image units per squared pixel).
    lam_prior : float
        Weight of the prior ``|w - w_0|^2`` towards the Eq. 15 answer.
    levels : int
        Gaussian pyramid levels (the paper's three).
    edges : bool or "background"
        The silhouette derivative (:meth:`reference.render.Renderer.jacobians`): ``False`` (the
        default, see :func:`fit_shading`), ``True`` (OpenDR's) or ``"background"``.
    """

    lam_curves: float = 1e-4
    lam_prior: float = 1e-2
    levels: int = 3
    edges: bool | str = False

    def __post_init__(self):
        object.__setattr__(self, "lam_curves", as_positive("lam_curves", self.lam_curves, allow_zero=True))
        object.__setattr__(self, "lam_prior", as_positive("lam_prior", self.lam_prior, allow_zero=True))
        if isinstance(self.levels, bool) or not isinstance(self.levels, (int, np.integer)) or self.levels < 1:
            raise InputError(f"levels: expected a whole number of pyramid levels >= 1, got {self.levels!r}")
        if self.edges not in (False, True, "background"):
            raise InputError(f"edges: expected False, True or 'background', got {self.edges!r}")


def _vertex_indices(vertices, V: int) -> np.ndarray:
    v = as_array("vertices", vertices, (None,), dtype=np.int64)
    if v.size == 0:
        raise InputError("vertices: expected at least one vertex index, got none")
    if v.min() < 0 or v.max() >= V:
        raise InputError(f"vertices: expected indices in [0, {V}), got [{v.min()}, {v.max()}]")
    return v


def _image(renderer, image) -> np.ndarray:
    image = as_array("image", image, finite=False)
    if image.shape != renderer.shape + (3,):
        raise InputError(f"image: expected shape {renderer.shape + (3,)}, got {image.shape}")
    if not np.all(np.isfinite(image)):
        raise InputError(f"image: {int(np.sum(~np.isfinite(image)))} pixel values are NaN or inf")
    return image


def _start(face, pose0) -> Pose:
    if pose0 is None:
        return Pose(np.zeros(face.n_controls))
    if not isinstance(pose0, Pose):
        pose0 = Pose(np.asarray(pose0, dtype=float))
    if pose0.w.shape != (face.n_controls,):
        raise InputError(f"the start's controls must have shape ({face.n_controls},), got {pose0.w.shape}")
    return Pose(np.array(pose0.w, float), np.array(pose0.theta, float), np.array(pose0.t, float))


def _posed(face, p):
    """``x_R`` and ``dx_R/dp (3V, n_w + 6)`` at packed parameters ``p``."""
    pose = Pose.unpack(p, face.n_controls)
    x = face.evaluate(pose.w)
    J = face.jacobian(pose.w)  # (3V, n_w)
    R = euler_rotation(pose.theta)
    V = len(x)
    J_w = np.einsum("ab,vbn->van", R, J.reshape(V, 3, -1)).reshape(3 * V, -1)
    d_rigid, _ = rigid_jacobian(x, pose.theta)
    return rigid_transform(x, pose.theta, pose.t), np.hstack([J_w, d_rigid])


def _domain(face, n_p: int) -> tuple[np.ndarray, np.ndarray]:
    """The box of the first ``n_p`` entries of ``p = (w, theta, t)`` where the face is defined:
    the jaw within the rig's :data:`reference.rig.JAW_LIMITS`, every other entry free.  The
    optimisers keep their trial points in it (:func:`reference.optimize.dogleg`'s ``domain``):
    the rig refuses a jaw beyond it as a bad input, which a trial point made far from the
    caller's start is not."""
    K = face.n_controls - N_JAW
    limits = np.concatenate([np.full(K, np.inf), JAW_LIMITS, np.full(6, np.inf)])[:n_p]
    return -limits, limits


def _run(fun, jac, p0, method, bounds, fun_and_grad, options, face=None):
    domain = None if face is None else _domain(face, len(p0))
    if method == "dogleg":
        return optimize.dogleg(fun, jac, p0, bounds=bounds, domain=domain, **options)
    if method == "nlopt":
        if bounds is None:
            raise InputError("method='nlopt' needs bounds (lower, upper) on p = (w, theta, t)")
        lower, upper = (np.broadcast_to(np.asarray(b, dtype=float), np.shape(p0)) for b in bounds)
        if domain is not None:
            start = np.clip(p0, lower, upper)
            outside = np.flatnonzero((start < domain[0]) | (start > domain[1]))
            if outside.size:
                raise InputError(f"pose0: the start lies outside what the face accepts at entries {outside.tolist()} "
                                 "(the jaw: rotations within +-pi rad, translations within +-100 cm)")
            lower, upper = np.maximum(lower, domain[0]), np.minimum(upper, domain[1])
        return optimize.minimize_bounded(fun_and_grad, p0, lower, upper, **options)
    raise InputError(f"unknown method {method!r}: use 'dogleg' or 'nlopt'")


def prior_block(n_w: int, n_columns: int, root: float) -> np.ndarray:
    """The Jacobian rows ``root * [I 0]`` (n_w, n_columns) of a prior ``root * (w - w_0)`` on the
    first ``n_w`` parameters (the weights), zero on the rest (the rigid motion): the regulariser
    of Eq. 12, 15 and 16 alike."""
    block = np.zeros((n_w, n_columns))
    block[:, :n_w] = root * np.eye(n_w)
    return block


def least_squares_gradient(fun, jac):
    """``p -> (1/2 |r|^2, J^T r)`` of a residual ``fun`` and its Jacobian ``jac``: what the bounded
    gradient method (:func:`reference.optimize.minimize_bounded`) asks of a least-squares fit."""
    def fun_and_grad(p):
        r = fun(p)
        return 0.5 * r @ r, jac(p).T @ r

    return fun_and_grad


def temporal_residual(p, n_w: int, w_previous, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """The temporal rows ``r_t = sqrt(lam) (w - w_prev)`` of a frame's fit and their Jacobian
    ``(n_w, len(p))`` with respect to ``p = (w, theta, t)``: ``sqrt(lam)`` on the controls'
    diagonal, zero on the rigid part (the head may move freely between frames; its smoothness is
    the plates' to show).  ``1/2 |r_t|^2`` is half the term ``lam |w - w_prev|^2``."""
    p = np.asarray(p, dtype=float)
    root = np.sqrt(lam)
    J = np.zeros((n_w, len(p)))
    J[:, :n_w] = root * np.eye(n_w)
    return root * (p[:n_w] - w_previous), J


def _temporal(face, temporal: Temporal | None):
    """The checked ``(w_previous, lam)`` of a fit's temporal term, or ``None`` when it is off."""
    if temporal is None or temporal.lam == 0.0:
        return None
    if not isinstance(temporal, Temporal):
        raise InputError(f"temporal: expected a fitting.Temporal, got {type(temporal).__name__}")
    return as_array("w_previous", temporal.w_previous, (face.n_controls,)), temporal.lam


def _temporal_report(temporal, w) -> dict:
    """The temporal term's value ``lam |w - w_prev|^2`` at the answer, for the fit's report."""
    if temporal is None:
        return {}
    w_previous, lam = temporal
    return {"temporal": float(lam * np.sum((w - w_previous) ** 2)), "lam_temporal": lam}


# ---------------------------------------------------------------------------------------------
# Eq. 12-13: geometry


def geometry_objective(face, target, lam: float, vertices, fixed=None):
    """Eq. 12-13's residual ``r(p)``, its Jacobian and ``(F, dF/dp)`` with ``F = 1/2 |r|^2``, the
    gradient by ``face.vjp`` (one adjoint solve for the muscle face), as used by
    :func:`fit_geometry`.  ``p = (w, theta, t)``, or ``w`` alone with the rigid part ``fixed``."""
    n_w = face.n_controls
    vertices = np.asarray(vertices)
    rows = vertex_dofs(vertices)
    root = np.sqrt(lam)

    def full(p):
        return p if fixed is None else np.concatenate([p, fixed])

    def fun(p):
        q = full(p)
        pose_ = Pose.unpack(q, n_w)
        x = rigid_transform(face.evaluate(pose_.w), pose_.theta, pose_.t)
        return np.concatenate([(x - target).reshape(-1)[rows], root * pose_.w])

    def jac(p):
        _, J = _posed(face, full(p))
        J = J[rows] if fixed is None else J[rows, :n_w]
        return np.vstack([J, prior_block(n_w, J.shape[1], root)])

    def fun_and_grad(p):
        q = full(p)
        pose_ = Pose.unpack(q, n_w)
        x = face.evaluate(pose_.w)
        R = euler_rotation(pose_.theta)
        e = np.zeros_like(x)
        e.reshape(-1)[rows] = (rigid_transform(x, pose_.theta, pose_.t) - target).reshape(-1)[rows]
        F = 0.5 * np.sum(e ** 2) + 0.5 * lam * pose_.w @ pose_.w
        g_w = face.vjp(pose_.w, (e @ R).reshape(-1)) + lam * pose_.w  # (dx/dw)^T R^T e
        d_rigid, _ = rigid_jacobian(x, pose_.theta)
        g = np.concatenate([g_w, d_rigid.T @ e.reshape(-1)])
        return F, (g if fixed is None else g[:n_w])

    return fun, jac, fun_and_grad


def fit_geometry(face, target, pose0=None, lam: float = 1e-6, vertices=None, fit_rigid: bool = True,
                 method: str = "dogleg", bounds=None, **options) -> Fit:
    """Fit controls and a rigid motion to target vertex positions in correspondence (Eq. 12-13).

    ``r(p) = [ (R(theta) x(w) + t - x_target)_vertices ; sqrt(lam) w ]``.

    Parameters
    ----------
    face : BlendshapeFace or MuscleFace
    target : (V, 3) positions of the face's vertices
    pose0 : Pose or (n_w,) controls, optional (default: zero)
    lam : the L2 weight on ``w`` (the paper: 1e-6)
    vertices : indices of the vertices in correspondence (default all)
    fit_rigid : solve for ``(theta, t)`` too (else they stay at ``pose0``'s)
    method : ``"dogleg"`` (with ``bounds = (lower, upper)`` on ``p``, optional: the box trust
        region of :func:`reference.optimize.dogleg`), or ``"nlopt"`` with bounds, using the
        adjoint gradient ``face.vjp``
    """
    pose = _start(face, pose0)
    n_w = face.n_controls
    V = face.rig.n_vertices
    target = as_array("target", target)
    if target.shape != (V, 3):
        raise InputError(f"target: expected the face's shape ({V}, 3), got {target.shape}")
    if not np.all(np.isfinite(target)):
        raise InputError(f"target: {int(np.sum(~np.isfinite(target)))} positions are NaN or inf")
    lam = as_positive("lam", lam, allow_zero=True)
    vertices = np.arange(V) if vertices is None else _vertex_indices(vertices, V)
    fixed = None if fit_rigid else pose.pack()[n_w:]
    fun, jac, fun_and_grad = geometry_objective(face, target, lam, vertices, fixed)
    p0 = pose.pack() if fixed is None else pose.w
    res = _run(fun, jac, p0, method, bounds, fun_and_grad, options, face)
    pose = Pose.unpack(res.x if fixed is None else np.concatenate([res.x, fixed]), n_w)
    x = rigid_transform(face.evaluate(pose.w), pose.theta, pose.t)
    err = np.linalg.norm((x - target)[vertices], axis=1)
    return Fit(pose, x, res, {"rms_error": float(np.sqrt(np.mean(err ** 2))), "max_error": float(err.max())})


# ---------------------------------------------------------------------------------------------
# Eq. 14: light and albedo


def smoothness_matrix(triangles, n_vertices: int) -> sp.csr_matrix:
    """``L (3V, 3V)`` with ``c^T L c = S(c) = sum_edges |c_i - c_k|^2`` for ``c`` flattened
    row-major (entry ``3 v + channel``): the graph Laplacian, once per channel."""
    return sp.kron(graph_laplacian(triangles, n_vertices), sp.identity(3), format="csr")


# The paper's lambda = 2500 balances its images and meshes; the balance depends on the pixel
# count, the vertex count and the pixel scale, so it does not carry over.  On the tiny face at
# 160 x 120 (pixels in [0, 1]) we chose lambda = 1 by the image experiment's outcome: the shape
# error after Eq. 16 was 1.7, 0.79, 2.5 and 4.2 mm for lambda = 0.04, 1, 10 and 100 (a weak
# smoothness lets the albedo absorb the shading; a strong one the light absorb the albedo).
ALBEDO_SMOOTHNESS = 1.0


def fit_light_albedo(renderer: render.Renderer, x, image, albedo0, gamma0, lam: float = ALBEDO_SMOOTHNESS,
                     iterations: int = 40, tol: float = 1e-10) -> dict:
    """Light ``gamma`` and albedo ``c`` from an image of a face of known shape (Eq. 14).

    Alternates: with ``gamma`` fixed, ``(A_c^T A_c + lam L) c = A_c^T (I_target - I_background)``
    (``A_c = dI/dc``, sparse; :func:`smoothness_matrix`); with ``c`` fixed, ``gamma`` by dense
    least squares on ``dI/dgamma``.  ``c gamma`` is invariant under ``(s c, gamma / s)``, so after
    each albedo solve the albedo is rescaled to keep the mean of ``albedo0`` (and the light the
    product).  Stops when the relative decrease of the energy falls below ``tol``.

    Returns
    -------
    dict with ``albedo (V, 3)``, ``gamma (9, 3)``, ``energy`` (per iteration), ``rms`` (image RMS
    on covered pixels), ``rendering``.
    """
    x = as_array("x", x, (renderer.n_vertices, 3))
    image = _image(renderer, image)
    lam = as_positive("lam", lam, allow_zero=True)
    albedo = np.array(np.broadcast_to(as_array("albedo0", albedo0), (renderer.n_vertices, 3)), dtype=float)
    gamma = np.array(as_array("gamma0", gamma0), dtype=float)
    mean0 = albedo.mean()
    L = smoothness_matrix(renderer.triangles, renderer.n_vertices)
    target = image.reshape(-1)
    # the shape is fixed, so visibility and normals are too: rasterise once; then the image is
    # I = W (c * H(n) gamma) + I_background, linear in c and in gamma
    r = renderer.render(x, albedo, gamma)
    if not r.covered.any():
        raise InputError("x: the face covers no pixel of the image (it is off-screen or behind the camera); "
                         "check the camera and the pose")
    W = renderer.interpolation(r)
    Hn = render.irradiance_basis(r.normals)  # (V, 9)
    background = np.where(r.covered[..., None], 0.0, r.image).reshape(-1)
    covered = np.repeat(r.covered.reshape(-1), 3)
    energies = []
    for it in range(iterations):
        A_c = W @ sp.diags((Hn @ gamma).reshape(-1))  # dI/dc
        lhs = (A_c.T @ A_c + lam * L + 1e-10 * sp.identity(L.shape[0])).tocsc()
        c = spla.spsolve(lhs, A_c.T @ (target - background))
        scale = mean0 / c.mean()
        albedo, gamma = (c * scale).reshape(-1, 3), gamma / scale
        A_g = (W @ render.colours_light_jacobian(albedo, r.normals))[covered].toarray()  # dI/dgamma
        gamma = np.linalg.lstsq(A_g, (target - background)[covered], rcond=None)[0].reshape(9, 3)
        e = W @ (albedo * (Hn @ gamma)).reshape(-1) + background - target
        energies.append(float(e @ e + lam * albedo.reshape(-1) @ (L @ albedo.reshape(-1))))
        log.info(f"light/albedo {it + 1:2d}: energy {energies[-1]:.6e}")
        if it > 0 and energies[-2] - energies[-1] <= tol * energies[-2]:
            break
    r = renderer.render(x, albedo, gamma)
    cov = r.covered
    rms = float(np.sqrt(np.mean((r.image - image)[cov] ** 2)))
    return {"albedo": albedo, "gamma": gamma, "energy": np.array(energies), "rms": rms, "rendering": r}


# ---------------------------------------------------------------------------------------------
# Eq. 15: rotoscoped curves


def project_curves(camera: render.Camera, x, curves: dict) -> dict:
    """The model curves (vertex index lists) projected into the image, ``name -> (n, 2)`` pixels."""
    uv, _ = camera.project(np.asarray(x, dtype=float))
    return {name: uv[np.asarray(idx)] for name, idx in curves.items()}


def curve_residuals(camera, x, curves: dict, drawn: dict, dx_dp=None):
    """Eq. 15's residuals ``q - c(q)``: each drawn point ``q`` minus the closest point
    ``c = (1 - s) u_a + s u_b`` of the projected model curve of the same name (``2 P`` entries,
    pixels).  With ``dx_dp (3V, n)`` also their exact Jacobian ``(2 P, n)`` for the closest
    segment held fixed: with ``e = q - u_a``, ``d = u_b - u_a``, ``s = e.d / |d|^2``,

        ds/du_a = (2 s d - d - e) / |d|^2,    ds/du_b = (e - 2 s d) / |d|^2,
        dc = (1 - s) du_a + s du_b + d ds,

    and ``ds = 0`` where ``s`` is clamped to an end of the segment."""
    x = np.asarray(x, dtype=float)
    uv, _ = camera.project(x)
    duv = camera.projection_jacobian(x) if dx_dp is not None else None  # (V, 2, 3)
    res, jac = [], []
    for name, q in drawn.items():
        if name not in curves:
            raise UnknownNameError(f"drawn curve {name!r} has no model curve; the model has {sorted(curves)}")
        idx = np.asarray(curves[name])
        q = np.asarray(q, dtype=float)
        k, s, _ = closest_on_polyline(q, uv[idx])
        ia, ib = idx[k], idx[k + 1]
        ua, ub = uv[ia], uv[ib]
        res.append((q - ((1 - s)[:, None] * ua + s[:, None] * ub)).reshape(-1))
        if dx_dp is not None:
            D = dx_dp.reshape(len(x), 3, -1)
            dua = np.einsum("pij,pjn->pin", duv[ia], D[ia])  # (P, 2, n)
            dub = np.einsum("pij,pjn->pin", duv[ib], D[ib])
            e, d = q - ua, ub - ua
            dd = np.maximum(np.einsum("pi,pi->p", d, d), 1e-300)[:, None]
            inside = ((s > 0) & (s < 1))[:, None]
            ds_dua = np.where(inside, (2 * s[:, None] * d - d - e) / dd, 0.0)  # (P, 2)
            ds_dub = np.where(inside, (e - 2 * s[:, None] * d) / dd, 0.0)
            ds = np.einsum("pi,pin->pn", ds_dua, dua) + np.einsum("pi,pin->pn", ds_dub, dub)  # (P, n)
            dc = (1 - s)[:, None, None] * dua + s[:, None, None] * dub + d[:, :, None] * ds[:, None, :]
            jac.append(-dc.reshape(-1, D.shape[2]))
    r = np.concatenate(res) if res else np.zeros(0)
    return (r, np.vstack(jac)) if dx_dp is not None else r


def curves_objective(face, camera: render.Camera, curves: DrawnCurves, lam: float, temporal: Temporal | None = None):
    """Eq. 15's residual ``r(p) = [q - c(q) ; sqrt(lam) w]``, its Jacobian and ``(F, dF/dp)``
    with ``F = 1/2 |r|^2``, as used by :func:`fit_curves`; ``p = (w, theta, t)``.  With a
    ``temporal`` term the rows of :func:`temporal_residual` follow."""
    n_w = face.n_controls
    root = np.sqrt(lam)
    temporal = _temporal(face, temporal)

    def fun(p):
        pose_ = Pose.unpack(p, n_w)
        x = rigid_transform(face.evaluate(pose_.w), pose_.theta, pose_.t)
        parts = [curves.residuals(camera, x), root * pose_.w]
        if temporal is not None:
            parts.append(temporal_residual(p, n_w, *temporal)[0])
        return np.concatenate(parts)

    def jac(p):
        x, dx_dp = _posed(face, p)
        _, J = curves.residuals(camera, x, dx_dp)
        blocks = [J, prior_block(n_w, J.shape[1], root)]
        if temporal is not None:
            blocks.append(temporal_residual(p, n_w, *temporal)[1])
        return np.vstack(blocks)

    return fun, jac, least_squares_gradient(fun, jac)


def fit_curves(face, camera: render.Camera, curves: DrawnCurves, pose0=None, lam: float = 1.0,
               method: str = "dogleg", bounds=None, temporal: Temporal | None = None, **options) -> Fit:
    """Fit controls and a rigid motion to curves drawn on an image (Eq. 15).

    ``r(p) = [ q - c(q) for every drawn point q ; sqrt(lam) w ]`` (pixels; see
    :func:`curve_residuals`).  Curves leave most controls undetermined, so ``lam`` matters:
    on the tiny face at 160 x 120 the shape error after this fit was 17, 3.3, 1.5 and 1.2 mm for
    ``lam`` = 0.01, 0.1, 1 and 10 (squared pixels per unit weight); the default is 1.

    ``temporal``: the temporal term ``lam |w - w_previous|^2`` of a performance
    (:class:`Temporal`); off by default, its value at the answer is in the report
    (``temporal``) when on.
    """
    pose = _start(face, pose0)
    n_w = face.n_controls
    if not isinstance(curves, DrawnCurves):
        raise InputError(f"curves: expected a fitting.DrawnCurves (the model's curves and the drawn points), "
                         f"got {type(curves).__name__}")
    lam = as_positive("lam", lam, allow_zero=True)
    fun, jac, fun_and_grad = curves_objective(face, camera, curves, lam, temporal)
    res = _run(fun, jac, pose.pack(), method, bounds, fun_and_grad, options, face)
    pose = Pose.unpack(res.x, n_w)
    x = rigid_transform(face.evaluate(pose.w), pose.theta, pose.t)
    d = curves.residuals(camera, x).reshape(-1, 2)
    return Fit(pose, x, res, {"curve_rms_px": float(np.sqrt(np.mean(np.sum(d ** 2, axis=1)))),
                              **_temporal_report(_temporal(face, temporal), pose.w)})


# ---------------------------------------------------------------------------------------------
# Eq. 16: shape from shading


def shading_objective(face, renderer: render.Renderer, image, albedo, gamma, w_prior,
                      curves: DrawnCurves | None = None, temporal: Temporal | None = None,
                      shading: ShadingOptions = ShadingOptions()):
    """Eq. 16's residual ``r(p) = [G(I(p) - I_target) ; sqrt(lam_curves) (q - c(q)) ; sqrt(lam_prior) (w - w_prior)]``,
    its Jacobian, ``(F, dF/dp)`` with ``F = 1/2 |r|^2``, and ``shot(p) -> (x, rendering)``, as used by
    :func:`fit_shading`; ``p = (w, theta, t)``.  The Jacobian is exact where visibility does not
    change (``shading.edges=False``).  With a ``temporal`` term the rows of
    :func:`temporal_residual` follow."""
    n_w = face.n_controls
    temporal = _temporal(face, temporal)
    pyramid = GaussianPyramid(*renderer.shape, levels=shading.levels)
    target = pyramid.stack(pyramid.apply(image))
    use_curves = curves is not None
    lam_curves, lam_prior, edges = shading.lam_curves, shading.lam_prior, shading.edges
    w_prior = np.array(w_prior, dtype=float)
    cache = {}

    def shot(p):
        key = p.tobytes()
        if cache.get("key") != key:
            pose_ = Pose.unpack(p, n_w)
            x = rigid_transform(face.evaluate(pose_.w), pose_.theta, pose_.t)
            cache.update(key=key, x=x, r=renderer.render(x, albedo, gamma))
        return cache["x"], cache["r"]

    def fun(p):
        x, r = shot(p)
        parts = [pyramid.stack(pyramid.apply(r.image)) - target]
        if use_curves:
            parts.append(np.sqrt(lam_curves) * curves.residuals(renderer.camera, x))
        parts.append(np.sqrt(lam_prior) * (p[:n_w] - w_prior))
        if temporal is not None:
            parts.append(temporal_residual(p, n_w, *temporal)[0])
        return np.concatenate(parts)

    def jac(p):
        x, r = shot(p)
        _, dx_dp = _posed(face, p)
        dI = renderer.apply_jacobian(r, dx_dp, edges=edges)
        blocks = [pyramid.stack_columns(pyramid.apply_columns(dI))]
        if use_curves:
            blocks.append(np.sqrt(lam_curves) * curves.residuals(renderer.camera, x, dx_dp)[1])
        blocks.append(prior_block(n_w, len(p), np.sqrt(lam_prior)))
        if temporal is not None:
            blocks.append(temporal_residual(p, n_w, *temporal)[1])
        return np.vstack(blocks)

    return fun, jac, least_squares_gradient(fun, jac), shot


def fit_shading(face, renderer: render.Renderer, image, albedo, gamma, pose0: Pose,
                curves: DrawnCurves | None = None, temporal: Temporal | None = None,
                shading: ShadingOptions = ShadingOptions(), **options) -> Fit:
    """Shape from shading (Eq. 16): the Gaussian pyramid of ``I(p) - I_target``, plus the curve
    term of Eq. 15 and a prior ``|w - w_0|^2`` towards ``pose0`` (the Eq. 15 result).

    ``r(p) = [ G(I(p) - I_target) ; sqrt(lam_curves) (q - c(q)) ; sqrt(lam_prior) (w - w_0) ]``,
    ``G`` the stacked pyramid levels (:class:`reference.pyramid.GaussianPyramid`); its Jacobian
    is ``G`` applied to the columns of ``dI/dp = (dI/dx)(dx/dp)`` (exact inside, OpenDR-style on
    silhouettes with ``edges=True``).  Light and albedo stay fixed (from Eq. 14).

    ``shading.edges`` (see :meth:`reference.render.Renderer.jacobians`) defaults to False, a departure from
    OpenDR: the dogleg trusts its linear model, and the image-gradient approximation predicts
    changes at boundary pixels that small steps do not make, so the trust region shrinks and the
    fit stalls.  Measured on the tiny face at 160 x 120 (an image the blendshape model made, 60
    iterations at most), the largest control error at the end:

    * ``True`` (OpenDR, all boundary pixels): 0.19 from the Eq. 15 fit, 0.55 from a random start;
    * ``"background"`` (the uncovered side of silhouettes only): 4e-3 (still improving), 0.03;
    * ``False``: 5e-8 (converged in 13 iterations), 0.05;

    so far from the answer the silhouettes' background side helps, and near it the exact
    fixed-visibility derivative converges quadratically.

    ``curves`` (:class:`DrawnCurves`, optional) adds the curve rows; ``temporal`` is the
    temporal term of a performance, as in :func:`fit_curves`; ``shading`` holds the weights and
    the pyramid (:class:`ShadingOptions`).
    ``options`` go to :func:`reference.optimize.dogleg` (``max_iter``, ``bounds`` on ``p``, ...).
    """
    pose0 = _start(face, pose0)
    n_w = face.n_controls
    image = _image(renderer, image)
    if not isinstance(shading, ShadingOptions):
        raise InputError(f"shading: expected a fitting.ShadingOptions, got {type(shading).__name__}")
    x0 = rigid_transform(face.evaluate(pose0.w), pose0.theta, pose0.t)
    if not renderer.render(x0, albedo, gamma).covered.any():
        raise InputError("pose0: the face covers no pixel of the image at the start (off-screen or behind the "
                         "camera); start from a pose that shows it (the Eq. 15 fit)")
    fun, jac, fun_and_grad, shot = shading_objective(face, renderer, image, albedo, gamma, pose0.w, curves, temporal,
                                                     shading)
    res = optimize.dogleg(fun, jac, pose0.pack(), domain=_domain(face, n_w + 6), **options)
    pose = Pose.unpack(res.x, n_w)
    x, r = shot(res.x)
    cov = r.covered
    return Fit(pose, x, res, {"image_rms": float(np.sqrt(np.mean((r.image - image)[cov] ** 2))), "rendering": r,
                              **_temporal_report(_temporal(face, temporal), pose.w)})
