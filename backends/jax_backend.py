"""A second backend in JAX, checked by the oracle: only energies and forward maps are written
here; every derivative (P, dP/dF, forces, stiffness, the rig's Jacobian, the Laplacian) comes
from ``jax.grad`` / ``jax.hessian`` / ``jax.jacfwd``, nothing hand-derived.

    python -m reference oracle check --backend backends/jax_backend.py

The formulas are the paper's (and this package's, see ``reference/constitutive.py``), written
again from their definitions: Mooney-Rivlin on the deviatoric invariants with the C2 extension
``phi(J)`` below ``j_min``, ``kappa/2 (J - 1)^2``, and Blemker and Delp's fibre curves.
"""

from __future__ import annotations

import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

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


def _key(material):
    """A hashable form of the material, for the compiled functions below."""
    return tuple(sorted(_m(material).items()))


@functools.lru_cache(maxsize=8)
def _density_fns(key):
    """The compiled (jit of vmap) density, P and dP/dF for one material: compiled once per
    material and process, whichever case asks first (a cache of code, not of answers)."""
    m = dict(key)
    psi = lambda F_, d_, a_: _psi(F_, d_, a_, m)  # noqa: E731
    zero_d = jnp.zeros(3)
    iso = lambda F_: _psi(F_, zero_d, 0.0, m)  # noqa: E731
    fib = lambda F_, d_, a_: _psi(F_, d_, a_, m) - _psi(F_, zero_d, 0.0, m)  # noqa: E731
    return {"psi": jax.jit(jax.vmap(psi)), "P": jax.jit(jax.vmap(jax.grad(psi))),
            "dP": jax.jit(jax.vmap(jax.hessian(psi))), "iso_dP": jax.jit(jax.vmap(jax.hessian(iso))),
            "fib_dP": jax.jit(jax.vmap(jax.hessian(fib)))}


def _check_fibres(d):
    """The contract's refusal: fibre directions are unit vectors or zero rows."""
    n = np.linalg.norm(np.asarray(d), axis=1)
    bad = (np.abs(n - 1.0) > 1e-6) & (n > 0)
    if bad.any():
        raise ValueError(f"fibre directions must be unit vectors or zero: {int(bad.sum())} rows are not")


def energy_density(F, d, a, material):
    _check_fibres(d)
    return np.asarray(_density_fns(_key(material))["psi"](F, d, a))


def first_piola(F, d, a, material):
    _check_fibres(d)
    return np.asarray(_density_fns(_key(material))["P"](F, d, a))


def first_piola_derivative(F, d, a, material):
    _check_fibres(d)
    return np.asarray(_density_fns(_key(material))["dP"](F, d, a))


# ----------------------------------------------------------------------------- the flesh
def _element_setup(X_rest, tets):
    D = X_rest[tets[:, 1:]] - X_rest[tets[:, :1]]  # (T, 3, 3), rows x_i - x_0
    vol = np.linalg.det(D) / 6.0
    if np.any(vol <= 0):
        raise ValueError(f"{int(np.sum(vol <= 0))} rest tets have non-positive volume (inverted or flat)")
    Dinv = np.linalg.inv(D)
    G = np.concatenate([-Dinv.sum(axis=2, keepdims=True).transpose(0, 2, 1), np.transpose(Dinv, (0, 2, 1))], axis=1)
    return G, vol  # G[t, a] = grad of the hat function of corner a


@functools.lru_cache(maxsize=8)
def _element_fns(key):
    """One element's energy as a function of its corner positions (4, 3), its shape gradients,
    volume, fibre directions and activations (the isotropic part plus every (muscle, tet) fibre
    term of the tet), and its compiled derivatives, for one material."""
    m = dict(key)
    zero_d = jnp.zeros(3)

    def energy(x, G_t, vol_t, dirs_t, acts_t, s_t):
        F = x.T @ G_t  # sum_a x_a (x) G_a
        iso = _psi(F, zero_d, 0.0, m)
        fib = jnp.sum(jax.vmap(lambda d_, a_: _psi(F, d_, a_, m) - _psi(F, zero_d, 0.0, m))(dirs_t, acts_t))
        return vol_t * (s_t * iso + fib)  # s_t: the tet's factor on its isotropic term (a skin layer)

    return {"E": jax.jit(jax.vmap(energy)), "grad": jax.jit(jax.vmap(jax.grad(energy))),
            "hessian": jax.jit(jax.vmap(jax.hessian(energy))),
            "grad_acts": jax.jit(jax.vmap(jax.jacfwd(jax.grad(energy), argnums=4)))}


