"""Hostile input at every public boundary: no crash, hang or wrong answer (issue 13).

Three tables, each row ``(case id, call, error class, message fragments)``:

* ``API``: wrong types, booleans/strings/complex in vectors and scalars, NaN/inf/huge/negative
  values, sizes no needle has (``MAX_NEEDLE_LENGTH``), queries that would allocate terabytes or
  never finish.
* ``FILES``: scene, plan and path files that are not UTF-8, malformed, nested too deeply, too
  large, of the wrong shape or type, or edited out of consistency.
* ``CLI``: the same through ``needle_opt.app.cli.main``: one line on stderr, exit code 2, never a
  traceback.

Every error must be a ``needle_opt.errors`` class (a ValueError) whose message names the field.
``tests/test_bad_inputs.py`` holds the ordinary bad inputs; this file adds the hostile classes.
"""

from __future__ import annotations

import functools
import math
import subprocess
import sys
from pathlib import Path as FilePath

import numpy as np
import pytest

from mpc import LookAheadController, RecedingHorizonController
from mpc.receding import RecedingHorizonOptions
from needle_opt import (
    Box,
    Cylinder,
    InvalidInputError,
    Needle,
    OptionsError,
    Path,
    PathError,
    Plan,
    Pose,
    ScenarioError,
    Scene,
    Sphere,
    TruncatedCone,
    get_triplet,
    load_plan,
    load_scene,
    move,
)
from needle_opt.estimation import AdaptiveOptions
from needle_opt.app.cli import main
from needle_opt.errors import InvalidInputError as BaseError
from needle_opt.estimation import NeedleEKF
from needle_opt.experiments.runner import load_records, run_experiment, trial_specs
from needle_opt.interfaces import Command
from needle_opt.estimation import DeadReckoningEstimator
from needle_opt.model.kinematics import duty_cycled_insertion, get_triplets, is_reachable, move_many
from needle_opt.needle import MAX_NEEDLE_LENGTH
from needle_opt.plan import plan_from_dict
from needle_opt.loop.plant import PlantOptions
from needle_opt.world.planted import crowded_scene, uniform_scene, walls_scene
from needle_opt.world.scene import random_scene, scene_from_dict
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig
from needle_opt.smoothing import SmoothingOptions, arc_seed, smoother_for, straight_seed
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner

NAN, INF = float("nan"), float("inf")
P0 = Pose([0.0, 0.0, 0.0])
W = Box([-10.0, -10.0, -10.0], [100.0, 10.0, 10.0], name="workspace")
E = Sphere([0.0, 0.0, 0.0], 3.0, name="entry")
SCENE = Scene(W, (Sphere([50.0, 0.0, 0.0], 3.0, name="ball"),), E, [80.0, 0.0, 0.0], name="hostile")
ARC = (0.0, 10.0, 0.01)
STRAIGHT = [(0.0, 80.0, 0.0)]


