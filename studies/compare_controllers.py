"""Compare the look-ahead controller (L = 0 and L = 6) with the receding-horizon MPC, nominal and under faults.

Paths: the reference paths A and B and ``--targets`` random targets from the DBS target region
(planned by the RRT and smoothed with fixed seeds, written to ``OUT/paths``). Conditions:

=============  ==========================================================
nominal        σ = 1 mm imaging, literal duty-cycled plant
kmax-20%       the needle bends 20 % less than modelled
kmax+20%       the needle bends 20 % more than modelled
lag-30deg      30° torsional backlash between base and tip
outliers-5%    5 % spurious detections (σ = 15 mm around the tip)
dropout-20%    20 % of the frames missing
ideal-plant    the effective-curvature arc instead of literal duty cycling
=============  ==========================================================

``--adaptive`` runs the closed loop beyond the paper instead: look-ahead L=6 and the MPC,
each with the plain EKF (the paper's loop, ``adaptive=False``), the needle model bank of
``SimConfig(adaptive=True)`` (its default switch: the nominal model until the evidence says the
needle is off-nominal, then the learning filter), the bank's mixture from the first frame
("adaptive-mixture": ``AdaptiveOptions(model_selection="mixture")``), the curvature-scale bank
("adaptive-grid": ``AdaptiveOptions(model_selection="grid")``, one pose EKF per candidate scale
weighed by Bayes), and the plain EKF or the bank with replanning, under

=================  ==========================================================
nominal            as above
kmax-20%           as above
kmax+20%           as above
lag-30deg          as above
boundary           tissue boundary: curvature scale 1.0, then 0.8 from half the path length
entry 3mm 5deg     the entry is 3 mm off and turned 5° towards the same side, unknown to the filter,
                   aimed against the plan's bend (where the arc to the target needs most curvature)
entry 3mm 5deg     the same deviation aimed where the plan's arcs replayed from the deviated entry
obstacle           come closest to an obstacle
shift 3mm 5deg     mid-insertion disturbance (tissue shift): when 25 mm of the plan remain the true
at 25mm            tip jumps 3 mm sideways and turns 5° towards the same side, unknown to the
                   filter, aimed against the bend (:func:`shift_options`)
shift 3mm 5deg     the same shift aimed where the rest of the plan replayed from the displaced tip
at 25mm obstacle   comes closest to an obstacle
shift 3mm 5deg     the bend-aimed shift when 15 mm remain (the target leaves the reach cone)
at 15mm
=================  ==========================================================

The loops: ``EKF`` (the plain EKF), ``EKF+replan``, ``adaptive``, ``adaptive-mixture``,
``adaptive-grid``, ``calibrated`` (the loop started from a calibration of the needle in the same
tissue, ``SimConfig(calibration=...)``: trial ``t`` uses the calibration from recorded insertion
``t`` of path A in that tissue, :func:`studies.calibration.calibration_trial`; under
``CALIBRATED_FAULTS`` only), ``adaptive+replan``, ``adaptive-grid+replan`` (``--loops`` picks a subset), and for the shift conditions only the diagnosis
``EKF told`` / ``EKF told+replan`` (:class:`ShiftToldEKF`, the EKF told the shift; the record's
``reach_error_bound`` is :func:`error_bound` at the displaced tip); replanning
(``SimConfig(replan=True)``) uses ``rrt.TargetTreeReplanner`` (the tree from the target back to
the tip, then the fixed-start smoothing when time allows) and runs under the ``REPLAN_FAULTS``.
The entry conditions also record an independent reach check of the true deviated start
(:func:`reach_check`: the eq. (1) cone at κmax and the exact clearance of the one arc to the target);
the shift conditions the same check of the true displaced tip.

and writes ``adaptive.md`` / ``adaptive.csv`` (resumable ``adaptive.jsonl``), with the paired
differences (± standard error) of each adaptive loop against the plain EKF and of the MPC against L=6.

``--tight`` runs the tight-needle condition instead (:mod:`studies.tight_needle`): random obstacle
fields in the DBS workspace (``--targets`` of them), needles of κmax 1/30 and 1/40, each field's
RRT plan and its smoothing followed by look-ahead L=6 and the MPC (``--trials`` each), and writes
``tight_needle.md`` / ``tight_needle.csv``.

``--scene mni`` runs the same controllers and conditions in the MNI-template brain (needs
the ``anatomy`` extra): the paths are RRT plans smoothed by the CasADi smoother to the left and right
subthalamic nucleus (``L``, ``R``) and to ``--targets`` random targets in the STN regions (``T00``
left, ``T01`` right, ...), in ``OUT/paths_mni``; the MPC constrains clearance to the label maps of
the plan's side. Outputs carry an ``_mni`` suffix (``controllers_mni.md``, ...) and add the
smallest true ventricle clearance of each cell (needle surface, the label maps' distance bound
subtracted) beside the judge's collision count and clearance to every obstacle.

Every controller sees the same seeds (entry deviation, imaging and plant noise) per path,
condition and trial. Runs on :func:`needle_opt.experiments.runner.run_experiment`: parallel
(``--workers``), resumable (``OUT/controllers.jsonl``), optionally on Dask (``--scheduler``).
Writes ``controllers.csv`` (per trial), ``controllers.md`` (mean ± sd per cell),
``controllers_final_error.png`` (box plots), ``controllers_examples.png`` (trajectories).

Also writes the results page ``docs/results/controllers.md`` (``controllers_mni.md``, ``adaptive.md``; ``--pages``).

Run: ``needle-opt study controllers [--scene dbs|mni] [--adaptive] [--trials 20] [--targets 20] [--workers N] [--out results]``.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
from pathlib import Path

import numpy as np

from studies._common import SCENES, add_page_option, check_scene, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

CONTROLLERS = ("look-ahead L=0", "look-ahead L=6", "MPC")
FAULTS = ("nominal", "kmax-20%", "kmax+20%", "lag-30deg", "outliers-5%", "dropout-20%", "ideal-plant")
METRICS = ("mean_error", "final_error", "max_error", "min_clearance", "controller_seconds")
STUDY_SEED = 6
ADAPTIVE_CONTROLLERS = ("look-ahead L=6", "MPC")
SHIFT_FAULTS = ("shift 3mm 5deg at 25mm", "shift 3mm 5deg at 25mm obstacle", "shift 3mm 5deg at 15mm")  # mid-insertion disturbances
ADAPTIVE_FAULTS = ("nominal", "kmax-20%", "kmax+20%", "lag-30deg", "boundary", "entry 3mm 5deg", "entry 3mm 5deg obstacle", *SHIFT_FAULTS)
LOOPS = ("EKF", "EKF+replan", "adaptive", "adaptive-mixture", "adaptive-grid", "calibrated", "adaptive+replan", "adaptive-grid+replan")
CALIBRATED_FAULTS = ("nominal", "kmax-20%", "kmax+20%", "lag-30deg")  # tissues a recorded insertion calibrates (not per-trial disturbances)
#: The estimator kind of each named loop (its name without "+replan"); any other estimator kind found in
#: needle_opt/estimation/ is a loop of its own name (``--loops ekf,grid,my-estimator``).
_ESTIMATOR_OF_LOOP = {"EKF": "ekf", "EKF told": "ekf", "adaptive": "switch", "adaptive-mixture": "mixture", "adaptive-grid": "grid"}


def loop_estimator(loop: str) -> str:
    """The estimator ``kind`` a loop runs."""
    base = loop.removesuffix("+replan")
    return _ESTIMATOR_OF_LOOP.get(base, base)


def known_loop(loop: str) -> bool:
    """A named loop, or an estimator kind (optionally with "+replan")."""
    from needle_opt.estimation import estimators

    return loop in LOOPS + TOLD_LOOPS or loop_estimator(loop) in estimators()
TOLD_LOOPS = ("EKF told", "EKF told+replan")  # diagnosis of the shift conditions: the EKF is told the shift
REPLAN_FAULTS = ("nominal", "boundary", "entry 3mm 5deg", "entry 3mm 5deg obstacle", *SHIFT_FAULTS)  # where replanning is compared (on/off)


ENTRY_SHIFT, ENTRY_TURN = 3.0, math.radians(5.0)  # the large entry deviation: mm sideways, rad turned


def sim_config(fault: str, loop: str = "EKF", length: float = math.nan, plan=None, calibration=None):
    """The trial settings of ``fault`` for ``loop`` ("EKF": the plain EKF; "EKF+replan"; "adaptive";
    "adaptive-mixture"; "adaptive-grid"; "calibrated", which needs ``calibration``; "adaptive+replan"; "adaptive-grid+replan"); ``length`` is the plan's length (mm), where the tissue boundary lies at its
    half; ``plan`` is needed by "entry 3mm 5deg" (its deviation is aimed against the plan's bend)."""
    from dataclasses import replace

    from needle_opt.loop.plant import PlantOptions
    from needle_opt.loop.simulate import SimConfig

    if fault == "boundary":
        config = SimConfig(plant=PlantOptions(boundary_depth=0.5 * length, boundary_scale=0.8))
    elif fault == "entry 3mm 5deg":
        if plan is None:
            raise ValueError("the 'entry 3mm 5deg' condition needs the plan (its deviation is aimed against the plan's bend)")
        config = SimConfig(entry_offset=worst_entry_offset(plan, "bend"))
    elif fault.startswith("shift 3mm 5deg"):
        if plan is None:
            raise ValueError(f"the {fault!r} condition needs the plan (its shift is aimed at the plan's worst side)")
        remaining = float(fault.split(" at ")[1].split("mm")[0])  # "shift 3mm 5deg at 25mm[ obstacle]"
        config = SimConfig(plant=worst_shift(plan, "obstacle" if fault.endswith("obstacle") else "bend", remaining=remaining))
    elif fault == "entry 3mm 5deg obstacle":
        if plan is None:
            raise ValueError("the 'entry 3mm 5deg obstacle' condition needs the plan (its deviation is aimed at the nearest obstacle)")
        config = SimConfig(entry_offset=worst_entry_offset(plan, "obstacle"))
    else:
        config = _fault_config(fault)
    return replace(config, estimator=loop_estimator(loop), replan=loop.endswith("+replan"), calibration=calibration)


def _deviated(entry, direction: float, shift: float, turn: float):
    """World shift (3,) and body rotation vector (3,) moving ``entry`` ``shift`` mm along the body
    direction at angle ``direction`` (rad, from body y towards z) and turning its tangent ``turn``
    rad towards that direction."""
    from needle_opt.model.rotations import quat_to_matrix

    d = np.array([0.0, math.cos(direction), math.sin(direction)])
    return quat_to_matrix(entry.quaternion) @ d * shift, turn * np.array([0.0, -d[2], d[1]])  # x × d turns x to d


_OFFSETS: dict = {}


def worst_entry_offset(plan, aim: str = "bend", **kwargs) -> tuple:
    """:func:`deviation_offset`, computed once per plan and aim in a process."""
    key = (id(plan), aim, tuple(sorted(kwargs.items())))
    if key not in _OFFSETS:
        _OFFSETS[key] = (plan, deviation_offset(plan, aim, **kwargs))  # the plan is kept so its id stays unique
    return _OFFSETS[key][1]


def deviation_offset(plan, aim: str = "bend", shift: float = ENTRY_SHIFT, turn: float = ENTRY_TURN, directions: int = 72) -> tuple:
    """The ``SimConfig.entry_offset`` of the large entry deviation for ``plan``: ``shift`` mm
    sideways and ``turn`` rad turned, both in the body direction (of ``directions`` around the
    tangent) that is worst for the plan. ``aim="bend"``: where the one arc from the deviated entry
    to the target needs the most curvature (against the plan's bend, the least slack);
    ``aim="obstacle"``: where the plan's own arcs replayed from the deviated entry come closest to
    an obstacle."""
    from needle_opt.model.kinematics import Pose, get_triplet
    from needle_opt.plan import Plan
    from needle_opt.model.rotations import quat_from_rotvec, quat_multiply

    best, offset = -math.inf, None
    for direction in np.linspace(0.0, 2.0 * math.pi, directions, endpoint=False):
        dp, rv = _deviated(plan.entry, direction, shift, turn)
        pose = Pose(plan.entry.position + dp, quat_multiply(plan.entry.quaternion, quat_from_rotvec(rv)))
        if aim == "bend":
            badness = get_triplet(pose, plan.target).curvature
        else:
            replay = Plan(pose, plan.triplets, plan.needle, plan.target, plan.scene).path(0.5)
            badness = -float(np.min(plan.scene.clearance(replay.positions)))
        if badness > best:
            best, offset = badness, tuple(float(v) for v in np.concatenate([dp, rv]))
    return offset


SHIFT_REMAINING = 25.0  # mm of the plan left when the mid-insertion shift happens


def shift_options(plan, aim: str = "bend", remaining: float = SHIFT_REMAINING, shift: float = ENTRY_SHIFT, turn: float = ENTRY_TURN, directions: int = 72):
    """The :class:`~needle_opt.loop.plant.PlantOptions` of the mid-insertion shift for ``plan``: when
    ``remaining`` mm of the plan are left, the true tip jumps ``shift`` mm sideways (perpendicular
    to the plan's tangent there) and turns ``turn`` rad towards the same side, in the world
    direction (of ``directions`` around the tangent) worst for the plan, computed on the plan's own
    pose at that depth: ``aim="bend"`` where the one arc from the displaced pose to the target needs
    the most curvature; ``aim="obstacle"`` where the rest of the plan replayed from the displaced
    pose (the same rigid motion applied to it) comes closest to an obstacle."""
    from needle_opt.model.kinematics import Pose, get_triplet
    from needle_opt.loop.plant import PlantOptions
    from needle_opt.model.rotations import quat_from_rotvec, quat_multiply, quat_to_matrix

    path = plan.path(0.5)
    depth = path.length - remaining
    if not 0.0 < depth < path.length:
        raise ValueError(f"remaining={remaining} mm must be inside the plan's length {path.length:.1f} mm")
    pose = path.point_at(depth)
    frame = quat_to_matrix(pose.quaternion)
    tangent = frame[:, 0]
    ahead = path.positions[path.arc_lengths > depth]
    best, chosen = -math.inf, None
    for direction in np.linspace(0.0, 2.0 * math.pi, directions, endpoint=False):
        d = math.cos(direction) * frame[:, 1] + math.sin(direction) * frame[:, 2]
        dp, rv = shift * d, turn * np.cross(tangent, d)  # t × d turns the tangent towards d
        if aim == "bend":
            moved = Pose(pose.position + dp, quat_multiply(quat_from_rotvec(rv), pose.quaternion))
            body = moved.to_body(np.asarray(plan.target, dtype=float)[None])[0]
            badness = get_triplet(moved, plan.target).curvature if body[0] > 0.0 else math.inf
        else:
            replay = (ahead - pose.position) @ quat_to_matrix(quat_from_rotvec(rv)).T + pose.position + dp
            badness = -float(np.min(plan.scene.clearance(replay)))
        if badness > best:
            best, chosen = badness, tuple(float(v) for v in np.concatenate([dp, rv]))
    return PlantOptions(shift_depth=float(depth), shift=chosen)


_SHIFTS: dict = {}


def worst_shift(plan, aim: str = "bend", **kwargs):
    """:func:`shift_options`, computed once per plan and aim in a process."""
    key = (id(plan), aim, tuple(sorted(kwargs.items())))
    if key not in _SHIFTS:
        _SHIFTS[key] = (plan, shift_options(plan, aim, **kwargs))
    return _SHIFTS[key][1]


class ShiftToldEKF:
    """The plain EKF told about the plant's shift: at ``plant.shift_depth`` of its own predicted
    insertion it applies the same rigid displacement to its estimate (keeping its covariance). Not a
    realisable filter: the diagnosis of how much of a shift condition's loss is the filter's lag."""

    def __init__(self, ekf, plant) -> None:
        self.ekf, self.plant = ekf, plant
        self.inserted, self.told = 0.0, False

    @property
    def last_update(self):
        return self.ekf.last_update

    def reset(self, pose):
        self.inserted, self.told = 0.0, False
        return self.ekf.reset(pose)

    def update(self, measurement):
        return self.ekf.update(measurement)

    def predict(self, command):
        from needle_opt.model.kinematics import Pose
        from needle_opt.model.rotations import quat_from_rotvec, quat_multiply, quat_normalize

        estimate = self.ekf.predict(command)
        self.inserted += command.length
        if not self.told and self.inserted >= self.plant.shift_depth - 1e-9:
            self.told = True
            shift = np.array(self.plant.shift)
            moved = Pose(estimate.position + shift[:3], quat_normalize(quat_multiply(quat_from_rotvec(shift[3:]), estimate.quaternion)))
            estimate = self.ekf.reset(moved, self.ekf.covariance)
        return estimate


def error_bound(pose, target, max_curvature: float) -> float:
    """Lower bound on the distance from ``target`` (mm) of every path of curvature <= ``max_curvature``
    and length < π / max_curvature that starts at ``pose``: the open balls of radius R = 1/κmax
    tangent to the tip's direction at the tip cannot be entered by such a path (the ball lemma of
    bounded-curvature curves), and the ball in the target's plane is the nearest to leave:
    ``max(0, R - |(x, ρ - R)|)`` with the target at body ``(x, ρ)``; 0 when the target is in the
    reach cone. Ahead targets only (``x > 0``)."""
    radius = 1.0 / max_curvature
    body = pose.to_body(np.asarray(target, dtype=float)[None])[0]
    x, rho = float(body[0]), math.hypot(float(body[1]), float(body[2]))
    return max(0.0, radius - math.hypot(x, rho - radius))


def reach_check(plan, start) -> dict:
    """Independent reachability of ``plan``'s target and of the rest of the plan from the true
    (deviated) start pose ``start``, by the reach cone of eq. (1) at the needle's κmax.

    Returns ``reach_target_kappa`` (curvature of the one arc from ``start`` to the target, in units
    of κmax; > 1 or a backward target: out of the cone), ``reach_target_free`` (that arc is within
    κmax and collision-free: the target is certainly reachable), ``reach_plan_fraction`` (share of
    the plan's points more than 5 mm ahead that lie in the cone) and ``plan_infeasible`` (the target
    is outside the cone, or its arc collides, and no point of the plan ahead is in the cone)."""
    import dataclasses

    from needle_opt.model.kinematics import get_triplet, reachable_many
    from needle_opt.plan import Plan
    from needle_opt.world.shapes.primitives import Sphere
    from needle_opt.world.verify import verify_plan

    kmax = plan.needle.max_curvature
    body = start.to_body(np.asarray(plan.target, dtype=float)[None])[0]
    arc = get_triplet(start, plan.target) if body[0] > 0.0 else None  # eq. (1): only forward points
    in_cone = arc is not None and arc.curvature <= kmax
    free = False
    if in_cone:
        scene = dataclasses.replace(plan.scene, entry_zone=Sphere(start.position, 1e-6, name="start"))
        free = verify_plan(scene, start, [arc], needle=plan.needle, margin=0.0, target=plan.target).ok
    path = plan.path(0.5)
    s, _ = path.distances(start.position[None])
    ahead = path.positions[path.arc_lengths > float(s[0]) + 5.0]
    fraction = float(np.mean(reachable_many(start, ahead, kmax))) if len(ahead) else 0.0
    return {
        "reach_target_kappa": float(arc.curvature / kmax) if arc is not None else math.inf,
        "reach_target_free": free,
        "reach_plan_fraction": fraction,
        "plan_infeasible": (not free) and fraction == 0.0,
    }


def _fault_config(fault: str):
    from needle_opt.loop.plant import PlantOptions
    from needle_opt.loop.sensor import SensorOptions
    from needle_opt.loop.simulate import SimConfig

    return {
        "nominal": SimConfig(),
        "kmax-20%": SimConfig(plant=PlantOptions(curvature_scale=0.8)),
        "kmax+20%": SimConfig(plant=PlantOptions(curvature_scale=1.2)),
        "lag-30deg": SimConfig(plant=PlantOptions(torsional_lag=math.radians(30.0))),
        "outliers-5%": SimConfig(sensor=SensorOptions(outlier_probability=0.05)),
        "dropout-20%": SimConfig(sensor=SensorOptions(dropout_probability=0.2)),
        "ideal-plant": SimConfig(plant=PlantOptions(model="ideal")),
    }[fault]


@functools.lru_cache(maxsize=None)
def _controller(name: str):
    """One controller per worker process (the MPC's NLP is built once and reused for every trial)."""
    from mpc import LookAheadController, RecedingHorizonController
    from needle_opt import dbs_scene

    if name == "MPC":
        return RecedingHorizonController(scene=dbs_scene())
    return LookAheadController(lookahead=float(name.split("=")[1]))


_SCENE_CONTROLLERS: dict = {}


def _controller_for(name: str, plan, scene_name: str = "dbs"):
    """The controller ``name`` for ``plan``: on the DBS scene :func:`_controller`; elsewhere the MPC
    constrains clearance in the plan's own scene (one per worker and anatomy)."""
    if scene_name == "dbs" or name != "MPC":
        return _controller(name)
    key = (name, plan.scene.anatomy_digest)
    if key not in _SCENE_CONTROLLERS:
        from mpc import RecedingHorizonController

        _SCENE_CONTROLLERS[key] = RecedingHorizonController(scene=plan.scene)
    return _SCENE_CONTROLLERS[key]


@functools.lru_cache(maxsize=None)
def _plan(directory: str, name: str):
    from needle_opt import load_plan

    return load_plan(Path(directory) / f"{name}.toml")


@functools.lru_cache(maxsize=None)
def _scene():
    from needle_opt import dbs_scene

    return dbs_scene()


def run_trial(condition: dict, rng: np.random.Generator) -> dict:
    """One closed-loop insertion of ``condition`` (controller, path, fault[, loop])."""
    from needle_opt.loop.simulate import simulate

    plan = _plan(condition["_paths"], condition["path"])
    calibration = None
    if condition.get("loop") == "calibrated":
        from needle_opt.estimation.calibration import Calibration

        pool = condition["_calibrations"][condition["fault"]]
        calibration = Calibration.from_dict(pool[rng.bit_generator.seed_seq.spawn_key[-1] % len(pool)])  # trial t: record t's calibration
    config = sim_config(condition["fault"], condition.get("loop", "EKF"), plan.length, plan, calibration)
    scene_name = condition.get("scene", "dbs")
    controller = _controller_for(condition["controller"], plan, scene_name)
    estimator = None
    if condition.get("loop", "EKF") in TOLD_LOOPS:
        from needle_opt.estimation import NeedleEKF

        estimator = ShiftToldEKF(NeedleEKF(plan.entry, config.filter_options()), config.plant)
    replanner = _replanner(condition.get("_replan_margin"), condition.get("_replan_iterations")) if config.replan else None
    trial = simulate(None, plan, controller, config, rng=rng, estimator=estimator, replanner=replanner)
    record = trial.metrics.as_dict()
    if condition["fault"].startswith("entry 3mm 5deg"):
        from needle_opt.model.kinematics import Pose

        record.update(reach_check(plan, Pose(trial.true_poses[0, :3], trial.true_poses[0, 3:])))
    elif condition["fault"].startswith("shift 3mm 5deg"):
        from needle_opt.model.kinematics import Pose

        rows = np.flatnonzero(trial.inserted >= config.plant.shift_depth - 1e-9)  # the first is the displaced tip
        if rows.size:
            displaced = Pose(trial.true_poses[rows[0], :3], trial.true_poses[rows[0], 3:])
            record.update(reach_check(plan, displaced), reach_error_bound=error_bound(displaced, plan.target, plan.needle.max_curvature))
        else:  # stopped before the shift (a collision): nothing was displaced
            record.update(reach_target_kappa=math.nan, reach_target_free=False, reach_plan_fraction=math.nan, plan_infeasible=False, reach_error_bound=math.nan)
    if scene_name == "mni":
        from studies.mni_scene import ventricle_clearance

        record["ventricle_clearance"] = ventricle_clearance(plan.scene, trial.trace, plan.needle)
    return record


@functools.lru_cache(maxsize=None)
def _replanner(margin: float | None = None, iterations: int | None = None):
    """The study's replanner: its default options, with ``clearance_margin=margin`` mm and
    ``tree_iterations=iterations`` (reproducible replans) when given."""
    from rrt import TargetTreeOptions, TargetTreeReplanner

    changes = {k: v for k, v in (("clearance_margin", margin), ("tree_iterations", iterations)) if v is not None}
    return TargetTreeReplanner(TargetTreeOptions(**changes))


def adaptive_summary(records: list[dict]) -> list[dict]:
    """One row per condition, controller and loop over all paths (mean ± sd, rates, replans)."""
    rows = []
    for fault in ADAPTIVE_FAULTS:
        for controller in ADAPTIVE_CONTROLLERS:
            for loop in LOOPS + TOLD_LOOPS:
                cell = [r for r in records if r["fault"] == fault and r["controller"] == controller and r["loop"] == loop]
                if not cell:
                    continue

                def stat(key):
                    v = np.array([r[key] for r in cell], dtype=float)
                    return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}"

                replan_times = np.array([r["replan_seconds_max"] for r in cell if r["replans"] + r["replan_failures"] > 0])
                medians = np.array([r["replan_seconds"] for r in cell if r["replans"] + r["replan_failures"] > 0])
                rows.append({
                    "condition": fault,
                    "controller": controller,
                    "loop": loop,
                    "trials": len(cell),
                    "mean error (mm)": stat("mean_error"),
                    "final error (mm)": stat("final_error"),
                    "reached": f"{100.0 * np.mean([bool(r['reached']) for r in cell]):.1f} %",
                    "collisions": sum(bool(r["collided"]) for r in cell),
                    "replans/trial": f"{np.mean([r['replans'] for r in cell]):.2f}",
                    "replan time median / max (ms)": f"{1e3 * np.median(medians):.0f} / {1e3 * replan_times.max():.0f}" if replan_times.size else "–",
                    "trials with a jump found": f"{sum(r.get('jumps_detected', 0) > 0 for r in cell)}/{len(cell)}",
                    **_reach_columns(cell),
                })
    return rows


