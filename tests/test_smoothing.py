"""CasADi smoothing against known answers, independent replay, and its failure modes."""

import math

import numpy as np
import pytest

from needle_opt import Box, Needle, OptionsError, Path, Plan, Pose, ScenarioError, Scene, Sphere, dbs_scene, get_triplet, load_scene, move
from needle_opt.smoothing import Smoother, SmoothingOptions, arc_seed, smooth, smoother_for, straight_seed
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner


def _replay_check(scene, result, options, target=None):
    """Independent: replay with move(), exact clearance every 0.05 mm, curvature, end at the target."""
    target = scene.target if target is None else target
    pose = result.entry
    need = 0.5 + options.clearance_margin  # Needle().radius
    for theta, length, curvature in result.triplets:
        assert curvature <= result.plan.needle.max_curvature * (1 + 1e-9)
        arc = Path.from_triplets(pose, [(theta, length, curvature)]).interpolate(0.05)
        assert scene.clearance(arc.positions).min() >= need - 1e-9
        pose = move(pose, theta, length, curvature)
    assert np.linalg.norm(pose.position - target) < 1e-6
    assert bool(scene.in_entry_zone(result.entry.position, tolerance=1e-9))


@pytest.mark.slow
def test_single_arc_is_the_optimum_without_obstacles():
    """Point-like entry with a fixed heading and no obstacles: the zero-variation plan is the one arc."""
    heading = np.array([1.0, 0.0, 0.35]) / np.linalg.norm([1.0, 0.0, 0.35])
    entry = Pose.looking_along([0, 0, 0], heading)
    target = move(entry, 0.7, 60.0, 0.012).position  # reachable by one arc of kappa = 0.012 < 1/25
    scene = Scene(Box([-10, -60, -60], [90, 60, 60]), (), Sphere([0, 0, 0], 0.01), target)
    options = SmoothingOptions(entry_direction=heading, entry_cone=1e-4, weight_length=1e-3, weight_clearance=0.0)
    result = smooth(straight_seed(scene), scene, options)
    assert result.success, result.message
    expected = get_triplet(entry, target)
    np.testing.assert_allclose(np.linalg.norm(result.controls, axis=1), expected.curvature, rtol=5e-3)
    assert result.length == pytest.approx(expected.length, rel=1e-3)
    # (the straight seed violates the entry heading, so its objective is no benchmark here)
    _replay_check(scene, result, options)


def test_sphere_blocking_the_straight_line():
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (Sphere([35, 0, 0], 6.0, name="ball"),), Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0])
    plan = RRTPlanner(scene, RRTOptions()).plan(np.random.default_rng(0))
    options = SmoothingOptions()
    result = smooth(plan.path, scene, options)
    assert result.success, result.message
    assert result.status == "Solve_Succeeded"  # IPOPT's KKT error is below its tolerance
    assert result.constraint_violation < 1e-8
    assert result.objective["smoothed"] < result.objective["seed"]
    assert result.min_clearance >= options.clearance_margin - 1e-9
    assert result.max_curvature <= result.plan.needle.max_curvature
    _replay_check(scene, result, options)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.slow
def test_rrt_seeds_on_the_dbs_scene(seed):
    scene = dbs_scene()
    plan = RRTPlanner(scene).plan(np.random.default_rng(seed))
    options = SmoothingOptions()
    result = smooth(plan.path, scene, options)
    assert result.success, result.message
    _replay_check(scene, result, options)
    # smoothing shortens the insertion and pushes it away from structures
    assert result.length <= plan.verification.length + 1e-6
    assert result.min_clearance >= plan.verification.min_clearance - 1e-6


@pytest.mark.slow
def test_the_nlp_is_built_once_and_reused():
    scene = dbs_scene()
    planner = RRTPlanner(scene)
    seeds = [planner.plan(np.random.default_rng(s)).path for s in (10, 11, 12)]
    smooth(seeds[0], scene)
    builds = Smoother.builds
    for path in seeds[1:]:
        smooth(path, scene)
    assert Smoother.builds == builds


@pytest.mark.slow
def test_same_seed_same_result():
    scene = dbs_scene()
    path = RRTPlanner(scene).plan(np.random.default_rng(5)).path
    a, b = smooth(path, scene), smooth(path, scene)
    np.testing.assert_array_equal(a.controls, b.controls)
    assert a.triplets == b.triplets