def _path(n=3):
    return Path(np.column_stack([np.linspace(0.0, 20.0, n), np.zeros(n), np.zeros(n)]), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def _verify(**changes):
    kwargs = dict(needle=Needle(), margin=1.0)
    kwargs.update(changes)
    scene, entry, triplets = kwargs.pop("scene", SCENE), kwargs.pop("entry", P0), kwargs.pop("triplets", STRAIGHT)
    return verify_plan(scene, entry, triplets, **kwargs)


def _dead_reckoning():
    estimator = DeadReckoningEstimator()
    estimator.reset(P0)
    return estimator


def _ekf_predict(*args):
    return NeedleEKF(P0).predict(*args)


# ----------------------------------------------------------------------------------------- API
API = [
    # vectors refuse what scalars refuse: strings, booleans, complex, None
    ("pose position strings", lambda: Pose(["1", "2", "3"]), InvalidInputError, ["position", "'1'"]),
    ("pose position booleans", lambda: Pose([True, False, True]), InvalidInputError, ["position", "True", "bool"]),
    ("pose position one boolean among floats", lambda: Pose([1.0, True, 0.0]), InvalidInputError, ["position", "bool"]),
    ("pose position numpy bool array", lambda: Pose(np.array([True, False, True])), InvalidInputError, ["position", "bool"]),
    ("pose position complex list", lambda: Pose([1 + 1j, 0.0, 0.0]), InvalidInputError, ["position", "(1+1j)"]),
    ("pose position complex array (no warning)", lambda: Pose(np.array([1 + 0j, 0.0, 0.0])), InvalidInputError, ["position", "complex"]),
    ("pose position None entry", lambda: Pose([0.0, None, 0.0]), InvalidInputError, ["position", "None"]),
    ("pose position bytes", lambda: Pose(b"abc"), InvalidInputError, ["position", "b'abc'"]),
    ("pose position dict", lambda: Pose({"x": 1.0}), InvalidInputError, ["position", "'x'"]),
    ("pose position ragged", lambda: Pose([0.0, [0.0], 0.0]), InvalidInputError, ["position", "numeric"]),
    ("pose position 1e308", lambda: Pose([1e308, 0.0, 0.0]), InvalidInputError, ["position", "1e+308"]),
    ("pose position -1e7 mm", lambda: Pose([0.0, -1e7, 0.0]), InvalidInputError, ["position", "within"]),
    ("pose position huge int", lambda: Pose([10**400, 0, 0]), InvalidInputError, ["position"]),
    ("pose quaternion strings", lambda: Pose([0, 0, 0], ["0", "0", "0", "1"]), InvalidInputError, ["quaternion", "'0'"]),
    ("pose quaternion booleans", lambda: Pose([0, 0, 0], [False, False, False, True]), InvalidInputError, ["quaternion", "bool"]),
    ("pose quaternion 1e200 (overflowing norm)", lambda: Pose([0, 0, 0], [1e200, 0.0, 0.0, 1e200]), InvalidInputError, ["quaternion", "1e+200"]),
    ("pose quaternion inf", lambda: Pose([0, 0, 0], [0.0, 0.0, INF, 1.0]), InvalidInputError, ["quaternion", "inf"]),
    ("pose from_vector string", lambda: Pose.from_vector("abcdefg"), InvalidInputError, ["pose vector"]),
    ("pose from_vector booleans", lambda: Pose.from_vector([True] * 7), InvalidInputError, ["pose vector", "bool"]),
    ("pose from_matrix NaN", lambda: Pose.from_matrix([0, 0, 0], np.full((3, 3), NAN)), InvalidInputError, ["rotation", "nan"]),
    ("pose from_matrix scaled", lambda: Pose.from_matrix([0, 0, 0], 2 * np.eye(3)), InvalidInputError, ["rotation", "orthonormal"]),
    ("pose looking_along zero direction", lambda: Pose.looking_along([0, 0, 0], [0, 0, 0]), InvalidInputError, ["direction", "non-zero"]),
    ("pose looking_along up parallel", lambda: Pose.looking_along([0, 0, 0], [1, 0, 0], up=[2, 0, 0]), InvalidInputError, ["up", "parallel"]),
    ("pose to_body strings", lambda: P0.to_body("abc"), InvalidInputError, ["points", "abc"]),
    ("pose to_body booleans", lambda: P0.to_body([True, False, True]), InvalidInputError, ["points"]),
    # kinematics
    ("move 1e200 mm at 1e200 1/mm", lambda: move(P0, 0.0, 1e200, 1e200), InvalidInputError, ["length", "1e+200"]),
    ("move length inf", lambda: move(P0, 0.0, INF, 0.0), InvalidInputError, ["length", "inf"]),
    ("move length numpy bool", lambda: move(P0, 0.0, np.bool_(True), 0.0), InvalidInputError, ["length", "True"]),
    ("move theta complex", lambda: move(P0, 1j, 1.0, 0.0), InvalidInputError, ["theta", "1j"]),
    ("move curvature string", lambda: move(P0, 0.0, 1.0, "0.01"), InvalidInputError, ["curvature", "'0.01'"]),
    ("move curvature huge int", lambda: move(P0, 0.0, 1.0, 10**400), InvalidInputError, ["curvature"]),
    ("move_many strings", lambda: move_many(P0, ["0"], [1.0], [0.0]), InvalidInputError, ["theta", "'0'"]),
    ("move_many booleans", lambda: move_many(P0, [True], [1.0], [0.0]), InvalidInputError, ["theta", "bool"]),
    ("move_many 1e200", lambda: move_many(P0, [0.0], [1e200], [1e200]), InvalidInputError, ["length", "1e+200"]),
    ("move_many mismatched lengths", lambda: move_many(P0, [0.0, 1.0], [1.0, 2.0, 3.0], [0.0]), InvalidInputError, ["same length", "2, 3, 1"]),
    ("get_triplet booleans", lambda: get_triplet(P0, [True, True, False]), InvalidInputError, ["point", "bool"]),
    ("get_triplet 1e300", lambda: get_triplet(P0, [1e300, 1e300, 0.0]), InvalidInputError, ["point", "1e+300"]),
    ("get_triplets complex", lambda: get_triplets(P0, np.array([[1j, 0, 0]])), InvalidInputError, ["points", "complex"]),
    ("is_reachable kmax bool", lambda: is_reachable(P0, [5.0, 0.0, 0.0], True), InvalidInputError, ["max_curvature", "True"]),
    ("duty-cycled 1e308 mm (hung)", lambda: duty_cycled_insertion(P0, 0.0, 1e308, 0.01, 0.04, 1.0), InvalidInputError, ["length", str(MAX_NEEDLE_LENGTH)]),
    ("duty-cycled 1e-9 mm spins (hung)", lambda: duty_cycled_insertion(P0, 0.0, 1000.0, 0.0, 0.04, 1e-9), InvalidInputError, ["spin_length", "1e-09"]),
    ("duty-cycled 1e9 samples per spin (hung)", lambda: duty_cycled_insertion(P0, 0.0, 10.0, 0.0, 0.04, 1.0, samples=True, samples_per_spin=10**9), InvalidInputError, ["samples_per_spin", "1000000000"]),
    ("duty-cycled 0 samples per spin", lambda: duty_cycled_insertion(P0, 0.0, 10.0, 0.0, 0.04, 1.0, samples=True, samples_per_spin=0), InvalidInputError, ["samples_per_spin", "0"]),
    ("needle spin length 1e-9 mm", lambda: Needle(spin_length=1e-9), OptionsError, ["spin_length", "1e-09"]),
    ("needle radius complex", lambda: Needle(radius=0.5j), OptionsError, ["radius", "0.5j"]),
    ("needle kmax numpy bool", lambda: Needle(max_curvature=np.bool_(True)), OptionsError, ["max_curvature", "True"]),
    ("needle from_dict list", lambda: Needle.from_dict([1]), OptionsError, ["needle", "table"]),
    # shapes and scenes
    ("scene axes a string", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], axes="xyz"), ScenarioError, ["axes", "three labels", "'xyz'"]),
    ("scene axes two labels", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], axes=("x", "y")), ScenarioError, ["axes", "three labels"]),
    ("scene axes empty label", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], axes=("x", " ", "z")), ScenarioError, ["axes", "empty"]),
    ("scene axes newline", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], axes=("x", "y\nz", "z")), ScenarioError, ["axes", "one line"]),
    ("scene obstacles None", lambda: Scene(W, None, E, [80.0, 0.0, 0.0]), ScenarioError, ["obstacles", "NoneType"]),
    ("scene obstacles a shape", lambda: Scene(W, Sphere([50, 0, 0], 1.0), E, [80.0, 0.0, 0.0]), ScenarioError, ["obstacles", "Sphere"]),
    ("scene target booleans", lambda: Scene(W, (), E, [True, False, False]), ScenarioError, ["target", "bool"]),
    ("scene target complex", lambda: Scene(W, (), E, [80j, 0.0, 0.0]), ScenarioError, ["target", "80j"]),
    ("scene target at the entry-zone centre", lambda: Scene(W, (), E, [0.0, 0.0, 0.0]), ScenarioError, ["target", "coincides", "entry-zone centre"]),
    ("scene entry zone inside an obstacle", lambda: Scene(W, (Sphere([0, 0, 0], 8.0, name="skull"),), E, [80.0, 0.0, 0.0]), ScenarioError, ["entry_zone", "entirely inside", "skull"]),
    ("scene workspace not a box", lambda: Scene(Sphere([0, 0, 0], 100.0), (), E, [80.0, 0.0, 0.0]), ScenarioError, ["workspace", "Sphere"]),
    ("scene entry zone a cylinder", lambda: Scene(W, (), Cylinder([0, 0, 0], [1, 0, 0], 1.0), [80.0, 0.0, 0.0]), ScenarioError, ["entry_zone", "Cylinder"]),
    ("scene target region a sphere", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], target_region=Sphere([80, 0, 0], 1.0)), ScenarioError, ["target_region", "Sphere"]),
    ("scene name an int", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name=3), ScenarioError, ["scene name", "string", "3"]),
    ("scene name bytes", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name=b"dbs"), ScenarioError, ["scene name", "string"]),
    ("scene name with a newline", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name="a\nb"), ScenarioError, ["scene name", "printable", "one line"]),
    ("scene name with a bell", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name="a\x07b"), ScenarioError, ["scene name", "printable"]),
    ("scene name with a line separator", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name="a\u2028b"), ScenarioError, ["scene name", "printable"]),
    ("scene name a lone surrogate", lambda: Scene(W, (), E, [80.0, 0.0, 0.0], name="\ud800"), ScenarioError, ["scene name", "printable"]),
    ("sphere name with a tab", lambda: Sphere([0, 0, 0], 1.0, name="a\tb"), ScenarioError, ["sphere name", "printable"]),
    ("box name a list", lambda: Box([0, 0, 0], [1, 1, 1], name=["w"]), ScenarioError, ["name", "string"]),
    ("sphere radius bool", lambda: Sphere([0, 0, 0], True), ScenarioError, ["radius", "True"]),
    ("sphere radius 1e300", lambda: Sphere([0, 0, 0], 1e300), ScenarioError, ["radius", "1e+300"]),
    ("sphere centre 1e300", lambda: Sphere([1e300, 0, 0], 1.0), ScenarioError, ["center", "1e+300"]),
    ("box 1e308 corners", lambda: Box([-1e308] * 3, [1e308] * 3), ScenarioError, ["lower", "1e+308"]),
    ("box strings", lambda: Box("abc", "def"), ScenarioError, ["lower", "abc"]),
    ("cylinder radius inf", lambda: Cylinder([0, 0, 0], [1, 0, 0], INF), ScenarioError, ["radius", "inf"]),
    ("cone radius NaN", lambda: TruncatedCone([0, 0, 0], [5, 0, 0], NAN, 1.0), ScenarioError, ["start_radius", "nan"]),
    ("cone end booleans", lambda: TruncatedCone([0, 0, 0], [True, True, True], 1.0, 1.0), ScenarioError, ["end", "bool"]),
    ("clearance booleans", lambda: SCENE.clearance([True, False, True]), ScenarioError, ["points", "True"]),
    ("clearance complex", lambda: SCENE.clearance([1j, 0.0, 0.0]), ScenarioError, ["points"]),
    ("obstacle_distances NaN", lambda: SCENE.obstacle_distances([NAN, 0.0, 0.0]), ScenarioError, ["points", "finite"]),
    ("in_workspace margin string", lambda: SCENE.in_workspace([0, 0, 0], margin="1"), ScenarioError, ["margin", "'1'"]),
    ("in_entry_zone tolerance NaN", lambda: SCENE.in_entry_zone([0, 0, 0], tolerance=NAN), ScenarioError, ["tolerance", "nan"]),
    ("with_target a string", lambda: SCENE.with_target("abc"), ScenarioError, ["target", "abc"]),
    ("sample_target rng an int", lambda: random_scene(np.random.default_rng(0)).sample_target(0), ScenarioError, ["rng", "int"]),
    ("sample_target 1e12 tries (hung)", lambda: random_scene(np.random.default_rng(0)).sample_target(np.random.default_rng(0), min_clearance=1e3, max_tries=10**12), ScenarioError, ["max_tries", "1000000000000"]),
    ("sample_target NaN clearance", lambda: random_scene(np.random.default_rng(0)).sample_target(np.random.default_rng(0), min_clearance=NAN), ScenarioError, ["min_clearance", "nan"]),
    ("random_scene rng an int", lambda: random_scene(0), ScenarioError, ["rng", "int"]),
    ("random_scene 1e9 obstacles (hung)", lambda: random_scene(np.random.default_rng(0), n_obstacles=10**9), ScenarioError, ["n_obstacles", "1000000000"]),
    ("random_scene obstacles a string", lambda: random_scene(np.random.default_rng(0), n_obstacles="3"), ScenarioError, ["n_obstacles", "'3'"]),
    ("random_scene negative depth", lambda: random_scene(np.random.default_rng(0), depth=-5.0), ScenarioError, ["depth", "-5.0"]),
    ("random_scene impossible keep_clear (hung)", lambda: random_scene(np.random.default_rng(0), n_obstacles=3, keep_clear=500.0), ScenarioError, ["placed only", "keep_clear"]),
    ("scene_from_dict a list", lambda: scene_from_dict([1, 2]), ScenarioError, ["scene", "table"]),
    # swept checks: never allocate terabytes, never call a bad arc free
    ("arc_is_free NaN length", lambda: SCENE.arc_is_free(P0, (0.0, NAN, 0.01)), ScenarioError, ["length", "nan"]),
    ("arc_is_free inf length", lambda: SCENE.arc_is_free(P0, (0.0, INF, 0.01)), ScenarioError, ["length", "inf"]),
    ("arc_is_free 1e12 mm (14.6 TiB)", lambda: SCENE.arc_is_free(P0, (0.0, 1e12, 0.01)), ScenarioError, ["length", "1000000000000.0", str(MAX_NEEDLE_LENGTH)]),
    ("arc_is_free negative length", lambda: SCENE.arc_is_free(P0, (0.0, -60.0, 0.0)), ScenarioError, ["length", "-60.0"]),
    ("arc_is_free negative curvature", lambda: SCENE.arc_is_free(P0, (0.0, 10.0, -0.01)), ScenarioError, ["curvature", "-0.01"]),
    ("arc_is_free curvature 1e6", lambda: SCENE.arc_is_free(P0, (0.0, 10.0, 1e6)), ScenarioError, ["curvature", "1000000.0"]),
    ("arc_is_free theta string", lambda: SCENE.arc_is_free(P0, ("0", 10.0, 0.0)), ScenarioError, ["theta", "'0'"]),
    ("arc_is_free a string", lambda: SCENE.arc_is_free(P0, "abc"), ScenarioError, ["triplet", "abc"]),
    ("arc_is_free two numbers", lambda: SCENE.arc_is_free(P0, (0.0, 1.0)), ScenarioError, ["triplet", "(0.0, 1.0)"]),
    ("arc_is_free bare pose array", lambda: SCENE.arc_is_free(np.zeros(7), ARC), ScenarioError, ["pose", "ndarray"]),
    ("arc_is_free NaN margin", lambda: SCENE.arc_is_free(P0, ARC, margin=NAN), ScenarioError, ["margin", "nan"]),
    ("arc_is_free negative margin", lambda: SCENE.arc_is_free(P0, ARC, margin=-1.0), ScenarioError, ["margin", "-1.0"]),
    ("arc_is_free unknown method", lambda: SCENE.arc_is_free(P0, ARC, method="exact"), ScenarioError, ["method", "exact"]),
    ("arc_is_free needle a float", lambda: SCENE.arc_is_free(P0, ARC, needle=0.5), ScenarioError, ["needle", "float"]),
    ("path_is_free not a path", lambda: SCENE.path_is_free([[0, 0, 0]]), ScenarioError, ["path", "list"]),
    ("path_is_free NaN margin", lambda: SCENE.path_is_free(_path(), margin=NAN), ScenarioError, ["margin", "nan"]),
    # the estimator
    ("EKF predict 1e308 mm", lambda: _ekf_predict(0.0, 1e308, 0.0), InvalidInputError, ["length", "1e+308"]),
    ("EKF predict boolean theta", lambda: _ekf_predict(True, 1.0, 0.0), InvalidInputError, ["theta", "True"]),
    ("EKF predict complex", lambda: _ekf_predict(1j, 1.0, 0.0), InvalidInputError, ["theta", "1j"]),
    ("EKF predict string", lambda: _ekf_predict(0.0, "1", 0.0), InvalidInputError, ["length", "'1'"]),
    ("EKF predict curvature 5", lambda: _ekf_predict(0.0, 1.0, 5.0), InvalidInputError, ["curvature", "5.0"]),
    ("EKF update booleans", lambda: NeedleEKF(P0).update([True, True, True]), InvalidInputError, ["measurement", "bool"]),
    ("EKF update 1e300", lambda: NeedleEKF(P0).update([1e300, 0.0, 0.0]), InvalidInputError, ["measurement", "1e+300"]),
    ("EKF initial covariance strings", lambda: NeedleEKF(P0, initial_covariance=[["1"] * 6] * 6), InvalidInputError, ["initial_covariance"]),
    ("dead reckoning reset a string", lambda: DeadReckoningEstimator().reset("pose"), InvalidInputError, ["entry_pose", "str"]),
    ("dead reckoning predict a string", lambda: _dead_reckoning().predict("cmd"), InvalidInputError, ["command", "str"]),
    ("dead reckoning predict 1e300 mm", lambda: _dead_reckoning().predict(Command(0.0, 1e300, 0.0)), InvalidInputError, ["length", "1e+300"]),
    ("dead reckoning before reset", lambda: DeadReckoningEstimator().predict(Command(0.0, 1.0, 0.0)), InvalidInputError, ["reset"]),
    # paths
    ("Path.from_poses bare arrays", lambda: Path.from_poses([np.zeros(7), np.ones(7)]), PathError, ["poses[0]", "ndarray"]),
    ("Path.from_poses a string", lambda: Path.from_poses("ab"), PathError, ["poses", "str"]),
    ("Path.from_poses one pose", lambda: Path.from_poses(P0), PathError, ["poses", "Pose"]),
    ("path boolean positions", lambda: Path([[True, False, False], [False, False, False]], [[0, 0, 0, 1]] * 2), PathError, ["positions", "bool"]),
    ("path complex quaternions", lambda: Path([[0, 0, 0], [1, 0, 0]], np.array([[0, 0, 0, 1 + 0j]] * 2)), PathError, ["quaternions", "complex"]),
    ("path 1e308 positions", lambda: Path([[0, 0, 0], [1e308, 0, 0]], [[0, 0, 0, 1]] * 2), PathError, ["positions", "1e+308"]),
    ("path 1e5 mm long", lambda: Path([[0, 0, 0], [1e5, 0, 0]], [[0, 0, 0, 1]] * 2), PathError, ["length", "100000", str(int(MAX_NEEDLE_LENGTH))]),
    ("path from_triplets 1e200 mm", lambda: Path.from_triplets(P0, [(0.0, 1e200, 0.0)]), PathError, ["triplets", "1e+200"]),
    ("path from_triplets 3 km", lambda: Path.from_triplets(P0, [(0.0, 1500.0, 0.0)] * 2), PathError, ["3000", "2000"]),
    ("path from_triplets a string", lambda: Path.from_triplets(P0, "abc"), PathError, ["triplets", "abc"]),
    ("path interpolate 1e-12 mm (728 TiB)", lambda: _path().interpolate(1e-12), PathError, ["spacing", "1e-12", "poses"]),
    ("path interpolate boolean", lambda: _path().interpolate(True), PathError, ["spacing", "True"]),
    ("path pose index out of range", lambda: _path().pose(5), PathError, ["index", "5"]),
    ("path pose index a float", lambda: _path().pose(1.0), PathError, ["index", "1.0"]),
    ("path point_at string", lambda: _path().point_at("1"), PathError, ["arc_length", "'1'"]),
    ("path distances booleans", lambda: _path().distances([[True, True, True]]), PathError, ["points", "bool"]),
    # plans and their verification
    ("Plan triplets a string", lambda: Plan(P0, "abc", Needle(), [80.0, 0.0, 0.0], SCENE), PathError, ["plan triplets", "'a' is a str"]),
    ("Plan target booleans", lambda: Plan(P0, STRAIGHT, Needle(), [True, False, False], SCENE), PathError, ["plan target", "bool"]),
    ("Plan 10 numbers in a triplet", lambda: Plan(P0, [(0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0, 0.0)], Needle(), [80.0, 0.0, 0.0], SCENE), PathError, ["plan triplets", "(N, 3)", "(1, 10)"]),
    ("Plan 3 km", lambda: Plan(P0, [(0.0, 1500.0, 0.0)] * 2, Needle(), [80.0, 0.0, 0.0], SCENE), PathError, ["3000", "2000"]),
    ("Plan.from_path a string", lambda: Plan.from_path("p", Needle(), SCENE), PathError, ["path", "str"]),
    ("verify_plan NaN margin", lambda: _verify(margin=NAN), InvalidInputError, ["margin", "nan"]),
    ("verify_plan NaN target tolerance", lambda: _verify(target_tolerance=NAN), InvalidInputError, ["target_tolerance", "nan"]),
    ("verify_plan NaN target", lambda: _verify(target=[NAN, 0.0, 0.0]), InvalidInputError, ["target", "nan"]),
    ("verify_plan NaN entry cone", lambda: _verify(entry_direction=[1, 0, 0], entry_cone=NAN), InvalidInputError, ["entry_cone", "nan"]),
    ("verify_plan zero entry direction", lambda: _verify(entry_direction=[0, 0, 0], entry_cone=0.1), InvalidInputError, ["entry_direction", "non-zero"]),
    ("verify_plan spacing 0 (overflow)", lambda: _verify(spacing=0.0), InvalidInputError, ["spacing", "0.0"]),
    ("verify_plan spacing 1e-300", lambda: _verify(spacing=1e-300), InvalidInputError, ["spacing", "1e-300"]),
    ("verify_plan negative spacing", lambda: _verify(spacing=-1.0), InvalidInputError, ["spacing", "-1.0"]),
    ("verify_plan bare array as entry", lambda: _verify(entry=np.zeros(7)), InvalidInputError, ["entry", "ndarray", "Pose.from_vector"]),
    ("verify_plan scene a string", lambda: _verify(scene="dbs"), InvalidInputError, ["scene", "str"]),
    ("verify_plan margin a string", lambda: _verify(margin="1"), InvalidInputError, ["margin", "'1'"]),
    ("verify_plan triplets a string", lambda: _verify(triplets="abc"), InvalidInputError, ["triplets", "abc"]),
    ("verify_plan four numbers a step", lambda: _verify(triplets=[(0.0, 1.0, 0.0, 4.0)]), InvalidInputError, ["triplets", "(N, 3)"]),
    ("verify_plan needle a float", lambda: _verify(needle=0.04), OptionsError, ["needle", "float"]),
    # planner, smoother, controllers and runner options that would never finish or allocate TiBs
    ("RRT segment 1e300 mm", lambda: RRTOptions(segment_length=1e300), OptionsError, ["segment_length", "1e+300"]),
    ("RRT path spacing 1e-300", lambda: RRTOptions(path_spacing=1e-300), OptionsError, ["path_spacing", "1e-300"]),
    ("smoothing path spacing 1e-300", lambda: SmoothingOptions(path_spacing=1e-300), OptionsError, ["path_spacing", "1e-300"]),
    ("smoother_for target a string", lambda: smoother_for(SCENE, Needle(), "abc"), ScenarioError, ["target", "abc"]),
    ("smoother_for NaN target", lambda: smoother_for(SCENE, Needle(), [NAN, 0.0, 0.0]), ScenarioError, ["target", "nan"]),
    ("smoother_for needle a string", lambda: smoother_for(SCENE, "needle"), OptionsError, ["needle", "str"]),
    ("straight_seed scene a string", lambda: straight_seed("dbs"), ScenarioError, ["scene", "str"]),
    ("arc_seed NaN bend", lambda: arc_seed(SCENE, NAN), OptionsError, ["bend", "nan"]),
    ("arc_seed direction a string", lambda: arc_seed(SCENE, 0.2, "up"), OptionsError, ["direction", "up"]),
    ("sim trace spacing 1e-300", lambda: SimConfig(trace_spacing=1e-300), OptionsError, ["trace_spacing", "1e-300"]),
    ("sim insertion factor 1e300", lambda: SimConfig(max_insertion_factor=1e300), OptionsError, ["max_insertion_factor", "1e+300"]),
    ("sim entry offset booleans", lambda: SimConfig(entry_offset=(True,) * 6), OptionsError, ["entry_offset", "bool"]),
    ("sensor noise 1e300 mm", lambda: SensorOptions(noise=1e300), OptionsError, ["noise", "1e+300"]),
    ("plant curvature scale 1e300", lambda: PlantOptions(curvature_scale=1e300), OptionsError, ["curvature_scale", "1e+300"]),
    ("planted scene rng an int", lambda: uniform_scene(0), ScenarioError, ["rng", "int"]),
    ("planted scene 1e9 obstacles (hung)", lambda: uniform_scene(np.random.default_rng(0), n_obstacles=10**9), ScenarioError, ["n_obstacles", "1000000000"]),
    ("planted scene obstacles a string", lambda: crowded_scene(np.random.default_rng(0), n_obstacles="5"), ScenarioError, ["n_obstacles", "'5'"]),
    ("planted scene impossible keep (hung)", lambda: uniform_scene(np.random.default_rng(0), n_obstacles=5, keep=900.0), ScenarioError, ["placed only", "keep"]),
    ("planted walls NaN hole", lambda: walls_scene(np.random.default_rng(0), hole_width=NAN), ScenarioError, ["hole_width", "nan"]),
    ("MPC horizon 1e9", lambda: RecedingHorizonController(horizon=10**9), OptionsError, ["horizon", "1000000000"]),
    ("look-ahead string", lambda: LookAheadController(lookahead="6"), OptionsError, ["lookahead", "'6'"]),
    ("trial_specs a string", lambda: trial_specs("abc", 1, 0), OptionsError, ["conditions", "str"]),
    ("trial_specs a dict", lambda: trial_specs({"a": 1}, 1, 0), OptionsError, ["conditions", "dict"]),
    ("trial_specs list of ints", lambda: trial_specs([1], 1, 0), OptionsError, ["conditions[0]", "int"]),
    ("trial_specs None", lambda: trial_specs(None, 1, 0), OptionsError, ["conditions", "NoneType"]),
    ("trial_specs pair_by a string", lambda: trial_specs([{"a": 1}], 1, 0, pair_by="a"), OptionsError, ["pair_by", "'a'"]),
    ("trial_specs 1e9 trials (hung)", lambda: trial_specs([{"a": 1}], 10**9, 0), OptionsError, ["trials", "1000000000"]),
    ("trial_specs boolean trials", lambda: trial_specs([{"a": 1}], True, 0), OptionsError, ["trials", "True"]),
    # a choice among names refuses arrays by name (numpy's truth-value error was leaking through)
    ("MPC clearance_model array", lambda: RecedingHorizonOptions(clearance_model=np.array(["exact", "auto"])), OptionsError, ["clearance_model", "one of"]),
    ("adaptive model_selection array", lambda: AdaptiveOptions(model_selection=np.array(["switch", "x"])), OptionsError, ["model_selection", "one of"]),
    ("plant model array", lambda: PlantOptions(model=np.array(["ideal"])), OptionsError, ["model", "one of"]),
    ("smoothing graph list", lambda: SmoothingOptions(graph=["sx"]), OptionsError, ["graph", "one of"]),
    ("load_records None", lambda: load_records(None), InvalidInputError, ["results file", "None"]),
    ("load_records empty name", lambda: load_records(""), InvalidInputError, ["results file", "''"]),
    ("run_experiment results None", lambda: run_experiment(lambda c, r: {}, [{"a": 1}], trials=1, seed=0, results=None), InvalidInputError, ["results", "None"]),
    ("run_experiment 1e9 workers", lambda: run_experiment(lambda c, r: {}, [{"a": 1}], trials=1, seed=0, results="unused.jsonl", workers=10**9), OptionsError, ["workers", "1000000000"]),
    ("Plan of 200001 steps", lambda: Plan(P0, [(0.0, 0.001, 0.0)] * 200_001, Needle(), [80.0, 0.0, 0.0], SCENE), PathError, ["steps", "200001"]),
    # file names that are not file names
    ("load_scene None", lambda: load_scene(None), ScenarioError, ["scene file", "NoneType"]),
    ("load_plan an int", lambda: load_plan(3), PathError, ["plan file", "int"]),
    ("Path.from_csv None", lambda: Path.from_csv(None), PathError, ["path file", "NoneType"]),
]