def _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material):
    """The element functions and their per-element inputs: the fibre pairs of each tet padded to
    the most any tet has (zero directions pad), their activations ``acts = S @ a`` and the 0/1
    map ``S (T, width, M)`` from the muscles' activations to them."""
    G, vol = _element_setup(np.asarray(X_rest), np.asarray(tets))
    T = len(tets)
    per_tet = np.bincount(fibre_tets, minlength=T)
    width = max(int(per_tet.max()) if len(fibre_tets) else 0, 1)
    order = np.argsort(fibre_tets, kind="stable")
    slot = np.arange(len(fibre_tets)) - np.repeat(np.cumsum(per_tet) - per_tet, per_tet)
    dirs = np.zeros((T, width, 3))
    dirs[fibre_tets[order], slot] = fibre_dirs[order]
    S = np.zeros((T, width, len(a)))
    S[fibre_tets[order], slot, fibre_muscle[order]] = 1.0
    return _element_fns(_key(material)), G, vol, dirs, S @ np.asarray(a, dtype=float), S


def _factors(stiffness, T):
    return np.ones(T) if stiffness is None else np.asarray(stiffness, dtype=float)


def fvm_forces(X_rest, tets, X, fibre_tets, fibre_dirs, fibre_muscle, a, material, stiffness=None):
    fns, G, vol, dirs, acts, _ = _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material)
    grads = fns["grad"](jnp.asarray(X)[tets], G, vol, dirs, acts, _factors(stiffness, len(tets)))  # (T, 4, 3)
    f = np.zeros_like(np.asarray(X, dtype=float))
    np.add.at(f, tets, -np.asarray(grads))
    return f


def fvm_hessian(X_rest, tets, X, fibre_tets, fibre_dirs, fibre_muscle, a, material, stiffness=None):
    fns, G, vol, dirs, acts, _ = _element_energies(X_rest, tets, fibre_tets, fibre_dirs, fibre_muscle, a, material)
    H = np.asarray(fns["hessian"](jnp.asarray(X)[tets], G, vol, dirs, acts,
                                  _factors(stiffness, len(tets))))  # (T, 4, 3, 4, 3)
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


def _plate_energy(X, rest, triangles, stiffness, jaw_weights, pivot, j):
    """The skin's thin plate from its definition: ``L u`` as minus the gradient of the P1
    Dirichlet energy of the rest triangles (so no cotangent formula is written here), then
    ``D/2 sum_v |(L u)_v|^2 / A_v`` with ``A_v`` a third of the adjacent triangles' areas."""
    rest, t = jnp.asarray(rest), np.asarray(triangles)
    V = rest.shape[0]
    e1, e2 = rest[t[:, 1]] - rest[t[:, 0]], rest[t[:, 2]] - rest[t[:, 0]]
    area = 0.5 * jnp.linalg.norm(jnp.cross(e1, e2), axis=1)
    g11, g12, g22 = jnp.sum(e1 * e1, 1), jnp.sum(e1 * e2, 1), jnp.sum(e2 * e2, 1)
    gram_inv = jnp.linalg.inv(jnp.stack([jnp.stack([g11, g12], -1), jnp.stack([g12, g22], -1)], -2))  # (F, 2, 2)

    def dirichlet(u):  # 1/2 sum_t A_t |grad u|^2, grad u from the two edge differences
        du = jnp.stack([u[t[:, 1]] - u[t[:, 0]], u[t[:, 2]] - u[t[:, 0]]], axis=1)  # (F, 2, 3)
        return 0.5 * jnp.sum(area[:, None] * jnp.einsum("fad,fab,fbd->fd", du, gram_inv, du))

    lumped = jnp.zeros(V).at[t.reshape(-1)].add(jnp.repeat(area / 3.0, 3))
    R = _rotation(jnp.asarray(j)[:3])
    moved = (rest - pivot) @ R.T + pivot + jnp.asarray(j)[3:]
    ref = rest + jnp.asarray(jaw_weights)[:, None] * (moved - rest)
    u = X[:V] - ref
    Lu = -jax.grad(dirichlet)(u)
    return 0.5 * stiffness * jnp.sum(Lu * Lu / lumped[:, None])


def bending_forces(X, rest, triangles, stiffness, jaw_weights, pivot, j):
    grad = jax.jit(jax.grad(lambda x: _plate_energy(x, rest, triangles, stiffness, jaw_weights, pivot, j)))
    return -np.asarray(grad(jnp.asarray(X)))


