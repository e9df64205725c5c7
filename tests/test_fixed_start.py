"""Fixed-start lattice planning: plans re-checked by the independent judge, exact arc merging,
determinism, refinement, bad input, certified infeasibility through the planner and the CLI."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from needle_opt import Needle, Pose, dbs_scene
from needle_opt.errors import OptionsError, UnknownOptionError
from needle_opt.model.kinematics import move_arrays
from needle_opt.world.planted import crowded_scene, walls_scene
from needle_opt.world.scene import Box, Sphere
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner
from rrt.fixed_start import FixedStartOptions, FixedStartPlanner, merge_triplets

from .judge_reference import _rhs
from .planted_cases import planted_problem
from .sweeps import sweep


def _aimed(scene, target=None):
    target = scene.target if target is None else target
    return Pose.looking_along(scene.entry_center, np.asarray(target) - scene.entry_center)


def _reference(scene, start, triplets, target, margin=1.0, spacing=0.01):
    """An independent replay of the controls (``solve_ivp`` of the needle ODE, positions every
    ``spacing`` mm): the end meets the target and the sampled clearance keeps radius + margin,
    less what the judge may accept (0.05 mm) and the scene's distance error."""
    pose_p, rotation = np.asarray(start.position, float), Rotation.from_quat(start.quaternion).as_matrix()
    points = [pose_p[None]]
    for t in triplets:
        rot = rotation @ Rotation.from_rotvec([t.theta, 0.0, 0.0]).as_matrix()
        y = np.concatenate([pose_p, rot.ravel()])
        sol = solve_ivp(_rhs, (0.0, t.length), y, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True, args=(np.array([0.0, 0.0, t.curvature]),))
        grid = np.append(np.arange(0.0, t.length, spacing), t.length)
        points.append(sol.sol(grid)[:3].T)
        pose_p, rotation = sol.y[:3, -1], sol.y[3:, -1].reshape(3, 3)
    points = np.vstack(points)
    assert np.linalg.norm(points[-1] - np.asarray(target)) < 1e-6
    if scene.obstacles:
        need = Needle().radius + margin
        assert float(scene.clearance(points).min()) >= need - 0.05 - scene.distance_error - 1e-9
    assert bool(np.all(scene.workspace.contains(points)))


def _judge(scene, start, result, margin=1.0):
    """The judge on its own (the start as a point entry zone, the plan's target), and the
    independent replay of :func:`_reference`."""
    check = dataclasses.replace(scene, entry_zone=Sphere(start.position, 1e-6, name="start"))
    verdict = verify_plan(check, start, result.triplets, needle=Needle(), margin=margin, target=result.plan.target)
    _reference(scene, start, result.triplets, result.plan.target, margin)
    return verdict


@pytest.fixture(scope="module")
def dbs():
    scene = dbs_scene()
    return scene, FixedStartPlanner(scene, Needle())


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_plans_from_the_entry_centre_pass_the_judge(dbs, seed):
    scene, planner = dbs
    target = scene.sample_target(np.random.default_rng(seed))
    start = _aimed(scene, target)
    result = planner.plan(start=start, target=target)
    assert result.success and result.status == "solved"
    assert result.plan.entry == start or np.allclose(result.plan.entry.as_vector(), start.as_vector(), atol=0)
    assert np.allclose(result.plan.target, target, atol=0)
    verdict = _judge(scene, start, result)
    assert verdict.ok, verdict.reasons
    assert verdict.end_error < 1e-6
    assert verdict.max_curvature <= Needle().max_curvature * (1 + 1e-9)
    assert verdict.min_clearance >= 1.0 - 0.05
    # the straight line from the centre is blocked by the caudate: the plan must bend
    assert any(t.curvature > 0 for t in result.triplets)
    # the path's first pose is the start, its last the target
    assert np.allclose(result.path.positions[0], start.position, atol=1e-12)
    assert np.linalg.norm(result.path.positions[-1] - target) < 1e-6


def test_deterministic(dbs):
    scene, planner = dbs
    start = _aimed(scene)
    a, b = planner.plan(start=start), FixedStartPlanner(scene, Needle()).plan(np.random.default_rng(5), start=start)
    assert a.success and b.success
    assert a.triplets == b.triplets
    assert _judge(scene, start, a).ok


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_planted_fields_from_the_planted_entry(seed):
    planted = crowded_scene(np.random.default_rng(seed), 200)
    result = FixedStartPlanner(planted.scene, Needle(), FixedStartOptions(time_limit=20.0)).plan(start=planted.entry)
    assert result.success, result.message
    assert _judge(planted.scene, planted.entry, result).ok