# --------------------------------------------------------------------------------------- FILES
GOOD_SCENE = """name = "files"
target = [80.0, 0.0, 0.0]
[workspace]
lower = [-10.0, -10.0, -10.0]
upper = [100.0, 10.0, 10.0]
[entry_zone]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 3.0
[[obstacles]]
type = "sphere"
center = [50.0, 0.0, 0.0]
radius = 3.0
"""


@functools.lru_cache(maxsize=None)
def _plan_text() -> str:
    triplets = [(0.0, 30.0, 0.0), (0.5, 20.0, 0.01), (-0.5, 20.0, 0.01)]
    plan = Plan(P0, triplets, Needle(), [0.0, 0.0, 0.0], SCENE)
    plan = Plan(P0, triplets, Needle(), plan.end.position, SCENE.with_target(plan.end.position))
    return plan.to_toml()


@functools.lru_cache(maxsize=None)
def _path_text() -> str:
    return _path(4).to_csv()


def _write(folder: FilePath, name: str, content: str | bytes) -> str:
    file = folder / name
    file.write_bytes(content.encode("utf-8") if isinstance(content, str) else content)
    return str(file)


def _scene_file(folder, content):
    return load_scene(_write(folder, "scene.toml", content))


def _plan_file(folder, content):
    return load_plan(_write(folder, "plan.toml", content))


