"""Eq. 6: the quasistatic Newton solve."""

import numpy as np
import pytest
from helpers import regular_tet

from reference import anatomy, fvm, io, rig
from reference import constitutive
from reference.errors import InputError
from reference import quasistatics as qs
from reference.energy import Inputs
from reference.fvm import FleshTerm
from reference.tracks import Tracks, TrackTerm


@pytest.fixture(scope="module")
def sim(tiny):
    return qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), rig.Rig.from_model(tiny))


def free_residual(sim, res, b, j):
    q = sim.inputs(b, j)
    f = sim.problem.forces(res.X, q).reshape(-1)[sim.problem.free_dofs]
    return np.abs(f).max()


def smile_problem(sim):
    """``(q, X0)`` of a smile on the small face: its inputs and its rig warm start."""
    b, j = sim.rig.weights(AU12_L=0.8), np.zeros(6)
    return sim.inputs(b, j), sim.warm_start(b, j)


def test_rest_state_is_returned_at_once(sim):
    r = sim.rig
    res = sim.solve(r.weights(), np.zeros(6))
    assert res.converged and res.iterations == 0
    np.testing.assert_allclose(res.X, sim.anatomy.X, atol=1e-12)


@pytest.mark.parametrize("pose", ["smile", "pucker", "jaw_open"])
def test_solutions_balance_the_forces(sim, pose):
    r = sim.rig
    b, j = {"smile": (r.weights(AU12_L=1.0, AU12_R=1.0), np.zeros(6)),
            "pucker": (r.weights(AU18=1.0), np.zeros(6)),
            "jaw_open": (r.weights(AU26=1.0), np.array([0.3, 0, 0, 0, 0, 0]))}[pose]
    res = sim.solve(b, j, tol=1e-8)
    assert res.converged and res.residual <= 1e-8
    assert free_residual(sim, res, b, j) <= 1e-8  # checked independently of the solver
    np.testing.assert_allclose(res.X[sim.anatomy.constrained], sim.anatomy.constrained_positions(j), atol=1e-12)
    assert res.residuals[0] > 1e3 * res.residuals[-1]  # it did real work
    # the last steps converge quadratically (the exact Hessian near the answer)
    r_ = np.array(res.residuals)
    assert r_[-1] < 1e-3 * r_[-2] or r_[-2] < 1e-6
    # the skin follows the rig closely but not exactly: the physics has its say
    gap = np.abs(res.X[:sim.anatomy.n_skin] - r.evaluate(b, j)).max()
    assert 1e-3 < gap < 1.0


def test_elastic_fill_is_the_passive_flesh_behind_a_held_skin(sim):
    r, a = sim.rig, sim.anatomy
    rest = sim.elastic_fill(a.X[:a.n_skin], np.zeros(6))
    assert rest.converged and rest.iterations == 0 and np.allclose(rest.X, a.X, atol=1e-12)
    b, j = r.weights(AU26=1.0, AU12_L=1.0), np.array([0.3, 0, 0, 0, 0, 0])
    skin = r.evaluate(b, j)
    res, harmonic = sim.elastic_fill(skin, j), sim.harmonic_fill(skin, j)
    assert res.converged
    # the skin and the bones are where they were given; the inside balances the passive flesh alone
    assert np.array_equal(res.X[:a.n_skin], skin)
    np.testing.assert_allclose(res.X[a.constrained], a.constrained_positions(j), atol=1e-12)
    inside = np.setdiff1d(np.arange(a.n_skin, len(a.X)), a.constrained)
    passive = np.zeros(len(sim.muscles.names))
    assert len(inside) and np.abs(sim.fvm.forces(res.X, passive)[inside]).max() <= 1e-7
    # ... and is not the harmonic start: the material has its say, at a lower elastic energy
    assert np.abs(res.X - harmonic).max() > 1e-3
    assert sim.fvm.energy(res.X, passive) < sim.fvm.energy(harmonic, passive)
    # the simulation's own problem is untouched (its skin is free, its tracks pull)
    assert len(sim.problem.constrained) == len(a.constrained)