def bending_hessian(X, rest, triangles, stiffness, jaw_weights, pivot, j):
    """The energy is one quadratic form per axis, the same for x, y and z, and zero off the
    skin: its Hessian is that of one axis (autodiff over the V skin values, the others held at
    the reference) on each axis's rows."""
    V, n = len(rest), len(X)
    X = jnp.asarray(X)

    def one_axis(u):  # the x coordinates of the skin varied, the rest of X fixed
        return _plate_energy(X.at[:V, 0].set(u), rest, triangles, stiffness, jaw_weights, pivot, j)

    H = np.asarray(jax.jit(jax.hessian(one_axis))(X[:V, 0]))  # (V, V)
    out = np.zeros((3 * n, 3 * n))
    for axis in range(3):
        rows = 3 * np.arange(V) + axis
        out[np.ix_(rows, rows)] = H
    return out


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


# ----------------------------------------------------------------------------- projected stiffness
def _clamp(H):
    """Each symmetric 9 x 9 matrix with its negative eigenvalues set to zero (a plain eigh)."""
    A = H.reshape(-1, 9, 9)
    A = 0.5 * (A + np.transpose(A, (0, 2, 1)))
    w, Q = np.linalg.eigh(A)
    return ((Q * np.maximum(w, 0.0)[:, None, :]) @ np.transpose(Q, (0, 2, 1))).reshape(H.shape)


def projected_stiffness(F, d, a, material):
    """The isotropic and the fibre parts of the autodiff ``dP/dF``, each clamped by eigh, summed."""
    fns = _density_fns(_key(material))
    iso, fib = fns["iso_dP"](F), fns["fib_dP"](F, d, a)
    return _clamp(np.asarray(iso)) + _clamp(np.asarray(fib))


# ----------------------------------------------------------------------------- the teeth proxy
def _teeth_energy(X, centre, radii, vertices, bone, pivot, stiffness, j):
    R = _rotation(jnp.asarray(j[:3])) if bone else jnp.eye(3)
    t = (pivot - R @ pivot + j[3:]) if bone else jnp.zeros(3)
    y = (X[vertices] - t) @ R  # each vertex in the bone's rest frame
    u = (y - centre) / radii
    phi = 1.0 - jnp.sum(u * u, axis=1)
    return 0.5 * stiffness * jnp.sum(jnp.maximum(phi, 0.0) ** 2)


def teeth_forces(X, centre, radii, vertices, bone, pivot, stiffness, j):
    g = jax.grad(_teeth_energy)(jnp.asarray(X), centre, radii, vertices, int(bone), pivot, float(stiffness), j)
    return -np.asarray(g)


def teeth_hessian(X, centre, radii, vertices, bone, pivot, stiffness, j):
    H = jax.hessian(_teeth_energy)(jnp.asarray(X), centre, radii, vertices, int(bone), pivot, float(stiffness), j)
    return np.asarray(H).reshape(3 * len(X), 3 * len(X))


# ----------------------------------------------------------------------------- Poisson, curves, activations
def dirichlet_solve(X, tets, fixed, values):
    """Minimise the Dirichlet energy with ``u[fixed] = values``: one dense solve on the free block."""
    L = laplacian(X, tets)
    free = np.setdiff1d(np.arange(len(X)), fixed)
    u = np.zeros((len(X), values.shape[1]))
    u[fixed] = values
    u[free] = np.linalg.solve(L[np.ix_(free, free)], -L[np.ix_(free, fixed)] @ values)
    return u


def curve_lengths(C, offsets):
    lengths = []
    for m in range(len(offsets) - 1):
        P = jnp.asarray(C[offsets[m]:offsets[m + 1]])
        lengths.append(jnp.sum(jnp.linalg.norm(P[1:] - P[:-1], axis=1)))
    return np.asarray(jnp.stack(lengths))