def _plan_edit(folder, old, new, count=1):
    text = _plan_text()
    assert old in text, old
    return _plan_file(folder, text.replace(old, new, count))


def _path_file(folder, content):
    return Path.from_csv(_write(folder, "path.csv", content))


def _path_rows(folder, *rows):
    head = "\n".join(_path_text().splitlines()[:3])
    return _path_file(folder, head + "\n" + "\n".join(rows) + "\n")


def _huge(folder, name, loader):
    file = folder / name
    with file.open("wb") as handle:  # sparse: 30 MB without writing them
        handle.write(b"# comment\n")
        handle.truncate(30_000_000)
    return loader(str(file))


ROW0, ROW1 = "0,0,0,0,0,0,0,1", "20,20,0,0,0,0,0,1"
FILES = [
    # scene files
    ("scene not UTF-8", lambda d: _scene_file(d, GOOD_SCENE.encode() + b"# caf\xe9\n"), ScenarioError, ["scene file", "not UTF-8", "\\xe9"]),
    ("scene UTF-16", lambda d: _scene_file(d, GOOD_SCENE.encode("utf-16")), ScenarioError, ["scene file", "not UTF-8"]),
    ("scene NUL bytes", lambda d: _scene_file(d, GOOD_SCENE + "\x00\n"), ScenarioError, ["malformed TOML"]),
    ("scene empty", lambda d: _scene_file(d, ""), ScenarioError, ["missing keys", "entry_zone"]),
    ("scene deeply nested arrays", lambda d: _scene_file(d, "a = " + "[" * 100_000 + "]" * 100_000 + "\n"), ScenarioError, ["malformed TOML", "nested too deeply"]),
    ("scene deeply nested tables", lambda d: _scene_file(d, "a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n"), ScenarioError, ["malformed TOML"]),
    ("scene 30 MB", lambda d: _huge(d, "huge.toml", load_scene), ScenarioError, ["scene file", "larger than"]),
    ("scene a directory", lambda d: load_scene(str(d)), ScenarioError, ["cannot read scene file"]),
    ("scene missing", lambda d: load_scene(str(d / "missing.toml")), ScenarioError, ["cannot read scene file", "missing.toml"]),
    ("scene /dev/zero (endless)", lambda d: load_scene("/dev/zero"), ScenarioError, ["scene file", "not a regular file"]),
    ("scene duplicate key", lambda d: _scene_file(d, "target = [1.0, 0.0, 0.0]\n" + GOOD_SCENE), ScenarioError, ["malformed TOML"]),
    ("scene name with an escaped bell", lambda d: _scene_file(d, GOOD_SCENE.replace('name = "files"', 'name = "a\\u0007b"')), ScenarioError, ["scene name", "printable"]),
    ("scene name an int", lambda d: _scene_file(d, GOOD_SCENE.replace('name = "files"', "name = 5")), ScenarioError, ["scene name", "string", "5"]),
    ("scene workspace name a table", lambda d: _scene_file(d, GOOD_SCENE.replace("[workspace]\n", "[workspace]\nname = {a = 1}\n")), ScenarioError, ["workspace name", "string"]),
    ("scene radius a boolean", lambda d: _scene_file(d, GOOD_SCENE.replace("radius = 3.0\n[[", "radius = true\n[[")), ScenarioError, ["radius", "True"]),
    ("scene centre strings", lambda d: _scene_file(d, GOOD_SCENE.replace("center = [50.0, 0.0, 0.0]", 'center = ["50", "0", "0"]')), ScenarioError, ["center", "'50'"]),
    ("scene centre 1e400 (inf)", lambda d: _scene_file(d, GOOD_SCENE.replace("center = [50.0, 0.0, 0.0]", "center = [1e400, 0.0, 0.0]")), ScenarioError, ["center", "inf"]),
    ("scene target nan", lambda d: _scene_file(d, GOOD_SCENE.replace("target = [80.0, 0.0, 0.0]", "target = [nan, 0.0, 0.0]")), ScenarioError, ["target", "nan"]),
    ("scene target 2 numbers", lambda d: _scene_file(d, GOOD_SCENE.replace("target = [80.0, 0.0, 0.0]", "target = [80.0, 0.0]")), ScenarioError, ["target", "(3,)", "(2,)"]),
    ("scene target a table", lambda d: _scene_file(d, GOOD_SCENE.replace("target = [80.0, 0.0, 0.0]", "target = {x = 1}")), ScenarioError, ["target"]),
    ("scene target at the entry centre", lambda d: _scene_file(d, GOOD_SCENE.replace("target = [80.0, 0.0, 0.0]", "target = [0.0, 0.0, 0.0]")), ScenarioError, ["coincides", "entry-zone centre"]),
    ("scene obstacles a string", lambda d: _scene_file(d, GOOD_SCENE.split("[[obstacles]]")[0].replace('name = "files"', 'name = "files"\nobstacles = "none"')), ScenarioError, ["obstacles", "array of tables"]),
    ("scene obstacle an array", lambda d: _scene_file(d, GOOD_SCENE.split("[[obstacles]]")[0].replace('name = "files"', 'name = "files"\nobstacles = [[1, 2]]')), ScenarioError, ["obstacles[0]"]),
    ("scene entry zone a cylinder", lambda d: _scene_file(d, GOOD_SCENE.replace('type = "sphere"\ncenter = [0.0', 'type = "cylinder"\ncenter = [0.0', 1)), ScenarioError, ["entry_zone", "cylinder"]),
    ("scene needle_radius key", lambda d: _scene_file(d, "needle_radius = 0.5\n" + GOOD_SCENE), ScenarioError, ["needle_radius", "needle_opt.Needle"]),
    # plan files
    ("plan not UTF-8", lambda d: _plan_file(d, _plan_text().encode() + b"# \xff\n"), PathError, ["plan file", "not UTF-8"]),
    ("plan 30 MB", lambda d: _huge(d, "huge_plan.toml", load_plan), PathError, ["plan file", "larger than"]),
    ("plan nested too deeply", lambda d: _plan_file(d, "a = " + "[" * 100_000 + "]" * 100_000 + "\n"), PathError, ["plan file", "nested too deeply"]),
    ("plan missing =", lambda d: _plan_edit(d, "version = 1", "version 1"), PathError, ["plan file", "not valid TOML"]),
    ("plan version a string", lambda d: _plan_edit(d, "version = 1", 'version = "1"'), PathError, ["version", "'1'"]),
    ("plan version true", lambda d: _plan_edit(d, "version = 1", "version = true"), PathError, ["version", "True"]),
    ("plan version 1.0", lambda d: _plan_edit(d, "version = 1", "version = 1.0"), PathError, ["version", "1.0"]),
    ("plan format missing", lambda d: _plan_edit(d, 'format = "needle-opt plan"\n', ""), PathError, ["not a needle-opt plan file"]),
    ("plan extra key", lambda d: _plan_edit(d, "version = 1", "version = 1\ncolour = 'red'"), PathError, ["unknown key", "colour"]),
    ("plan extra steps key", lambda d: _plan_edit(d, "[steps]", "[steps]\nspeed_mm_s = [1.0, 1.0, 1.0]"), PathError, ["unknown key", "speed_mm_s", "steps"]),
    ("plan extra needle key", lambda d: _plan_edit(d, "[needle]", "[needle]\nstiffness = 3.0"), OptionsError, ["unknown key", "stiffness"]),
    ("plan missing needle", lambda d: _plan_file(d, _plan_text().replace("[needle]", "[needle_]")), PathError, ["unknown key", "needle_"]),
    ("plan missing entry", lambda d: _plan_file(d, _plan_text().replace("[entry]", "[entry.extra]")), PathError, ["[entry]", "position"]),
    ("plan missing a steps column", lambda d: _plan_edit(d, "theta_rad = ", "theta = "), PathError, ["steps", "theta_rad"]),
    ("plan entry quaternion strings", lambda d: _plan_edit(d, "quaternion = [0.0, 0.0, 0.0, 1.0]", 'quaternion = ["0", "0", "0", "1"]'), PathError, ["entry quaternion", "'0'"]),
    ("plan entry position 2 numbers", lambda d: _plan_edit(d, "position = [0.0, 0.0, 0.0]", "position = [0.0, 0.0]"), PathError, ["entry position", "(3,)"]),
    ("plan target a string", lambda d: _plan_file(d, _plan_text().replace("target = [", 'target = "here"\nold_target = [', 1)), PathError, ["unknown key", "old_target"]),
    ("plan lengths a string", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", 'length_mm = "70"'), PathError, ["length_mm", "'70'"]),
    ("plan lengths booleans", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [true, true, true]"), PathError, ["length_mm", "bool"]),
    ("plan lengths nested (10 numbers a row)", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [[30.0, 20.0, 20.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]]"), PathError, ["length_mm", "(N,)", "(1, 10)"]),
    ("plan columns of different lengths", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [30.0, 20.0, 20.0, 5.0]"), PathError, ["different lengths", "length_mm 4"]),
    ("plan NaN length", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [nan, 20.0, 20.0]"), PathError, ["length_mm", "nan"]),
    ("plan inf theta", lambda d: _plan_edit(d, "theta_rad = [0.0,", "theta_rad = [inf,"), PathError, ["theta_rad", "inf"]),
    ("plan negative length", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [30.0, -20.0, 20.0]"), PathError, ["triplet 2", "length", "-20.0"]),
    ("plan zero length", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [30.0, 0.0, 20.0]"), PathError, ["triplet 2", "length", "0.0"]),
    ("plan 3 km long", lambda d: _plan_edit(d, "length_mm = [30.0, 20.0, 20.0]", "length_mm = [1000.0, 1000.0, 1000.0]"), PathError, ["plan length", "3000", "2000"]),
    ("plan curvature above kappa_max", lambda d: _plan_edit(d, "curvature_per_mm = [0.0, 0.01, 0.01]", "curvature_per_mm = [0.0, 0.05, 0.01]"), PathError, ["triplet 2", "curvature", "0.05"]),
    ("plan duty cycle edited", lambda d: _plan_edit(d, "duty_cycle = [1.0,", "duty_cycle = [0.5,"), PathError, ["step 1", "duty_cycle", "0.5"]),
    ("plan needle kmax a string", lambda d: _plan_edit(d, "max_curvature = 0.04", 'max_curvature = "1/25"'), OptionsError, ["max_curvature", "'1/25'"]),
    ("plan needle spin 1e-9", lambda d: _plan_edit(d, "spin_length = 1.0", "spin_length = 1e-9"), OptionsError, ["spin_length", "1e-09"]),
    ("plan edited digest", lambda d: _plan_file(d, _plan_text().replace('scene_digest = "', 'scene_digest = "0')), PathError, ["digest", "edited"]),
    ("plan edited scene", lambda d: _plan_file(d, _plan_text().replace("center = [50.0, 0.0, 0.0]\nradius = 3.0", "center = [50.0, 0.0, 0.0]\nradius = 3.5")), PathError, ["digest", "edited"]),
    ("plan old CSV", lambda d: _plan_file(d, "# needle-opt plan v1\ntheta,length,curvature\n0,1,0\n"), PathError, ["old CSV plan"]),
    ("plan not a table at top", lambda d: plan_from_dict([1, 2]), PathError, ["plan", "table"]),
    # path files
    ("path not UTF-8", lambda d: _path_file(d, _path_text().encode() + b"\xff\n"), PathError, ["path file", "not UTF-8"]),
    ("path 30 MB", lambda d: _huge(d, "huge.csv", Path.from_csv), PathError, ["path file", "larger than"]),
    ("path empty", lambda d: _path_file(d, ""), PathError, ["path file", "header"]),
    ("path header only", lambda d: _path_rows(d), PathError, ["path file", "at least two pose rows", "0"]),
    ("path one row", lambda d: _path_rows(d, ROW0), PathError, ["at least two pose rows", "1"]),
    ("path bad number", lambda d: _path_rows(d, ROW0, "20,abc,0,0,0,0,0,1"), PathError, ["line 5", "'abc'", "not a number"]),
    ("path semicolons", lambda d: _path_file(d, _path_text().replace(",", ";")), PathError, ["header"]),
    ("path semicolon rows", lambda d: _path_rows(d, ROW0.replace(",", ";"), ROW1.replace(",", ";")), PathError, ["line 4", "1 comma-separated", "expected 8"]),
    ("path tabs", lambda d: _path_rows(d, ROW0.replace(",", "\t"), ROW1), PathError, ["line 4", "expected 8"]),
    ("path ragged row (9)", lambda d: _path_rows(d, ROW0, ROW1 + ",1"), PathError, ["line 5", "9 comma-separated"]),
    ("path short row (7)", lambda d: _path_rows(d, ROW0, ROW1.rsplit(",", 1)[0]), PathError, ["line 5", "7 comma-separated"]),
    ("path row of 10 numbers", lambda d: _path_rows(d, ROW0, ROW1 + ",1,2"), PathError, ["line 5", "10 comma-separated"]),
    ("path row of 16 (two rows in one)", lambda d: _path_rows(d, ROW0 + "," + ROW1), PathError, ["line 4", "16 comma-separated"]),
    ("path NaN position", lambda d: _path_rows(d, ROW0, "20,nan,0,0,0,0,0,1"), PathError, ["line 5", "non-finite"]),
    ("path NaN arc length", lambda d: _path_rows(d, ROW0, "nan,20,0,0,0,0,0,1"), PathError, ["line 5", "non-finite"]),
    ("path inf quaternion", lambda d: _path_rows(d, ROW0, "20,20,0,0,0,0,inf,1"), PathError, ["line 5", "non-finite"]),
    ("path empty field", lambda d: _path_rows(d, ROW0, "20,20,,0,0,0,0,1"), PathError, ["line 5", "''", "not a number"]),
    ("path repeated pose", lambda d: _path_rows(d, ROW0, ROW0), PathError, ["path file", "coincide"]),
    ("path zero quaternion", lambda d: _path_rows(d, ROW0, "20,20,0,0,0,0,0,0"), PathError, ["path file", "quaternions", "row 1"]),
    ("path 1e9 mm", lambda d: _path_rows(d, ROW0, "1e9,1e9,0,0,0,0,0,1"), PathError, ["path file", "positions", "within"]),
    ("path a directory", lambda d: Path.from_csv(str(d)), PathError, ["cannot read path file"]),
]


# ----------------------------------------------------------------------------------------- CLI
def _cli_scene(d):
    return _write(d, "cli_scene.toml", GOOD_SCENE)


CLI = [
    ("plan --seed -1", lambda d: ["plan", "--seed", "-1", "--out", str(d / "p.toml")], ["--seed", "-1", ">= 0"]),
    ("plan --seed 1.5", lambda d: ["plan", "--seed", "1.5", "--out", str(d / "p.toml")], ["--seed", "1.5"]),
    ("simulate --seed -3", lambda d: ["simulate", "--seed", "-3", "--out", str(d / "o")], ["--seed", "-3"]),
    ("scene show --out x.unknownext", lambda d: ["scene", "show", "--out", str(d / "x.unknownext")], ["--out", ".unknownext", ".png"]),
    ("plan --plot x.docx", lambda d: ["plan", "--plot", str(d / "x.docx"), "--out", str(d / "p.toml")], ["--plot", ".docx"]),
    ("smooth --plot x.unknownext", lambda d: ["smooth", _write(d, "plan.toml", _plan_text()), "--plot", str(d / "x.unknownext")], ["--plot", ".unknownext"]),
    ("simulate --torsional-lag 200 (degrees)", lambda d: ["simulate", "--torsional-lag", "200", "--out", str(d / "o")], ["--torsional-lag", "200", "degrees"]),
    ("simulate --torsional-lag -5", lambda d: ["simulate", "--torsional-lag", "-5", "--out", str(d / "o")], ["--torsional-lag", "-5", "degrees"]),
    ("simulate --trials 1e9 (hung)", lambda d: ["simulate", "--trials", "1000000000", "--out", str(d / "o")], ["--trials", "10000"]),
    ("demo --trials 1e9 (hung)", lambda d: ["demo", "--trials", "1000000000", "--out", str(d / "o")], ["--trials", "10000"]),
    ("simulate --noise 1e300", lambda d: ["simulate", "--noise", "1e300", "--out", str(d / "o")], ["noise", "1e+300"]),
    ("simulate --noise nan", lambda d: ["simulate", "--noise", "nan", "--out", str(d / "o")], ["noise", "nan"]),
    ("plan --goal-bias nan", lambda d: ["plan", "--goal-bias", "nan", "--out", str(d / "p.toml")], ["goal_bias", "nan"]),
    ("plan --max-curvature 1e300", lambda d: ["plan", "--max-curvature", "1e300", "--out", str(d / "p.toml")], ["max_curvature", "1e+300"]),
    ("plan --max-curvature 1/0", lambda d: ["plan", "--max-curvature", "1/0"], ["--max-curvature", "1/0"]),
    ("plan --spin-length 1e-9", lambda d: ["plan", "--spin-length", "1e-9", "--out", str(d / "p.toml")], ["spin_length", "1e-09"]),
    ("plan --segment-length 1e300", lambda d: ["plan", "--segment-length", "1e300", "--out", str(d / "p.toml")], ["segment_length", "1e+300"]),
    ("simulate --horizon 1e9", lambda d: ["simulate", "--controller", "mpc", "--horizon", "1000000000", "--out", str(d / "o")], ["horizon", "1000000000"]),
    ("scene check not UTF-8", lambda d: ["scene", "check", _write(d, "s.toml", GOOD_SCENE.encode() + b"\xe9\n")], ["not UTF-8"]),
    ("scene check UTF-8 BOM is fine", None, None),  # see test_a_byte_order_mark_is_accepted
    ("scene check deeply nested", lambda d: ["scene", "check", _write(d, "s.toml", "a = " + "[" * 100_000 + "]" * 100_000)], ["nested too deeply"]),
    ("scene check 30 MB", lambda d: ["scene", "check", str(d / "huge.toml")] if _huge(d, "huge.toml", lambda f: f) else [], ["larger than"]),
    ("scene check a directory", lambda d: ["scene", "check", str(d)], ["cannot read scene file"]),
    ("scene check /dev/zero", lambda d: ["scene", "check", "/dev/zero"], ["not a regular file"]),
    ("scene check control character name", lambda d: ["scene", "check", _write(d, "s.toml", GOOD_SCENE.replace('"files"', '"a\\u001bb"'))], ["scene name", "printable"]),
    ("scene check target at the entry", lambda d: ["scene", "check", _write(d, "s.toml", GOOD_SCENE.replace("target = [80.0", "target = [0.0"))], ["coincides"]),
    ("scene show entry zone in an obstacle", lambda d: ["scene", "show", _write(d, "s.toml", GOOD_SCENE.replace("center = [50.0, 0.0, 0.0]\nradius = 3.0", "center = [0.0, 0.0, 0.0]\nradius = 9.0")), "--out", str(d / "s.png")], ["entirely inside"]),
    ("plan on a bad scene", lambda d: ["plan", "--scene", _write(d, "s.toml", GOOD_SCENE.replace("radius = 3.0\n[[", "radius = -3.0\n[[")), "--out", str(d / "p.toml")], ["radius", "-3.0"]),
    ("smooth plan not UTF-8", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().encode() + b"\xff")], ["plan file", "not UTF-8"]),
    ("smooth plan missing =", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().replace("version = 1", "version 1"))], ["not valid TOML"]),
    ("smooth plan 10 numbers a row", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().replace("length_mm = [30.0, 20.0, 20.0]", "length_mm = [[30.0, 20.0, 20.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]]"))], ["length_mm", "(1, 10)"]),
    ("smooth plan NaN length", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().replace("length_mm = [30.0,", "length_mm = [nan,"))], ["length_mm", "nan"]),
    ("smooth plan curvature above kappa_max", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().replace("curvature_per_mm = [0.0, 0.01", "curvature_per_mm = [0.0, 0.5"))], ["curvature", "0.5"]),
    ("smooth plan edited digest", lambda d: ["smooth", _write(d, "plan.toml", _plan_text().replace('scene_digest = "', 'scene_digest = "f'))], ["digest"]),
    ("smooth plan a directory", lambda d: ["smooth", str(d)], ["cannot read plan file"]),
    ("simulate --plan deeply nested", lambda d: ["simulate", "--plan", _write(d, "plan.toml", "a = " + "{b = " * 3000 + "1" + "}" * 3000), "--out", str(d / "o")], ["plan file", "TOML"]),
    ("simulate --path not UTF-8", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text().encode() + b"\xff\n"), "--scene", _cli_scene(d), "--out", str(d / "o")], ["path file", "not UTF-8"]),
    ("simulate --path bad number", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text().replace("\n0,", "\nzero,", 1)), "--scene", _cli_scene(d), "--out", str(d / "o")], ["line 4", "'zero'"]),
    ("simulate --path semicolons", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text().replace(",", ";")), "--scene", _cli_scene(d), "--out", str(d / "o")], ["header"]),
    ("simulate --path ragged", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text().rstrip("\n") + ",1\n"), "--scene", _cli_scene(d), "--out", str(d / "o")], ["9 comma-separated"]),
    ("simulate --path header only", lambda d: ["simulate", "--path", _write(d, "p.csv", "\n".join(_path_text().splitlines()[:3])), "--scene", _cli_scene(d), "--out", str(d / "o")], ["at least two pose rows"]),
    ("simulate --path NaN position (multi-line repr)", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text().replace("\n0,0,", "\n0,nan,", 1)), "--scene", _cli_scene(d), "--out", str(d / "o")], ["non-finite"]),
    ("view a non-UTF-8 source", lambda d: ["view", _write(d, "s.toml", b"\xff\xfe"), "--out", str(d / "v.html")], ["not UTF-8"]),
    ("view non-UTF-8 trials", lambda d: ["view", _write(d, "plan.toml", _plan_text()), "--trials", _write(d, "t.csv", b"\xff\xfe\x00"), "--out", str(d / "v.html")], ["trials file", "not UTF-8"]),
    ("view --seed-plan a scene", lambda d: ["view", _write(d, "plan.toml", _plan_text()), "--seed-plan", _cli_scene(d), "--out", str(d / "v.html")], ["not a needle-opt plan file"]),
    ("simulate --path without --scene", lambda d: ["simulate", "--path", _write(d, "p.csv", _path_text()), "--out", str(d / "o")], ["--scene"]),
]
CLI = [c for c in CLI if c[1] is not None]


