"""The vessel family of crowded scenes (benchmarks/crowded_fields.py): solvable by construction, as
many obstacles as asked, long thin vessels, deterministic per seed, and planned by the planner."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from needle_opt import Needle
from needle_opt.world.shapes import Cylinder, TruncatedCone
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from crowded_fields import vessel_field  # noqa: E402


@pytest.mark.parametrize("seed", [0, 1])
def test_vessel_field_keeps_the_planted_line_clear_and_feasible(seed):
    scene, line = vessel_field(np.random.default_rng(seed), 150, planted_line=True)
    assert len(scene.obstacles) == 150
    assert all(isinstance(o, (Cylinder, TruncatedCone)) for o in scene.obstacles)
    # every vessel surface keeps 2 mm from the planted centre line (the scene's exact distance)
    assert float(scene.clearance(line).min()) >= 2.0 - 1e-9
    assert np.allclose(line[0], 0.0) and np.allclose(line[-1], scene.target)
    # the planted line is a curvature-bounded curve: turning between 0.25 mm steps at most 0.85 kmax
    steps = np.diff(line, axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    assert np.allclose(lengths, 0.25, atol=1e-9)
    cos = np.einsum("ij,ij->i", steps[:-1], steps[1:]) / (lengths[:-1] * lengths[1:])
    assert float(np.arccos(np.clip(cos, -1.0, 1.0)).max()) <= 0.85 / 25.0 * 0.25 * (1 + 1e-6)
    # it heads down, within 45 deg of the entry-to-target chord (inside the planner's 60 deg cone)
    chord = line[-1] / np.linalg.norm(line[-1])
    assert float(steps[0] @ chord) / 0.25 >= math.cos(math.radians(45.0)) - 1e-9
    assert line[-1][2] < -30.0
    # long thin obstacles: every segment at least 3 mm long, at most 1.6 mm in radius
    for o in scene.obstacles:
        assert o.height >= 3.0 - 1e-9 and max(o.start_radius, o.end_radius) <= 1.6 + 1e-12
    assert bool(scene.workspace.contains(scene.target)) and bool(scene.in_entry_zone(np.zeros(3)))


def test_vessel_field_is_deterministic_per_seed():
    a, b = (vessel_field(np.random.default_rng(7), 80) for _ in range(2))
    assert [o.to_dict() for o in a.obstacles] == [o.to_dict() for o in b.obstacles]
    assert np.array_equal(a.target, b.target)
    c = vessel_field(np.random.default_rng(8), 80)
    assert not np.array_equal(a.target, c.target)


def test_the_planner_plans_a_vessel_field():
    scene = vessel_field(np.random.default_rng(3), 200)
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    result = planner.plan(np.random.default_rng(0))
    assert result.success, result.message
    check = verify_plan(scene, result.entry, result.triplets, needle=planner.needle, margin=1.0, entry_direction=planner._entry_dir,
                        entry_cone=planner.options.entry_cone)
    assert check.ok and check.min_clearance >= 1.0 - 1e-9