def activations(L, L0, L1):
    s = np.clip((L0 - L) / (L0 - L1), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


# ----------------------------------------------------------------------------- the quasistatic solve
def _problem(i):
    """Energy, gradient, sparse Hessian and d(gradient)/da of the whole problem (flesh and tracks),
    from the element energies' autodiff, as functions of the positions and the activations."""
    fns, G, vol, dirs, _, S = _element_energies(i["X_rest"], i["tets"], i["fibre_tets"], i["fibre_dirs"],
                                                i["fibre_muscle"], i["a"], i["material"])
    tets, tv, k = np.asarray(i["tets"]), np.asarray(i["track_vertices"]), np.asarray(i["track_k"])
    N, T, width = len(i["X_rest"]), dirs.shape[0], dirs.shape[1]
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(T, 12)
    e_all, g_all, h_all = fns["E"], fns["grad"], fns["hessian"]
    ga_all = fns["grad_acts"]  # d(grad)/d(slot activations)
    ones = np.ones(T)  # no skin layer in the solve's cases

    def E(X, a):
        r = X[tv] - i["track_targets"]
        flesh = float(jnp.sum(e_all(jnp.asarray(X)[tets], G, vol, dirs, S @ a, ones)))
        return flesh + 0.5 * float(np.sum(k * np.sum(r * r, 1)))

    def grad(X, a):
        g = np.zeros(3 * N)
        np.add.at(g, dof, np.asarray(g_all(jnp.asarray(X)[tets], G, vol, dirs, S @ a, ones)).reshape(T, 12))
        np.add.at(g, (3 * tv[:, None] + np.arange(3)).reshape(-1),
                  (k[:, None] * (X[tv] - i["track_targets"])).reshape(-1))
        return g

    rows, cols = np.broadcast_to(dof[:, :, None], (T, 12, 12)), np.broadcast_to(dof[:, None, :], (T, 12, 12))
    td = (3 * tv[:, None] + np.arange(3)).reshape(-1)

    def hess(X, a):
        """Sparse (assembly is bookkeeping; every entry comes from jax.hessian)."""
        He = np.asarray(h_all(jnp.asarray(X)[tets], G, vol, dirs, S @ a, ones)).reshape(-1)
        H = sp.coo_matrix((np.concatenate([He, np.repeat(k, 3)]),
                           (np.concatenate([rows.reshape(-1), td]), np.concatenate([cols.reshape(-1), td]))),
                          shape=(3 * N, 3 * N))
        return H.tocsc()

    def grad_a(X, a):
        Ge = np.asarray(ga_all(jnp.asarray(X)[tets], G, vol, dirs, S @ a, ones)).reshape(T, 12, width)
        out = np.zeros((3 * N, len(a)))
        np.add.at(out, dof, np.einsum("tew,twm->tem", Ge, S))
        return out

    free = np.setdiff1d(np.arange(N), i["fixed"])
    return E, grad, hess, grad_a, (3 * free[:, None] + np.arange(3)).reshape(-1)


def _solve(i):
    """Newton on the free positions with the autodiff Hessian (shifted until Cholesky succeeds where
    it is not positive definite), backtracking on the energy, to ``max |grad| <= 1e-11``."""
    E, grad, hess, grad_a, U = _problem(i)
    a = np.asarray(i["a"], dtype=float)
    X_rest, fixed = np.asarray(i["X_rest"], dtype=float), np.asarray(i["fixed"])
    # start from the fixed vertices' displacement extended harmonically (the backend's own solve)
    X = X_rest + dirichlet_solve(X_rest, i["tets"], fixed, np.asarray(i["X_fixed"]) - X_rest[fixed])
    for it in range(100):
        g = grad(X, a)[U]
        if np.abs(g).max() <= 1e-11:
            break
        H = hess(X, a)[U][:, U]
        shift = 0.0
        while True:  # shift the Hessian until its Newton step goes downhill
            p = -spla.spsolve((H + shift * sp.identity(len(U))).tocsc(), g)
            if np.all(np.isfinite(p)) and g @ p < 0:
                break
            shift = max(4 * shift, 1e-6 * np.abs(H.diagonal()).max())
        e0, step = E(X, a), 1.0
        while step > 1e-12:
            Y = X.copy()
            Y.reshape(-1)[U] += step * p
            if E(Y, a) <= e0 + 1e-4 * step * (g @ p):
                break
            step *= 0.5
        X = Y
    return X, a, grad, hess, grad_a, U


_MEMO = {}  # the last solve, by its inputs (dX_da and adjoint of the same case reuse it)


def _solved(i):
    key = hashlib.sha256(b"".join(np.ascontiguousarray(v).tobytes() for k, v in sorted(i.items())
                                  if k not in ("r", "material")) + repr(sorted(i["material"].items())).encode()
                         ).hexdigest()
    if key not in _MEMO:
        _MEMO.clear()
        _MEMO[key] = _solve(i)
    return _MEMO[key]


def quasistatic_solve(**i):
    return _solved(i)[0].copy()


def dX_da(**i):
    """Differentiate ``grad E(X(a), a) = 0``: ``dX_U/da = -H_UU^-1 d(grad E)_U/da``, both by autodiff."""
    X, a, grad, hess, grad_a, U = _solved(i)
    out = np.zeros((X.size, len(a)))
    out[U] = -spla.splu(hess(X, a)[U][:, U].tocsc()).solve(grad_a(X, a)[U])
    return out


def adjoint(r, **i):
    """``(dX/da)^T r`` by one adjoint solve ``H_UU lam = r_U``, then ``-lam^T d(grad E)_U/da``."""
    X, a, grad, hess, grad_a, U = _solved(i)
    lam = spla.spsolve(hess(X, a)[U][:, U].tocsc(), np.asarray(r)[U])
    return -grad_a(X, a)[U].T @ lam


# ----------------------------------------------------------------------------- the barrier contact
# IPC's barrier between patches (reference/contact.py's contract), written again: every pair of
# primitives of two patches found by brute force, its closest feature chosen as the smallest of
# the candidate distances that are valid, the distance of that feature in jnp, and every
# derivative by autodiff of the pair's energy in its 12 coordinates.
def _pp2(z, a, b):
    u = z[a] - z[b]
    return u @ u


def _pl2(z, p, e0, e1):
    u, e = z[p] - z[e0], z[e1] - z[e0]
    c = jnp.cross(u, e)
    return (c @ c) / (e @ e)


def _plane2(u, e1, e2):
    n = jnp.cross(e1, e2)
    t = u @ n
    return t * t / (n @ n)


# the features of a point-triangle pair (z = p, t0, t1, t2) and of an edge-edge pair (a0, a1, b0, b1)
_PT = [lambda z: _pp2(z, 0, 1), lambda z: _pp2(z, 0, 2), lambda z: _pp2(z, 0, 3),
       lambda z: _pl2(z, 0, 1, 2), lambda z: _pl2(z, 0, 2, 3), lambda z: _pl2(z, 0, 3, 1),
       lambda z: _plane2(z[0] - z[1], z[2] - z[1], z[3] - z[1])]
_EE = [lambda z: _pp2(z, 0, 2), lambda z: _pp2(z, 0, 3), lambda z: _pp2(z, 1, 2), lambda z: _pp2(z, 1, 3),
       lambda z: _pl2(z, 2, 0, 1), lambda z: _pl2(z, 3, 0, 1), lambda z: _pl2(z, 0, 2, 3), lambda z: _pl2(z, 1, 2, 3),
       lambda z: _plane2(z[0] - z[2], z[1] - z[0], z[3] - z[2])]


def _segment_t(p, a, b):
    e = b - a
    return np.einsum("pd,pd->p", p - a, e) / np.einsum("pd,pd->p", e, e)


def _pt_feature(z):
    """Per pair (P, 4, 3): the index into _PT of the nearest feature, and its squared distance."""
    p, t = z[:, 0], z[:, 1:]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    cand = np.full((len(z), 7), np.inf)
    for k in range(3):
        cand[:, k] = np.sum((p - t[:, k]) ** 2, 1)
        a, b = t[:, k], t[:, (k + 1) % 3]
        s = _segment_t(p, a, b)
        r = p - a - s[:, None] * (b - a)
        cand[:, 3 + k] = np.where((s > 0) & (s < 1), np.sum(r * r, 1), np.inf)
    # inside: the projection is on the inner side of all three edges
    inside = np.ones(len(z), bool)
    for k in range(3):
        a, b = t[:, k], t[:, (k + 1) % 3]
        inside &= np.einsum("pd,pd->p", np.cross(b - a, p - a), n) >= 0
    cand[:, 6] = np.where(inside, np.einsum("pd,pd->p", p - t[:, 0], n) ** 2 / np.sum(n * n, 1), np.inf)
    k = np.argmin(cand, 1)
    return k, cand[np.arange(len(z)), k]


def _ee_feature(z):
    a0, a1, b0, b1 = z[:, 0], z[:, 1], z[:, 2], z[:, 3]
    cand = np.full((len(z), 9), np.inf)
    for k, (x, y) in enumerate(((a0, b0), (a0, b1), (a1, b0), (a1, b1))):
        cand[:, k] = np.sum((x - y) ** 2, 1)
    for k, (p, e0, e1) in enumerate(((b0, a0, a1), (b1, a0, a1), (a0, b0, b1), (a1, b0, b1))):
        s = _segment_t(p, e0, e1)
        r = p - e0 - s[:, None] * (e1 - e0)
        cand[:, 4 + k] = np.where((s > 0) & (s < 1), np.sum(r * r, 1), np.inf)
    ea, eb, w = a1 - a0, b1 - b0, a0 - b0
    A, B, C = np.sum(ea * ea, 1), np.sum(ea * eb, 1), np.sum(eb * eb, 1)
    D, E = np.sum(ea * w, 1), np.sum(eb * w, 1)
    den = A * C - B * B
    ok = den > 1e-20 * A * C
    sa = np.where(ok, (B * E - C * D) / np.where(ok, den, 1), -1)
    sb = np.where(ok, (A * E - B * D) / np.where(ok, den, 1), -1)
    n = np.cross(ea, eb)
    line = np.einsum("pd,pd->p", w, n) ** 2 / np.where(ok, np.sum(n * n, 1), 1)
    cand[:, 8] = np.where(ok & (sa > 0) & (sa < 1) & (sb > 0) & (sb < 1), line, np.inf)
    k = np.argmin(cand, 1)
    return k, cand[np.arange(len(z)), k]


def _barrier_fn(s, s_hat):
    return jnp.where(s < s_hat, -(s - s_hat) ** 2 * jnp.log(s / s_hat), 0.0)


@jax.jit
def _kappa(dhat, force):
    """Per pair, the stiffness that makes it push with ``force`` at half its activation distance
    ``dhat`` (P,): ``force / |d(b(d^2))/dd|`` there, the slope by autodiff."""
    slope = jax.vmap(jax.grad(lambda d, h: _barrier_fn(d * d, h * h)))(dhat / 2.0, dhat)
    return force / jnp.abs(slope)


def _mollifier(x, eps):
    return jnp.where(x < eps, (2.0 - x / eps) * x / eps, 1.0)


def _pair_energy(kind, feature):
    forms = _PT if kind == "pt" else _EE

    def energy(z, s_hat, kappa, eps):
        s = forms[feature](z)
        e = kappa * _barrier_fn(s, s_hat)
        if kind == "ee":
            c = jnp.cross(z[1] - z[0], z[3] - z[2])
            e = e * _mollifier(c @ c, eps)
        return e
    return energy


@functools.lru_cache(maxsize=None)
def _pair_fns(kind, feature):
    """Energy, gradient and Hessian of one kind of pair, batched, in one compiled function (one
    compilation per feature: the compilations are most of this backend's time on small cases)."""
    e = _pair_energy(kind, feature)

    def all_three(*args):
        return e(*args), jax.grad(e)(*args), jax.hessian(e)(*args)

    return jax.jit(jax.vmap(all_three))


def _surface(i):
    """The collision surface: vertices at X (flesh, then obstacles at the jaw), triangles, each
    vertex's patch and whether it is an obstacle, and the surface at rest."""
    X, rest = np.asarray(i["X"], float), np.asarray(i["rest"], float)
    tri = np.asarray(i["triangles"], np.int64)
    flesh = np.unique(tri)
    local = np.full(len(X), -1)
    local[flesh] = np.arange(len(flesh))
    P = np.asarray(i["obstacle_points"], float)
    R = np.asarray(_rotation(jnp.asarray(i["j"][:3], dtype=float)))
    pivot = np.asarray(i["pivot"], float)
    moved = (P - pivot) @ R.T + pivot + np.asarray(i["j"][3:], float)
    bone = np.asarray(i["obstacle_bone"])
    Pj = np.where(bone[:, None] == 1, moved, P)
    nf = len(flesh)
    F = np.vstack([local[tri], np.asarray(i["obstacle_triangles"], np.int64) + nf])
    vpatch = np.zeros(nf + len(P), np.int64)
    vpatch[local[tri].reshape(-1)] = np.repeat(np.asarray(i["patch"]), 3)
    offset = int(np.max(i["patch"])) + 1
    vpatch[(np.asarray(i["obstacle_triangles"]) + nf).reshape(-1)] = np.repeat(np.asarray(i["obstacle_patch"]) + offset, 3)
    obstacle = np.arange(nf + len(P)) >= nf
    return flesh, np.vstack([X[flesh], Pj]), np.vstack([rest[flesh], P]), F, vpatch, obstacle


def _edges(F):
    e = np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), 1)
    return np.unique(e, axis=0)