def _reach_columns(cell: list[dict]) -> dict:
    """The independent reach check of an entry-deviation cell (empty for other conditions)."""
    if "plan_infeasible" not in cell[0]:
        return dict.fromkeys(("original plan infeasible (check)", "target arc free", "target arc κ/κmax max", "plan ahead in cone (min)", "error bound max (mm)"), "–")
    kappa = np.array([r["reach_target_kappa"] for r in cell], dtype=float)
    bounds = np.array([r.get("reach_error_bound", math.nan) for r in cell], dtype=float)
    return {
        "error bound max (mm)": f"{np.nanmax(bounds):.2f}" if np.isfinite(bounds).any() else "–",
        "original plan infeasible (check)": f"{sum(bool(r['plan_infeasible']) for r in cell)}/{len(cell)}",
        "target arc free": f"{sum(bool(r['reach_target_free']) for r in cell)}/{len(cell)}",
        "target arc κ/κmax max": f"{kappa.max():.2f}",
        "plan ahead in cone (min)": f"{100.0 * min(r['reach_plan_fraction'] for r in cell):.0f} %",
    }


def _paired(records: list[dict], a: dict, b: dict) -> dict:
    """``a − b`` per metric over the trials both cells ran with the same seeds (path, fault, trial):
    mean ± standard error of the paired differences, and the share of pairs where ``a`` is lower."""
    def cell(where):
        return {(r["path"], r["trial"]): r for r in records if all(r.get(k) == v for k, v in where.items())}

    left, right = cell(a), cell(b)
    keys = sorted(set(left) & set(right))
    row = {"pairs": len(keys)}
    for metric in ("mean_error", "final_error"):
        d = np.array([left[k][metric] - right[k][metric] for k in keys], dtype=float)
        se = d.std(ddof=1) / math.sqrt(d.size) if d.size > 1 else math.nan
        row[metric] = (float(d.mean()) if d.size else math.nan, float(se), float(np.mean(d < 0)) if d.size else math.nan)
    return row