def test_activation_alone_shortens_the_muscle(sim):
    """With the targets at rest, activating the zygomaticus pulls its curve shorter."""
    a_m = sim.muscles
    m = a_m.index("zygomaticus_major_L")
    X_C = sim.anatomy.constrained_positions(np.zeros(6))
    act = np.zeros(a_m.n_muscles)
    act[m] = 1.0
    res = sim.problem.solve(Inputs(X_C, act, a_m.targets(sim.rig.weights(), np.zeros(6))))
    C = sim.anatomy.curve_points(res.X)
    o = a_m.curve_offsets
    length = np.linalg.norm(np.diff(C[o[m]:o[m + 1]], axis=0), axis=1).sum()
    assert length < 0.995 * a_m.rest_length[m]


def test_warm_start_from_last_is_faster(sim):
    r = sim.rig
    b = r.weights(AU12_L=0.8)
    first = sim.solve(b, np.zeros(6))
    again = sim.solve(b * 1.02, np.zeros(6), warm="last")
    assert again.converged and again.iterations < first.iterations


def test_forced_failure_is_reported(sim):
    r = sim.rig
    b = r.weights(AU18=1.0)
    with pytest.raises(qs.NotConvergedError, match="did not converge: max_iter reached"):
        sim.solve(b, np.zeros(6), max_iter=1)
    res = sim.solve(b, np.zeros(6), max_iter=1, raise_on_failure=False)
    assert not res.converged and res.residual > res.tol
    with pytest.raises(qs.NotConvergedError):
        res.require_converged()


def test_a_continuation_step_that_fails_is_halved(sim):
    """With Newton held to 3 steps a pucker is out of reach in one go (and in one continuation
    step); halving the failed steps walks there, to the answer of an unrestricted solve."""
    b, j = sim.rig.weights(AU18=1.0), np.zeros(6)
    sim.last = None
    ref = sim.solve(b, j)
    assert ref.iterations > 3  # so a 3-step solve from rest cannot get there directly
    sim.last = None
    res = sim.solve(b, j, max_iter=3, continuation=1, raise_on_failure=False)
    assert res.converged and "halved" in res.message, res.message
    assert np.abs(res.X - ref.X).max() < 1e-6
    # with no Newton step at all nothing is in reach: reported, with where the walk stopped
    sim.last = None
    res = sim.solve(b, j, max_iter=0, raise_on_failure=False)
    assert not res.converged and "out of reach" in res.message and "s = 0.016" in res.message
    # three Newton steps per solve, a pucker with the lips pressed: the walk creeps forward and
    # stops at its budget of steps
    sim.last = None
    res = sim.solve(sim.rig.weights(AU18=1.0, AU24=1.0), j, max_iter=3, continuation=1, raise_on_failure=False,
                    tol=1e-9)
    assert not res.converged and "used its 50 Newton steps" in res.message
    sim.last = None


def test_a_walk_from_the_last_state_that_stops_short_is_tried_again_from_rest(sim, monkeypatch):
    """The walk from the last converged state can stop short where one from rest gets there (the
    ICT face's half mouthClose after its full one): the solve then walks from rest."""
    b, j = sim.rig.weights(AU18=1.0), np.zeros(6)
    sim.last = None
    sim.solve(sim.rig.weights(AU12_L=0.5), j)  # a last state to walk from
    assert sim.last is not None
    walk, bases = sim._walk, []

    def stops_short_from_the_last_state(b_, j_, base, *args):
        bases.append(base)
        res = walk(b_, j_, base, *args)
        if base is not None:  # as if the controls were out of reach from there
            res.converged, res.message = False, "stopped at s = 0.375 (forced)"
        return res

    monkeypatch.setattr(sim, "_walk", stops_short_from_the_last_state)
    res = sim.solve(b, j, max_iter=3, continuation=1, raise_on_failure=False)
    assert res.converged and [x is None for x in bases] == [False, True]  # from the last state, then rest
    monkeypatch.undo()
    sim.last = None
    ref = sim.solve(b, j)
    assert np.abs(res.X - ref.X).max() < 1e-6  # the answer of an unrestricted solve
    # out of reach from both: the message names both walks
    res = sim.solve(b * 1.1, j, max_iter=0, raise_on_failure=False)
    assert not res.converged and "from the last state:" in res.message and res.message.count("out of reach") == 2
    sim.last = None


