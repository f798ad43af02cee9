"""The muscle constitutive model: Mooney-Rivlin, quasi-incompressibility, fibres (Sec. 4, Eq. 4).

After Teran et al. 2003 and Sifakis et al. 2005, as Bao et al. use it, the strain energy density
of a tet with deformation gradient ``F``, fibre direction ``d`` (unit, or 0 where no muscle
runs) and activation ``a`` is

    Psi(F) = mu10 (I1~ - 3) + mu01 (I2~ - 3)                  isotropic Mooney-Rivlin
           + kappa / 2 (J - 1)^2                              quasi-incompressibility
           + sigma_max Psi_p(lambda) + a sigma_max Psi_a(lambda)    fibre: passive + a * active

with ``J = det F``, ``I1 = tr C``, ``I2 = (I1^2 - tr C^2) / 2`` (``C = F^T F``), the deviatoric
invariants ``I1~ = J^(-2/3) I1``, ``I2~ = J^(-4/3) I2``, and the fibre stretch ``lambda = |F d|``.
The fibre stress along the fibre is ``sigma_max (f_p(lambda) + a f_a(lambda))`` with the
force-length curves of Blemker and Delp 2005 (optimal fibre length 1):

    f_p(l) = 0                                          l <= 1
           = c2 x^2 + c3 x^3 + c4 x^4,  x = l - 1       1 < l < 1 + h    (a C2 start, below)
           = P1 (exp(P2 (l - 1)) - 1)                   1 + h <= l <= l*
           = f_p(l*) + f_p'(l*) (l - l*)                l > l*     (C1 continuation)
    f_a(l) = 9 (l - 0.4)^2 on [0.4, 0.6],  1 - 4 (1 - l)^2 on [0.6, 1.4],
             9 (l - 1.6)^2 on [1.4, 1.6],  0 elsewhere,

``P1 = 0.05``, ``P2 = 6.6``, ``l* = 1.4``; ``Psi_p`` and ``Psi_a`` are their antiderivatives from
``l = 1`` (so the energy is 0 at rest).  The active part is linear in ``a`` (Eq. 4:
``f = f_p + a f_a``).  ``f_a`` has kinks at 0.6 and 1.4, where ``dP/dF`` jumps.

Where we depart from Blemker and Delp: their passive curve ``P1 (exp(P2 (l - 1)) - 1)`` starts
with slope ``P1 P2`` at ``l = 1``, so the fibre stiffness jumps exactly at every fibre's rest
length, the state a face starts from: the equilibrium then has a second derivative that jumps
wherever a fibre crosses its rest length (a Taylor test of the whole simulation observed order
1.5 instead of 2), and Newton loses its quadratic end near rest.  So on a short interval above
rest, ``1 < l < 1 + h`` (``h = Material.passive_blend = 0.05``), the curve is a quartic that
starts flat (zero force and slope at ``l = 1``) and meets theirs at ``1 + h`` with the same
value, slope and curvature (C2); from ``1 + h`` on it *is* theirs.  The largest departure is
inside the blend, ``0.0017 sigma_max`` at ``l = 1.0125`` (theirs is 0.0043 there), and none beyond
(a test holds both).  (Subtracting the slope ``P1 P2 (l - 1)`` everywhere instead would leave
the curve 32% below theirs at ``l = 1.3``, the gap growing without bound.)

Units: lengths in cm, stresses in kPa (so energies in kPa cm^3 = mJ).  The defaults give a soft
tissue with shear modulus ``mu = 2 (mu10 + mu01) = 5 kPa`` and bulk modulus 50 kPa (Poisson
ratio about 0.45); ``sigma_max`` is 30 kPa, a tenth of Blemker and Delp's 300 kPa for limb
muscle, so that an active facial muscle moves flesh of that stiffness by millimetres to
centimetres.  The small-strain limit is linear elasticity with Lame parameters ``mu`` and
``lambda = kappa - 2 mu / 3``.

How the derivatives are built
-----------------------------
Each term is a scalar function ``g`` of a few invariants ``x`` (``(I1, I2, J)``, ``(J,)`` or
``(lambda,)``), so

    P      = sum_a g_a dx_a/dF
    dP/dF  = sum_a g_a d2x_a/dF2 + sum_ab g_ab dx_a/dF (x) dx_b/dF

with the invariants' first and second derivatives in closed form (:func:`invariant_derivatives`).
That is the plain path, term by term, and the oracle.  The FVM assembly calls
:func:`isotropic_stiffness` and :func:`fibre_stiffness` instead: the same sums regrouped (the
rank-one pieces of the second derivatives moved into a 3 x 3 matrix product), about twice as
fast for the isotropic part and ten times for the fibres; a test holds them to the plain path
to round-off.  Shapes: ``F (T, 3, 3)``, ``d (T, 3)``, ``a (T,)``; ``P (T, 3, 3)``; ``dP (T, 3, 3, 3, 3)`` with
``dP[t, i, j, k, l] = dP_ij / dF_kl``.

Inverted elements: an energy defined for every ``F``
----------------------------------------------------
Of the four terms only the deviatoric invariants break down when a tet inverts: ``J^(-2/3)``
is undefined for ``J <= 0``.  The volume term, the fibre terms and the invariants themselves
are polynomials in ``F`` (or ``|F d|``).  Following the idea of Irving, Teran and Fedkiw 2004
(extend the energy past a threshold instead of refusing the element; they extrapolate in the
singular values, we in ``J``), the Mooney-Rivlin term uses ``phi(J)`` for ``J`` in its
deviatoric factors,

    phi(J) = J                                   J >= J_min
           = J_min / (1 - t + t^2),  t = (J - J_min) / J_min     J < J_min,

which matches ``J`` at ``J_min`` with its first and second derivatives (``phi' = 1``,
``phi'' = 0``: the energy is C2), stays positive for every ``J`` (so the energy is finite,
with finite derivatives, for flat and inverted tets alike) and goes to 0 as ``J -> -inf``
(so a deeper inversion costs more).  ``J_min = Material.j_min = 0.25``: a quasi-incompressible
tissue (Poisson ratio 0.45) never gets near it in a physical state, so above it the model is
exactly the paper's, and below it the energy only has to lead Newton back out: a warm start
that inverts tets (a rig's skin pushed through a thin flesh) is a valid starting point.  ``dJ``
and ``d2J`` are written with cofactors (``dJ = cof F``, ``d2J_ijkl = e_ikm e_jln F_mn``), which
hold for every ``F``, and the closed-form eigen-system uses the signed SVD (the smallest singular
value negative when ``J < 0``).  Quantities that need a non-inverted tet (the mesh quality, a
converged answer's report) check the tets themselves: the quasistatic result counts those below
``J_min`` and inverted, and :func:`reference.anatomy.tet_quality` raises
:class:`InvertedElementError` on a tet that is not upright.

References
----------
Teran, Blemker, Ng Thow Hing, Fedkiw. Finite volume methods for the simulation of skeletal
muscle. SCA 2003.  Sifakis, Neverov, Fedkiw. Automatic determination of facial muscle
activations from sparse motion capture marker data. SIGGRAPH 2005.  Blemker, Delp.
Three-dimensional representation of complex muscle architectures and geometries. Ann. Biomed.
Eng. 33, 2005.  Irving, Teran, Fedkiw. Invertible finite elements for robust simulation of
large deformation. SCA 2004.  Smith, de Goes, Kim. Analytic eigensystems for isotropic distortion energies.
ACM TOG 38(1), 2019 (the closed-form projection of :func:`isotropic_eigensystem`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError, InvertedElementError, UnknownNameError, as_array

__all__ = [
    "Material", "InvertedElementError", "invariant_derivatives", "volume_factor", "TERMS",
    "term_energy", "term_first_piola", "term_first_piola_derivative", "ISOTROPIC", "FIBRE",
    "energy_density", "first_piola", "first_piola_derivative", "project_psd",
    "isotropic_stiffness", "fibre_stiffness", "isotropic_eigensystem", "isotropic_stiffness_psd",
    "fibre_stiffness_psd",
    "fibre_passive_curve", "fibre_active_curve",
]


@dataclass(frozen=True)
class Material:
    """Constitutive constants (kPa; the fibre curve constants are dimensionless)."""

    mu10: float = 2.0
    mu01: float = 0.5
    kappa: float = 50.0
    sigma_max: float = 30.0
    P1: float = 0.05
    P2: float = 6.6
    lambda_star: float = 1.4
    passive_blend: float = 0.05  # the passive curve starts flat and is Blemker and Delp's from 1 + this
    j_min: float = 0.25  # below it the deviatoric terms use the C2 extension phi(J) (module docstring)

    def __post_init__(self):
        for name in ("mu10", "mu01", "kappa", "sigma_max", "P1", "P2", "lambda_star", "passive_blend", "j_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise InputError(f"Material.{name}: expected a finite number, got {v!r}")
        for name in ("mu10", "mu01", "kappa", "sigma_max", "P1", "P2"):
            if getattr(self, name) < 0:
                raise InputError(f"Material.{name}: expected a modulus >= 0, got {getattr(self, name)!r}")
        if self.lambda_star <= 1:
            raise InputError(f"Material.lambda_star: expected a stretch > 1, got {self.lambda_star}")
        if not 0 < self.passive_blend < self.lambda_star - 1:
            raise InputError(f"Material.passive_blend: expected a stretch interval in (0, lambda_star - 1), got "
                             f"{self.passive_blend}")
        if not 0 < self.j_min < 1:
            raise InputError(f"Material.j_min: expected a threshold in (0, 1), got {self.j_min}")

    @property
    def shear_modulus(self) -> float:
        return 2.0 * (self.mu10 + self.mu01)

    @property
    def lame_lambda(self) -> float:
        return self.kappa - 2.0 * self.shear_modulus / 3.0


# ----------------------------------------------------------------------------- invariants
# e_ikm e_jln as a (9, 81) matrix: d2J/dF2 = F.reshape(T, 9) @ _EPS2 (rows m n, columns i j k l)
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EPS2 = np.einsum("ikm,jln->mnijkl", _EPS, _EPS).reshape(9, 81)


def cofactor(F: np.ndarray) -> np.ndarray:
    """``cof F = dJ/dF`` (``= J F^-T`` where ``F`` is invertible), shape (T, 3, 3): its columns
    are the cross products of the other two columns of ``F``."""
    f0, f1, f2 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
    return np.stack([np.cross(f1, f2), np.cross(f2, f0), np.cross(f0, f1)], axis=2)


def determinant_hessian(F: np.ndarray) -> np.ndarray:
    """``d2J/dF_ij dF_kl = e_ikm e_jln F_mn``, shape (T, 3, 3, 3, 3) (linear in ``F``)."""
    return (F.reshape(len(F), 9) @ _EPS2).reshape(len(F), 3, 3, 3, 3)


def volume_factor(J: np.ndarray, j_min: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(phi, phi', phi'')`` of the inversion-safe stand-in for ``J`` in the deviatoric
    invariants: ``J`` above ``j_min``, ``j_min / (1 - t + t^2)`` with ``t = J / j_min - 1`` below
    (C2 at ``j_min``, positive everywhere; see the module docstring)."""
    J = np.asarray(J, dtype=float)
    t = np.minimum(J / j_min - 1.0, 0.0)
    q = 1.0 - t + t * t
    below = J < j_min
    phi = np.where(below, j_min / q, J)
    dphi = np.where(below, (1.0 - 2.0 * t) / (q * q), 1.0)
    ddphi = np.where(below, (2.0 * (1.0 - 2.0 * t) ** 2 / q - 2.0) / (q * q * j_min), 0.0)
    return phi, dphi, ddphi