# ----------------------------------------------------------------------------------------- tests
def _check_error(case, info, error, fragments):
    exc = info.value
    assert isinstance(exc, error), f"{case}: {type(exc).__name__} is not {error.__name__}"
    assert isinstance(exc, BaseError) and isinstance(exc, ValueError), f"{case}: {type(exc).__mro__} is not a needle-opt ValueError"
    message = str(exc)
    assert "\n" not in message, f"{case}: message spans lines: {message!r}"
    for fragment in fragments:
        assert fragment.lower() in message.lower(), f"{case}: {fragment!r} not in {message!r}"


@pytest.mark.filterwarnings("error")  # a warning (ComplexWarning, overflow) is not an answer
@pytest.mark.parametrize("case, call, error, fragments", API, ids=[c[0] for c in API])
def test_hostile_api_input_raises_a_named_error(case, call, error, fragments):
    with pytest.raises(Exception) as info:
        call()
    _check_error(case, info, error, fragments)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("case, call, error, fragments", FILES, ids=[c[0] for c in FILES])
def test_hostile_file_raises_a_named_error(case, call, error, fragments, tmp_path):
    with pytest.raises(Exception) as info:
        call(tmp_path)
    _check_error(case, info, error, fragments)


@pytest.mark.parametrize("case, argv, fragments", CLI, ids=[c[0] for c in CLI])
def test_hostile_cli_input_is_one_line_and_exit_2(case, argv, fragments, tmp_path, capsys):
    try:
        code = main(argv(tmp_path))
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    captured = capsys.readouterr()
    err = captured.err
    assert code == 2, f"{case}: exit code {code}, stderr {err!r}"
    assert err.count("\n") == 1 and err.endswith("\n"), f"{case}: stderr is not one line: {err!r}"
    assert "Traceback" not in err and "error" in err
    for fragment in fragments:
        assert fragment.lower() in err.lower(), f"{case}: {fragment!r} not in {err!r}"