def paired_wins(records: list[dict], loop: str = "adaptive") -> list[dict]:
    """MPC vs look-ahead L=6 with the same loop, paired by path, fault and trial (same seeds):
    difference ± standard error of the paired differences."""
    rows = []
    for fault in ADAPTIVE_FAULTS:
        d = _paired(records, {"fault": fault, "loop": loop, "controller": "MPC"}, {"fault": fault, "loop": loop, "controller": "look-ahead L=6"})
        if not d["pairs"]:
            continue
        rows.append(_paired_row({"condition": fault, "loop": loop}, d, "MPC", "L=6"))
    return rows


def paired_loops(records: list[dict], loop: str = "adaptive", baseline: str = "EKF") -> list[dict]:
    """``loop`` vs ``baseline`` (the plain EKF) for each controller and condition, paired by
    path, fault and trial: difference ± standard error of the paired differences."""
    rows = []
    for fault in ADAPTIVE_FAULTS:
        for controller in ADAPTIVE_CONTROLLERS:
            d = _paired(records, {"fault": fault, "loop": loop, "controller": controller}, {"fault": fault, "loop": baseline, "controller": controller})
            if not d["pairs"]:
                continue
            rows.append(_paired_row({"condition": fault, "controller": controller}, d, loop, baseline))
    return rows