def invariant_derivatives(F: np.ndarray, d: np.ndarray | None = None, second: bool = True) -> dict:
    """The invariants and their first (and second) derivatives with respect to ``F``.

    Returns a dict with, for ``x`` in ``I1, I2, J`` (and ``lam`` when ``d`` is given): ``x`` of
    shape (T,), ``d_x`` (T, 3, 3) and, when ``second``, ``dd_x`` (T, 3, 3, 3, 3).

    Notes
    -----
    ``dI1 = 2 F``; ``dI2 = 2 (I1 F - F C)``; ``dJ = cof F`` (``= J F^-T``); ``dlam = (F d) d^T / lam``;
    ``d2I1_ijkl = 2 d_ik d_jl``;
    ``d2I2_ijkl = 4 F_ij F_kl + 2 I1 d_ik d_jl - 2 (d_ik C_lj + F_il F_kj + B_ik d_jl)``, ``B = F F^T``;
    ``d2J_ijkl = e_ikm e_jln F_mn`` (``= J (Finv_ji Finv_lk - Finv_li Finv_jk)``);
    ``d2lam_ijkl = d_ik d_j d_l / lam - (Fd)_i d_j (Fd)_k d_l / lam^3``.
    All hold for any ``F``, inverted or flat ones included.
    """
    I = np.eye(3)
    C = np.einsum("tki,tkj->tij", F, F)  # F^T F, (T, 3, 3)
    B = np.einsum("tik,tjk->tij", F, F)  # F F^T
    I1 = np.einsum("tii->t", C)
    I2 = 0.5 * (I1 ** 2 - np.einsum("tij,tji->t", C, C))
    cof = cofactor(F)
    J = np.einsum("tij,tij->t", F, cof) / 3.0  # each column of F dotted with its cofactor is J
    out = {"I1": I1, "I2": I2, "J": J,
           "d_I1": 2.0 * F,
           "d_I2": 2.0 * (I1[:, None, None] * F - np.einsum("tik,tkj->tij", F, C)),
           "d_J": cof}
    if second:
        II = np.einsum("ik,jl->ijkl", I, I)[None]  # d_ik d_jl
        out["dd_I1"] = np.broadcast_to(2.0 * II, (len(F), 3, 3, 3, 3))
        FF = F[:, :, :, None, None] * F[:, None, None, :, :]  # F_ij F_kl
        out["dd_I2"] = (4.0 * FF + 2.0 * I1[:, None, None, None, None] * II
                        - 2.0 * (np.einsum("ik,tlj->tijkl", I, C) + np.transpose(FF, (0, 1, 4, 3, 2))
                                 + np.einsum("tik,jl->tijkl", B, I)))
        out["dd_J"] = determinant_hessian(F)
    if d is not None:
        a = np.einsum("tij,tj->ti", F, d)  # F d, (T, 3)
        lam = np.linalg.norm(a, axis=1)
        has = lam > 0
        safe = np.where(has, lam, 1.0)
        out["lam"] = lam
        out["d_lam"] = np.where(has[:, None, None], np.einsum("ti,tj->tij", a, d) / safe[:, None, None], 0.0)
        if second:
            dd = (np.einsum("ik,tj,tl->tijkl", I, d, d) / safe[:, None, None, None, None]
                  - np.einsum("ti,tj,tk,tl->tijkl", a, d, a, d) / safe[:, None, None, None, None] ** 3)
            out["dd_lam"] = np.where(has[:, None, None, None, None], dd, 0.0)
    return out