def test_spring_closed_form_with_a_massless_material():
    """No elastic stiffness: the free vertex goes exactly to its track target."""
    X0, tets = regular_tet(1.0)
    soft = constitutive.Material(mu10=0.0, mu01=0.0, kappa=0.0, sigma_max=0.0)
    problem = qs.QuasistaticProblem([FleshTerm(fvm.FVMMesh(X0, tets, material=soft)),
                                     TrackTerm(Tracks([0, 1], [3], 5.0, 4))], [0, 1, 2], X0)
    M = X0[3:] + [[0.1, -0.05, 0.2]]
    res = problem.solve(Inputs(X0[:3], np.zeros(0), M))
    np.testing.assert_allclose(res.X[3], M[0], atol=1e-12)
    assert res.iterations == 1  # a quadratic energy: one Newton step


def test_a_start_with_inverted_tets_converges_to_the_same_answer(sim):
    # the energy is defined through inversion, so a start that turns tets inside out is valid
    b, j = sim.rig.weights(AU12_L=0.6), np.zeros(6)
    q = sim.inputs(b, j)
    X = sim.warm_start(b, j)
    # push 30 free vertices through their neighbourhoods (each moved past the centroid of its
    # neighbours, as a skin pushed into thin flesh does): their stars turn inside out
    tets = sim.anatomy.tets
    v = sim.problem.free[::max(1, len(sim.problem.free) // 30)][:30]
    for u in v:
        ring = np.unique(tets[np.any(tets == u, axis=1)])
        centroid = X[ring[ring != u]].mean(axis=0)
        X[u] = centroid + 1.5 * (centroid - X[u])
    J = np.linalg.det(sim.fvm.deformation_gradients(X))
    assert (J <= 0).sum() > 30
    res = sim.problem.solve(q, X0=X, max_iter=200)
    assert res.converged and res.inverted == 0 and res.flattened == 0
    ref = sim.problem.solve(q, X0=sim.warm_start(b, j))
    assert np.abs(res.X - ref.X).max() < 1e-6 and res.min_J == pytest.approx(ref.min_J, rel=1e-6)


def test_non_finite_start_is_reported(sim):
    X = sim.anatomy.X.copy()
    X[sim.problem.free[3]] = np.nan
    q = sim.inputs(sim.rig.weights(), np.zeros(6))
    with pytest.raises(ValueError, match="X0: expected finite values"):
        sim.problem.solve(q, X0=X)


# ----------------------------------------------------------------------------- the same question, the same answer
_HISTORY_SCRIPT = """
import hashlib, sys
import numpy as np
from reference import anatomy, io, quasistatics as qs, rig
m = io.load_default("tiny")
r, a = rig.Rig.from_model(m), anatomy.Anatomy.from_model(m)
c = qs.default_contacts(a, m)
sim = qs.MuscleSimulation(a, r, collisions=c)
X = sim.solve(r.weights(AU24=1.0, AU12_L=0.3), np.zeros(6), tol=1e-9).X
sys.stdout.write(hashlib.sha256(np.ascontiguousarray(X).tobytes()).hexdigest())
"""


def _contact_sim(tiny):
    r, a = rig.Rig.from_model(tiny), anatomy.Anatomy.from_model(tiny)
    c = qs.default_contacts(a, tiny)
    return qs.MuscleSimulation(a, r, collisions=c)


def test_two_processes_give_the_same_bytes(tiny):
    import subprocess
    import sys

    runs = [subprocess.run([sys.executable, "-c", _HISTORY_SCRIPT], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]
    assert len(runs[0]) == 64 and runs[0] == runs[1]


def test_a_tolerance_below_the_forces_round_off_is_met_at_round_off(sim, tiny):
    # a stiff term (the skin's plate, 1000 kPa cm^3) puts the force's round-off, eps max(|H||X|),
    # above tol = 1e-13: Newton cannot settle the force below it, so the solve stops there and
    # says so instead of failing at a state as converged as the arithmetic allows
    a, r = sim.anatomy, sim.rig
    b, j = r.weights(AU12_L=0.8, AU12_R=0.8, AU26=0.4), np.array([0.08, 0.01, 0.0, 0.0, 0.0, 0.05])
    stiff = qs.MuscleSimulation(a, r, qs.SimulationOptions(skin_bending=1e3))
    res = stiff.solve(b, j, tol=1e-13, max_iter=40)
    floor = stiff.problem._force_floor
    assert res.converged and "round-off" in res.message and 1e-13 < res.residual <= floor
    assert floor < 1e-7  # a floor of round-off, not a loose tolerance
    reachable = stiff.solve(b, j, tol=1e-7)
    assert reachable.message == "converged"  # tol above the floor: the plain rule
    np.testing.assert_allclose(res.X, reachable.X, atol=1e-7)
    # without the stiff term the floor is far below a tight tol: the rule never applies
    plain = sim.solve(b, j, tol=1e-11)
    assert plain.message == "converged" and sim.problem._force_floor < 1e-11


def test_the_newton_solve_reads_in_one_screen():
    """QuasistaticProblem.solve's body (its docstring aside) stays within 50 lines, and it holds no
    contact policy: no name of pairs, updates, refreshes or stalls."""
    import ast
    import inspect
    import textwrap

    node = ast.parse(textwrap.dedent(inspect.getsource(qs.QuasistaticProblem.solve))).body[0]
    body = node.body[1:] if isinstance(node.body[0], ast.Expr) else node.body
    assert body[-1].end_lineno - body[0].lineno + 1 <= 50
    names = {n.attr if isinstance(n, ast.Attribute) else n.id for n in ast.walk(node)
             if isinstance(n, (ast.Attribute, ast.Name))}
    assert not names & {"update", "refresh", "pairing", "restore", "contact_pairs", "contact_updates", "_stalled"}


def test_a_refused_exact_matrix_is_held_off_until_the_force_falls_tenfold(sim, monkeypatch):
    """With psd=False every step asks for the exact matrix; once one is refused (here the first,
    forced) at the force r, the steps are projected until the force is below EXACT_HOLD r, and
    exact again after, to the same answer."""
    q, X0 = smile_problem(sim)
    plain = sim.problem.solve(q, X0=X0, tol=1e-9, psd=False)
    original, calls = qs.QuasistaticProblem._newton_direction, []

    def refusing_once(self, X, q_, g, project):
        r = float(np.abs(g).max())
        calls.append((r, project))
        if not project and len(calls) == 1:
            return None  # the first exact matrix refused, as a singular one would be
        return original(self, X, q_, g, project)

    monkeypatch.setattr(qs.QuasistaticProblem, "_newton_direction", refusing_once)
    res = sim.problem.solve(q, X0=X0, tol=1e-9, psd=False)
    r0 = calls[0][0]
    held = [project for r, project in calls[1:] if r > qs.EXACT_HOLD * r0]
    after = [project for r, project in calls[1:] if r <= qs.EXACT_HOLD * r0]
    assert len(held) >= 2 and all(held)  # the refused step's retry and the steps after it: projected
    assert after and not any(after)  # below a tenth of the refused force: exact again
    assert res.converged and np.abs(res.X - plain.X).max() < 1e-7


def test_a_simulation_is_built_from_a_model_one_way(tiny):
    """``from_model`` reads the model's stored anatomy and rig and adds the lips' barrier where
    the model names its lips; the options record is checked when it is made."""
    sim = qs.MuscleSimulation.from_model(tiny)
    assert sim.contacts is not None and sim.contacts.barrier is not None
    assert sim.options == qs.SimulationOptions() and sim.tracks.stiffness.max() == 20.0
    bare = qs.MuscleSimulation.from_model(tiny, options=qs.SimulationOptions(contacts=False, track_stiffness=5.0))
    assert bare.contacts is None and bare.tracks.stiffness.max() == 5.0
    near = qs.MuscleSimulation.from_model(tiny, options=qs.SimulationOptions(dhat=0.03, force=2.0))
    assert (near.contacts.barrier.dhat, near.contacts.barrier.force) == (0.03, 2.0)
    volume = {f.name for f in io.VOLUME_SCHEMA}
    surface = io.FaceModel({k: v for k, v in tiny.arrays.items() if k not in volume}, source="surface only")
    assert not surface.has_volume
    with pytest.raises(InputError, match="no volumetric part"):
        qs.MuscleSimulation.from_model(surface)
    with pytest.raises(InputError, match="SimulationOptions"):
        qs.MuscleSimulation(sim.anatomy, sim.rig, {"skin_bending": 0.3})
    for bad, field in (({"teeth": "gums"}, "teeth"), ({"dhat": 0.0}, "dhat"), ({"contacts": "yes"}, "contacts"),
                       ({"track_stiffness": -1.0}, "track_stiffness"), ({"material": 3}, "material")):
        with pytest.raises(InputError, match=f"SimulationOptions.{field}"):
            qs.SimulationOptions(**bad)


def test_a_factorisation_has_one_owner(tiny):
    """A solve keeps no factorisation of its own past its end: the one it hands to the result
    (``keep_factorisation``) belongs to the result, which frees it on ``release``."""
    sim = qs.MuscleSimulation.from_model(tiny, options=qs.SimulationOptions(contacts=False))
    b, j = sim.rig.weights(AU12_L=0.5), np.zeros(6)
    plain = sim.solve(b, j)
    assert plain.factorisation is None and sim.problem._last_solver is None
    kept = sim.solve(b, j, keep_factorisation=True)
    assert kept.factorisation is not None and sim.problem._last_solver is None
    x = kept.factorisation.solve(np.ones(len(sim.problem.free_dofs)))
    assert np.all(np.isfinite(x))
    kept.release()
    assert kept.factorisation is None and kept.hessian is None


@pytest.mark.parametrize("settings, named", [
    ({"max_iter": -1}, "max_iter"), ({"tol": np.inf}, "tol"), ({"psd": "sometimes"}, "psd"),
    ({"exact_below": 2.0}, "exact_below"), ({"exact_below": 0.0}, "exact_below"), ({"maxiter": 3}, "maxiter"),
])
def test_newton_settings_are_checked_in_one_place(sim, settings, named):
    """A solve's Newton settings are a record (NewtonOptions), checked when made, whether given as
    the record or by name; an unknown name (scipy's spelling) is refused, not ignored."""
    with pytest.raises(ValueError, match=named):
        sim.solve(np.zeros(sim.rig.n_shapes), np.zeros(6), **settings)
    if named != "maxiter":
        with pytest.raises(ValueError, match=named):
            qs.NewtonOptions(**settings)
    q = sim.inputs(sim.rig.weights(AU12_L=1.0), np.zeros(6))
    once = sim.problem.solve(q, newton=qs.NewtonOptions(max_iter=1), raise_on_failure=False)
    assert once.iterations == 1 and not once.converged  # the record's limit is the one used
    assert sim.problem.solve(q, newton=qs.NewtonOptions(max_iter=1), max_iter=3, raise_on_failure=False).iterations == 3
