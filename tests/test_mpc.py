"""The receding-horizon controller: exact tracking, clearance constraints, one build, warm starts."""

import numpy as np

from needle_opt.needle import Needle
import pytest

from mpc import Controller, LookAheadController, MPCWeights, RecedingHorizonController
from needle_opt import Box, OptionsError, Path, Pose, Scene, Sphere, dbs_scene
from needle_opt.estimation import EKFOptions, NeedleEKF
from needle_opt.loop.plant import PlantOptions
from needle_opt.reference_paths import dbs_path
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate

from .test_sim import NOISELESS, _arc_path, _open, _open_scene

ENTRY = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def free_mpc():
    return RecedingHorizonController()


def test_mpc_tracks_a_constant_curvature_arc_exactly_without_noise(free_mpc):
    path = _arc_path(curvature=0.03)
    trial = simulate(*_open(path), free_mpc, NOISELESS, rng=np.random.default_rng(0))
    m = trial.metrics
    assert m.reached and m.fallbacks == 0
    assert m.max_error < 0.05
    assert m.final_error < 0.05


def _bend_scene(path_clearance: float):
    """A path that bends around a sphere lying inside the bend, ``path_clearance`` mm from the needle."""
    path = Path.from_triplets(ENTRY, [(0.0, 1.0, 0.0)] * 25 + [(0.0, 1.0, 0.035)] * 25 + [(0.0, 1.0, 0.0)] * 10)
    near = path.point_at(37.0)
    center = near.position + near.bending_direction * (5.0 + 0.5 + path_clearance)
    scene = Scene(
        workspace=Box([-20.0, -80.0, -80.0], [120.0, 80.0, 80.0]),
        obstacles=(Sphere(center, 5.0),),
        entry_zone=Sphere([0.0, 0.0, 0.0], 3.0),
        target=path.end.position,
    )
    return scene, path


# The needle enters 1 mm off the plan and 3 deg towards the inside of the bend; the imager is
# nearly exact (0.1 mm), so the difference between the controllers is the control law.
DISTURBED = SimConfig(
    plant=PlantOptions(model="ideal"),
    sensor=SensorOptions(noise=0.1),
    initial_position_sigma=0.0,
    initial_heading_sigma=0.0,
    initial_roll_sigma=0.0,
    entry_offset=(0.0, 1.0, 0.0, 0.0, 0.0, 0.05),
    matched_filter=False,
    ekf=EKFOptions(measurement_sigma=0.1, initial_position_sigma=2.0, initial_heading_sigma=0.1),
)


def test_mpc_keeps_clearance_where_the_lookahead_law_cuts_the_corner():
    scene, path = _bend_scene(path_clearance=0.8)
    margin = 0.5
    cutter = simulate(scene, path, LookAheadController(lookahead=9.0, feedforward=False), DISTURBED, rng=np.random.default_rng(0))
    lookdown = simulate(scene, path, LookAheadController(lookahead=0.0), DISTURBED, rng=np.random.default_rng(0))
    mpc = RecedingHorizonController(scene=scene, clearance_margin=margin)
    guarded = simulate(scene, path, mpc, DISTURBED, rng=np.random.default_rng(0))
    assert cutter.metrics.min_clearance < margin  # Alg. 2 aims at the chord inside the bend
    assert lookdown.metrics.min_clearance < margin  # the under-damped look-down law overshoots
    assert guarded.metrics.min_clearance >= margin - 0.02
    assert not guarded.metrics.collided and guarded.metrics.reached


def test_mpc_holds_its_margin_even_where_the_plan_is_closer():
    # the plan passes 0.3 mm from the sphere; the MPC must leave it to keep its 0.6 mm margin
    scene, path = _bend_scene(path_clearance=0.3)
    mpc = RecedingHorizonController(scene=scene, clearance_margin=0.6)
    trial = simulate(scene, path, mpc, DISTURBED, rng=np.random.default_rng(0))
    follower = simulate(scene, path, LookAheadController(), DISTURBED, rng=np.random.default_rng(0))
    assert follower.metrics.min_clearance < 0.4
    assert trial.metrics.min_clearance >= 0.6 - 0.03
    assert trial.metrics.final_error < 1.0