# ----------------------------------------------------------------------------- fibre curves
def _passive_blend(m: Material) -> np.ndarray:
    """``(c2, c3, c4)`` of the blend ``f = c2 x^2 + c3 x^3 + c4 x^4`` on ``0 < x = l - 1 < h``: it
    starts flat (``f = f' = 0`` at rest) and meets Blemker and Delp's ``P1 (e^{P2 x} - 1)`` at
    ``x = h`` with the same value, slope and curvature (C2)."""
    h, P1, P2 = m.passive_blend, m.P1, m.P2
    e = np.exp(P2 * h)
    A = np.array([[h ** 2, h ** 3, h ** 4], [2 * h, 3 * h ** 2, 4 * h ** 3], [2.0, 6 * h, 12 * h ** 2]])
    return np.linalg.solve(A, [P1 * np.expm1(P2 * h), P1 * P2 * e, P1 * P2 * P2 * e])


def fibre_passive_curve(lam: np.ndarray, m: Material) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Psi_p, f_p, f_p')`` at stretch ``lam``: the passive antiderivative (from ``l = 1``),
    force and slope.  With ``x = l - 1``, ``h = m.passive_blend`` and ``x* = l* - 1``:

    * ``x <= 0``: 0 (a fibre resists stretch only);
    * ``0 < x < h``: the C2 blend ``c2 x^2 + c3 x^3 + c4 x^4`` (:func:`_passive_blend`);
    * ``h <= x <= x*``: Blemker and Delp's curve itself, ``P1 (exp(P2 x) - 1)``;
    * ``x > x*``: continued linearly (C1), as they do.

    See the module docstring for why the start is blended.
    """
    lam = np.asarray(lam, dtype=float)
    h, P1, P2 = m.passive_blend, m.P1, m.P2
    xs = m.lambda_star - 1.0
    c2, c3, c4 = _passive_blend(m)
    x = lam - 1.0
    # the blend, on [0, h]
    xb = np.clip(x, 0.0, h)
    f_b = xb * xb * (c2 + xb * (c3 + xb * c4))
    df_b = xb * (2 * c2 + xb * (3 * c3 + xb * 4 * c4))
    psi_b = xb ** 3 * (c2 / 3 + xb * (c3 / 4 + xb * c4 / 5))
    # Blemker and Delp's exponential, on [h, x*] (expm1: no cancellation just above h)
    xe = np.clip(x, h, xs)
    f_e = P1 * np.expm1(P2 * xe)
    df_e = P1 * P2 * np.exp(P2 * xe)
    psi_e = P1 * ((np.exp(P2 * xe) - np.exp(P2 * h)) / P2 - (xe - h))
    # the linear continuation beyond x*
    beyond = np.maximum(x - xs, 0.0)
    exp_part = x > h
    f = np.where(exp_part, f_e + df_e * beyond, f_b)
    df = np.where(exp_part, df_e, df_b)
    psi = psi_b + np.where(exp_part, psi_e + f_e * beyond + 0.5 * df_e * beyond ** 2, 0.0)
    below = x <= 0.0
    return np.where(below, 0.0, psi), np.where(below, 0.0, f), np.where(below, 0.0, df)


_A06 = 3.0 * 0.2 ** 3  # antiderivative of f_a from 0.4 up to 0.6
_A14 = _A06 + 0.8 + (4.0 / 3.0) * (-(0.4 ** 3) - 0.4 ** 3)  # ... up to 1.4


def _active_antiderivative(l):
    return np.where(l < 0.4, 0.0, np.where(
        l <= 0.6, 3.0 * (l - 0.4) ** 3, np.where(
            l <= 1.4, _A06 + (l - 0.6) + (4.0 / 3.0) * ((1.0 - l) ** 3 - 0.4 ** 3), np.where(
                l <= 1.6, _A14 + 3.0 * (l - 1.6) ** 3 + 3.0 * 0.2 ** 3, _A14 + 3.0 * 0.2 ** 3))))


def fibre_active_curve(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Psi_a, f_a, f_a')`` at stretch ``lam`` (Blemker and Delp's active force-length curve)."""
    l = np.asarray(lam, dtype=float)
    psi = _active_antiderivative(l) - _active_antiderivative(np.array(1.0))
    f = np.where((l >= 0.4) & (l <= 0.6), 9.0 * (l - 0.4) ** 2, np.where(
        (l > 0.6) & (l <= 1.4), 1.0 - 4.0 * (1.0 - l) ** 2,
        np.where((l > 1.4) & (l <= 1.6), 9.0 * (l - 1.6) ** 2, 0.0)))
    df = np.where((l >= 0.4) & (l <= 0.6), 18.0 * (l - 0.4), np.where(
        (l > 0.6) & (l <= 1.4), 8.0 * (1.0 - l), np.where((l > 1.4) & (l <= 1.6), 18.0 * (l - 1.6), 0.0)))
    return psi, f, df