def test_unreachable_target_returns_failure_with_the_seed():
    # entry heading pinned along +x, target 8 mm to the side: needs curvature far above 1/25
    scene = Scene(Box([-10, -40, -40], [60, 40, 40]), (), Sphere([0, 0, 0], 0.01), [4.0, 8.0, 0.0])
    options = SmoothingOptions(entry_direction=[1.0, 0.0, 0.0], entry_cone=1e-3, max_iterations=100)
    seed = straight_seed(scene)
    result = smooth(seed, scene, options)
    assert not result.success
    assert "solver did not converge" in result.message or "verification" in result.message
    assert "fallback" in result.message
    np.testing.assert_allclose(result.path.positions, seed.positions, atol=1e-9)  # the seed comes back
    assert result.plan.triplets == Plan.from_path(seed, Needle(), scene).triplets


def test_target_inside_an_obstacle_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="inside obstacle"):
        dbs_scene().with_target([62.0, -9.0, -13.0])


def test_arc_seed_reaches_the_target():
    scene = dbs_scene()
    seed = arc_seed(scene)
    assert np.linalg.norm(seed.positions[-1] - scene.target) < 1e-9
    assert np.ptp(seed.curvatures) < 1e-9  # one constant-curvature arc


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(segment_length=-1.0), "segment_length"),
        (dict(target_tolerance=0.0), "target_tolerance"),
        (dict(weight_length=-1.0), "weight_length"),
        (dict(intermediate_points=-1), "intermediate_points"),
        (dict(solver="snopt"), "solver"),
        (dict(max_iterations=0), "max_iterations"),
        (dict(entry_direction=None), "entry_cone needs"),
        (dict(clearance_margin=math.inf), "clearance_margin"),
    ],
)
def test_bad_options_name_the_option(kwargs, name):
    with pytest.raises(OptionsError, match=name):
        SmoothingOptions(**kwargs)


def test_bad_arguments():
    with pytest.raises(ValueError, match="path"):
        smooth("seed", dbs_scene())
    with pytest.raises(ValueError, match="scene"):
        smooth(straight_seed(dbs_scene()), "dbs")


def _dbs_seed(seed=0):
    return RRTPlanner(dbs_scene(), Needle()).plan(np.random.default_rng(seed))


@pytest.mark.slow
def test_moved_target_is_a_warm_resolve_verified_against_the_moved_target():
    scene = dbs_scene()
    first = smooth(_dbs_seed(0).plan)
    assert first.success, first.message
    builds = Smoother.builds
    target = scene.target + np.array([0.0, 1.2, -0.9])
    moved = smooth(first.plan, scene.with_target(target))
    assert moved.success, moved.message
    assert Smoother.builds == builds  # the NLP of this anatomy was re-solved with a new target parameter
    assert moved.warm and not first.warm
    np.testing.assert_array_equal(moved.plan.target, target)
    _replay_check(scene, moved, SmoothingOptions(), target=target)
    # independent verification against the moved target; the old target is now missed
    again = verify_plan(moved.plan.scene, moved.entry, moved.triplets, needle=Needle(), margin=1.0, target=target, target_tolerance=1e-6)
    assert again.ok, again.reasons
    assert not verify_plan(scene, moved.entry, moved.triplets, needle=Needle(), margin=1.0, target_tolerance=0.1).ok


def test_smoother_solve_takes_the_target_it_is_given():
    scene = dbs_scene()
    seed = _dbs_seed(1)
    smoother, _ = smoother_for(scene, Needle())
    builds = Smoother.builds
    target = scene.target + np.array([0.7, -0.5, 0.4])
    result = smoother.solve(seed.path, target=target)
    assert result.success, result.message
    assert not result.warm and Smoother.builds == builds
    _replay_check(scene, result, SmoothingOptions(), target=target)
    np.testing.assert_array_equal(result.plan.target, target)