@pytest.mark.slow
def test_problem_is_built_once_and_warm_started():
    scene, path = dbs_scene(), dbs_path("A")
    mpc = RecedingHorizonController(scene=scene, needle=Needle())  # a given needle: built here, once
    builds = RecedingHorizonController.builds
    iterations = []
    original = mpc.step

    def counting_step(estimate, inserted):
        command = original(estimate, inserted)
        iterations.append(mpc.last_iterations)
        return command

    mpc.step = counting_step
    trial = simulate(scene, path, mpc, rng=np.random.default_rng(3))
    assert RecedingHorizonController.builds == builds  # no rebuild inside the loop
    assert mpc.solves == trial.metrics.steps
    assert np.median(iterations[5:]) <= 4  # shifted warm starts converge in a few SQP iterations
    simulate(scene, dbs_path("B"), mpc, rng=np.random.default_rng(4))
    assert RecedingHorizonController.builds == builds  # nor between trials


def test_failed_solves_fall_back_to_the_shifted_plan_and_are_counted():
    mpc = RecedingHorizonController(max_iterations=3)  # too few for some of the solves
    config = SimConfig(plant=PlantOptions(model="ideal"))
    trial = simulate(*_open(_arc_path()), mpc, config, rng=np.random.default_rng(1))
    assert trial.metrics.fallbacks > 0
    assert trial.metrics.fallbacks == mpc.fallbacks
    assert trial.metrics.stop_reason == "reached depth"


@pytest.mark.slow
def test_ipopt_and_sqpmethod_agree():
    path = dbs_path("A")
    estimate = NeedleEKF(Pose(path.pose(10).position + [0.0, 0.8, -0.5], path.pose(10).quaternion)).estimate
    commands = []
    for solver in ("sqpmethod", "ipopt"):
        mpc = RecedingHorizonController(scene=dbs_scene(), solver=solver)
        mpc.reset(path)
        commands.append(mpc.step(estimate, 10.0))
    a, b = commands
    assert a.status == b.status == "ok"
    assert a.curvature == pytest.approx(b.curvature, abs=1e-5)
    assert a.theta == pytest.approx(b.theta, abs=1e-3)


@pytest.mark.slow
def test_nominal_mpc_meets_the_accuracy_targets_on_the_reference_paths():
    scene = dbs_scene()
    mpc = RecedingHorizonController(scene=scene)
    for name in ("A", "B"):
        metrics = [simulate(scene, dbs_path(name), mpc, rng=np.random.default_rng([2, ord(name), s])).metrics for s in range(4)]
        assert np.mean([m.mean_error for m in metrics]) < 1.0
        assert np.mean([m.final_error for m in metrics]) < 1.0
        assert not any(m.collided for m in metrics)


def test_mpc_protocol_lost_estimate_and_bad_options():
    from needle_opt.estimation import PoseEstimate

    mpc = RecedingHorizonController(horizon=3, lost_position_sigma=2.0)
    assert isinstance(mpc, Controller)
    mpc.reset(_arc_path())
    lost = PoseEstimate(ENTRY.position, ENTRY.quaternion, covariance=np.eye(6) * 9.0)
    assert mpc.step(lost, 0.0).status == "lost"
    for kwargs, field in [
        ({"horizon": 0}, "horizon"),
        ({"solver": "magic"}, "solver"),
        ({"step_length": -1.0}, "step_length"),
        ({"weights": MPCWeights(heading=1.0), "clearance_margin": -1.0}, "clearance_margin"),
        ({"scene": "dbs"}, "scene"),
    ]:
        with pytest.raises(OptionsError, match=field):
            RecedingHorizonController(**kwargs)
    with pytest.raises(OptionsError, match="weights.position"):
        MPCWeights(position=-1.0)


def _problem_functions(controller):
    """The solver's NLP (x, p) -> (f, g) and its derivative functions, and a random point."""
    solver = controller._solver
    nlp = solver.oracle()
    rng = np.random.default_rng(5)
    x = rng.normal(scale=0.5, size=nlp.size1_in(0))
    p = np.concatenate([[10.0, -3.0, 40.0], np.eye(3).ravel(), rng.normal(scale=0.3, size=nlp.size1_in(1) - 12)])
    return solver, nlp, x, p