def test_the_tables_are_large_enough():
    counts = {"API": len(API), "files": len(FILES), "CLI": len(CLI)}
    assert sum(counts.values()) >= 150, counts
    assert min(counts.values()) >= 30, counts


# ------------------------------------------------------------------ properties that are not errors
def test_frozen_arrays_cannot_be_made_writable_again():
    pose = move(P0, 0.3, 5.0, 0.02)
    path = _path()
    plan = Plan(P0, STRAIGHT, Needle(), [80.0, 0.0, 0.0], SCENE)
    arrays = {
        "Pose.position": pose.position,
        "Pose.quaternion": pose.quaternion,
        "Pose(...) position": Pose([1.0, 2.0, 3.0]).position,
        "Scene.target": SCENE.target,
        "Sphere.center": SCENE.obstacles[0].center,
        "Box.lower": W.lower,
        "Path.positions": path.positions,
        "Path.quaternions": path.quaternions,
        "Plan.target": plan.target,
        "PoseEstimate.position": NeedleEKF(P0).estimate.position,
        "PoseEstimate.covariance": NeedleEKF(P0).estimate.covariance,
    }
    for name, array in arrays.items():
        before = array.copy()
        with pytest.raises(ValueError):
            array.setflags(write=True)
        with pytest.raises(ValueError):
            array[0] = 99.0
        assert np.array_equal(array, before), name
    # a pickled or deep-copied pose (or estimate) is as read-only as the original
    import copy
    import pickle

    estimate = NeedleEKF(pose).estimate
    for source, clone in ((pose, pickle.loads(pickle.dumps(pose))), (pose, copy.deepcopy(pose)), (estimate, pickle.loads(pickle.dumps(estimate)))):
        assert type(clone) is type(source) and np.array_equal(clone.position, source.position) and np.array_equal(clone.quaternion, source.quaternion)
        for array in (clone.position, clone.quaternion):
            with pytest.raises(ValueError):
                array.setflags(write=True)
    restored = pickle.loads(pickle.dumps(estimate))
    assert type(restored) is type(estimate) and np.array_equal(restored.covariance, estimate.covariance)
    with pytest.raises(ValueError):
        restored.covariance.setflags(write=True)
    # the same for scenes (with their shapes), plans and paths, also after use: a scene that has
    # built its (unpicklable) fcl checker pickles without it and rebuilds it on demand
    plan.path(1.0)
    verdict = SCENE.arc_is_free(P0, STRAIGHT[0])  # builds the fcl checker
    assert SCENE.__dict__.get("collision_checker") is not None
    for source in (SCENE, plan, path):
        for clone in (pickle.loads(pickle.dumps(source)), copy.deepcopy(source)):
            writable = [name for name, array in _arrays_of(clone) if array.flags.writeable]
            assert writable == [], (type(source).__name__, writable)
            for name, array in _arrays_of(clone):
                with pytest.raises(ValueError):
                    array.setflags(write=True)
    clone = pickle.loads(pickle.dumps(plan))
    assert clone.scene.digest == SCENE.digest and clone.scene.arc_is_free(P0, STRAIGHT[0]) == verdict
    assert np.array_equal(clone.path(1.0).positions, plan.path(1.0).positions)
    assert len(list(_arrays_of(SCENE))) >= 4 and len(list(_arrays_of(path))) >= 5  # the walk sees them
    # the caller's own array stays the caller's: a pose does not alias it
    source = np.array([1.0, 2.0, 3.0])
    held = Pose(source)
    source[0] = -5.0
    assert held.position[0] == 1.0


