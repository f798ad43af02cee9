"""A second backend in JAX, checked by the oracle: only energies and forward maps are written
here; every derivative (P, dP/dF, forces, stiffness, the rig's Jacobian, the Laplacian) comes
from ``jax.grad`` / ``jax.hessian`` / ``jax.jacfwd``, nothing hand-derived.

    python -m reference oracle check --backend backends/jax_backend.py

The formulas are the paper's (and this package's, see ``reference/constitutive.py``), written
again from their definitions: Mooney-Rivlin on the deviatoric invariants with the C2 extension
``phi(J)`` below ``j_min``, ``kappa/2 (J - 1)^2``, and Blemker and Delp's fibre curves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


# ----------------------------------------------------------------------------- the material
def _phi(J, j_min):
    """J above j_min; below, j_min / (1 - t + t^2) with t = J / j_min - 1 (C2, positive)."""
    t = jnp.minimum(J / j_min - 1.0, 0.0)
    return jnp.where(J < j_min, j_min / (1.0 - t + t * t), J)


def _passive_blend(m):
    """Coefficients of c2 x^2 + c3 x^3 + c4 x^4 meeting P1 (exp(P2 x) - 1) at x = h with value,
    slope and curvature (the curve's flat C2 start)."""
    h, P1, P2 = m["passive_blend"], m["P1"], m["P2"]
    e = np.exp(P2 * h)
    A = np.array([[h ** 2, h ** 3, h ** 4], [2 * h, 3 * h ** 2, 4 * h ** 3], [2.0, 6 * h, 12 * h ** 2]])
    return np.linalg.solve(A, [P1 * (e - 1.0), P1 * P2 * e, P1 * P2 * P2 * e])


def _passive_energy(lam, m):
    """The antiderivative from 1 of the passive force-length curve."""
    c2, c3, c4 = _passive_blend(m)
    h, P1, P2, xs = m["passive_blend"], m["P1"], m["P2"], m["lambda_star"] - 1.0
    x = lam - 1.0
    xb = jnp.clip(x, 0.0, h)
    blend = c2 * xb ** 3 / 3 + c3 * xb ** 4 / 4 + c4 * xb ** 5 / 5
    xe = jnp.clip(x, h, xs)
    expo = P1 * ((jnp.exp(P2 * xe) - np.exp(P2 * h)) / P2 - (xe - h))
    fs, dfs = P1 * (np.exp(P2 * xs) - 1.0), P1 * P2 * np.exp(P2 * xs)
    beyond = jnp.maximum(x - xs, 0.0)
    return jnp.where(x > 0, blend + jnp.where(x > h, expo + fs * beyond + 0.5 * dfs * beyond ** 2, 0.0), 0.0)


def _active_force_integral(l):
    """The antiderivative (from 0) of f_a: 9 (l - 0.4)^2, 1 - 4 (1 - l)^2, 9 (l - 1.6)^2 on
    [0.4, 0.6], [0.6, 1.4], [1.4, 1.6], zero elsewhere."""
    def seg(lo, hi, F):
        return F(jnp.clip(l, lo, hi)) - F(lo)
    return (seg(0.4, 0.6, lambda s: 3.0 * (s - 0.4) ** 3)
            + seg(0.6, 1.4, lambda s: s + (4.0 / 3.0) * (1.0 - s) ** 3)
            + seg(1.4, 1.6, lambda s: 3.0 * (s - 1.6) ** 3))


def _psi(F, d, a, m):
    """The energy density of one element."""
    C = F.T @ F
    I1 = jnp.trace(C)
    I2 = 0.5 * (I1 * I1 - jnp.trace(C @ C))
    J = jnp.linalg.det(F)
    phi = _phi(J, m["j_min"])
    psi = m["mu10"] * (phi ** (-2.0 / 3.0) * I1 - 3.0) + m["mu01"] * (phi ** (-4.0 / 3.0) * I2 - 3.0)
    psi = psi + 0.5 * m["kappa"] * (J - 1.0) ** 2
    has_fibre = jnp.sum(d * d) > 0
    w = F @ d
    lam = jnp.sqrt(jnp.where(has_fibre, w @ w, 1.0))  # no sqrt(0) in the derivative where d = 0
    fibre = m["sigma_max"] * (_passive_energy(lam, m)
                              + a * (_active_force_integral(lam) - _active_force_integral(1.0)))
    return psi + jnp.where(has_fibre, fibre, 0.0)


def _m(material):
    return {k: float(v) for k, v in material.items()}


def energy_density(F, d, a, material):
    m = _m(material)
    return np.asarray(jax.vmap(lambda F_, d_, a_: _psi(F_, d_, a_, m))(F, d, a))


def first_piola(F, d, a, material):
    m = _m(material)
    return np.asarray(jax.vmap(jax.grad(lambda F_, d_, a_: _psi(F_, d_, a_, m)))(F, d, a))


def first_piola_derivative(F, d, a, material):
    m = _m(material)
    return np.asarray(jax.vmap(jax.hessian(lambda F_, d_, a_: _psi(F_, d_, a_, m)))(F, d, a))


# ----------------------------------------------------------------------------- the flesh
def _element_setup(X_rest, tets):
    D = X_rest[tets[:, 1:]] - X_rest[tets[:, :1]]  # (T, 3, 3), rows x_i - x_0
    vol = np.linalg.det(D) / 6.0
    Dinv = np.linalg.inv(D)
    G = np.concatenate([-Dinv.sum(axis=2, keepdims=True).transpose(0, 2, 1), np.transpose(Dinv, (0, 2, 1))], axis=1)
    return G, vol  # G[t, a] = grad of the hat function of corner a


def _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material):
    """A function of one element's corner positions (4, 3) (and which element) to its energy:
    the isotropic part, plus every (muscle, tet) fibre term of that tet."""
    m = _m(material)
    G, vol = _element_setup(np.asarray(X_rest), np.asarray(tets))
    T = len(tets)
    # the fibre pairs of each tet, padded to the most any tet has (zero directions pad)
    per_tet = np.bincount(fibre_tets, minlength=T)
    width = max(int(per_tet.max()) if len(fibre_tets) else 0, 1)
    order = np.argsort(fibre_tets, kind="stable")
    slot = np.arange(len(fibre_tets)) - np.repeat(np.cumsum(per_tet) - per_tet, per_tet)
    dirs = np.zeros((T, width, 3))
    acts = np.zeros((T, width))
    dirs[fibre_tets[order], slot] = fibre_dirs[order]
    acts[fibre_tets[order], slot] = np.asarray(a)[fibre_muscle[order]]
    zero_d = jnp.zeros(3)

    def energy(x, G_t, vol_t, dirs_t, acts_t):
        F = x.T @ G_t  # sum_a x_a (x) G_a
        iso = _psi(F, zero_d, 0.0, m)
        fib = jnp.sum(jax.vmap(lambda d_, a_: _psi(F, d_, a_, m) - _psi(F, zero_d, 0.0, m))(dirs_t, acts_t))
        return vol_t * (iso + fib)

    return energy, G, vol, dirs, acts