def test_walls_with_offset_holes():
    planted = walls_scene(np.random.default_rng(0))
    result = FixedStartPlanner(planted.scene, Needle(), FixedStartOptions(time_limit=20.0)).plan(start=planted.entry)
    assert result.success, result.message
    assert _judge(planted.scene, planted.entry, result).ok


def test_merge_triplets_is_exact(rng):
    """Merged controls replay to the same poses as the primitives they join (independent replay)."""
    for _ in range(50):
        n = int(rng.integers(2, 12))
        kappa = rng.choice([0.0, 0.04], size=n)
        theta = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-math.pi, math.pi, n))
        raw = [(float(t), float(rng.uniform(0.5, 5.0)), float(k)) for t, k in zip(theta, kappa)]
        merged = merge_triplets(raw)
        assert len(merged) <= len(raw)
        p1, q1 = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
        for t, s, k in raw:
            p1, q1 = move_arrays(p1, q1, t, s, k)
        p2, q2 = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
        for t, s, k in merged:
            p2, q2 = move_arrays(p2, q2, t, s, k)
        assert np.allclose(p1, p2, atol=1e-9)
        assert min(np.linalg.norm(q1 - q2), np.linalg.norm(q1 + q2)) < 1e-9
        assert math.isclose(sum(s for _, s, _ in merged), sum(s for _, s, _ in raw), rel_tol=1e-12)


