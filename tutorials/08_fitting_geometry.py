# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 8: fitting the face to 3D geometry (Sec. 8.1-8.2, Eq. 12-13)
#
# Everything so far makes the face a differentiable function $x(w)$ of the controls.  Now we
# invert it: given a target, find $w$ (and the head's rigid motion) by nonlinear least squares
# with Powell's dogleg, for the blendshape rig and for the muscle simulation through one
# interface, and compare the two as the paper does (the pucker of Fig. 5-6).  The muscle fits
# run on the tiny face.

# %%
import os
from pathlib import Path

import numpy as np

from reference import experiments, face, fitting, gradcheck, io, optimize, viz

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)

# %% [markdown]
# ## Step 1: Powell's dogleg
#
# For $F(x) = \frac12|r(x)|^2$ with Jacobian $J$: the Gauss-Newton step $h_{gn}$ minimises
# $|r + Jh|$, the steepest-descent step is $h_{sd} = -\alpha g$ with $g = J^T r$,
# $\alpha = |g|^2/|Jg|^2$; inside a trust region of radius $\Delta$ the dogleg takes $h_{gn}$
# if it fits, else walks from $h_{sd}$ towards $h_{gn}$ up to the boundary.  The gain ratio of
# actual to predicted decrease grows or shrinks $\Delta$.  Rosenbrock's valley from $(-1.2, 1)$:

# %%
res = optimize.dogleg(lambda x: np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]]),
                      lambda x: np.array([[-20 * x[0], 10.0], [-1.0, 0.0]]), [-1.2, 1.0], gtol=1e-14)
print(f"Rosenbrock: x = {res.x}, {res.nit} iterations, {res.message}")
checks["Rosenbrock error"] = np.abs(res.x - 1).max()
assert np.abs(res.x - 1).max() < 1e-8

# %% [markdown]
# ## Step 2: a fit to 3D geometry (Eq. 12-13)
#
# $\min_{w, \theta, t} |R(\theta)\,x(w) + t - x^*|^2 + \lambda |w|^2$.  A target made by the
# model itself, with the head turned and moved, must come back exactly.

# %%
tiny = io.load_default("tiny")
setup = experiments.make_setup(tiny)
for f in (setup.blendshape, setup.muscle):
    w_true = np.zeros(f.n_controls)
    w_true[[f.names.index("AU12_L"), f.names.index("AU18"), f.names.index("jaw_rx")]] = [0.5, 0.3, 0.03]
    theta, t = np.array([0.05, -0.08, 0.03]), np.array([0.3, -0.2, 0.5])
    target = face.rigid_transform(f.evaluate(w_true), theta, t)
    fit = fitting.fit_geometry(f, target, lam=0.0)
    err = max(np.abs(fit.pose.w - w_true).max(), np.abs(fit.pose.t - t).max())
    print(f"{type(f).__name__:15s}: {fit.result.nit} dogleg iterations, controls and head motion back to {err:.1e}")
    checks[f"{type(f).__name__} fit error"] = err
    assert err < 1e-6

# %% [markdown]
# ## Step 3: the pucker experiment (Fig. 5-6)
#
# A target neither model makes: the muscle simulation of a pucker with *extra* activation of
# the lip muscles, noise and a head motion.  Both models are fitted with the paper's
# $\lambda = 10^{-6}$.  We compare the error, the lips' volume (measured by one rule for all
# three surfaces), and how many controls each fit uses.

# %%
pucker = experiments.pucker_experiment(setup)
print("\n".join(pucker.lines[-4:]))
table = pucker.table
checks["pucker: muscle controls"] = table["muscle"]["nonzero"]
checks["pucker: blendshape controls"] = table["blendshape"]["nonzero"]
assert table["muscle"]["nonzero"] < table["blendshape"]["nonzero"]

# %% [markdown]
# ## Step 4: a picture of what each fit uses
#
# The blendshape fit's weights (many, some negative or above one) against the muscle fit's
# activations (a few lip muscles).

# %%
K = setup.rig.n_shapes
named = experiments.pucker_titles(pucker)  # each fit's RMS error and how many controls it uses
path = viz.bar_charts(OUT / "08_pucker_controls.png",
                      [dict(zip(viz.control_labels(setup.rig.names, setup.model),
                                pucker.fits["blendshape"].pose.w[:K])),
                       dict(zip(setup.simulation.muscles.names, pucker.activations))],
                      [named["blendshape"].replace("fit", "fit: weights"),
                       named["muscle"].replace("fit", "fit: activations")],
                      threshold=experiments.ACTIVE, ylabel=["blendshape weight", "muscle activation"])
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "08_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