# ----------------------------------------------------------------------------- the terms
def _mooney_rivlin(inv, m, a=None):
    """g(I1, I2, J) = mu10 (phi^-2/3 I1 - 3) + mu01 (phi^-4/3 I2 - 3), ``phi = phi(J)`` (= J above
    ``m.j_min``), and its derivatives.

    ``P = g_I1 2 F + g_I2 2 (I1 F - F C) + g_J cof F`` with ``g_I1 = mu10 phi^-2/3``,
    ``g_I2 = mu01 phi^-4/3``, ``g_J = -(2/3 mu10 phi^-5/3 I1 + 4/3 mu01 phi^-7/3 I2) phi'``.
    """
    I1, I2, J = inv["I1"], inv["I2"], inv["J"]
    phi, dphi, ddphi = volume_factor(J, m.j_min)
    j23, j43 = phi ** (-2.0 / 3.0), phi ** (-4.0 / 3.0)
    g = m.mu10 * (j23 * I1 - 3.0) + m.mu01 * (j43 * I2 - 3.0)
    h1 = -(2.0 / 3.0) * m.mu10 * j23 / phi * I1 - (4.0 / 3.0) * m.mu01 * j43 / phi * I2  # dg/dphi
    h2 = (10.0 / 9.0) * m.mu10 * j23 / phi ** 2 * I1 + (28.0 / 9.0) * m.mu01 * j43 / phi ** 2 * I2
    gx = np.stack([m.mu10 * j23, m.mu01 * j43, h1 * dphi], axis=1)
    gxx = np.zeros((len(J), 3, 3))
    gxx[:, 0, 2] = gxx[:, 2, 0] = -(2.0 / 3.0) * m.mu10 * j23 / phi * dphi
    gxx[:, 1, 2] = gxx[:, 2, 1] = -(4.0 / 3.0) * m.mu01 * j43 / phi * dphi
    gxx[:, 2, 2] = h2 * dphi ** 2 + h1 * ddphi
    return ("I1", "I2", "J"), g, gx, gxx