def test_an_equal_scene_reloaded_from_toml_reuses_the_nlp(tmp_path):
    scene = dbs_scene()
    first = smooth(_dbs_seed(2).plan)
    assert first.success, first.message
    scene.to_toml(tmp_path / "scene.toml")
    reloaded = load_scene(tmp_path / "scene.toml")
    assert reloaded is not scene and reloaded.anatomy_digest == scene.anatomy_digest
    builds = Smoother.builds
    target = scene.target + np.array([-0.6, 0.3, 0.8])
    result = smooth(first.plan, reloaded.with_target(target))
    assert result.success, result.message
    assert Smoother.builds == builds
    assert result.plan.scene.digest == reloaded.with_target(target).digest
    _replay_check(reloaded, result, SmoothingOptions(), target=target)
    # a plan smoothed with a Path seed in the reloaded scene: same NLP as well
    cold = smooth(_dbs_seed(3).path, reloaded, needle=Needle())
    assert cold.success and Smoother.builds == builds


def test_another_anatomy_for_a_plan_is_an_error_naming_both():
    first = _dbs_seed(0)
    other = Scene(Box([-10, -40, -40], [90, 40, 40]), (), Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0], name="empty")
    with pytest.raises(OptionsError, match="anatomy.*'empty'"):
        smooth(first.plan, other)


@pytest.mark.slow
def test_pruning_keeps_the_optimum_of_the_full_constraint_set():
    """The cached NLP with far (point, obstacle) pairs relaxed finds the optimum of the NLP that keeps every pair."""
    scene = dbs_scene()
    seed = _dbs_seed(4).plan
    pruned = smooth(seed)
    full = smooth(seed, options=SmoothingOptions(pruning_window=None))
    assert pruned.success and full.success, (pruned.message, full.message)
    assert pruned.kept_pairs < 0.6 and full.kept_pairs == 1.0
    # With the control-reserve hinge in the objective the two NLPs can stop in neighbouring local
    # optima (1.4 % apart on this seed); both must be verified, and the pruned one no worse than 2 %.
    assert pruned.objective["smoothed"] <= full.objective["smoothed"] * (1.0 + 2e-2)
    np.testing.assert_allclose(pruned.plan.end.position, full.plan.end.position, atol=1e-6)
    _replay_check(scene, pruned, SmoothingOptions())


@pytest.mark.slow
def test_relaxed_pairs_that_the_solution_violates_are_switched_on(monkeypatch):
    """Pruning that relaxes every pair: the first solve goes straight through the ball; the pairs it
    violates are switched on and the warm re-solve goes around it (nothing unverified comes back)."""
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (Sphere([35, 0, 0], 5.0, name="ball"),), Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0])
    seed = arc_seed(scene, bend=math.radians(28.0), direction=[0.0, 0.0, 1.0])
    monkeypatch.setattr(Smoother, "relaxation", lambda self, x, *rest: np.full(self.n_points * len(self.scene.obstacles), 1e4))
    options = SmoothingOptions(pruning_rounds=5)
    result = smooth(seed, scene, options, needle=Needle())
    assert result.success, result.message
    assert result.rounds >= 2 and 0.0 < result.kept_pairs < 0.5
    _replay_check(scene, result, options)
    no_rounds = smooth(seed, scene, SmoothingOptions(pruning_rounds=0), needle=Needle())
    assert not no_rounds.success and "pruned constraints still violated" in no_rounds.message


def test_the_mx_graph_solves_the_same_nlp():
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (Sphere([35, 0, 0], 6.0, name="ball"),), Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0])
    seed = arc_seed(scene, direction=[0.0, 1.0, 0.0])
    sx = smooth(seed, scene, needle=Needle())
    mx = smooth(seed, scene, SmoothingOptions(graph="mx"), needle=Needle())
    assert sx.success and mx.success, (sx.message, mx.message)
    assert mx.iterations == sx.iterations
    assert mx.objective["smoothed"] == pytest.approx(sx.objective["smoothed"], rel=1e-10)
    # the SX derivatives are composed in another order (rounding differs at ~1e-16), and this scene
    # is symmetric about the x axis (a flat direction at the optimum): 1e-7 1/mm is 2.5e-6 κmax
    np.testing.assert_allclose(mx.controls, sx.controls, atol=1e-7)
    _replay_check(scene, mx, SmoothingOptions())


