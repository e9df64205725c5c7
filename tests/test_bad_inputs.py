"""Every bad input at the public boundary raises the documented ValueError subclass, naming the field
and the bad value; none surfaces as a TypeError, IndexError, ZeroDivisionError or solver crash.
The CLI turns the same errors into one line with exit code 2."""

import numpy as np

from needle_opt.needle import Needle
import pytest

from mpc import LookAheadController, MPCWeights, RecedingHorizonController
from needle_opt import (
    Box,
    Cylinder,
    InvalidInputError,
    OptionsError,
    Path,
    PathError,
    Pose,
    Scene,
    ScenarioError,
    Sphere,
    TruncatedCone,
    UnknownOptionError,
    dbs_scene,
    duty_cycle_from_curvature,
    get_triplet,
    is_reachable,
    move,
)
from needle_opt.estimation import EKFOptions, NeedleEKF
from needle_opt.experiments.runner import run_experiment
from needle_opt.model.kinematics import duty_cycled_insertion
from needle_opt.loop.plant import PlantOptions
from needle_opt.reference_paths import dbs_path
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.smoothing import SmoothingOptions, smooth
from rrt import RRTOptions, RRTPlanner

NAN, INF = float("nan"), float("inf")
POSE = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
WORKSPACE = Box([-10.0, -10.0, -10.0], [100.0, 10.0, 10.0])
ENTRY = Sphere([0.0, 0.0, 0.0], 3.0)


def _scene(**changes):
    kwargs = dict(workspace=WORKSPACE, obstacles=(Sphere([50.0, 0.0, 0.0], 3.0),), entry_zone=ENTRY, target=[80.0, 0.0, 0.0])
    kwargs.update(changes)
    return Scene(**kwargs)


def _toml(text):
    import tempfile

    from needle_opt import load_scene

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as handle:
        handle.write(text)
    return load_scene(handle.name)


GOOD_TOML = """
target = [80.0, 0.0, 0.0]
[workspace]
lower = [-10.0, -10.0, -10.0]
upper = [100.0, 10.0, 10.0]
[entry_zone]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 3.0
"""