def _volume(inv, m, a=None):
    """g(J) = kappa / 2 (J - 1)^2, so ``P = kappa (J - 1) cof F`` (``cof F = J F^-T``)."""
    J = inv["J"]
    return ("J",), 0.5 * m.kappa * (J - 1.0) ** 2, (m.kappa * (J - 1.0))[:, None], np.full((len(J), 1, 1), m.kappa)


def _fibre_passive(inv, m, a=None):
    """g(lambda) = sigma_max Psi_p(lambda), so ``P = sigma_max f_p(lambda) (F d) d^T / lambda``
    (``dlambda/dF = (F d) d^T / lambda``, ``lambda = |F d|``)."""
    psi, f, df = fibre_passive_curve(inv["lam"], m)
    return ("lam",), m.sigma_max * psi, (m.sigma_max * f)[:, None], (m.sigma_max * df)[:, None, None]


def _fibre_active(inv, m, a=None):
    """g(lambda) = a sigma_max Psi_a(lambda): linear in the activation a, so
    ``P = a sigma_max f_a(lambda) (F d) d^T / lambda``."""
    psi, f, df = fibre_active_curve(inv["lam"])
    psi = np.where(inv["lam"] > 0, psi, 0.0)  # a row without a fibre (d = 0) has no fibre energy
    s = m.sigma_max * np.asarray(a, dtype=float)
    return ("lam",), s * psi, (s * f)[:, None], (s * df)[:, None, None]


# each term: (invariants, material, activations) -> (the invariants it uses, g, dg/dx, d2g/dx2)
TERMS = {"mooney_rivlin": _mooney_rivlin, "volume": _volume,
         "fibre_passive": _fibre_passive, "fibre_active": _fibre_active}
ISOTROPIC = ("mooney_rivlin", "volume")  # the terms every tet has
FIBRE = ("fibre_passive", "fibre_active")  # the terms of each (muscle, tet) pair


def check_inputs(F, d=None, a=None, material: Material | None = None):
    """The arguments of the public functions, checked (``InputError`` naming the one that is wrong):
    ``F`` a finite (T, 3, 3) array; ``d`` (T, 3) rows of unit length, or zero where no fibre runs;
    ``a`` (T,) activations in [0, 1].  Returns them as float arrays."""
    F = as_array("F", F, (None, 3, 3))
    T = len(F)
    if d is not None:
        d = as_array("d", d, (T, 3))
        n = np.linalg.norm(d, axis=1)
        bad = np.flatnonzero((np.abs(n - 1) > 1e-6) & (n > 0))
        if bad.size:
            raise InputError(f"d: expected unit fibre directions (or zero rows), got |d| = {n[bad[0]]:.6g} "
                             f"at row {bad[0]} ({bad.size} rows)")
    if a is not None:
        a = as_array("a", a, (T,))
        if a.size and (a.min() < 0 or a.max() > 1):
            raise InputError(f"a: expected activations in [0, 1], got values in [{a.min():.6g}, {a.max():.6g}]")
    if material is not None and not isinstance(material, Material):
        raise InputError(f"material: expected a Material, got {type(material).__name__}")
    return F, d, a


def _evaluate(terms, F, d, a, m, order, check: bool = True):
    """The sum of several terms at one order (0: energy, 1: P, 2: dP/dF), sharing the
    invariants (the fibre terms of a call must share ``d``).  ``check=False`` skips the argument
    checks (for :mod:`reference.fvm`, which checks its own inputs once)."""
    terms = (terms,) if isinstance(terms, str) else tuple(terms)
    for t in terms:
        if t not in TERMS:
            raise UnknownNameError(f"unknown energy term {t!r}; the terms are {', '.join(TERMS)}")
    fibre = any(t in FIBRE for t in terms)
    if fibre and d is None:
        raise InputError(f"terms {terms} need fibre directions d")
    if check:
        F, d, a = check_inputs(F, d if fibre else None, a, m)
    else:
        F = np.asarray(F, dtype=float)
    inv = invariant_derivatives(F, np.asarray(d, dtype=float) if fibre else None, second=order >= 2)
    a = np.zeros(len(F)) if a is None else a
    out = 0.0
    for term in terms:
        names, g, gx, gxx = TERMS[term](inv, m, a)
        if order == 0:
            out = out + g
            continue
        dx = np.stack([inv[f"d_{n}"] for n in names], axis=1)  # (T, n, 3, 3)
        if order == 1:
            out = out + np.einsum("ta,taij->tij", gx, dx)
            continue
        # sum_a g_a d2x_a, one invariant at a time (no stacked (T, n, 3, 3, 3, 3) copy)
        for a_, name in enumerate(names):
            out = out + gx[:, a_, None, None, None, None] * inv[f"dd_{name}"]
        out = out + np.einsum("tab,taij,tbkl->tijkl", gxx, dx, dx, optimize=True)
    return out