@pytest.mark.parametrize("kinds", ["analytic", pytest.param("mesh", marks=pytest.mark.slow)])
def test_composed_derivatives_equal_casadis_differentiation_of_the_plain_nlp(kinds, tmp_path, monkeypatch):
    """The SX graph's gradient, constraint Jacobian and Lagrangian Hessian, composed through the inner
    clearance points, against CasADi's own differentiation of the same NLP built as the MX graph (no
    composition), at perturbed points, random pruning patterns, multipliers and targets; with the
    analytic kinds and with a mesh (a B-spline distance called from the SX graph)."""
    import casadi as ca

    from needle_opt.world.scene import Cylinder, TruncatedCone

    obstacles = (Sphere([35, 2, 1], 6.0), Cylinder([20, -12, -5], [30, -4, 9], 3.0), TruncatedCone([45, 6, -9], [52, 9, 4], 4.0, 1.5))
    if kinds == "mesh":
        trimesh = pytest.importorskip("trimesh")
        from needle_opt.world.shapes.mesh import Mesh

        monkeypatch.setenv("NEEDLE_OPT_CACHE", str(tmp_path))
        ball = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
        ball.apply_translation([35.0, 2.0, 1.0])
        ball.export(tmp_path / "ball.stl")
        obstacles = (Mesh(tmp_path / "ball.stl"), obstacles[1])
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), obstacles, Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0])
    sx = Smoother(scene, 8, needle=Needle())
    mx = Smoother(scene, 8, SmoothingOptions(graph="mx"), needle=Needle())
    assert set(sx._derivatives) == {"grad_f", "jac_g", "hess_lag"} and not mx._derivatives
    plain = ca.nlpsol("plain", "ipopt", mx._problem, {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False})
    rng = np.random.default_rng(5)
    x_seed = sx.initial_guess(arc_seed(scene, direction=[0.0, 0.0, 1.0]))
    n_g = sx._lbg.size
    for _ in range(4):
        x = x_seed + rng.normal(scale=0.3, size=x_seed.size)
        # target, pruning pattern, and each point's extra comfort (the loop-clearance parameter)
        p = np.concatenate([scene.target + rng.normal(size=3), np.where(rng.random(sx.n_points * len(obstacles)) < 0.5, 0.0, 1e4), rng.uniform(0.0, 3.0, sx.n_points)])
        lam_f, lam_g = rng.uniform(0.5, 2.0), rng.normal(size=n_g)
        pairs = [("grad_f", "nlp_grad_f", (x, p)), ("jac_g", "nlp_jac_g", (x, p)), ("hess_lag", "nlp_hess_l", (x, p, lam_f, lam_g))]
        for ours, theirs, args in pairs:
            mine, reference = sx._derivatives[ours], plain.get_function(theirs)
            for k in range(mine.n_out()):
                a, b = ca.densify(mine(*args)[k] if mine.n_out() > 1 else mine(*args)).full(), ca.densify(reference(*args)[k] if reference.n_out() > 1 else reference(*args)).full()
                assert np.any(b != 0.0)
                np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-10 * np.max(np.abs(b)), err_msg=f"{ours} output {k}")


def test_bad_barrier_graph_and_pruning_options():
    with pytest.raises(OptionsError, match="barrier"):
        SmoothingOptions(barrier="fast")
    with pytest.raises(OptionsError, match="graph"):
        SmoothingOptions(graph="jit")
    with pytest.raises(OptionsError, match="pruning_window"):
        SmoothingOptions(pruning_window=0.0)
    with pytest.raises(OptionsError, match="pruning_rounds"):
        SmoothingOptions(pruning_rounds=-1)


def test_a_seed_smooths_to_the_same_plan_whatever_the_process_smoothed_before():
    """A cold solve takes the segment count its own target asks for: smoothing another target first
    (whose NLP, one segment longer, would have served) changes nothing, bit for bit."""
    from needle_opt.smoothing import _segments, clear_cache

    scene = dbs_scene()
    options = SmoothingOptions()
    seed = _dbs_seed(4).plan
    direction = scene.target - scene.entry_center
    direction /= np.linalg.norm(direction)
    deeper = None
    for step in np.arange(0.5, 8.0, 0.5):  # a target whose NLP has one more segment than this one's
        candidate = scene.target + step * direction
        if _segments(scene, candidate, options) == _segments(scene, scene.target, options) + 1:
            deeper = scene.with_target(candidate)
            break
    assert deeper is not None
    clear_cache()
    alone = smooth(seed)
    clear_cache()
    other = smooth(RRTPlanner(deeper).plan(np.random.default_rng(4)).plan)
    assert other.success and len(other.controls) != len(alone.controls)
    after = smooth(seed)
    assert alone.success and after.success and not after.warm
    np.testing.assert_array_equal(after.controls, alone.controls)
    assert after.triplets == alone.triplets