def _active_pairs(V, V0, F, vpatch, obstacle, dhat, rest_fraction):
    """Every point-triangle and edge-edge pair of two patches (not both obstacles) within its
    activation distance: ``[(kind, stencil (P, 4), feature (P,), s_hat (P,))]``."""
    from scipy.spatial import cKDTree

    out = []
    E = _edges(F)
    # candidates: bounding spheres within dhat (a k-d tree; the pairs' features decide the rest)
    c = V[F].mean(1)
    r = np.linalg.norm(V[F] - c[:, None], axis=2).max()
    pairs = cKDTree(V).query_ball_tree(cKDTree(c), r + dhat)
    v = np.repeat(np.arange(len(V)), [len(p) for p in pairs])
    f = np.concatenate([np.asarray(p, np.int64) for p in pairs]) if len(v) else np.zeros(0, np.int64)
    keep = (vpatch[v] != vpatch[F[f, 0]]) & ~(obstacle[v] & obstacle[F[f, 0]])
    pt = np.column_stack([v[keep], F[f[keep]]])
    m = V[E].mean(1)
    half = 0.5 * np.linalg.norm(V[E[:, 1]] - V[E[:, 0]], axis=1).max()
    ab = cKDTree(m).query_pairs(2 * half + dhat, output_type="ndarray")
    a, b = ab[:, 0], ab[:, 1]
    keep = (vpatch[E[a, 0]] != vpatch[E[b, 0]]) & ~(obstacle[E[a, 0]] & obstacle[E[b, 0]])
    ee = np.column_stack([E[a[keep]], E[b[keep]]])
    for kind, st, feature in (("pt", pt, _pt_feature), ("ee", ee, _ee_feature)):
        k, s = feature(V[st])
        _, s0 = feature(V0[st])
        s_hat = np.minimum(dhat * dhat, rest_fraction ** 2 * s0)
        on = s < s_hat
        out.append((kind, st[on], k[on], s_hat[on]))
    return out


