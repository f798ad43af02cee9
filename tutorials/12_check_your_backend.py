# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 12: check your backend against the oracle
#
# A faster implementation of a stage (JAX, PyTorch, C++, a GPU kernel) is right when it gives
# this package's answers on inputs that exercise every branch.  `reference.oracle` holds those
# inputs as named cases, the contract (function names, arguments, shapes, index conventions) in
# its docstring, and a tolerance per case derived from the formula, not guessed:
#
# $$ \max |y_\text{backend} - y_\text{ref}| \le \text{condition} \cdot \varepsilon \cdot \max |y_\text{ref}| $$
#
# with $\varepsilon = 2.2 \cdot 10^{-16}$ in float64 and a stated condition per function (how
# many digits its formula loses: $10^3$ for sums, $10^4$ for $P$ and forces, $10^5$ for
# $\partial P / \partial F$ and the stiffness).

# %%
import os
from pathlib import Path

import numpy as np

from reference import gradcheck, oracle, render, viz

OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
print("the contract:", ", ".join(oracle.CONTRACT))
print(f"{len(oracle.cases())} cases, for example:", ", ".join(c.name for c in oracle.cases()[:4]), "...")

# %% [markdown]
# ## Step 1: a one-function backend
#
# A backend is any module or object with some of the contract's functions.  Here, the nine
# spherical harmonics of the light model (Sec. 8.3) written again from their definition
# ($Y_{00} = \tfrac12 \sqrt{1/\pi}$, $Y_{1m} \propto (y, z, x)$, ...):

# %%
def my_sh_basis(n):
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    c0, c1 = 0.5 / np.sqrt(np.pi), np.sqrt(3 / (4 * np.pi))
    c2, c3, c4 = 0.5 * np.sqrt(15 / np.pi), 0.25 * np.sqrt(5 / np.pi), 0.25 * np.sqrt(15 / np.pi)
    return np.stack([np.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z,
                     c3 * (3 * z * z - 1), c2 * x * z, c4 * (x * x - y * y)], axis=1)


class MyBackend:
    sh_basis = staticmethod(my_sh_basis)


rows = oracle.check(MyBackend)
print(oracle.format_rows([r for r in rows if r.status != "skip"]))
assert all(r.status == "pass" for r in rows if r.case.startswith("sh_basis"))
assert all(r.status == "skip" for r in rows if not r.case.startswith("sh_basis"))  # skipped, never "passed"

# %% [markdown]
# ## Step 2: break it, and see the row that says so
#
# A sign slip in one coefficient ($Y_{2,-1}$, the $yz$ one), the kind of mistake a port makes:

# %%
class Broken:
    @staticmethod
    def sh_basis(n):
        Y = my_sh_basis(n)
        Y[:, 5] *= -1
        return Y


broken = oracle.check(Broken, "sh_basis*")
print(oracle.format_rows(broken))
checks["broken SH: relative error"] = broken[0].max_rel
assert broken[0].status == "FAIL" and broken[0].max_rel > 0.1

# %% [markdown]
# The same from the shell, for a backend in a file (the JAX backend of `backends/` computes every
# derivative by autodiff of the energies and passes every case to about 1e-15):
#
# ```bash
# python -m reference oracle check --backend backends/jax_backend.py
# python -m reference oracle dump golden/      # npz files and manifest.json, for non-Python backends
# python -m reference oracle check --backend my_backend.py --golden golden/ --dtype float32
# ```
#
# (`--golden` takes the cases and answers from the files, `--dtype float32` hands the backend
# single-precision inputs and holds it to float32's epsilon.)  Some cases are *refusals*: an
# inverted rest tet, fibre directions that are not unit vectors; the contract requires an
# exception there, and a backend that returns a value fails.
#
# and from another project's test suite, one line:
#
# ```python
# from reference.oracle import pytest_check
# test_against_reference = pytest_check(my_backend)
# ```

# %% [markdown]
# ## The picture: each case's error against its tolerance

# %%
from matplotlib.figure import Figure  # noqa: E402

reference = oracle._reference_functions()
perturbed = type("Perturbed", (), {"sh_basis": staticmethod(lambda n: render.sh_basis(n) * (1 + 1e-13)),
                                   "tracks_forces": staticmethod(reference["tracks_forces"])})
mine = oracle.check(perturbed)
shown = [r for r in mine if r.status != "skip"] + broken
labels = ([f"backend A: {r.case}" for r in mine if r.status != "skip"]
          + [f"backend B (sign slip): {r.case}" for r in broken])
fig = Figure(figsize=(9, 3.2))
ax = fig.subplots()
errors = [max(r.max_rel, 1e-18) for r in shown]  # (an exact match drawn at 1e-18)
colours = ["tab:green" if r.status == "pass" else "tab:red" for r in shown]
ax.barh(labels, errors, color=colours, label="max relative error")
ax.scatter([r.tol for r in shown], labels, marker="|", s=400, color="black", label="tolerance")
ax.set_xscale("log")
ax.set_xlabel("relative error (log scale); green: pass, red: FAIL")
ax.set_title("backend A: SH 1e-13 off, tracks exact (both pass); backend B: a sign slip (fails)", fontsize=10)
ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
fig.tight_layout()
OUT.mkdir(parents=True, exist_ok=True)
fig.savefig(OUT / "12_oracle_check.png", dpi=100)
print("wrote", OUT / "12_oracle_check.png")
viz.show(OUT / "12_oracle_check.png")  # inline when this runs as a notebook

# %%
checks.save(OUT / "12_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