def _paired_row(row: dict, d: dict, name: str, baseline: str) -> dict:
    """``row`` with the pair count and, per error metric, "difference ± SE" and the share of pairs
    where ``name`` did better than ``baseline`` (``d`` from :func:`_paired`)."""
    row = {**row, "pairs": d["pairs"]}
    for metric in ("mean_error", "final_error"):
        mean, se, better = d[metric]
        row[f"{name} − {baseline} {metric.replace('_', ' ')} (mm)"] = f"{mean:+.3f} ± {se:.3f}"
        row[f"{name} better ({metric.split('_')[0]})"] = f"{100.0 * better:.0f} %"
    return row


def run_adaptive(args, faults: list[str], names: list[str], paths_dir: Path, out: Path) -> str:
    from needle_opt.experiments.runner import run_experiment

    replanner = {k: v for k, v in (("_replan_margin", args.replan_margin), ("_replan_iterations", args.replan_iterations)) if v is not None}
    if "calibrated" in args.loops:  # one recorded insertion of path A per trial index and tissue, calibrated
        from studies.calibration import CALIBRATION_SEED, calibration_trial

        tissues = [f for f in faults if f in CALIBRATED_FAULTS]
        made = run_experiment(
            calibration_trial, [{"tissue": t} for t in tissues], trials=args.trials, seed=CALIBRATION_SEED,
            results=out / "adaptive_calibrations.jsonl", workers=args.workers, scheduler=args.scheduler, description="calibrations",
        )
        replanner["_calibrations"] = {t: [r["calibration"] for r in sorted((r for r in made if r["tissue"] == t), key=lambda r: r["trial"])] for t in tissues}
    conditions = [
        {"controller": c, "path": p, "fault": f, "loop": loop, "_paths": str(paths_dir.resolve()), **replanner}
        for f in faults for p in names for c in ADAPTIVE_CONTROLLERS for loop in LOOPS + TOLD_LOOPS + tuple(x for x in args.loops if x not in LOOPS + TOLD_LOOPS)
        if loop in args.loops and (not loop.endswith("+replan") or f in REPLAN_FAULTS) and (loop not in TOLD_LOOPS or f in SHIFT_FAULTS)
        and (loop != "calibrated" or f in CALIBRATED_FAULTS)
    ]
    records = run_experiment(
        run_trial, conditions, trials=args.trials, seed=STUDY_SEED, results=out / "adaptive.jsonl",
        pair_by=["path", "fault"], workers=args.workers, scheduler=args.scheduler, description="adaptive",
    )
    write_csv(out / "adaptive.csv", [{k: v for k, v in r.items() if not k.startswith("_")} for r in records])
    text = "# Closed loop beyond the paper: needle-learning EKF and replanning\n\n" + markdown_table(adaptive_summary(records))
    for loop in ("adaptive", "adaptive-mixture", "adaptive-grid", "calibrated"):
        if any(r["loop"] == loop for r in records):
            against_ekf = paired_loops(records, loop)  # empty without the EKF loop in --loops
            if against_ekf:
                text += f"\n## {loop} vs the plain EKF, paired seeds (difference ± standard error)\n\n" + markdown_table(against_ekf)
            text += f"\n## MPC vs look-ahead L=6, both {loop}, paired seeds (difference ± standard error)\n\n" + markdown_table(paired_wins(records, loop))
    text += f"\n{args.trials} trials per controller, loop, path and condition; {len(names)} paths (A, B and {len(names) - 2} random targets).\n"
    (out / "adaptive.md").write_text(text)
    print(text)
    return text