def _barrier_parts(i, V, derivatives=2):
    """Energy, surface gradient (3V,) and surface Hessian (3V, 3V) dense of the barrier at V."""
    flesh, _, V0, F, vpatch, obstacle = _surface(i)
    dhat, force, rf = float(i["dhat"]), float(i["force"]), float(i["rest_fraction"])
    e, g = 0.0, np.zeros(V.size)
    rows_, cols_, vals_ = [], [], []
    for kind, st, feature, s_hat in _active_pairs(V, V0, F, vpatch, obstacle, dhat, rf):
        for k in np.unique(feature):
            rows = feature == k
            n = int(rows.sum())
            pad = max(8, 1 << (n - 1).bit_length()) - n  # batch sizes in powers of two: few compilations
            za = V0[st[rows]]
            eps = 1e-3 * np.sum((za[:, 1] - za[:, 0]) ** 2, 1) * np.sum((za[:, 3] - za[:, 2]) ** 2, 1)
            args = [np.concatenate([x, np.repeat(x[:1], pad, axis=0)]) for x in (V[st[rows]], s_hat[rows], eps)]
            kap = np.asarray(_kappa(np.sqrt(args[1]), force))
            pe, pg, ph = (np.asarray(y)[:n] for y in _pair_fns(kind, int(k))(args[0], args[1], kap, args[2]))
            e += float(np.sum(pe))
            if derivatives == 0:
                continue
            dof = (3 * st[rows][:, :, None] + np.arange(3)).reshape(-1, 12)
            np.add.at(g, dof, pg.reshape(-1, 12))
            if derivatives > 1:
                h = ph.reshape(-1, 12, 12)
                rows_.append(np.broadcast_to(dof[:, :, None], h.shape).reshape(-1))
                cols_.append(np.broadcast_to(dof[:, None, :], h.shape).reshape(-1))
                vals_.append(h.reshape(-1))
    H = None
    if derivatives > 1:  # sparse: the surface's pairs touch few of its coordinates
        cat = (lambda x: np.concatenate(x) if x else np.zeros(0))
        H = sp.csr_matrix((cat(vals_), (cat(rows_).astype(np.int64), cat(cols_).astype(np.int64))),
                          shape=(V.size, V.size))
    return flesh, e, g, H