@pytest.mark.parametrize("scene", [None, "dbs"])
def test_reverse_constraint_jacobian_is_the_forward_one(scene):
    """The solver's constraint Jacobian (one reverse sweep per row) against CasADi's forward-mode
    Jacobian of the same constraints and against central differences of them."""
    import casadi as ca

    controller = RecedingHorizonController(scene=dbs_scene() if scene else None, needle=Needle())
    solver, nlp, x, p = _problem_functions(controller)
    xs, ps = nlp.sx_in()
    g = nlp.call([xs, ps])[1]
    forward = ca.Function("forward", [xs, ps], [ca.jacobian(g, xs)])
    f_val, grad_f, g_val, jac_g = solver.get_function("nlp_jac_fg")(x, p)
    reference = forward(x, p)
    assert jac_g.sparsity() == reference.sparsity()
    np.testing.assert_allclose(np.array(jac_g), np.array(reference), rtol=1e-12, atol=1e-12)
    h = 1e-6
    columns = [(np.array(nlp(x + h * e, p)[1]) - np.array(nlp(x - h * e, p)[1])).ravel() / (2 * h) for e in np.eye(x.size)]
    np.testing.assert_allclose(np.array(jac_g), np.column_stack(columns), rtol=1e-5, atol=1e-5)
    f_ref, g_ref = nlp(x, p)
    assert float(f_val) == float(f_ref) and np.array_equal(np.array(g_val), np.array(g_ref))


def test_gauss_newton_hessian_is_symmetric_and_convex():
    """The mirrored upper triangle of 2 J^T J: exactly symmetric, positive semi-definite, and the
    exact Hessian of the cost along the slack variables (whose residuals are linear)."""
    controller = RecedingHorizonController(scene=dbs_scene(), needle=Needle())
    solver, nlp, x, p = _problem_functions(controller)
    lam_g = np.zeros(nlp.size1_out(1))
    hessian = np.array(solver.get_function("nlp_hess_l")(x, p, 1.0, lam_g))
    assert np.array_equal(hessian, hessian.T)
    assert np.min(np.linalg.eigvalsh(hessian)) > -1e-9 * np.max(np.abs(hessian))
    n = controller.horizon
    np.testing.assert_allclose(np.diag(hessian)[2 * n :], 2.0 * controller.weights.slack, rtol=1e-12)


def test_bound_solver_calls_give_the_dictionary_calls_solutions():
    """A controller steps through numpy buffers bound to the solver once; the same solver called
    with a dictionary of arguments gives the same numbers, and the controller pickles (the
    binding is rebuilt)."""
    import pickle

    scene, path = dbs_scene(), dbs_path("A")
    controller = RecedingHorizonController(scene=scene, needle=Needle())
    original = controller._solver
    trial = simulate(scene, path, controller, rng=np.random.default_rng(2))
    bound = controller._bound
    assert bound is not None and controller.solves == trial.metrics.steps
    arguments = {name: value.copy() for name, value in bound.inputs.items()}
    last = {name: value.copy() for name, value in bound.outputs.items()}
    again = original(**arguments)
    for name in ("x", "g", "lam_x", "lam_g"):
        assert np.array_equal(np.array(again[name]).ravel(), last[name]), name
    clone = pickle.loads(pickle.dumps(controller))
    assert clone._bound is None
    a = simulate(scene, path, controller, rng=np.random.default_rng(3))
    b = simulate(scene, path, clone, rng=np.random.default_rng(3))
    assert np.array_equal(a.commands, b.commands) and a.command_status == b.command_status


def test_reference_table_is_the_paths_geometry():
    """The controller's per-reset table gives Path.nearest's arc length and Path.frames_at's points
    and tangents (to rounding) at estimates around the path, beyond its end included."""
    from mpc.receding import _ReferenceTable
    from needle_opt.model.rotations import quat_to_matrix

    controller = RecedingHorizonController(needle=Needle())
    controller.reset(dbs_path("B"))
    path = controller._path
    table = _ReferenceTable(path)
    rng = np.random.default_rng(11)
    for s in rng.uniform(-2.0, path.length + 3.0, 40):
        point = path.point_at(s).position + rng.normal(scale=1.5, size=3)
        s0 = table.nearest_arc_length(point)
        assert abs(s0 - path.nearest(point).arc_length) < 1e-9
        depth = s0 + np.arange(1, 11, dtype=float)
        points, tangents = table.frames_at(depth)
        ref_points, ref_quats, _ = path.frames_at(depth)
        np.testing.assert_allclose(points, ref_points, rtol=0, atol=1e-12)
        np.testing.assert_allclose(tangents, quat_to_matrix(ref_quats)[:, :, 0], rtol=0, atol=1e-12)
    refs = controller._reference(path.end.position)
    np.testing.assert_allclose(refs[0][-1], path.end.position + 10.0 * path.end.tangent, atol=1e-9)  # straight on past the end
