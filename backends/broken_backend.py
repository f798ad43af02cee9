"""A deliberately broken backend, for the oracle's own tests: each function is the reference's
with one mistake a port could make.  The oracle must fail exactly these cases.

* ``first_piola_derivative``: the fibre terms dropped from ``dP/dF`` (only the isotropic part);
* ``sh_basis``: the sign of one coefficient (``Y_2,-1``, the ``y z`` one) slipped;
* ``rig_jacobian``: the rows off by one vertex (``3 (v + 1) + axis``);
* ``energy_density``, ``tracks_forces``: right (so they pass).
"""

import numpy as np

from reference import constitutive
from reference import render
from reference.constitutive import Material
from reference.rig import Rig
from reference.tracks import Tracks

BROKEN = ("first_piola_derivative", "sh_basis", "rig_jacobian")


def energy_density(F, d, a, material):
    return constitutive.energy_density(F, d, a, Material(**material))


def first_piola_derivative(F, d, a, material):
    return constitutive.term_first_piola_derivative(constitutive.ISOTROPIC, F, material=Material(**material))


def sh_basis(n):
    Y = render.sh_basis(n)
    Y[:, 5] *= -1.0
    return Y


def rig_jacobian(neutral, deltas, jaw_weights, pivot, b, j):
    return np.roll(Rig(neutral, deltas, pivot, jaw_weights).jacobian(b, j), 3, axis=0)


def tracks_forces(X, vertices, M, k):
    return Tracks(np.arange(len(vertices) + 1), vertices, k, len(X)).forces(X, M)
