"""Small meshes with known answers, for tests."""

import itertools

import numpy as np


def box_tets(n=3, size=1.0, jitter=0.0, seed=0):
    """A cube [0, size]^3 cut into n^3 cells of 6 tets each (Kuhn's subdivision).

    Returns (X (N, 3), tets (T, 4)) with positively oriented tets; ``jitter`` moves the
    interior vertices randomly by that fraction of a cell, to leave the regular grid.
    """
    g = np.linspace(0.0, size, n + 1)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    index = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    corners = np.stack(np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 3)
    tets = []
    for perm in itertools.permutations(range(3)):
        steps = np.eye(3, dtype=int)[list(perm)]
        path = [np.zeros(3, int), steps[0], steps[0] + steps[1], np.ones(3, int)]
        tets.append(np.stack([index[tuple((corners + p).T)] for p in path], axis=1))
    tets = np.concatenate(tets)
    if jitter:
        interior = np.all((X > 1e-9) & (X < size - 1e-9), axis=1)
        X[interior] += jitter * size / n * np.random.default_rng(seed).uniform(-1, 1, (interior.sum(), 3))
    D = X[tets[:, 1:]] - X[tets[:, :1]]
    neg = np.linalg.det(D) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return X, tets


def boundary_vertices(X, size=1.0):
    return np.flatnonzero(np.any((X < 1e-9) | (X > size - 1e-9), axis=1))


def regular_tet(a=1.0):
    """A regular tet of edge a, positively oriented."""
    X = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1.0]]) * a / (2 * np.sqrt(2))
    return X, np.array([[0, 1, 2, 3]])


def ict_like_npz(path, model, **changes):
    """A small file in the layout of the ICT face's npz (the fields :func:`reference.ict.load_source`
    reads), made from a model of this project: its neutral, triangles, UVs, blendshape names and
    deltas (float32, as ICT's), and its first 68 vertices as the Multi-PIE landmarks; ``changes``
    replace fields.  Returns the path."""
    fields = {"neutral": model.neutral, "triangles": model.triangles.astype(np.int32), "uv": model.uv,
              "expression_names": np.array([str(n) for n in model.blendshape_names]),
              "deltas": model.blendshape_deltas.astype(np.float32),
              "landmarks_multipie68": np.arange(68, dtype=np.int32)}
    fields.update(changes)
    np.savez(path, **fields)
    return path
