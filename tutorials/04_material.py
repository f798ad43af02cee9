# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 4: the material of the flesh and the muscles (Sec. 5, Eq. 3)
#
# Every tet of the flesh stores energy as it deforms, $\Psi(F)$ per unit rest volume, with $F$ the
# deformation gradient.  The paper's material: a quasi-incompressible Mooney-Rivlin solid, and in
# the muscles a fibre term whose active part scales with the activation $a$.  Everything the
# simulation needs comes from $\Psi$: the first Piola-Kirchhoff stress $P = \partial \Psi/\partial F$
# (forces, lesson 5) and $\partial P/\partial F$ (Newton's matrix and the sensitivities, lesson 6).
# This lesson states $\Psi$, checks each derivative against finite differences of the one before,
# finds the stiffness's eigen-system in closed form, and draws the curves that make the muscle.
# `REFERENCE_OUT` says where the picture goes (a second or two: there is no mesh here).

# %%
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from reference import constitutive
from reference import gradcheck, viz

OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)

# %% [markdown]
# ## Step 1: the energy and two closed forms
#
# $\Psi = \mu_{10}(\tilde I_1 - 3) + \mu_{01}(\tilde I_2 - 3) + \frac{\kappa}{2}(J-1)^2
#   + \sigma_{max}\,[\Psi_p(\lambda) + a\,\Psi_a(\lambda)]$, with $\lambda = |F d|$ and the
# force-length curves of Blemker and Delp.  Two closed forms: at small strain it is linear
# elasticity with shear modulus $\mu = 2(\mu_{10} + \mu_{01})$; at rest an active fibre pulls with
# $\sigma_{max}$ along itself.

# %%
mat = constitutive.Material()
dP = constitutive.first_piola_derivative(np.eye(3)[None])[0]
print(f"shear modulus {mat.shear_modulus} kPa: dP_0101 + dP_0110 = {dP[0, 1, 0, 1] + dP[0, 1, 1, 0]:.3f} "
      f"(2 mu = {2 * mat.shear_modulus})")
d = np.array([[0.0, 0.6, 0.8]])
print("active stress at rest along d = (0, .6, .8):\n",
      np.round(constitutive.first_piola(np.eye(3)[None], d, np.ones(1))[0], 3))

# %% [markdown]
# ## Step 2: the derivative ladder on one element
#
# Energy, then $P = \partial\Psi/\partial F$, then $\partial P/\partial F$, each against central
# differences of the one before.

# %%
F = np.array([[1.1, 0.05, -0.02], [0.03, 0.92, 0.04], [-0.01, 0.06, 1.04]])
a = np.array([0.6])
r1 = gradcheck.check_jacobian(lambda f: constitutive.energy_density(f.reshape(1, 3, 3), d, a),
                              constitutive.first_piola(F[None], d, a).reshape(1, 9), F.reshape(-1), tol=1e-7)
r2 = gradcheck.check_jacobian(lambda f: constitutive.first_piola(f.reshape(1, 3, 3), d, a),
                              constitutive.first_piola_derivative(F[None], d, a).reshape(9, 9), F.reshape(-1), tol=1e-6)
print(f"P: {r1.error:.1e}   dP/dF: {r2.error:.1e}")
checks["P vs differences"], checks["dP/dF vs differences"] = r1.error, r2.error
assert r1.ok and r2.ok

# %% [markdown]
# ## Step 3: the stiffness's eigen-system in closed form
#
# Newton far from the answer needs a positive semi-definite stiffness.  For the isotropic terms,
# with $F = U \Sigma V^T$, the nine eigenvectors of $\partial P/\partial F$ are
# $\mathrm{vec}(U T V^T)$ for three "scaling" $T = \mathrm{diag}(c)$ and six "twist" and "flip"
# $T = (e_i e_j^T \mp e_j e_i^T)/\sqrt2$, with eigenvalues in closed form (Smith, de Goes and
# Kim 2019); clamping them at zero is the projection, without a 9 x 9 eigendecomposition.  The
# fibre term has just two non-zero eigenvalues, $g''$ and $g'/\lambda$.

# %%
F_squeezed = F @ np.diag([0.7, 1.0, 1.25])
lam, Q = constitutive.isotropic_eigensystem(F_squeezed[None])
exact = constitutive.isotropic_stiffness(F_squeezed[None]).reshape(9, 9)
print("isotropic eigenvalues:", np.round(np.sort(lam[0]), 2))
projection_gap = np.abs(constitutive.isotropic_stiffness_psd(F_squeezed[None])
                        - constitutive.project_psd(exact.reshape(1, 3, 3, 3, 3)))