def _on_flesh(i, flesh, g, H=None):
    N = len(i["X"]) if "X" in i else len(i["rest"])
    n = 3 * len(flesh)
    dof = (3 * flesh[:, None] + np.arange(3)).reshape(-1)
    f = np.zeros(3 * N)
    f[dof] = g[:n]
    if H is None:
        return f
    P = sp.csr_matrix((np.ones(n), (dof, np.arange(n))), shape=(3 * N, n))
    return f, (P @ H[:n, :n] @ P.T).tocsr()


def barrier_energy(**i):
    _, V, *_ = _surface(i)
    return np.array([_barrier_parts(i, V, 1)[1]])


def barrier_forces(**i):
    _, V, *_ = _surface(i)
    flesh, _, g, _ = _barrier_parts(i, V, 1)
    return -_on_flesh(i, flesh, g).reshape(-1, 3)


def barrier_hessian(**i):
    _, V, *_ = _surface(i)
    flesh, _, g, H = _barrier_parts(i, V, 2)
    return _on_flesh(i, flesh, g, H)[1].toarray()


# ----------------------------------------------------------------------------- the face's solve with contact
def _ipc_step(i, V0, V1):
    """The collision-free fraction of the straight step V0 -> V1 of the surface (IPC Toolkit's
    continuous collision detection; patches never against themselves, obstacles never each other)."""
    import ipctk

    flesh, _, Vr, F, vpatch, obstacle = _surface({**i, "X": i["rest"]})
    mesh = ipctk.CollisionMesh(np.asfortranarray(Vr), np.asfortranarray(_edges(F), dtype=np.int32),
                               np.asfortranarray(F, dtype=np.int32))
    mesh.can_collide = (ipctk.make_vertex_patches_filter(vpatch.astype(np.int32))
                        & ipctk.make_static_obstacle_filter(len(flesh)))
    return float(ipctk.compute_collision_free_stepsize(mesh, np.asfortranarray(V0), np.asfortranarray(V1)))