def _arrays_of(obj, prefix="", depth=0):
    """(name, array) of every numpy array reachable through attributes, tuples and lists."""
    if isinstance(obj, np.ndarray):
        yield prefix, obj
    elif depth < 4 and isinstance(obj, (tuple, list)):
        for i, item in enumerate(obj):
            yield from _arrays_of(item, f"{prefix}[{i}]", depth + 1)
    elif depth < 4 and type(obj).__module__.startswith("needle_opt"):
        for key, value in vars(obj).items():
            yield from _arrays_of(value, f"{prefix}.{key}", depth + 1)


def test_scene_names_round_trip_through_toml(tmp_path):
    scene = Scene(
        Box([-10, -10, -10], [100, 10, 10], name='skull "box" \\ ✓'),
        (Sphere([50, 0, 0], 3.0, name="ventricle 脑室"), Cylinder([30, -5, 0], [30, 5, 0], 1.0, name="vessel ‘A’")),
        Sphere([0, 0, 0], 3.0, name="Kocher's point"),
        [80, 0, 0],
        target_region=Box([70, -5, -5], [90, 5, 5], name="STN région"),
        name="naïve ⚕ scene 🧠",
    )
    file = tmp_path / "named.toml"
    scene.to_toml(file)
    back = load_scene(file)
    assert back.name == scene.name and back.digest == scene.digest
    assert back.workspace.name == scene.workspace.name
    assert back.target_region.name == scene.target_region.name
    assert back.entry_zone.name == scene.entry_zone.name
    assert [o.name for o in back.obstacles] == [o.name for o in scene.obstacles]