def test_a_plan_needing_the_refined_lattice():
    """A 4 mm straight corridor (room 1 mm for the centre line) that the coarse lattice's first
    node already overshoots: found after refinement, or found directly; either way judged."""
    scene = dbs_scene()
    start = Pose.looking_along([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    target = np.array([20.0, 0.0, 0.0])
    walls = (Box([2.0, 2.0, -10.0], [30.0, 10.0, 10.0], name="a"), Box([2.0, -10.0, -10.0], [30.0, -2.0, 10.0], name="b"))
    corridor = dataclasses.replace(scene, obstacles=walls, target=target, target_region=None)
    result = FixedStartPlanner(corridor, Needle()).plan(start=start)
    assert result.success, result.message
    assert _judge(corridor, start, result).ok
    assert sum(t.length for t in result.triplets) == pytest.approx(20.0, abs=1e-6)  # the straight line


def test_bad_input():
    scene = dbs_scene()
    with pytest.raises(OptionsError, match="rolls"):
        FixedStartOptions(rolls=2)
    with pytest.raises(OptionsError, match="time_limit"):
        FixedStartOptions(time_limit=-1.0)
    with pytest.raises(UnknownOptionError, match="step"):
        FixedStartOptions(stepp=1.0)
    with pytest.raises(OptionsError, match="start"):
        FixedStartPlanner(scene).plan(start="entry")
    with pytest.raises(OptionsError, match="rng"):
        FixedStartPlanner(scene).plan(_aimed(scene))  # the pose belongs in start=
    with pytest.raises(OptionsError, match="target"):
        FixedStartPlanner(scene).plan(start=_aimed(scene), target=[1.0, 2.0])
    with pytest.raises(OptionsError, match="prove_infeasible"):
        FixedStartOptions(prove_infeasible=1)


def test_family_keys_and_the_planner_interface():
    import rrt
    from needle_opt.interfaces import Planner
    from rrt.anytime import AnytimePlanner

    family = rrt.planners()
    assert family["fixed-start"] is FixedStartPlanner and family["anytime-fixed-start"] is AnytimePlanner
    scene = dbs_scene()
    for kind in ("fixed-start", "anytime-fixed-start"):
        cls = family[kind]
        planner = cls(scene, Needle(), cls.options_class(time_limit=1.0))
        assert isinstance(planner, Planner)
        result = planner.plan(np.random.default_rng(0))  # no start: the entry-zone centre aimed at the target
        assert result.success and result.status == "solved" and result.plan is not None and result.seconds > 0
        assert np.allclose(result.plan.entry.position, scene.entry_center)
        verdict = _judge(scene, result.plan.entry, result)
        assert verdict.ok, verdict.reasons


def test_status_of_rrt_results():
    scene = dbs_scene()
    ok = RRTPlanner(scene, Needle(), RRTOptions(time_limit=5.0)).plan(np.random.default_rng(0))
    assert ok.success and ok.status == "solved"
    fail = RRTPlanner(scene, Needle(), RRTOptions(max_iterations=1, bidirectional=False)).plan(np.random.default_rng(0), start=Pose.looking_along([0, 0, 0], [-1, 0, 0]))
    assert not fail.success and fail.status == "failed"


def test_infeasible_when_the_start_or_target_is_outside_or_blocked():
    scene = dbs_scene()
    planner = FixedStartPlanner(scene)
    outside = planner.plan(start=Pose.looking_along([500.0, 0.0, 0.0], [1.0, 0.0, 0.0]))
    assert not outside.success and outside.status == "infeasible" and "outside the workspace" in outside.message
    inside = planner.plan(start=_aimed(scene), target=scene.obstacles[0].center)  # the caudate head's centre
    assert inside.status == "infeasible" and "target's clearance" in inside.message


def test_sealed_wall_is_certified_infeasible():
    """The planted walls scene with its holes closed: every path is cut off, and the planner says so
    (the RRT could only time out)."""
    planted = walls_scene(np.random.default_rng(1))
    scene = planted.scene
    x = float(np.mean([o.bounds()[0][0] for o in scene.obstacles[:4]]))
    seal = Box([x - 0.2, -45.0, -45.0], [x + 0.8, 45.0, 45.0], name="seal")
    sealed = dataclasses.replace(scene, obstacles=scene.obstacles + (seal,))
    result = FixedStartPlanner(sealed, Needle(), FixedStartOptions(time_limit=1.0)).plan(start=planted.entry)
    assert not result.success
    assert result.status == "infeasible", result.message
    assert "not connected" in result.message


def test_cli_start_and_infeasible_exit_code(tmp_path, capsys):
    from needle_opt.app.cli import EXIT_INFEASIBLE, main

    out = tmp_path / "p.toml"
    assert main(["plan", "--start", "0,0,0", "--time-limit", "5", "--out", str(out)]) == 0
    assert out.exists()
    capsys.readouterr()
    code = main(["plan", "--start", "500,0,0", "--out", str(tmp_path / "q.toml")])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert code == EXIT_INFEASIBLE == 3
    assert len([line for line in lines if line.startswith("infeasible:")]) == 1
    assert "outside the workspace" in lines[-1]
    # proved by the reachable set, not by a clearance or workspace check: aimed at the caudate head
    # (a sphere of radius 4.5 mm at (30, 1.8, -1.2)) from 2.5 mm before its surface
    code = main(["plan", "--start", "23,1.8,-1.2", "--heading", "1,0,0", "--out", str(tmp_path / "r.toml")])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert code == 3
    assert [line for line in lines if line.startswith("infeasible:")] == lines[-1:]
    assert "steer around" in lines[-1]
    assert not (tmp_path / "r.toml").exists()
    assert main(["plan", "--heading", "1,0,0"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--start", "1,2"])
    assert exc.value.code == 2




def _never_infeasible_onplanted(cases, time_limits):
    """Through the planner: a planted problem (its planted insertion keeps >= 2 mm of every
    obstacle) is never answered "infeasible"; a tiny budget makes the planner try its proof, a
    longer one lets it plan; every plan is judged. Returns the number solved per budget."""
    solved = dict.fromkeys(time_limits, 0)
    for kind, seed in cases:
        planted = planted_problem(kind, seed)
        assert planted.clearance >= Needle().radius + 1.0
        for limit in time_limits:
            result = FixedStartPlanner(planted.scene, Needle(), FixedStartOptions(time_limit=limit)).plan(start=planted.entry)
            assert result.status != "infeasible", (kind, seed, limit, result.message)
            assert result.status in ("solved", "time_limit", "exhausted"), (kind, seed, limit, result.status, result.message)
            if result.success:
                solved[limit] += 1
                verdict = _judge(planted.scene, planted.entry, result)
                assert verdict.ok, (kind, seed, verdict.reasons)
    return solved


def test_planner_never_claims_infeasible_on_planted_problems():
    solved = _never_infeasible_onplanted([(k, 1) for k in ("crowded", "uniform", "walls")], (0.02, 2.0))
    assert solved[2.0] >= 2  # it also plans them


@pytest.mark.slow
def test_planner_never_claims_infeasible_on_200_planted_problems():
    """200 planted problems with NEEDLE_OPT_FULL_SWEEPS=1, an even 60 of them otherwise."""
    cases = sweep([("crowded", s) for s in range(100, 200)] + [("uniform", s) for s in range(100, 150)] + [("walls", s) for s in range(100, 150)], 60)
    solved = _never_infeasible_onplanted(cases, (0.02, 1.0))
    assert solved[1.0] >= 0.75 * len(cases)