def term_energy(term, F, d=None, a=None, material: Material = Material(), check: bool = True) -> np.ndarray:
    """Energy density of one term (a key of :data:`TERMS`) or the sum of a tuple of them, (T,)."""
    return _evaluate(term, F, d, a, material, 0, check)


def term_first_piola(term, F, d=None, a=None, material: Material = Material(), check: bool = True) -> np.ndarray:
    """``P = dPsi/dF`` of one term, shape (T, 3, 3)."""
    return _evaluate(term, F, d, a, material, 1, check)


def term_first_piola_derivative(term, F, d=None, a=None, material: Material = Material(),
                                check: bool = True) -> np.ndarray:
    """``dP/dF`` of one term, shape (T, 3, 3, 3, 3), ``[t, i, j, k, l] = dP_ij / dF_kl``."""
    return _evaluate(term, F, d, a, material, 2, check)


def _total(order, F, d, a, material):
    terms = ("mooney_rivlin", "volume")
    if d is not None:
        terms += ("fibre_passive",) + (("fibre_active",) if a is not None else ())
    return _evaluate(terms, F, d, a, material, order)


def energy_density(F, d=None, a=None, material: Material = Material()) -> np.ndarray:
    """``Psi(F)`` of all terms, shape (T,); ``d`` (T, 3) with zero rows where no fibre runs."""
    return _total(0, F, d, a, material)


def first_piola(F, d=None, a=None, material: Material = Material()) -> np.ndarray:
    """``P = dPsi/dF``, shape (T, 3, 3)."""
    return _total(1, F, d, a, material)


def first_piola_derivative(F, d=None, a=None, material: Material = Material()) -> np.ndarray:
    """``dP/dF``, shape (T, 3, 3, 3, 3), ``[t, i, j, k, l] = dP_ij / dF_kl`` (exact, unprojected)."""
    return _total(2, F, d, a, material)


# ----------------------------------------------------------------------------- fast stiffness
def isotropic_stiffness(F, material: Material = Material()) -> np.ndarray:
    """``dP/dF`` of the isotropic terms (Mooney-Rivlin + volume), the same numbers as
    ``term_first_piola_derivative(ISOTROPIC, F)``, regrouped so that fewer (T, 81) arrays pass
    through memory; shape (T, 3, 3, 3, 3).

    The chain rule ``sum_a g_a d2x_a + sum_ab g_ab dx_a (x) dx_b`` has a rank-one piece inside
    ``d2I2``: ``4 F (x) F = dI1 (x) dI1``.  Moving it into the 3 x 3 matrix
    ``M = g_xx + diag(g_I2, 0, 0)`` (with the volume term's ``kappa`` added to ``M_JJ``) leaves

        dP = D^T M D + 2 (g_I1 + g_I2 I1) delta_ik delta_jl
             - 2 g_I2 (delta_ik C_jl + B_ik delta_jl + F_il F_kj) + g_J e_ikm e_jln F_mn,

    ``D = (dI1, dI2, dJ)`` as a (3, 9) matrix per tet, ``g_J`` the sum of both terms' ``dg/dJ``:
    one small matrix product, a diagonal, two block fills, an outer product and one (T, 9) x
    (9, 81) product for ``d2J`` (valid for inverted tets too).  A test holds it to the plain path to round-off
    (the plain path stays the oracle).
    """
    F = np.asarray(F, dtype=float)
    T = len(F)
    inv = invariant_derivatives(F, second=False)
    _, _, gx, gxx = _mooney_rivlin(inv, material)
    I1, J = inv["I1"], inv["J"]
    g_I1, g_I2 = gx[:, 0], gx[:, 1]
    g_J = gx[:, 2] + material.kappa * (J - 1.0)
    M = gxx.copy()
    M[:, 2, 2] += material.kappa
    M[:, 0, 0] += g_I2
    D = np.stack([inv["d_I1"], inv["d_I2"], inv["d_J"]], axis=1).reshape(T, 3, 9)
    out = np.transpose(D, (0, 2, 1)) @ M @ D  # (T, 9, 9)
    out[:, np.arange(9), np.arange(9)] += (2.0 * (g_I1 + g_I2 * I1))[:, None]
    view = out.reshape(T, 3, 3, 3, 3)
    C = np.einsum("tki,tkj->tij", F, F)
    B = np.einsum("tik,tjk->tij", F, F)
    c = (2.0 * g_I2)[:, None, None]
    for i in range(3):
        view[:, i, :, i, :] -= c * C  # delta_ik C_jl
        view[:, :, i, :, i] -= c * B  # B_ik delta_jl
    FT = np.transpose(F, (0, 2, 1))
    view -= (c * F)[:, :, None, None, :] * FT[:, None, :, :, None]  # F_il F_kj
    out += g_J[:, None, None] * (F.reshape(T, 9) @ _EPS2).reshape(T, 9, 9)  # g_J d2J
    return view