print(f"Q diag(lam) Q^T vs dP/dF: {np.abs(Q[0] @ np.diag(lam[0]) @ Q[0].T - exact).max():.1e};  "
      f"closed-form projection vs eigendecomposition: {projection_gap.max():.1e}")
checks["eigen-system vs dP/dF"] = np.abs(Q[0] @ np.diag(lam[0]) @ Q[0].T - exact).max()
assert np.allclose(Q[0] @ np.diag(lam[0]) @ Q[0].T, exact, atol=1e-10)

# %% [markdown]
# ## Step 4: the curves that make a muscle
#
# Along a fibre of stretch $\lambda$ the stress is $\sigma_{max}\,[f_p(\lambda) + a f_a(\lambda)]$:
# Blemker and Delp's passive curve (zero below rest length, a flat C2 start, exponential, then
# linear past $\lambda^*$) and the active force-length parabola pieces (zero outside
# $0.4 < \lambda < 1.6$, 1 at rest).  Below $J = j_{min}$ the deviatoric terms use the C2
# stand-in $\phi(J)$ for $J$, so a flattened or inverted tet has a finite energy and a force
# that pushes it back.  The third panel is a uniaxial pull along the fibre ($F = \mathrm{diag}
# (\lambda, \lambda^{-1/2}, \lambda^{-1/2})$): the fibre's stress $P_{11}$ at three activations.

# %%
lam_axis = np.linspace(0.3, 1.8, 400)
_, f_p, _ = constitutive.fibre_passive_curve(lam_axis, mat)
_, f_a, _ = constitutive.fibre_active_curve(lam_axis)
J_axis = np.linspace(-0.5, 1.5, 400)
phi, _, _ = constitutive.volume_factor(J_axis, mat.j_min)
stretch = np.linspace(0.6, 1.5, 60)
F_pull = np.zeros((len(stretch), 3, 3))
F_pull[:, 0, 0], F_pull[:, 1, 1], F_pull[:, 2, 2] = stretch, stretch ** -0.5, stretch ** -0.5
along_x = np.tile([1.0, 0.0, 0.0], (len(stretch), 1))
fig = Figure(figsize=(12, 3.4))
ax = fig.subplots(1, 3)
ax[0].plot(lam_axis, f_p, label="passive $f_p$")
ax[0].plot(lam_axis, f_a, label="active $f_a$ (at $a = 1$)")
for k in (0.4, 0.6, 1.4, 1.6):
    ax[0].axvline(k, color="grey", lw=0.5, ls=":", label="the active curve's kinks" if k == 0.4 else None)
ax[0].set(xlabel="fibre stretch $\\lambda$", ylabel="force / $\\sigma_{max}$", title="fibre force-length curves")
ax[0].legend(fontsize=8)
ax[1].plot(J_axis, phi, label="$\\phi(J)$")
ax[1].plot(J_axis, J_axis, color="grey", lw=0.6, ls="--", label="$J$")
ax[1].axvline(mat.j_min, color="tab:red", lw=0.6, ls=":", label=f"$j_{{min}}$ = {mat.j_min}")
ax[1].set(xlabel="volume ratio $J = \\det F$", ylabel="stand-in for $J$", title="the inversion-safe extension")
ax[1].legend(fontsize=8)
for a_level in (0.0, 0.5, 1.0):
    P11 = constitutive.first_piola(F_pull, along_x, np.full(len(stretch), a_level))[:, 0, 0]
    ax[2].plot(stretch, P11, label=f"$a$ = {a_level:g}")
ax[2].axhline(0, color="black", lw=0.5)
ax[2].set(xlabel="stretch along the fibre", ylabel="$P_{11}$ (kPa)", title="uniaxial pull along a fibre")
ax[2].legend(fontsize=8)
fig.tight_layout()
OUT.mkdir(parents=True, exist_ok=True)
path = OUT / "04_material.png"
fig.savefig(path, dpi=100)
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook
at_rest = constitutive.first_piola(np.eye(3)[None], along_x[:1], np.ones(1))[0, 0, 0]
checks["active stress at rest (kPa)"] = at_rest
assert abs(at_rest - mat.sigma_max) < 1e-9  # f_a(1) = 1: the fibre pulls with sigma_max

# %%
checks.save(OUT / "04_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