def prepare_paths(directory: Path, targets: int) -> list[str]:
    """Write the reference plans and ``targets`` planned + smoothed random-target plans to ``directory``."""
    from needle_opt import Needle, dbs_scene
    from needle_opt.reference_paths import dbs_plan
    from needle_opt.smoothing import smooth
    from rrt import RRTOptions, RRTPlanner

    directory.mkdir(parents=True, exist_ok=True)
    names = []
    for name in ("A", "B"):
        dbs_plan(name).save(directory / f"{name}.toml")
        names.append(name)
    scene = dbs_scene()
    rng = np.random.default_rng(STUDY_SEED)
    index = 0
    while len(names) < 2 + targets:
        name = f"T{index:02d}"
        index += 1
        file = directory / f"{name}.toml"
        if file.exists():
            names.append(name)
            continue
        target_scene = scene.with_target(scene.sample_target(rng))
        plan = RRTPlanner(target_scene, Needle(), RRTOptions()).plan(np.random.default_rng([STUDY_SEED, index]))
        if not plan.success:
            continue
        result = smooth(plan.plan)
        (result.plan if result.success else plan.plan).save(file)  # the verified seed if smoothing failed
        names.append(name)
    return names


def prepare_mni_paths(directory: Path, targets: int) -> list[str]:
    """Plan (RRT) and smooth paths in the MNI-template brain: ``L`` / ``R`` to the left / right STN
    and ``targets`` random STN-region targets ``T00`` (left), ``T01`` (right), ...; written to
    ``directory`` (reused when present). A path whose smoothing fails keeps the verified RRT plan."""
    from needle_opt import Needle
    from needle_opt.world.scenes import mni_dbs_scene
    from needle_opt.smoothing import smooth
    from rrt import RRTOptions, RRTPlanner

    directory.mkdir(parents=True, exist_ok=True)
    scenes = {side: mni_dbs_scene(side) for side in ("left", "right")}
    rng = np.random.default_rng(STUDY_SEED)
    jobs = [("L", "left", None), ("R", "right", None)]
    for index in range(targets):
        side = ("left", "right")[index % 2]
        jobs.append((f"T{index:02d}", side, scenes[side].sample_target(rng)))  # drawn even if the file exists
    names = []
    for index, (name, side, target) in enumerate(jobs):
        file = directory / f"{name}.toml"
        if not file.exists():
            scene = scenes[side] if target is None else scenes[side].with_target(target)
            planned = RRTPlanner(scene, Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng([STUDY_SEED, index]))
            if not planned.success:
                print(f"path {name} ({side}): no RRT plan ({planned.message}); left out")
                continue
            result = smooth(planned.plan)
            (result.plan if result.success else planned.plan).save(file)
            print(f"path {name} ({side} STN{'' if target is None else ' region'}): {'smoothed' if result.success else 'RRT plan (smoothing failed: ' + result.message + ')'}")
        names.append(name)
    return names