def _fibre_scalars(F, d, a, material: Material):
    """What both fibre stiffnesses need: ``d (T, 3)``, ``g' (T,)``, ``g'' (T,)``, the stretch
    ``lambda`` (1 where there is no fibre) and ``u = dlambda/dF`` flattened ``(T, 9)``;
    ``g' = g'' = 0`` on rows with ``d = 0``."""
    F, d = np.asarray(F, dtype=float), np.asarray(d, dtype=float)
    a = np.zeros(len(F)) if a is None else np.asarray(a, dtype=float)
    w = np.einsum("tij,tj->ti", F, d)
    lam = np.linalg.norm(w, axis=1)
    has = lam > 0
    safe = np.where(has, lam, 1.0)
    _, fp, dfp = fibre_passive_curve(lam, material)
    _, fa, dfa = fibre_active_curve(lam)
    g1 = material.sigma_max * (fp + a * fa) * has
    g2 = material.sigma_max * (dfp + a * dfa) * has
    u = (w[:, :, None] * d[:, None, :] / safe[:, None, None]).reshape(len(F), 9)
    return d, g1, g2, safe, u


def fibre_stiffness(F, d, a, material: Material = Material()) -> np.ndarray:
    """``dP/dF`` of the fibre terms (passive + ``a`` active), the same numbers as
    ``term_first_piola_derivative(FIBRE, F, d, a)``, shape (T, 3, 3, 3, 3).

    With ``w = F d``, ``lambda = |w|``, ``dlambda = w d^T / lambda`` and
    ``d2lambda = delta_ik d_j d_l / lambda - dlambda (x) dlambda / lambda``:

        dP = (g'' - g' / lambda) dlambda (x) dlambda + (g' / lambda) delta_ik d_j d_l,

    ``g(lambda) = sigma_max (Psi_p + a Psi_a)``; rows with ``d = 0`` get zero.
    """
    d, g1, g2, safe, u = _fibre_scalars(F, d, a, material)
    T = len(d)
    out = ((g2 - g1 / safe)[:, None, None] * u[:, :, None] * u[:, None, :]).reshape(T, 3, 3, 3, 3)
    dd = (g1 / safe)[:, None, None] * d[:, :, None] * d[:, None, :]  # (T, j, l)
    for i in range(3):
        out[:, i, :, i, :] += dd
    return out


def isotropic_eigensystem(F, material: Material = Material()) -> tuple[np.ndarray, np.ndarray]:
    """The eigen-system of the isotropic terms' ``dP/dF`` (as a 9 x 9 matrix) in closed form.

    After Smith, de Goes and Kim 2019 ("Analytic eigensystems for isotropic distortion
    energies"): with the signed SVD ``F = U diag(s) V^T`` (``U``, ``V`` rotations, ``s_0 < 0``
    when the tet is inverted) and the energy
    ``Psi(s) = f(I1, I2, J)``, ``I1 = sum s_i^2``, ``I2 = sum_{i<j} s_i^2 s_j^2``, ``J = s1 s2 s3``,
    the nine eigenvectors are ``vec(U T V^T)``:

    * scaling, ``T = diag(c)`` with ``c`` an eigenvector of the 3 x 3 Hessian ``d2 Psi / ds2``;
    * for each pair ``(i, j)`` (``k`` the third index), ``T = (e_i e_j^T - e_j e_i^T)/sqrt 2``
      with eigenvalue ``(Psi_i + Psi_j)/(s_i + s_j) = 2 f_1 + 2 f_2 (s_k^2 + s_i s_j) + f_J s_k``
      and ``T = (e_i e_j^T + e_j e_i^T)/sqrt 2`` with ``(Psi_i - Psi_j)/(s_i - s_j) =
      2 f_1 + 2 f_2 (s_k^2 - s_i s_j) - f_J s_k`` (written without the division, so equal
      singular values, as at rest, are no special case).

    Returns ``lam (T, 9)`` and ``Q (T, 9, 9)`` (eigenvectors in the columns, rows ``3 i + j``),
    so ``dP = Q diag(lam) Q^T``; a test holds that to :func:`isotropic_stiffness`.
    """
    F = np.asarray(F, dtype=float)
    T = len(F)
    # the SVD through the eigen-decomposition of C = F^T F = V diag(s^2) V^T (a batched 3 x 3
    # eigh is several times faster than a batched SVD), V a rotation; U's two columns of the
    # larger singular values are F v / s, the third their cross product (so U is a rotation),
    # and the smallest singular value is u_0 . F v_0, negative when the tet is inverted
    s2_, V = np.linalg.eigh(np.einsum("tki,tkj->tij", F, F))
    V[np.linalg.det(V) < 0, :, 0] *= -1
    FV = F @ V
    U = np.empty_like(FV)
    U[:, :, 1:] = FV[:, :, 1:] / np.sqrt(s2_[:, None, 1:])
    U[:, :, 0] = np.cross(U[:, :, 1], U[:, :, 2])
    s = np.concatenate([np.einsum("ti,ti->t", U[:, :, 0], FV[:, :, 0])[:, None], np.sqrt(s2_[:, 1:])], axis=1)
    Vt = np.transpose(V, (0, 2, 1))
    I1 = np.sum(s * s, axis=1)
    I2 = 0.5 * (I1 ** 2 - np.sum(s ** 4, axis=1))
    Js = np.prod(s, axis=1)
    _, _, gx, gxx = _mooney_rivlin({"I1": I1, "I2": I2, "J": Js}, material)
    f1, f2 = gx[:, 0], gx[:, 1]
    fJ = gx[:, 2] + material.kappa * (Js - 1.0)
    fxx = gxx.copy()
    fxx[:, 2, 2] += material.kappa
    # invariants' derivatives in the singular values, (T, 3 invariants, 3 values), written
    # without divisions (dJ/ds_i and d2J/ds_i ds_j are products of the other values)
    s2 = s * s
    other = s[:, [[1, 2], [0, 2], [0, 1]]].prod(axis=2)  # (T, 3): s_j s_k
    D = np.stack([2 * s, 2 * s * (I1[:, None] - s2), other], axis=1)
    A = np.transpose(D, (0, 2, 1)) @ fxx @ D  # (T, 3, 3)
    outer = s[:, :, None] * s[:, None, :]
    off = ~np.eye(3, dtype=bool)
    d2I2 = np.where(off, 4 * outer, 2 * (I1[:, None, None] - s2[:, :, None]) * np.eye(3))
    third = s[:, [[0, 2, 1], [2, 0, 0], [1, 0, 0]]]  # (T, 3, 3): s_k for i != j (diagonal unused)
    d2J = np.where(off, third, 0.0)
    A += 2 * f1[:, None, None] * np.eye(3) + f2[:, None, None] * d2I2 + fJ[:, None, None] * d2J
    lam_s, C = np.linalg.eigh(A)  # (T, 3), (T, 3, 3)
    lams, modes = [lam_s[:, m] for m in range(3)], [np.einsum("tam,tm,tmb->tab", U, C[:, :, m], Vt) for m in range(3)]
    r2 = 1.0 / np.sqrt(2.0)
    for i, j, k in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
        ui, uj, vi, vj = U[:, :, i], U[:, :, j], Vt[:, i, :], Vt[:, j, :]
        a = ui[:, :, None] * vj[:, None, :]
        b = uj[:, :, None] * vi[:, None, :]
        lams.append(2 * f1 + 2 * f2 * (s2[:, k] + s[:, i] * s[:, j]) + fJ * s[:, k])  # twist
        modes.append(r2 * (a - b))
        lams.append(2 * f1 + 2 * f2 * (s2[:, k] - s[:, i] * s[:, j]) - fJ * s[:, k])  # flip
        modes.append(r2 * (a + b))
    Q = np.stack([q.reshape(T, 9) for q in modes], axis=2)  # (T, 9, 9)
    return np.stack(lams, axis=1), Q