def _face(i):
    """Newton from X_start on flesh + tracks + barrier, each step first cut to its collision-free
    fraction, then backtracked on the energy; the shifted Hessian as in _solve."""
    E, grad, hess, grad_a, U = _problem(i)
    a = np.asarray(i["a"], dtype=float)
    X = np.array(i["X_start"], dtype=float)
    X[np.asarray(i["fixed"])] = i["X_fixed"]
    flesh = np.unique(np.asarray(i["triangles"]))

    def parts(X, derivatives):
        _, V, *_ = _surface({**i, "X": X})
        _, e, g, H = _barrier_parts({**i, "X": X}, V, derivatives)
        return (e, _on_flesh({**i, "X": X}, flesh, g, H) if derivatives > 1 else _on_flesh({**i, "X": X}, flesh, g))

    def total_E(X):
        _, V, *_ = _surface({**i, "X": X})
        return E(X, a) + _barrier_parts({**i, "X": X}, V, 0)[1]

    for it in range(100):
        _, gb = parts(X, 1)
        g = (grad(X, a) + gb)[U]
        if _DEBUG:
            print(f"newton {it}: max|g| {np.abs(g).max():.3e} E {total_E(X):.10e}")
        if np.abs(g).max() <= 1e-11:
            break
        _, (_, Hb) = parts(X, 2)
        H = (hess(X, a) + Hb).tocsc()[U][:, U]
        shift = 0.0
        while True:
            p = -spla.spsolve((H + shift * sp.identity(len(U))).tocsc(), g)
            if np.all(np.isfinite(p)) and g @ p < 0:
                break
            shift = max(4 * shift, 1e-6 * np.abs(H.diagonal()).max())
        step_X = np.zeros_like(X)
        step_X.reshape(-1)[U] = p
        _, V0, *_ = _surface({**i, "X": X})
        _, V1, *_ = _surface({**i, "X": X + step_X})
        step = min(1.0, _ipc_step(i, V0, V1))
        e0 = total_E(X)
        while step > 1e-12:
            Y = X + step * step_X
            e1 = total_E(Y)
            if np.isfinite(e1) and e1 <= e0 + 1e-4 * step * (g @ p):
                break
            step *= 0.5
        X = Y
    _, (_, Hb) = parts(X, 2)
    return X, a, grad_a, U, (hess(X, a) + Hb).tocsc()


_FACE = {}
_DEBUG = False


def _face_solved(i):
    key = hashlib.sha256(b"".join(np.ascontiguousarray(v).tobytes() for k, v in sorted(i.items())
                                  if k != "material") + repr(sorted(i["material"].items())).encode()).hexdigest()
    if key not in _FACE:
        _FACE.clear()
        _FACE[key] = _face(i)
    return _FACE[key]


def face_solve(**i):
    return _face_solved(i)[0].copy()


def face_dX_da(**i):
    X, a, grad_a, U, H = _face_solved(i)
    out = np.zeros((X.size, len(a)))
    out[U] = -spla.splu(H[U][:, U].tocsc()).solve(grad_a(X, a)[U])
    return out