def summary(records: list[dict], nominal: tuple[str, str] = ("A", "B")) -> list[dict]:
    """Mean ± sd per condition, path group (``nominal`` paths, random targets) and controller; on
    the MNI scene also the judge's smallest clearance and the smallest true ventricle clearance."""
    rows = []
    for fault in FAULTS:
        for group, members in (("+".join(nominal), nominal), ("random targets", None)):
            for controller in CONTROLLERS:
                cell = [
                    r for r in records
                    if r["fault"] == fault and r["controller"] == controller and ((r["path"] in members) if members else r["path"].startswith("T"))
                ]
                if not cell:
                    continue

                def stat(key, scale=1.0, digits=2):
                    v = np.array([r[key] for r in cell], dtype=float) * scale
                    v = v[np.isfinite(v)]
                    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}" if v.size > 1 else "n/a"

                rows.append({
                    "condition": fault,
                    "paths": group,
                    "controller": controller,
                    "trials": len(cell),
                    "mean error (mm)": stat("mean_error"),
                    "final error (mm)": stat("final_error"),
                    "max error (mm)": stat("max_error"),
                    "collisions": sum(bool(r["collided"]) for r in cell),
                    "reached": f"{100.0 * np.mean([bool(r['reached']) for r in cell]):.0f} %",
                    "fallbacks/trial": f"{np.mean([r['fallbacks'] for r in cell]):.2f}",
                    "step time (ms)": f"{1e3 * np.median([r['controller_seconds'] for r in cell]):.2f}",
                })
                if all("ventricle_clearance" in r for r in cell):
                    rows[-1]["min clearance, judge (mm)"] = f"{min(r['min_clearance'] for r in cell):.2f}"
                    rows[-1]["min ventricle clearance (mm)"] = f"{min(r['ventricle_clearance'] for r in cell):.2f}"
    return rows


def headline(records: list[dict]) -> list[dict]:
    """One line per condition, pooled over every path: each controller's final error, mean (median),
    and the share of trials that reached the target."""
    rows = []
    for fault in FAULTS:
        row = {"condition": fault}
        for controller in CONTROLLERS:
            cell = [r for r in records if r["fault"] == fault and r["controller"] == controller]
            if not cell:
                continue
            final = np.array([r["final_error"] for r in cell], dtype=float)
            final = final[np.isfinite(final)]
            reached = 100.0 * np.mean([bool(r["reached"]) for r in cell])
            value = f"{final.mean():.2f} ({np.median(final):.2f})" if final.size else "n/a"
            row[f"{controller}: final error, mm"] = value
            row[f"{controller}: reached"] = f"{reached:.0f} %"
        if len(row) > 1:
            rows.append(row)
    return rows


def figures(records: list[dict], paths_dir: Path, out: Path, scene_name: str = "dbs") -> None:
    import matplotlib.pyplot as plt

    suffix = "" if scene_name == "dbs" else f"_{scene_name}"
    example = examples_figure(paths_dir, "A" if scene_name == "dbs" else "L", scene_name)
    for fig, name in ((final_error_figure(records), f"controllers_final_error{suffix}.png"), (example, f"controllers_examples{suffix}.png")):
        fig.savefig(out / name, dpi=130)
        plt.close(fig)


