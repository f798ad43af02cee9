"""One protocol for every term of the quasistatic energy (Eq. 6), and the inputs they read.

The paper's balance of forces is the stationary point of one energy of the flesh positions ``X``,

    E(X; q) = E_flesh(X; a) + E_tracks(X; M) + E_contact(X; j) + ...,           (Eq. 6)

where ``q`` are what the rig controls ``w = (b, j)`` hand to the simulation: the bones'
positions ``X_C(j)``, the activations ``a(w)``, the muscle track targets ``M(w)`` and the jaw
``j`` itself (the lower teeth and the skin plate move with it).  :class:`Inputs` holds ``q`` as a
frozen record, so a term never carries a pose of its own: the same ``(X, q)`` always gives the
same value, whatever was evaluated before.

Every term implements :class:`EnergyTerm`:

* ``energy(X, q) -> float``, ``forces(X, q) -> (N, 3)`` (``f = -dE/dX``);
* ``hessian(X, q, psd=False)``: ``d^2 E / dX^2``, ``psd`` a positive semi-definite part for
  Newton steps.  A term with a fixed ``stencil`` (elements ``(E, m)`` of flesh vertices, the
  same at every state: the flesh's tets, the tracks' vertices) returns its element blocks
  ``(E, 3, 3, m, m)``, entry ``[e, i, k, a, b] = d^2 E / dx_(v_a, i) dx_(v_b, k)``, and the
  problem sums them into the pattern it built once from every term's stencil
  (:class:`reference.geometry.ElementBlockPattern`); any other term (contact, whose pairs come
  and go) returns a sparse ``(3N, 3N)`` matrix;
* ``force_derivatives(X, q) -> {name: df/dq_name}``: the force's derivative with respect to each
  input the term reads, at fixed ``X`` (``"a"``: (3N, M), ``"M"``: (3N, 3n), ``"j"``: (3N, 6)),
  which the sensitivities (Sec. 7) chain with the inputs' own derivatives ``dq/dw``;
* ``max_step(X, dX, q)``, ``crossings(X, q)``: for a term that keeps surfaces from crossing
  (``stops_crossings``), the fraction of a step that crosses nothing and the triangle pairs that
  cut each other; 1 and 0 for the others;
* ``report(X, q) -> dict``: what the term has to say about a state (the flesh: its tets' smallest
  ``det F`` and how many are flattened or inverted).

Adding a term means writing one class with these methods and its finite-difference test; the
solve (:class:`reference.quasistatics.QuasistaticProblem`) and the derivatives
(:class:`reference.sensitivities.Sensitivity`) take it without being told its name.

Shapes: ``X (N, 3)`` flesh positions (skin vertices first); forces ``(N, 3)``; Hessians on the
degrees of freedom ``3 v + axis``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError

__all__ = ["Inputs", "EnergyTerm", "TermSum", "INPUT_NAMES", "element_matrix"]

INPUT_NAMES = ("X_C", "a", "M", "j")  # the fields of Inputs a term may depend on


def _frozen(name, value, shape=None):
    """``value`` as a read-only float array (a copy), or None."""
    if value is None:
        return None
    a = np.array(value, dtype=float)
    if shape is not None and a.shape != shape:
        raise InputError(f"Inputs.{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"Inputs.{name}: expected finite values")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Inputs:
    """What Eq. 6 takes from the controls, ``q = (X_C, a, M, j)``, frozen (read-only copies).

    Attributes
    ----------
    X_C : ndarray (NX, 3), optional
        Positions of the constrained (bone) vertices.
    a : ndarray (M,), optional
        Muscle activations in [0, 1] (None: the flesh reads them as 0).
    M : ndarray (n, 3), optional
        Track targets of all muscles, stacked.
    j : ndarray (6,)
        The jaw (axis-angle rotation, translation), which the lower teeth and the skin plate follow.
    """

    X_C: np.ndarray = None
    a: np.ndarray = None
    M: np.ndarray = None
    j: np.ndarray = field(default_factory=lambda: np.zeros(6))

    def __post_init__(self):
        object.__setattr__(self, "X_C", _frozen("X_C", self.X_C))
        object.__setattr__(self, "a", _frozen("a", self.a))
        object.__setattr__(self, "M", _frozen("M", self.M))
        object.__setattr__(self, "j", _frozen("j", self.j, (6,)))


class EnergyTerm:
    """The protocol every term of the energy implements (module docstring).  The defaults are
    those of a term with no fixed stencil that reads no input, does not stop crossings and has
    nothing to report."""

    stencil = None  # elements (E, m) whose blocks hessian() returns, the same at every state; or None
    stops_crossings = False  # True: max_step keeps this term's surfaces from crossing

    def energy(self, X, q: Inputs) -> float:
        raise NotImplementedError

    def forces(self, X, q: Inputs) -> np.ndarray:
        raise NotImplementedError

    def hessian(self, X, q: Inputs, psd: bool = False):
        raise NotImplementedError

    def force_derivatives(self, X, q: Inputs) -> dict:
        return {}

    def max_step(self, X, dX, q: Inputs) -> float:
        """The largest fraction of the step ``dX`` that crosses no surfaces (1: a term that does
        not prevent crossing)."""
        return 1.0

    def crossings(self, X, q: Inputs) -> int:
        """How many pairs of this term's triangles cut each other at ``X`` (0: none, or a term
        that does not look)."""
        return 0

    def report(self, X, q: Inputs) -> dict:
        return {}

    def hessian_matrix(self, X, q: Inputs, psd: bool = False) -> sp.csr_matrix:
        """:meth:`hessian` as a sparse ``(3N, 3N)`` matrix whatever its form (for a term used on
        its own: tests, lessons; the solve sums element blocks into its pattern instead)."""
        H = self.hessian(X, q, psd)
        return sp.csr_matrix(H) if sp.issparse(H) else element_matrix(self.stencil, H, len(X))


def element_matrix(elements, blocks, n_vertices: int) -> sp.csr_matrix:
    """The ``(3N, 3N)`` matrix of element blocks ``(E, 3, 3, m, m)`` on ``elements (E, m)``
    (entry ``[e, i, k, a, b]`` at row ``3 v_a + i``, column ``3 v_b + k``), summed."""
    el = np.asarray(elements, dtype=np.int64)
    E, m = el.shape
    blocks = np.asarray(blocks, dtype=float).reshape(E, 3, 3, m, m)
    i = np.arange(3)
    rows = 3 * el[:, None, None, :, None] + i[None, :, None, None, None]  # (E, i, 1, a, 1)
    cols = 3 * el[:, None, None, None, :] + i[None, None, :, None, None]  # (E, 1, k, 1, b)
    rows, cols = np.broadcast_arrays(rows, cols, blocks)[:2]
    n = 3 * int(n_vertices)
    return sp.csr_matrix((blocks.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(n, n))


class TermSum(EnergyTerm):
    """Several terms summed as one: their energies, forces, Hessians (sparse) and input
    derivatives added, the smallest of their collision-free step fractions, their crossings
    added."""

    def __init__(self, *terms):
        for t in terms:
            if not isinstance(t, EnergyTerm):
                raise InputError(f"{type(self).__name__}: expected energy terms (reference.energy.EnergyTerm), got "
                                 f"{type(t).__name__}")
        self.terms = list(terms)

    @property
    def stops_crossings(self) -> bool:
        return any(t.stops_crossings for t in self.terms)

    def energy(self, X, q: Inputs) -> float:
        return sum(t.energy(X, q) for t in self.terms)

    def forces(self, X, q: Inputs) -> np.ndarray:
        return sum(t.forces(X, q) for t in self.terms)

    def hessian(self, X, q: Inputs, psd: bool = False) -> sp.csr_matrix:
        n = 3 * len(X)
        return sum((t.hessian_matrix(X, q, psd) for t in self.terms), sp.csr_matrix((n, n)))

    def force_derivatives(self, X, q: Inputs) -> dict:
        return sum_derivatives(t.force_derivatives(X, q) for t in self.terms)

    def max_step(self, X, dX, q: Inputs) -> float:
        return min((t.max_step(X, dX, q) for t in self.terms), default=1.0)

    def crossings(self, X, q: Inputs) -> int:
        return sum(t.crossings(X, q) for t in self.terms)

    def report(self, X, q: Inputs) -> dict:
        out = {}
        for t in self.terms:
            out.update(t.report(X, q))
        return out


def sum_derivatives(parts) -> dict:
    """``{name: sum of the parts' df/dq_name}`` of several terms' :meth:`EnergyTerm.force_derivatives`."""
    out = {}
    for part in parts:
        for name, d in part.items():
            if name not in INPUT_NAMES:
                raise InputError(f"force_derivatives: {name!r} is not an input (expected one of {INPUT_NAMES})")
            out[name] = d if name not in out else out[name] + d
    return out