def test_a_byte_order_mark_is_accepted(tmp_path, capsys):
    scene_file = _write(tmp_path, "bom.toml", b"\xef\xbb\xbf" + GOOD_SCENE.encode())
    assert load_scene(scene_file).name == "files"
    plan_file = _write(tmp_path, "bom_plan.toml", b"\xef\xbb\xbf" + _plan_text().encode())
    assert load_plan(plan_file).length == pytest.approx(70.0)
    path_file = _write(tmp_path, "bom.csv", b"\xef\xbb\xbf" + _path_text().encode())
    assert Path.from_csv(path_file).length == pytest.approx(20.0)
    assert main(["scene", "check", scene_file]) == 0
    assert "valid" in capsys.readouterr().out


def test_a_written_path_file_reads_back_exactly(tmp_path):
    path = Path.from_triplets(P0, [(0.0, 10.0, 0.02), (1.0, 15.0, 0.03)]).interpolate(2.0)
    back = Path.from_csv(_write(tmp_path, "p.csv", path.to_csv()))
    assert np.array_equal(back.positions, path.positions) and np.array_equal(back.quaternions, path.quaternions)


def test_a_planner_whose_entry_zone_is_blocked_says_so_at_once():
    # a sphere of radius 2 at the centre of a zone of radius 3: the zone is not inside it (a valid
    # scene), but no entry point is farther than 1 mm from it, below radius + margin = 1.5 mm
    scene = Scene(W, (Sphere([0.0, 0.0, 0.0], 2.0, name="bone"),), Sphere([0.0, 0.0, 0.0], 3.0), [80.0, 0.0, 0.0])
    for variant in ("improved", "legacy", "paper"):
        result = RRTPlanner(scene, Needle(), RRTOptions(time_limit=60.0, variant=variant)).plan(np.random.default_rng(0))
        assert not result.success and result.iterations == 0, variant
        assert "entry zone blocked" in result.message and "1.500" in result.message, (variant, result.message)
    # a zone with a free part is not refused: the planner finds an entry there
    partly = Scene(W, (Sphere([0.0, 0.0, -4.2], 2.0, name="bone"),), Sphere([0.0, 0.0, 0.0], 3.0), [80.0, 0.0, 0.0])
    assert RRTPlanner(partly, Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng(0)).success


def test_verification_names_the_wall_not_fcl_for_a_target_on_it():
    scene = Scene(W, (), E, [60.0, 10.0, 0.0])  # y = 10 is the workspace wall
    entry = Pose.looking_along([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    triplet = get_triplet(entry, scene.target)
    report = verify_plan(scene, entry, [triplet], needle=Needle(), margin=1.0)
    assert not report.ok
    assert all("fcl" not in r for r in report.reasons), report.reasons
    assert any("workspace wall" in r for r in report.reasons), report.reasons


def test_the_planner_names_the_wall_and_an_outside_start():
    wall = Scene(W, (), E, [60.0, 10.0, 0.0])
    result = RRTPlanner(wall, Needle(), RRTOptions(time_limit=0.3, max_iterations=200)).plan(np.random.default_rng(0))
    assert not result.success and "workspace wall" in result.message and "fcl" not in result.message, result.message
    outside = RRTPlanner(SCENE, Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng(0), start=Pose([200.0, 0.0, 0.0]))
    assert not outside.success and outside.iterations == 0 and "outside the workspace" in outside.message


def test_verification_never_passes_on_nan_even_through_numpy_scalars():
    for bad in (np.float64("nan"), np.float32("nan")):
        with pytest.raises(InvalidInputError, match="margin"):
            _verify(margin=bad)
    assert _verify(margin=1.0, scene=Scene(W, (), E, [80.0, 0.0, 0.0])).ok  # a real margin passes: the test can fail


@pytest.mark.slow
def test_module_entry_point_prints_one_line_without_traceback(tmp_path):
    bad_scene = _write(tmp_path, "bad.toml", GOOD_SCENE.encode() + b"\xff\xfe\n")
    bad_path = _write(tmp_path, "bad.csv", _path_text().replace("\n0,", "\n0;", 1))
    for argv, fragment in (
        (["scene", "check", bad_scene], "not UTF-8"),
        (["plan", "--seed", "-1"], "--seed"),
        (["simulate", "--path", bad_path, "--scene", _cli_scene(tmp_path), "--out", str(tmp_path / "o")], "line 4"),
    ):
        run = subprocess.run([sys.executable, "-m", "needle_opt", *argv], capture_output=True, text=True, timeout=120)
        assert run.returncode == 2, (argv, run.stderr)
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, (argv, run.stderr)
        assert fragment in run.stderr, (argv, run.stderr)