def isotropic_stiffness_psd(F, material: Material = Material()) -> np.ndarray:
    """The isotropic ``dP/dF`` with its negative eigenvalues clamped to zero, from the closed
    form eigen-system (:func:`isotropic_eigensystem`, no 9 x 9 eigendecomposition); (T, 3, 3, 3, 3)."""
    lam, Q = isotropic_eigensystem(F, material)
    return ((Q * np.maximum(lam, 0.0)[:, None, :]) @ np.transpose(Q, (0, 2, 1))).reshape(-1, 3, 3, 3, 3)


def fibre_stiffness_psd(F, d, a, material: Material = Material()) -> np.ndarray:
    """The fibre terms' ``dP/dF`` with negative eigenvalues clamped, in closed form.

    In :func:`fibre_stiffness`, ``K = delta_ik d_j d_l`` is the identity on the three directions
    ``e_i (x) d`` (zero elsewhere) and ``u = dlambda`` is a unit vector among them, so
    ``dP = (g'' - g'/lambda) u u^T + (g'/lambda) K`` has the eigenvalue ``g''`` along ``u``,
    ``g'/lambda`` on the other two and 0 on the rest: clamped,
    ``max(g'', 0) u u^T + max(g'/lambda, 0) (K - u u^T)``.
    """
    d, g1, g2, safe, u = _fibre_scalars(F, d, a, material)
    T = len(d)
    beta = np.maximum(g1 / safe, 0.0)
    out = ((np.maximum(g2, 0.0) - beta)[:, None, None] * u[:, :, None] * u[:, None, :]).reshape(T, 3, 3, 3, 3)
    dd = beta[:, None, None] * d[:, :, None] * d[:, None, :]
    for i in range(3):
        out[:, i, :, i, :] += dd
    return out


def project_psd(dP: np.ndarray) -> np.ndarray:
    """Clamp the negative eigenvalues of each ``dP/dF`` (as a symmetric 9 x 9 matrix) to zero.

    For robust Newton steps: the element stiffness ``vol G^T dP G`` is then positive
    semi-definite too.  Not for derivatives, which need the exact ``dP/dF``.  (Skipping the tets
    that are already positive definite does not pay: in a simulated smile about half are not.)
    """
    T = len(dP)
    A = dP.reshape(T, 9, 9)
    A = 0.5 * (A + np.transpose(A, (0, 2, 1)))
    w, Q = np.linalg.eigh(A)
    return ((Q * np.maximum(w, 0.0)[:, None, :]) @ np.transpose(Q, (0, 2, 1))).reshape(T, 3, 3, 3, 3)