"""The face interface: both models' Jacobians, activations, and the rigid head motion."""

import numpy as np
import pytest

from reference import anatomy, face, rig
from reference import gradcheck as gc
from reference import quasistatics as qs
from reference.errors import InputError
from reference.sensitivities import Sensitivity


@pytest.fixture(scope="module")
def faces(tiny):
    r = rig.Rig.from_model(tiny)
    sim = qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), r)
    return face.BlendshapeFace(r), face.MuscleFace(sim)


def controls(r):
    w = np.zeros(r.n_controls)
    w[[r.names.index("AU12_L"), r.names.index("AU18"), r.names.index("AU1")]] = [0.7, 0.4, 0.5]
    w[r.n_shapes:] = [0.05, 0.02, -0.01, 0.01, 0.0, 0.02]
    return w


def test_blendshape_face_jacobian(faces):
    bf, _ = faces
    w = controls(bf.rig)
    res = gc.check_jacobian(lambda v: bf.evaluate(v), bf.jacobian(w), w, tol=1e-7)
    assert res.ok, str(res)
    assert len(bf.names) == bf.n_controls
    with pytest.raises(ValueError, match="controls w must have shape"):
        bf.evaluate(w[:3])


def test_muscle_face_jacobian_and_reuse(faces):
    _, mf = faces
    w = controls(mf.rig)
    J = mf.jacobian(w)
    assert J.shape == (3 * mf.sim.anatomy.n_skin, mf.n_controls)
    S = mf._sens
    np.testing.assert_array_equal(mf.jacobian(w), J)
    assert mf._sens is S  # same w: no new solve, no new factorisation
    dirs = np.random.default_rng(0).standard_normal((3, mf.n_controls)) * 0.5
    res = gc.check_jacobian(lambda v: mf.evaluate(v), J, w, tol=1e-6, directions=dirs, steps=(1e-4, 1e-5))
    assert res.ok, str(res)
    # the simulation differs from the rig, but not wildly
    gap = np.abs(mf.evaluate(w) - faces[0].evaluate(w)).max()
    assert 1e-3 < gap < 1.0


def test_muscle_face_frees_the_last_state_before_the_next_solve(tiny):
    # a fit's memory: the factors and derivatives of the last state are freed once the next
    # state's predictor is computed (at 1.47M tets they kept a fit iteration 4-5 GB above the
    # solve's peak); derivatives asked for there again are rebuilt, and equal
    r = rig.Rig.from_model(tiny)
    mf = face.MuscleFace(qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), r))
    w0 = controls(r)
    J0 = mf.jacobian(w0)
    assert J0.flags.owndata and J0.base is None  # a copy of the skin's rows, not a view of dX/dp
    first = mf._result
    assert first.factorisation is not None and first.hessian is not None
    solver = first.factorisation
    w1 = w0.copy()
    w1[r.names.index("AU12_L")] += 0.1
    mf.evaluate(w1)
    assert first.factorisation is None and first.hessian is None  # freed ...
    parts = (solver, getattr(solver, "P", None), getattr(solver, "_direct", None))
    assert all(getattr(s, "closed", True) for s in parts if s is not None)
    assert mf._result is not first and mf._result.factorisation is not None  # ... the new state's kept
    np.testing.assert_allclose(mf.jacobian(w0), J0, rtol=0, atol=1e-8 * np.abs(J0).max())  # rebuilt, equal


def test_vjp_is_the_transposed_jacobian(faces):
    """Both faces' vjp (the muscle face's by one adjoint solve) equal J^T v."""
    v = np.random.default_rng(5).standard_normal(3 * faces[0].rig.neutral.shape[0])
    for f in faces:
        w = controls(f.rig)
        assert np.abs(f.vjp(w, v) - f.jacobian(w).T @ v).max() < 1e-9 * np.abs(f.jacobian(w).T @ v).max()


def test_extra_activation_moves_the_simulated_face(faces):
    _, mf = faces
    sim = mf.sim
    w = controls(mf.rig)
    b, j = mf.split(w)
    base = sim.solve(b, j, tol=1e-9).X
    extra = np.zeros(sim.muscles.n_muscles)
    extra[sim.muscles.index("orbicularis_oris_upper")] = 0.5
    assert sim.inputs(b, j, extra).a[sim.muscles.index("orbicularis_oris_upper")] >= 0.5
    moved = sim.solve(b, j, tol=1e-9, extra_activation=extra)
    assert np.abs(moved.X - base).max() > 1e-2
    with pytest.raises(InputError, match="extra_activation"):
        Sensitivity(sim, moved, b, j)
    # nothing stays behind: the next solve without it gives the first answer
    np.testing.assert_allclose(sim.solve(b, j, tol=1e-9, warm="last").X, base, atol=1e-8)


def test_muscle_face_activations(faces):
    _, mf = faces
    w = controls(mf.rig)
    a = mf.activations(w)
    assert a.max() > 0.05  # not a vacuous check
    res = gc.check_jacobian(lambda v: mf.activations(v), mf.activations_jacobian(w), w, tol=1e-6)
    assert res.ok, str(res)


def test_rigid_transform_and_derivatives():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((20, 3)) * 5
    theta, t = np.array([0.3, -0.7, 1.2]), np.array([1.0, -2.0, 0.5])
    R = face.euler_rotation(theta)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(face.euler_rotation([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    J, R2 = face.rigid_jacobian(x, theta)
    q = np.concatenate([theta, t])
    res = gc.check_jacobian(lambda p: face.rigid_transform(x, p[:3], p[3:]), J, q, tol=1e-8)
    assert res.ok, str(res)
    res = gc.check_jacobian(lambda y: face.rigid_transform(y.reshape(-1, 3), theta, t),
                            np.kron(np.eye(len(x)), R2), x.reshape(-1), tol=1e-8)
    assert res.ok, str(res)


def test_a_failed_evaluation_carries_its_cause(faces):
    from reference.errors import FaceEvaluationError

    _, mf = faces
    fresh = qs.MuscleSimulation(mf.sim.anatomy, mf.sim.rig)  # no last state to start next to
    stuck = face.MuscleFace(fresh, max_iter=0, continuation=0)  # and no Newton step allowed
    w = controls(mf.rig)
    with pytest.raises(FaceEvaluationError, match="did not converge") as err:
        stuck.evaluate(w)
    assert err.value.cause is not None and not err.value.cause.converged
    assert err.value.cause.controls is not None and np.array_equal(err.value.cause.controls[0], mf.split(w)[0])


def test_the_muscle_face_owns_one_factorisation_and_frees_it(tiny):
    """The simulated face keeps one factorisation for its last controls (for the Jacobian and the
    next start's tangent), hands the old one back before the next solve, and frees it on
    ``release``; after that the same controls give the same surface."""
    r = rig.Rig.from_model(tiny)
    mf = face.MuscleFace(qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), r))
    w = np.zeros(mf.n_controls)
    w[:r.n_shapes] = r.weights(AU12_L=0.5, AU24=0.5)
    x = mf.evaluate(w)
    mf.jacobian(w)
    first = mf._result.factorisation  # a RefinedSolver: the last Newton factorisation, or its own
    assert first is not None and not first.closed
    w2 = w.copy()
    w2[0] += 0.05
    mf.evaluate(w2)
    assert mf._result.factorisation is not None and mf._result.factorisation is not first
    assert first.closed  # handed back before the next solve
    kept, factors = mf._result, mf._result.factorisation
    mf.release()
    assert kept.factorisation is None and factors.closed and mf._result is None
    assert np.allclose(mf.evaluate(w), x, atol=1e-8)