def final_error_figure(records: list[dict]):
    """Box plots of the final error per condition and controller, for the conditions that were run."""
    import matplotlib.pyplot as plt

    from needle_opt.app.colors import controller_color
    from needle_opt.app.plotting import SLIDE, legend_outside

    # one group per condition that was run (no empty slots for conditions left out with --faults)
    faults = [f for f in FAULTS if any(r["fault"] == f for r in records)]
    fig, ax = plt.subplots(figsize=(SLIDE[0], SLIDE[1] * 0.62))
    positions, data, facecolors = [], [], []
    for i, fault in enumerate(faults):
        for j, controller in enumerate(CONTROLLERS):
            values = [r["final_error"] for r in records if r["fault"] == fault and r["controller"] == controller]
            positions.append(i * (len(CONTROLLERS) + 1) + j)
            data.append(values)
            facecolors.append(controller_color(controller))
    box = ax.boxplot(data, positions=positions, widths=0.8, patch_artist=True, showfliers=True, flierprops={"markersize": 2}, medianprops={"color": "black"})
    for patch, color in zip(box["boxes"], facecolors):
        patch.set_facecolor(color)
    top = 5.0  # collided trials stop far from the target; show them as counts above the axis
    ax.set_ylim(0.0, top)
    for x, values in zip(positions, data):
        beyond = sum(v > top for v in values)
        if beyond:
            ax.annotate(f"{beyond} > {top:g}", (x, top), xytext=(0, -12), textcoords="offset points", ha="center", fontsize=7, color="darkred")
    ax.set_xticks([i * (len(CONTROLLERS) + 1) + (len(CONTROLLERS) - 1) / 2 for i in range(len(faults))], faults)
    ax.set_xlim(-1, len(faults) * (len(CONTROLLERS) + 1) - 1)
    ax.set_ylabel("final tip error to target (mm)")
    tolerance = ax.axhline(2.0, color="black", lw=0.8, ls=":", label="2 mm (reached)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=controller_color(c), label=c) for c in CONTROLLERS]
    ax.set_title("Final error per controller and condition (all paths, same seeds per controller)", fontsize=11)
    ax.grid(axis="y", alpha=0.3)
    legend_outside(fig, handles + [tolerance], right=0.85)
    return fig


def examples_figure(paths_dir: Path, path: str = "A", scene_name: str = "dbs"):
    """Path ``path`` under torsional lag, trial 0 (the same seed) of each controller."""
    from needle_opt.app.plotting import trial_figure
    from needle_opt.experiments.runner import trial_specs
    from needle_opt.loop.simulate import simulate

    plan = _plan(str(paths_dir), path)
    fault = "lag-30deg"
    examples = []
    for controller in CONTROLLERS:
        condition = {"controller": controller, "path": path, "fault": fault}
        spec = next(s for s in trial_specs([condition], 1, STUDY_SEED, pair_by=["path", "fault"]))
        examples.append((controller, simulate(None, plan, _controller_for(controller, plan, scene_name), sim_config(fault), rng=spec.generator())))
    return trial_figure(plan.scene, examples, f"Path {path} under 30° torsional lag, trial 0 of each controller (same seed)")


#: Former spellings of condition names, still accepted: the old name -> the name.
FAULT_ALIASES = {"lag 30deg": "lag-30deg"}


def resolve_faults(text: str | None, known, note: bool = True) -> list[str]:
    """The condition names of ``--faults`` (all of ``known`` when None); a former spelling
    (:data:`FAULT_ALIASES`) is replaced by its name (with a note on stderr when ``note``), an
    unknown name is an OptionsError listing the names."""
    import sys

    from needle_opt.errors import OptionsError

    faults = []
    for name in (f.strip() for f in (text or ",".join(known)).split(",")):
        if not name:
            continue
        if name in FAULT_ALIASES:
            if note:
                print(f"note: condition {name!r} is written {FAULT_ALIASES[name]!r}; running {FAULT_ALIASES[name]!r}", file=sys.stderr)
            name = FAULT_ALIASES[name]
        faults.append(name)
    unknown = sorted(set(faults) - set(known))
    if unknown:
        raise OptionsError(f"--faults: unknown condition(s) {unknown}; choose from {list(known)}")
    return faults


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--trials", type=at_least(1), default=20, help="trials per controller, path and condition (default: %(default)s)")
    parser.add_argument("--scene", default="dbs", help=f"one of {', '.join(SCENES)}: dbs (default) or mni (the MNI-template brain, see above)")
    parser.add_argument("--targets", type=at_least(0), default=20, help="random targets besides paths A and B (L and R on --scene mni) (default: %(default)s)")
    parser.add_argument("--faults", default=None, help="comma-separated subset of the conditions (of the --adaptive ones with --adaptive)")
    parser.add_argument("--workers", type=at_least(1), default=None, help="processes (default: all cores)")
    parser.add_argument("--scheduler", default=None, help="'local' or a Dask scheduler address")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    parser.add_argument("--adaptive", action="store_true", help="run the needle-learning / replanning comparison instead (see above)")
    parser.add_argument("--tight", action="store_true", help="run the tight-needle study instead: look-ahead L=6 and the MPC on random obstacle fields at kappa_max 1/30 and 1/40 "
                        "(studies/tight_needle.py; --targets random fields per needle, --trials per plan and controller, --workers, --out and --pages, and its own options below)")
    parser.add_argument("--replan-margin", type=float, default=None, help="with --adaptive: the replanner's clearance margin, mm (default: TargetTreeOptions' own)")
    parser.add_argument("--replan-iterations", type=at_least(1), default=None, help="with --adaptive: bound the replanner's tree by iterations instead of wall time (reproducible replans; TargetTreeOptions.tree_iterations)")
    parser.add_argument("--loops", default=",".join(LOOPS + TOLD_LOOPS), help=f"with --adaptive: comma-separated subset of {', '.join(LOOPS + TOLD_LOOPS)} (the told loops run under the shift conditions only)")
    add_page_option(parser)
    _add_tight_options(parser)
    return parser


def _add_tight_options(parser: argparse.ArgumentParser) -> None:
    """The tight-needle study's own options, as that study defines them (type, help, default), in a
    group of their own: only with ``--tight``."""
    from studies import tight_needle

    group = parser.add_argument_group("with --tight (the tight-needle study's own options)")
    own = {option: action for action in tight_needle.build_parser()._actions for option in action.option_strings}
    for option in tight_needle.OWN_OPTIONS:
        action = own[option]
        text = (action.help or "") % {"default": action.default}  # shown with its default; absent unless given
        group.add_argument(option, dest=f"tight_{action.dest}", type=action.type, metavar=action.metavar, default=argparse.SUPPRESS, help=text)


#: Options of the controller study that mean nothing to the tight-needle study, with their defaults.
_NOT_TIGHT = {"--scene": ("scene", "dbs"), "--faults": ("faults", None), "--adaptive": ("adaptive", False), "--scheduler": ("scheduler", None),
              "--replan-margin": ("replan_margin", None), "--replan-iterations": ("replan_iterations", None), "--loops": ("loops", ",".join(LOOPS + TOLD_LOOPS))}


def _tight_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """The tight-needle study's arguments for ``--tight`` (validated there while parsing); the
    controller study's options that do not apply, and tight options without ``--tight``, are
    refused in one line."""
    from studies import tight_needle

    given = [option for option in tight_needle.OWN_OPTIONS if hasattr(args, "tight_" + option[2:].replace("-", "_"))]
    if not args.tight:
        if given:
            parser.error(f"{', '.join(given)}: option(s) of the tight-needle study; add --tight")
        return []
    ignored = [option for option, (dest, default) in _NOT_TIGHT.items() if getattr(args, dest) != default]
    if ignored:
        parser.error(f"{', '.join(ignored)} do(es) not apply to --tight (the tight-needle study runs its own needles, fields and conditions); drop them")
    forwarded = ["--fields", str(args.targets), "--trials", str(args.trials), "--workers", str(args.workers or 1), "--out", args.out]
    for option in given:
        forwarded += [option, str(getattr(args, "tight_" + option[2:].replace("-", "_")))]
    if "--scratch" not in given:
        forwarded += ["--scratch", str(Path(args.out) / "tight_needle_runs")]
    if args.pages is not None:
        forwarded += ["--pages", args.pages]
    return forwarded


INTRO = (
    "The look-ahead controller (L = 0: the paper's look-down law, and L = 6 mm) and the receding-horizon MPC follow "
    "{paths} paths ({nominal} and {random} random targets, planned by the RRT and smoothed with fixed seeds), {trials} trials "
    "per controller, path and condition, the same seeds (entry deviation, imaging and plant noise) for every controller. "
    "Conditions: `nominal` (σ = 1 mm imaging, literal duty-cycled plant), `kmax-20%` / `kmax+20%` (the needle bends 20 % "
    "less / more than modelled), `lag-30deg` (30° torsional backlash between base and tip), `outliers-5%` (5 % spurious "
    "detections, σ = 15 mm), `dropout-20%` (20 % of the frames missing), `ideal-plant` (the effective-curvature arc "
    "instead of literal duty cycling). Collisions and clearances come from the certified judge of the executed motion; "
    "\"reached\" is a final error within the target tolerance (2 mm) without contact."
)
ADAPTIVE_INTRO = (
    "The closed loop beyond the paper: look-ahead L=6 and the MPC, each with the plain EKF (`adaptive=False`), the "
    "needle model bank of `SimConfig(adaptive=True)` (its default switch), the bank's mixture, the curvature-scale bank "
    "(`model_selection=\"grid\"`), and with replanning (`SimConfig(replan=True)`, `rrt.TargetTreeReplanner`), on "
    "{paths} paths ({random} random targets besides A and B), {trials} trials per cell, paired seeds. The paired tables "
    "give the difference of each loop against the plain EKF, ± its standard error."
)


def parse_args(argv=None, prog=None) -> argparse.Namespace:
    """The study's options, every one checked (before any work: ``needle-opt study`` calls this first)."""
    from needle_opt.errors import OptionsError

    parser = build_parser(prog)
    args = parser.parse_args(argv)
    args.tight_arguments = _tight_arguments(args, parser)
    if args.tight:
        return args
    args.loops = tuple(loop.strip() for loop in args.loops.split(",") if loop.strip())
    unknown = sorted(loop for loop in args.loops if not known_loop(loop))
    if unknown:
        parser.error(f"--loops: unknown loop(s) {unknown}; choose from {list(LOOPS + TOLD_LOOPS)} or an estimator kind")
    check_scene(args.scene)  # not argparse choices: a bad name is one line (exit 2)
    if args.adaptive and args.scene != "dbs":
        raise OptionsError(f"--adaptive runs on the DBS scene only, not --scene {args.scene}")
    resolve_faults(args.faults, ADAPTIVE_FAULTS if args.adaptive else FAULTS, note=False)
    return args


def main(argv=None, prog=None) -> None:
    args = parse_args(argv, prog)
    if args.tight:
        from studies import tight_needle

        return tight_needle.main(args.tight_arguments, prog=prog, command=study_command("controllers", argv))
    from needle_opt.experiments.runner import run_experiment

    faults = resolve_faults(args.faults, ADAPTIVE_FAULTS if args.adaptive else FAULTS)
    out = out_dir(args.out)
    start = time.perf_counter()
    suffix = "" if args.scene == "dbs" else f"_{args.scene}"
    paths_dir = out / f"paths{suffix}"
    names = prepare_paths(paths_dir, args.targets) if args.scene == "dbs" else prepare_mni_paths(paths_dir, args.targets)
    if args.adaptive:
        text = run_adaptive(args, faults, names, paths_dir, out)
        page = write_results_page(
            "adaptive", "Learning the needle and replanning", [("", text.split("\n", 1)[1])],
            intro=ADAPTIVE_INTRO.format(paths=len(names), random=len(names) - 2, trials=args.trials),
            command=study_command("controllers", argv), seeds=f"study seed {STUDY_SEED}; trial seeds paired by path and condition",
            wall_seconds=time.perf_counter() - start, pages_dir=args.pages,
        )
        print(f"wrote {out}/adaptive.csv, adaptive.md; results page {page}; study time {time.perf_counter() - start:.1f} s")
        return
    conditions = [
        {"controller": c, "path": p, "fault": f, "_paths": str(paths_dir.resolve()), **({} if args.scene == "dbs" else {"scene": args.scene})}
        for f in faults for p in names for c in CONTROLLERS
    ]
    records = run_experiment(
        run_trial, conditions, trials=args.trials, seed=STUDY_SEED, results=out / f"controllers{suffix}.jsonl",
        pair_by=["path", "fault"], workers=args.workers, scheduler=args.scheduler, description="controllers",
    )
    write_csv(out / f"controllers{suffix}.csv", [{k: v for k, v in r.items() if not k.startswith("_")} for r in records])
    nominal = ("A", "B") if args.scene == "dbs" else ("L", "R")
    rows = summary(records, nominal)
    title = "# Controller comparison\n\n" if args.scene == "dbs" else "# Controller comparison in the MNI-template brain\n\n"
    text = title + markdown_table(rows)
    text += f"\n{args.trials} trials per controller, path and condition; {len(names)} paths ({', '.join(nominal)} and {len(names) - 2} random targets).\n"
    (out / f"controllers{suffix}.md").write_text(text)
    figures(records, paths_dir, out, args.scene)
    page = write_results_page(
        f"controllers{suffix}", "Controllers under faults" + ("" if args.scene == "dbs" else " in the MNI-template brain"),
        [("Summary", f"Pooled over the {len(names)} paths; final error: mean (median).\n\n" + markdown_table(headline(records))),
         ("Every condition, path group and controller", text.split("\n", 1)[1])],
        intro=INTRO.format(paths=len(names), nominal=" and ".join(nominal), random=len(names) - 2, trials=args.trials),
        command=study_command("controllers", argv), seeds=f"study seed {STUDY_SEED}; trial seeds paired by path and condition",
        wall_seconds=time.perf_counter() - start, figures=[out / f"controllers_final_error{suffix}.png", out / f"controllers_examples{suffix}.png"],
        pages_dir=args.pages,
    )
    print(text)
    print(f"results page {page}")
    print(f"wrote {out}/controllers{suffix}.csv, controllers{suffix}.md, controllers_final_error{suffix}.png, controllers_examples{suffix}.png")
    print(f"study time {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    run_script(main)