# (case id, callable, exception type, substrings the message must contain: field and bad value)
CASES = [
    # --- poses and quaternions
    ("pose NaN position", lambda: Pose([0.0, NAN, 0.0]), InvalidInputError, ["position", "nan"]),
    ("pose inf position", lambda: Pose([INF, 0.0, 0.0]), InvalidInputError, ["position", "inf"]),
    ("pose 2-D position", lambda: Pose([0.0, 0.0]), InvalidInputError, ["position", "(3,)", "(2,)"]),
    ("pose zero quaternion", lambda: Pose([0, 0, 0], [0, 0, 0, 0]), InvalidInputError, ["quaternion", "non-zero", "[0.0, 0.0, 0.0, 0.0]"]),
    ("pose NaN quaternion", lambda: Pose([0, 0, 0], [NAN, 0, 0, 1]), InvalidInputError, ["quaternion", "nan"]),
    ("pose non-unit quaternion", lambda: Pose([0, 0, 0], [0, 0, 0, 2.0]), InvalidInputError, ["quaternion", "norm 2"]),
    ("pose 3-element quaternion", lambda: Pose([0, 0, 0], [0, 0, 1]), InvalidInputError, ["quaternion", "(4,)"]),
    ("pose string position", lambda: Pose("abc"), InvalidInputError, ["position", "abc"]),
    # --- kinematics
    ("move negative length", lambda: move(POSE, 0.0, -1.0, 0.01), InvalidInputError, ["length", "-1.0"]),
    ("move negative curvature", lambda: move(POSE, 0.0, 1.0, -0.01), InvalidInputError, ["curvature", "-0.01"]),
    ("move NaN theta", lambda: move(POSE, NAN, 1.0, 0.01), InvalidInputError, ["theta", "nan"]),
    ("move not a pose", lambda: move([0, 0, 0], 0.0, 1.0, 0.01), InvalidInputError, ["pose", "list"]),
    ("get_triplet NaN point", lambda: get_triplet(POSE, [1.0, NAN, 0.0]), InvalidInputError, ["point", "nan"]),
    ("is_reachable kmax 0", lambda: is_reachable(POSE, [5.0, 1.0, 0.0], 0.0), InvalidInputError, ["max_curvature", "0.0"]),
    ("duty cycle kmax negative", lambda: duty_cycle_from_curvature(0.01, -0.04), InvalidInputError, ["max_curvature", "-0.04"]),
    ("duty cycle curvature > kmax", lambda: duty_cycle_from_curvature(0.05, 0.04), InvalidInputError, ["curvature", "0.05"]),
    ("duty-cycled spin length 0", lambda: duty_cycled_insertion(POSE, 0.0, 1.0, 0.01, 0.04, 0.0), InvalidInputError, ["spin_length", "0.0"]),
    # --- primitives
    ("sphere radius 0", lambda: Sphere([0, 0, 0], 0.0), ScenarioError, ["radius", "0.0"]),
    ("sphere radius negative", lambda: Sphere([0, 0, 0], -2.0), ScenarioError, ["radius", "-2.0"]),
    ("sphere inf centre", lambda: Sphere([0, INF, 0], 1.0), ScenarioError, ["center", "inf"]),
    ("cylinder radius 0", lambda: Cylinder([0, 0, 0], [1, 0, 0], 0.0), ScenarioError, ["radius", "0.0"]),
    ("cylinder zero length", lambda: Cylinder([1, 2, 3], [1, 2, 3], 1.0), ScenarioError, ["zero-length", "[1.0, 2.0, 3.0]"]),
    ("cone both radii 0", lambda: TruncatedCone([0, 0, 0], [5, 0, 0], 0.0, 0.0), ScenarioError, ["radius", "0.0"]),
    ("cone negative radius", lambda: TruncatedCone([0, 0, 0], [5, 0, 0], -1.0, 2.0), ScenarioError, ["start_radius", "-1.0"]),
    ("cone zero length", lambda: TruncatedCone([0, 0, 0], [0, 0, 0], 1.0, 2.0), ScenarioError, ["zero-length", "[0.0, 0.0, 0.0]"]),
    ("box lower == upper", lambda: Box([0, 0, 0], [1, 0, 1]), ScenarioError, ["lower", "upper", "[1.0, 0.0, 1.0]"]),
    ("box lower > upper", lambda: Box([5, 0, 0], [1, 1, 1]), ScenarioError, ["lower", "[5.0, 0.0, 0.0]"]),
    ("box wrong shape", lambda: Box([0, 0], [1, 1]), ScenarioError, ["lower", "(3,)", "(2,)"]),
    # --- scenes
    ("target inside obstacle", lambda: _scene(target=[50.0, 1.0, 0.0]), ScenarioError, ["target", "[50.0, 1.0, 0.0]", "inside obstacle"]),
    ("target outside workspace", lambda: _scene(target=[200.0, 0.0, 0.0]), ScenarioError, ["target", "[200.0, 0.0, 0.0]", "outside the workspace"]),
    ("target NaN", lambda: _scene(target=[NAN, 0.0, 0.0]), ScenarioError, ["target", "nan"]),
    ("entry zone outside workspace", lambda: _scene(entry_zone=Sphere([0.0, 50.0, 0.0], 3.0)), ScenarioError, ["entry_zone", "workspace"]),
    ("needle radius negative", lambda: Needle(radius=-0.5), OptionsError, ["radius", "-0.5"]),
    ("obstacle of wrong type", lambda: _scene(obstacles=("sphere",)), ScenarioError, ["obstacles[0]", "str"]),
    ("malformed TOML", lambda: _toml("target = [1, 2"), ScenarioError, ["malformed TOML"]),
    ("unknown TOML key", lambda: _toml(GOOD_TOML + "colour = 'red'\n"), ScenarioError, ["unknown key", "colour"]),
    ("unknown obstacle key", lambda: _toml(GOOD_TOML + "[[obstacles]]\ntype = 'sphere'\ncenter = [50, 0, 0]\nradius = 2\nradiuss = 3\n"), ScenarioError, ["unknown key", "radiuss"]),
    ("unknown obstacle type", lambda: _toml(GOOD_TOML + "[[obstacles]]\ntype = 'torus'\n"), ScenarioError, ["type", "torus"]),
    ("missing TOML keys", lambda: _toml("target = [80.0, 0.0, 0.0]\n"), ScenarioError, ["missing keys", "'entry_zone', 'workspace'"]),
    ("TOML radius as string", lambda: _toml(GOOD_TOML.replace("radius = 3.0", "radius = 'big'")), ScenarioError, ["radius", "big"]),
    # --- paths
    ("path one pose", lambda: Path([[0, 0, 0]], [[0, 0, 0, 1]]), PathError, ["at least two poses", "1"]),
    ("path zero poses", lambda: Path(np.zeros((0, 3)), np.zeros((0, 4))), PathError, ["at least two poses", "0"]),
    ("path wrong position shape", lambda: Path(np.zeros((3, 2)), np.tile([0, 0, 0, 1.0], (3, 1))), PathError, ["positions", "(N, 3)", "(3, 2)"]),
    ("path zero quaternion", lambda: Path([[0, 0, 0], [1, 0, 0]], [[0, 0, 0, 1], [0, 0, 0, 0]]), PathError, ["quaternions", "row 1"]),
    ("path NaN position", lambda: Path([[0, 0, 0], [NAN, 0, 0]], [[0, 0, 0, 1]] * 2), PathError, ["positions", "nan"]),
    ("path repeated position", lambda: Path([[0, 0, 0], [0, 0, 0]], [[0, 0, 0, 1]] * 2), PathError, ["coincide", "rows 0 and 1"]),
    ("path interpolate spacing 0", lambda: dbs_path("A").interpolate(0.0), PathError, ["spacing", "0.0"]),
    ("path point_at NaN", lambda: dbs_path("A").point_at(NAN), PathError, ["arc_length", "nan"]),
    # --- planner options
    ("needle kmax 0", lambda: Needle(max_curvature=0.0), OptionsError, ["max_curvature", "0.0"]),
    ("needle kmax negative", lambda: Needle(max_curvature=-0.04), OptionsError, ["max_curvature", "-0.04"]),
    ("rrt segment length 0", lambda: RRTOptions(segment_length=0.0), OptionsError, ["segment_length", "0.0"]),
    ("rrt segment length negative", lambda: RRTOptions(segment_length=-5.0), OptionsError, ["segment_length", "-5.0"]),
    ("rrt lambda > 1", lambda: RRTOptions(goal_bias=1.5), OptionsError, ["goal_bias", "1.5"]),
    ("rrt lambda < 0", lambda: RRTOptions(goal_bias=-0.1), OptionsError, ["goal_bias", "-0.1"]),
    ("rrt lambda NaN", lambda: RRTOptions(goal_bias=NAN), OptionsError, ["goal_bias", "nan"]),
    ("rrt unknown variant", lambda: RRTOptions(variant="fast"), OptionsError, ["variant", "fast"]),
    ("rrt unknown option", lambda: RRTOptions(goal_bais=0.1), UnknownOptionError, ["goal_bais", "did you mean 'goal_bias'"]),
    ("rrt option that belongs to the needle", lambda: RRTOptions(max_curvature=0.04), UnknownOptionError, ["max_curvature", "needle_opt.Needle"]),
    ("sim unknown option", lambda: SimConfig(noise=2.0), UnknownOptionError, ["SimConfig", "'noise'"]),
    ("ekf unknown option", lambda: EKFOptions(sigma=1.0), UnknownOptionError, ["EKFOptions", "'sigma'"]),
    ("rrt scene not a scene", lambda: RRTPlanner("dbs"), InvalidInputError, ["scene", "str"]),
    ("rrt rng not a generator", lambda: RRTPlanner(dbs_scene()).plan(42), InvalidInputError, ["rng", "int"]),
    # --- smoothing options
    ("needle kmax above 1/mm", lambda: Needle(max_curvature=2.0), OptionsError, ["max_curvature", "2.0"]),
    ("smoothing segment length negative", lambda: SmoothingOptions(segment_length=-3.0), OptionsError, ["segment_length", "-3.0"]),
    ("smoothing seed not a path", lambda: smooth([[0, 0, 0]], dbs_scene()), PathError, ["path", "list"]),
    # --- estimation, sensor, plant, simulator
    ("sensor negative noise", lambda: SensorOptions(noise=-1.0), OptionsError, ["noise", "-1.0"]),
    ("sensor dropout > 1", lambda: SensorOptions(dropout_probability=1.2), OptionsError, ["dropout_probability", "1.2"]),
    ("ekf negative roll noise", lambda: EKFOptions(roll_noise=-0.1), OptionsError, ["roll_noise", "-0.1"]),
    ("ekf measurement sigma 0", lambda: EKFOptions(measurement_sigma=0.0), OptionsError, ["measurement_sigma", "0.0"]),
    ("ekf measurement NaN", lambda: NeedleEKF(POSE).update([0.0, NAN, 0.0]), InvalidInputError, ["measurement", "nan"]),
    ("plant negative curvature noise", lambda: PlantOptions(curvature_noise=-1e-3), OptionsError, ["curvature_noise", "-0.001"]),
    ("plant curvature scale 0", lambda: PlantOptions(curvature_scale=0.0), OptionsError, ["curvature_scale", "0.0"]),
    ("sim needle not a Needle", lambda: SimConfig(needle=0.04), OptionsError, ["needle", "float"]),
    ("sim negative initial sigma", lambda: SimConfig(initial_position_sigma=-1.0), OptionsError, ["initial_position_sigma", "-1.0"]),
    ("sim entry offset shape", lambda: SimConfig(entry_offset=(1.0, 2.0)), OptionsError, ["entry_offset", "(6,)", "(2,)"]),
    ("simulate rng seed int", lambda: simulate(dbs_scene(), dbs_path("A"), LookAheadController(), rng=3), InvalidInputError, ["rng", "int"]),
    # --- controllers
    ("lookahead needle not a Needle", lambda: LookAheadController(needle=-0.04), OptionsError, ["needle", "float"]),
    ("lookahead negative L", lambda: LookAheadController(lookahead=-3.0), OptionsError, ["lookahead", "-3.0"]),
    ("mpc horizon 0", lambda: RecedingHorizonController(horizon=0), OptionsError, ["horizon", "0"]),
    ("mpc horizon negative", lambda: RecedingHorizonController(horizon=-5), OptionsError, ["horizon", "-5"]),
    ("mpc horizon float", lambda: RecedingHorizonController(horizon=2.5), OptionsError, ["horizon", "2.5"]),
    ("mpc negative weight", lambda: MPCWeights(heading=-1.0), OptionsError, ["weights.heading", "-1.0"]),
    ("mpc unknown solver", lambda: RecedingHorizonController(solver="snopt"), OptionsError, ["solver", "snopt"]),
    # --- experiment runner
    ("experiment trials 0", lambda: run_experiment(lambda c, r: {}, [{"a": 1}], trials=0, seed=0, results="/tmp/x.jsonl"), OptionsError, ["trials", "0"]),
    ("experiment negative seed", lambda: run_experiment(lambda c, r: {}, [{"a": 1}], trials=1, seed=-1, results="/tmp/x.jsonl"), OptionsError, ["seed", "-1"]),
]


@pytest.mark.parametrize("case, call, error, fragments", CASES, ids=[c[0] for c in CASES])
def test_bad_input_raises_a_named_value_error(case, call, error, fragments):
    with pytest.raises(error) as info:
        call()
    assert isinstance(info.value, ValueError), f"{case}: {type(info.value).__name__} is not a ValueError"
    message = str(info.value)
    for fragment in fragments:
        assert fragment.lower() in message.lower(), f"{case}: {fragment!r} not in {message!r}"


def test_the_table_is_large_enough():
    assert len(CASES) >= 40