def fvm_forces(X_rest, tets, X, fibre_tets, fibre_dirs, fibre_muscle, a, material):
    energy, G, vol, dirs, acts = _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material)
    grads = jax.vmap(jax.grad(energy))(jnp.asarray(X)[tets], G, vol, dirs, acts)  # (T, 4, 3)
    f = np.zeros_like(np.asarray(X, dtype=float))
    np.add.at(f, tets, -np.asarray(grads))
    return f


def fvm_hessian(X_rest, tets, X, fibre_tets, fibre_dirs, fibre_muscle, a, material):
    energy, G, vol, dirs, acts = _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material)
    H = np.asarray(jax.vmap(jax.hessian(energy))(jnp.asarray(X)[tets], G, vol, dirs, acts))  # (T, 4, 3, 4, 3)
    n = 3 * len(X)
    dof = (3 * np.asarray(tets)[:, :, None] + np.arange(3)).reshape(len(tets), 12)
    out = np.zeros((n, n))
    np.add.at(out, (dof[:, :, None], dof[:, None, :]), H.reshape(len(tets), 12, 12))
    return out


def laplacian(X, tets):
    """The Hessian of the Dirichlet energy 1/2 sum_t vol_t |grad u|^2 (P1), by autodiff."""
    G, vol = _element_setup(np.asarray(X), np.asarray(tets))

    def energy(u, G_t, vol_t):
        g = u @ G_t
        return 0.5 * vol_t * g @ g

    H = np.asarray(jax.vmap(jax.hessian(energy))(jnp.zeros((len(tets), 4)), G, vol))  # (T, 4, 4)
    out = np.zeros((len(X), len(X)))
    np.add.at(out, (np.asarray(tets)[:, :, None], np.asarray(tets)[:, None, :]), H)
    return out


def tracks_forces(X, vertices, M, k):
    def energy(Xf):
        r = jnp.asarray(M) - Xf[vertices]
        return 0.5 * jnp.sum(jnp.asarray(k) * jnp.sum(r * r, axis=1))
    return -np.asarray(jax.grad(energy)(jnp.asarray(X)))


# ----------------------------------------------------------------------------- the rig and light
def _rotation(omega):
    """exp([omega]_x) by Rodrigues, with the series where the angle is tiny (safe to differentiate)."""
    theta2 = omega @ omega
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    A = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    B = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2))
    K = jnp.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    return jnp.eye(3) + A * K + B * K @ K


def _rig(neutral, deltas, jaw_weights, pivot, p):
    K = deltas.shape[0]
    b, j = p[:K], p[K:]
    y = neutral + jnp.einsum("k,kvd->vd", b, deltas)
    R = _rotation(j[:3])
    jaw = (y - pivot) @ R.T + pivot + j[3:]
    return y + jaw_weights[:, None] * (jaw - y)


def rig_evaluate(neutral, deltas, jaw_weights, pivot, b, j):
    return np.asarray(_rig(neutral, deltas, jaw_weights, pivot, jnp.concatenate([b, j])))


def rig_jacobian(neutral, deltas, jaw_weights, pivot, b, j):
    Jx = jax.jacfwd(lambda p: _rig(neutral, deltas, jaw_weights, pivot, p).reshape(-1))(jnp.concatenate([b, j]))
    return np.asarray(Jx)


def sh_basis(n):
    """The 9 real spherical harmonics (l <= 2) at unit normals, Ramamoorthi and Hanrahan's order
    and constants: Y00, Y1-1 (y), Y10 (z), Y11 (x), then xy, yz, 3z^2 - 1, xz, x^2 - y^2."""
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    c0, c1 = 0.5 / np.sqrt(np.pi), np.sqrt(3 / (4 * np.pi))
    c2, c3, c4 = 0.5 * np.sqrt(15 / np.pi), 0.25 * np.sqrt(5 / np.pi), 0.25 * np.sqrt(15 / np.pi)
    return np.stack([np.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z,
                     c3 * (3 * z * z - 1), c2 * x * z, c4 * (x * x - y * y)], axis=1)


# ----------------------------------------------------------------------------- the lips' penalty
def _lip_energy(z, onset, k, delta):
    """One pair's penalty: ``s`` the signed distance of ``p`` to the triangle's plane, ``g = onset - s``,
    ``k g^3 / (6 delta)`` on the onset band ``0 < g < delta``, ``k (g^2/2 - delta g/2 + delta^2/6)`` past it."""
    p, x0, x1, x2 = z[0], z[1], z[2], z[3]
    n = jnp.cross(x1 - x0, x2 - x0)
    s = (p - x0) @ n / jnp.sqrt(n @ n)
    g = jnp.maximum(onset - s, 0.0)
    return k * jnp.where(g < delta, g ** 3 / (6 * delta), g * g / 2 - delta * g / 2 + delta * delta / 6)


def lip_forces(X, pairs, onset, stiffness, delta):
    grads = jax.vmap(jax.grad(_lip_energy), in_axes=(0, 0, None, None))(
        jnp.asarray(X)[pairs], jnp.asarray(onset), float(stiffness), float(delta))
    f = np.zeros_like(np.asarray(X, dtype=float))
    np.add.at(f, pairs, -np.asarray(grads))
    return f


def lip_hessian(X, pairs, onset, stiffness, delta):
    H = np.asarray(jax.vmap(jax.hessian(_lip_energy), in_axes=(0, 0, None, None))(
        jnp.asarray(X)[pairs], jnp.asarray(onset), float(stiffness), float(delta)))  # (P, 4, 3, 4, 3)
    n = 3 * len(X)
    dof = (3 * np.asarray(pairs)[:, :, None] + np.arange(3)).reshape(len(pairs), 12)
    out = np.zeros((n, n))
    np.add.at(out, (dof[:, :, None], dof[:, None, :]), H.reshape(len(pairs), 12, 12))
    return out
