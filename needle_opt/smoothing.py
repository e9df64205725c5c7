r"""CasADi trajectory smoothing: from a feasible seed (the RRT) to a locally optimal insertion plan.

The needle is ``N`` constant-curvature segments of a common length ``h`` (a decision variable, so
the total length ``N h`` is free). Each segment's control is the bending-curvature vector
``u = (u_y, u_z)`` in the body y–z plane: curvature ``|u| <= kmax`` towards body direction
``(0, u_y, u_z)``, with no angle wrap-around and no singularity at zero curvature. Its body angular
velocity is ``omega = (0, -u_z, u_y)`` (perpendicular to the tangent), so a segment is an exact
circular arc:

.. math::

    R_{k+1} = R_k \left(I + s_1 [\phi] + c_1 [\phi]^2\right), \quad
    p_{k+1} = p_k + h R_k \left(e_x + c_1 \phi \times e_x + c_2 \phi \times (\phi \times e_x)\right),
    \quad \phi = h\,\omega,

with :math:`s_1 = \sin a / a`, :math:`c_1 = (1 - \cos a)/a^2`, :math:`c_2 = (a - \sin a)/a^3`,
:math:`a = h |u|`, evaluated as power series in :math:`a^2` (truncation below 1e-10 relative for
``a <= 1``; the options keep ``h kmax <= 1``), so the dynamics are exact arcs, smooth at ``u = 0``.
Multiple shooting: positions and rotation matrices of every node are decision variables tied by
these equalities; the entry orientation is a free unit quaternion (the relaxed entry).

Constraints: ``|u_k| <= kmax``; exact signed clearance (each shape's ``casadi_distance``) >= needle
radius + margin at every node and at ``intermediate_points`` points inside every arc; the first
position in the entry zone, its heading within the entry cone (optional); the last position at the
target; nodes inside the workspace. Objective (named weights in :class:`SmoothingOptions`): total
length, curvature variation between segments, bevel-rotation effort, and a squared hinge that pushes
the needle to ``comfort_distance`` mm beyond the margin.

The NLP is built once per scene, segment count and options (:class:`Smoother`) and re-solved with
the target as a parameter; :func:`smooth` caches smoothers. Every result is verified independently
(:func:`needle_opt.verify.verify_plan`): on a solver failure or a failed verification the result has
``success=False``, the reason, and the seed as fallback path.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ._validation import as_float, as_int, strict_options
from .errors import OptionsError, PathError, ScenarioError
from .kinematics import Pose, Triplet, get_triplet, move_arrays, triplets_arrays
from .needle import Needle, check_needle, check_same_needle
from .path import Path
from .plan import Plan
from .rotations import quat_about_x, quat_multiply, quat_to_matrix
from .scene import Box, Scene, Sphere
from .verify import Verification, verify_plan

__all__ = ["SmoothingOptions", "SmoothingResult", "Smoother", "smooth", "straight_seed", "arc_seed"]

# sqpmethod + qrqp (fine for the small MPC) did not finish within 2 minutes on this NLP
# (~500 variables, ~700 constraints), so IPOPT is the only choice offered here.
_SOLVERS = ("ipopt",)


@strict_options
@dataclass(frozen=True)
class SmoothingOptions:
    """Settings of the smoother (frozen, validated).

    Attributes
    ----------
    clearance_margin : float
        Required gap between needle surface and obstacles, mm (>= 0); the planner's default.
    segment_length : float
        Nominal segment length, mm (> 0): :func:`smooth` uses ``N = ceil(1.15 · entry-to-target
        distance / segment_length)`` segments; the common length ``h`` is then optimised.
    target_tolerance : float
        Largest accepted distance of the replayed end from the target, mm (> 0). The NLP itself
        imposes the end position as an equality.
    entry_direction : (3,) array, "target" or None
        Reference insertion direction for ``entry_cone`` (``"target"``: entry-zone centre → target).
    entry_cone : float or None
        Largest angle between the entry heading and ``entry_direction``, rad; ``None`` frees it.
    weight_length : float
        Cost per mm of inserted length.
    weight_curvature_variation : float
        Cost of ``sum |u_{k+1} - u_k|^2 / kmax^2`` (abrupt changes of curvature or bevel angle).
    weight_bevel_rotation : float
        Cost of ``sum (u_k × u_{k+1})^2 / kmax^4``: bevel re-orientations weighted by curvature
        (turning the bevel of a nearly straight needle is cheap, as it should be).
    weight_clearance : float
        Cost of ``sum max(0, radius + margin + comfort - distance)^2`` (mm²) over nodes × obstacles.
    comfort_distance : float
        Clearance beyond the margin that the clearance term asks for, mm (>= 0).
    intermediate_points : int
        Clearance-constrained points inside each arc, besides its end nodes (>= 0).
    clearance_safety : float
        Extra clearance imposed in the NLP, mm (>= 0). Between two constrained points ``s`` mm
        apart an arc passing a convex obstacle at distance ``b`` from its nearest feature dips by
        about ``(s/2)^2 / (2 b)`` (≈ 0.09 mm for 3 mm segments, one intermediate point and
        b = 1.5 mm); the verification that follows catches any remainder.
    solver : {"ipopt"}
        CasADi NLP solver (IPOPT with MUMPS, silent). ``sqpmethod`` was tried and is not offered:
        it did not finish within 2 minutes on this problem.
    max_iterations : int
        Solver iteration limit (>= 1).
    tolerance : float
        Solver optimality tolerance (> 0).
    path_spacing : float
        Spacing of the returned interpolated path, mm (> 0).
    """

    clearance_margin: float = 1.0
    segment_length: float = 3.0
    target_tolerance: float = 0.1
    entry_direction: Any = "target"
    entry_cone: float | None = math.radians(60.0)
    weight_length: float = 1.0
    weight_curvature_variation: float = 20.0
    weight_bevel_rotation: float = 5.0
    weight_clearance: float = 1.0
    comfort_distance: float = 2.0
    intermediate_points: int = 1
    clearance_safety: float = 0.1
    solver: str = "ipopt"
    max_iterations: int = 300
    tolerance: float = 1e-7
    path_spacing: float = 1.0

    def __post_init__(self) -> None:
        E = OptionsError
        set_ = object.__setattr__
        set_(self, "clearance_margin", as_float("clearance_margin", self.clearance_margin, E, nonnegative=True))
        set_(self, "segment_length", as_float("segment_length", self.segment_length, E, positive=True))
        set_(self, "target_tolerance", as_float("target_tolerance", self.target_tolerance, E, positive=True))
        for name in ("weight_length", "weight_curvature_variation", "weight_bevel_rotation", "weight_clearance", "comfort_distance", "clearance_safety"):
            set_(self, name, as_float(name, getattr(self, name), E, nonnegative=True))
        set_(self, "intermediate_points", as_int("intermediate_points", self.intermediate_points, E, low=0))
        set_(self, "max_iterations", as_int("max_iterations", self.max_iterations, E, low=1))
        set_(self, "tolerance", as_float("tolerance", self.tolerance, E, positive=True))
        set_(self, "path_spacing", as_float("path_spacing", self.path_spacing, E, positive=True))
        if self.solver not in _SOLVERS:
            raise OptionsError(f"solver must be one of {', '.join(_SOLVERS)}, got {self.solver!r}")
        if isinstance(self.entry_direction, str):
            if self.entry_direction != "target":
                raise OptionsError(f"entry_direction must be a (3,) vector, 'target' or None, got {self.entry_direction!r}")
        elif self.entry_direction is not None:
            from ._validation import as_array

            d = as_array("entry_direction", self.entry_direction, (3,), E)
            if np.linalg.norm(d) < 1e-12:
                raise OptionsError("entry_direction must be non-zero")
            set_(self, "entry_direction", tuple((d / np.linalg.norm(d)).tolist()))
        if self.entry_cone is not None:
            if self.entry_direction is None:
                raise OptionsError("entry_cone needs an entry_direction (a vector or 'target')")
            set_(self, "entry_cone", as_float("entry_cone", self.entry_cone, E, positive=True, high=math.pi))


@dataclass(frozen=True, eq=False)
class SmoothingResult:
    """Outcome of :func:`smooth` / :meth:`Smoother.solve`.

    ``path``, ``entry`` and ``triplets`` are the smoothed plan when ``success`` and the seed's
    otherwise (the fallback). ``objective`` maps ``"seed"`` and ``"smoothed"`` to the NLP objective.
    ``length`` (mm), ``max_curvature`` (1/mm) and ``min_clearance`` (needle surface to obstacle, mm)
    describe the returned plan as measured by the independent verification. ``controls`` (N, 2) are
    the optimal curvature vectors (1/mm) and ``constraint_violation`` the largest violation of the
    NLP's constraint and variable bounds at the returned solver point.
    """

    success: bool
    status: str
    message: str
    path: Path
    entry: Pose
    triplets: tuple[Triplet, ...]
    length: float
    max_curvature: float
    min_clearance: float
    objective: dict[str, float]
    iterations: int
    seconds: float
    verification: Verification | None = None
    seed: Path | None = None
    controls: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    constraint_violation: float = math.nan
    plan: Plan | None = None


# ------------------------------------------------------------------------------------- dynamics


def _series(a2, coefficients):
    out = coefficients[-1]
    for c in coefficients[-2::-1]:
        out = c + a2 * out
    return out


_S1 = [1.0 / math.factorial(2 * n + 1) * (-1) ** n for n in range(7)]
_C1 = [1.0 / math.factorial(2 * n + 2) * (-1) ** n for n in range(7)]
_C2 = [1.0 / math.factorial(2 * n + 3) * (-1) ** n for n in range(7)]


def _skew(v):
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def _segment(u, s):
    """Relative rotation (3x3) and displacement (3,) of an arc of length ``s`` with curvature vector ``u``."""
    phi = s * ca.vertcat(0, -u[1], u[0])
    a2 = ca.sumsqr(phi)
    k = _skew(phi)
    rotation = ca.DM.eye(3) + _series(a2, _S1) * k + _series(a2, _C1) * (k @ k)
    ex = ca.DM([1.0, 0.0, 0.0])
    c1 = ca.cross(phi, ex)
    displacement = s * (ex + _series(a2, _C1) * c1 + _series(a2, _C2) * ca.cross(phi, c1))
    return rotation, displacement


def _quat_to_matrix_ca(q):
    x, y, z, w = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _controls_from_pose(position, quaternion, point):
    theta, _, kappa = triplets_arrays(position, quaternion, point)
    return np.array([kappa * math.cos(theta), kappa * math.sin(theta)])


# ------------------------------------------------------------------------------------- smoother


class Smoother:
    """The smoothing NLP for one scene, segment count and option set, built once and re-solved.

    Parameters
    ----------
    scene : Scene
    n_segments : int
        Number of constant-curvature segments N (>= 2).
    options : SmoothingOptions
    needle : Needle, optional
        The needle (κmax bounds the curvature; clearance from its radius); default ``Needle()``.

    Attributes
    ----------
    builds : int
        Class-wide count of NLP constructions (tests use it to prove reuse).
    """

    builds = 0

    def __init__(self, scene: Scene, n_segments: int, options: SmoothingOptions | None = None, *, needle: Needle | None = None) -> None:
        if not isinstance(scene, Scene):
            raise ScenarioError(f"scene must be a needle_opt.Scene, got {type(scene).__name__}")
        self.options = options = SmoothingOptions() if options is None else options
        if not isinstance(options, SmoothingOptions):
            raise OptionsError(f"options must be SmoothingOptions, got {type(options).__name__}")
        self.n = n = as_int("n_segments", n_segments, OptionsError, low=2)
        self.scene = scene
        self.needle = needle = Needle() if needle is None else check_needle(needle)
        Smoother.builds += 1
        kmax = needle.max_curvature
        if options.segment_length * kmax > 0.5:
            raise OptionsError(f"segment_length * needle max_curvature must be <= 0.5 (arc angle per segment), got {options.segment_length * kmax:.3g}")
        need = needle.radius + options.clearance_margin
        comfort = need + options.comfort_distance

        P = ca.SX.sym("P", 3, n + 1)
        Rs = ca.SX.sym("R", 9, n)  # rotation matrices of nodes 1..N, column-major
        q0 = ca.SX.sym("q0", 4)
        U = ca.SX.sym("U", 2, n)
        h = ca.SX.sym("h")
        target = ca.SX.sym("target", 3)
        rotations = [_quat_to_matrix_ca(q0)] + [ca.reshape(Rs[:, k], 3, 3) for k in range(n)]

        g, lbg, ubg = [], [], []
        clearance_points = [P[:, 0]]
        for k in range(n):
            rel_r, rel_p = _segment(U[:, k], h)
            g += [P[:, k + 1] - (P[:, k] + rotations[k] @ rel_p), ca.reshape(rotations[k + 1] - rotations[k] @ rel_r, 9, 1)]
            lbg += [0.0] * 12
            ubg += [0.0] * 12
            for j in range(1, options.intermediate_points + 1):
                _, mid = _segment(U[:, k], h * j / (options.intermediate_points + 1))
                clearance_points.append(P[:, k] + rotations[k] @ mid)
            clearance_points.append(P[:, k + 1])
        g.append(ca.sumsqr(q0))
        lbg.append(1.0)
        ubg.append(1.0)
        for k in range(n):  # |u| <= kmax, a hair inside so solver tolerance never exceeds it
            g.append(ca.sumsqr(U[:, k]))
            lbg.append(0.0)
            ubg.append((kmax * (1.0 - 1e-7)) ** 2)
        hinge = 0
        for point in clearance_points:
            for obstacle in scene.obstacles:
                d = obstacle.casadi_distance(point)
                g.append(d)
                # approximate kinds (label maps) are verified with their bound subtracted
                lbg.append(need + options.clearance_safety + obstacle.distance_error)
                ubg.append(ca.inf)
                hinge += ca.fmax(0.0, comfort - d) ** 2
        zone = scene.entry_zone
        if isinstance(zone, Sphere):
            g.append(ca.sumsqr(P[:, 0] - ca.DM(zone.center)))
            lbg.append(0.0)
            ubg.append(zone.radius**2 * (1.0 - 1e-9))
        entry_dir = self._entry_direction()
        if entry_dir is not None:
            g.append(ca.dot(rotations[0][:, 0], ca.DM(entry_dir)))
            lbg.append(math.cos(options.entry_cone) + 1e-9)
            ubg.append(1.0)
        g.append(P[:, n] - target)
        lbg += [0.0] * 3
        ubg += [0.0] * 3

        variation = sum(ca.sumsqr(U[:, k + 1] - U[:, k]) for k in range(n - 1)) / kmax**2
        rotation = sum((U[0, k] * U[1, k + 1] - U[1, k] * U[0, k + 1]) ** 2 for k in range(n - 1)) / kmax**4
        objective = (
            options.weight_length * n * h
            + options.weight_curvature_variation * variation
            + options.weight_bevel_rotation * rotation
            + options.weight_clearance * hinge
        )
        x = ca.vertcat(ca.reshape(P, -1, 1), ca.reshape(Rs, -1, 1), q0, ca.reshape(U, -1, 1), h)
        self._sizes = (3 * (n + 1), 9 * n, 4, 2 * n, 1)
        problem = {"x": x, "f": objective, "g": ca.vertcat(*g), "p": target}
        solver_options = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": options.max_iterations,
            "ipopt.tol": options.tolerance,
            "ipopt.constr_viol_tol": 1e-9,  # verification demands the bounds, not IPOPT's 1e-4 default
            "ipopt.bound_relax_factor": 0.0,
            "ipopt.mu_strategy": "adaptive",
        }
        self._solver = ca.nlpsol("needle_smoother", options.solver, problem, solver_options)
        self._objective = ca.Function("objective", [x, target], [objective])
        self._lbg = np.array(lbg)
        self._ubg = np.array(ubg)
        lbx = np.full(x.shape[0], -np.inf)
        ubx = np.full(x.shape[0], np.inf)
        lo, hi = scene.workspace.lower, scene.workspace.upper
        for k in range(n + 1):
            lbx[3 * k : 3 * k + 3] = lo
            ubx[3 * k : 3 * k + 3] = hi
        if isinstance(zone, Box):
            lbx[0:3], ubx[0:3] = zone.lower, zone.upper
        h_index = x.shape[0] - 1
        lbx[h_index], ubx[h_index] = 0.05, 0.5 / kmax
        self._lbx, self._ubx = lbx, ubx

    def _entry_direction(self) -> np.ndarray | None:
        options, scene = self.options, self.scene
        if options.entry_cone is None:
            return None
        if options.entry_direction == "target":
            d = scene.target - scene.entry_center
            return d / np.linalg.norm(d)
        return np.array(options.entry_direction)

    # --------------------------------------------------------------------------------- warm start
    def initial_guess(self, seed: Path) -> np.ndarray:
        """Decision vector from a seed path: N + 1 poses at equal arc length, exact arcs between."""
        n = self.n
        h = seed.length / n
        start = seed.point_at(0.0)
        p, q = start.position, start.quaternion
        positions, matrices, controls = [p], [], []
        targets = [seed.point_at(h * (k + 1)).position for k in range(n)]
        targets[-1] = seed.positions[-1]
        for k in range(n):
            u = _controls_from_pose(p, q, targets[k])
            kappa = float(np.linalg.norm(u))
            if kappa > self.needle.max_curvature:
                u *= self.needle.max_curvature / kappa
            theta = math.atan2(u[1], u[0]) if kappa > 0 else 0.0
            # the NLP frames carry no roll: bend in direction theta without rotating the frame
            step_p, step_q = move_arrays(p, q, theta, h, float(np.linalg.norm(u)))
            q = quat_multiply(step_q, quat_about_x(-theta))
            p = step_p
            positions.append(p)
            matrices.append(quat_to_matrix(q).reshape(-1, order="F"))
            controls.append(u)
        return np.concatenate([np.ravel(np.array(positions)), np.ravel(np.array(matrices)), start.quaternion, np.ravel(np.array(controls)), [h]])

    # --------------------------------------------------------------------------------- solve
    def solve(self, seed: Path, target: np.ndarray | None = None) -> SmoothingResult:
        """Smooth ``seed`` (a forward :class:`~needle_opt.path.Path`) towards ``target`` (default: the scene's)."""
        start_time = time.perf_counter()
        if not isinstance(seed, Path):
            raise PathError(f"seed must be a needle_opt.Path, got {type(seed).__name__}")
        scene, options = self.scene, self.options
        target = scene.target if target is None else np.asarray(target, dtype=float)
        x0 = self.initial_guess(seed)
        seed_objective = float(self._objective(x0, target))
        result = self._solver(x0=x0, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg, p=target)
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", -1))
        x = np.array(result["x"]).ravel()
        smoothed_objective = float(result["f"])
        g = np.array(result["g"]).ravel()
        violation = float(
            max(np.max(np.maximum(self._lbg - g, 0.0)), np.max(np.maximum(g - self._ubg, 0.0)), np.max(np.maximum(self._lbx - x, 0.0)), np.max(np.maximum(x - self._ubx, 0.0)))
        )
        fallback = self._fallback(seed, target, start_time, status, iterations, seed_objective, smoothed_objective)
        if not stats.get("success", False):
            return fallback(f"solver did not converge: {status}")
        n = self.n
        sizes = np.cumsum((0,) + self._sizes)
        positions = x[sizes[0] : sizes[1]].reshape(n + 1, 3)
        q0 = x[sizes[2] : sizes[3]]
        controls = x[sizes[3] : sizes[4]].reshape(n, 2)
        entry = Pose(positions[0], q0 / np.linalg.norm(q0))
        triplets, pose = [], entry
        for point in positions[1:-1].tolist() + [target.tolist()]:
            t = get_triplet(pose, point)
            triplets.append(t)
            pose = Pose(*move_arrays(pose.position, pose.quaternion, *t))
        verification = verify_plan(
            scene,
            entry,
            triplets,
            needle=self.needle,
            margin=options.clearance_margin,
            target=target,
            target_tolerance=options.target_tolerance,
            entry_direction=self._entry_direction(),
            entry_cone=options.entry_cone,
        )
        if not verification.ok:
            return fallback("smoothed plan failed verification: " + "; ".join(verification.reasons))
        path = Path.from_triplets(entry, triplets).interpolate(options.path_spacing, method="arc")
        return SmoothingResult(
            True,
            status,
            f"smoothed in {iterations} iterations: length {verification.length:.1f} mm, objective {seed_objective:.3g} -> {smoothed_objective:.3g}",
            path,
            entry,
            tuple(triplets),
            verification.length,
            verification.max_curvature,
            verification.min_clearance,
            {"seed": seed_objective, "smoothed": smoothed_objective},
            iterations,
            time.perf_counter() - start_time,
            verification,
            seed,
            controls,
            violation,
            Plan(entry, tuple(triplets), self.needle, target, scene),
        )

    def _fallback(self, seed, target, start_time, status, iterations, seed_objective, smoothed_objective):
        scene, options = self.scene, self.options

        def make(message: str) -> SmoothingResult:
            triplets = tuple(seed.triplets())
            verification = verify_plan(
                scene, seed.entry, triplets, needle=self.needle, margin=options.clearance_margin, target=target, target_tolerance=options.target_tolerance
            )
            return SmoothingResult(
                False,
                status,
                message + " (the seed is returned as the fallback)",
                seed,
                seed.entry,
                triplets,
                verification.length,
                verification.max_curvature,
                verification.min_clearance,
                {"seed": seed_objective, "smoothed": smoothed_objective},
                iterations,
                time.perf_counter() - start_time,
                verification,
                seed,
            )

        return make


_CACHE: "OrderedDict[tuple, Smoother]" = OrderedDict()
_CACHE_SIZE = 16


def smooth(plan_or_path: Plan | Path, scene: Scene | None = None, options: SmoothingOptions | None = None, *, needle: Needle | None = None) -> SmoothingResult:
    """Smooth a seed (a :class:`~needle_opt.plan.Plan`, or a forward :class:`Path` entry → target); see the module docstring.

    A plan brings its scene, needle and target (a ``scene`` or ``needle`` that contradicts it is an
    :class:`OptionsError`); a bare path needs ``scene`` and smooths towards ``scene.target`` with
    ``needle`` (default ``Needle()``). The NLP is cached by scene content, segment count, needle and
    options, so repeated calls (also on an equal scene reloaded from TOML) re-solve it.

    Raises
    ------
    PathError, ScenarioError, OptionsError
        For a malformed seed, scene or options (bad input). An infeasible or failed smoothing is
        not an exception: it returns ``success=False`` with the reason and the seed as fallback.
    """
    options = SmoothingOptions() if options is None else options
    if not isinstance(options, SmoothingOptions):
        raise OptionsError(f"options must be SmoothingOptions, got {type(options).__name__}")
    if isinstance(plan_or_path, Plan):
        plan = plan_or_path
        if scene is not None and (not isinstance(scene, Scene) or scene.digest != plan.scene.digest):
            name = scene.name if isinstance(scene, Scene) else type(scene).__name__
            raise OptionsError(f"the plan was made in scene {plan.scene.name!r} ({plan.scene.digest[:12]}) but smooth got scene {name!r}; pass scene=None")
        if needle is not None:
            check_same_needle(needle, "smooth(needle=)", plan.needle, "the plan")
        scene, needle, target, path = plan.scene, plan.needle, plan.target, plan.path()
    elif isinstance(plan_or_path, Path):
        if not isinstance(scene, Scene):
            raise ScenarioError(f"scene must be a needle_opt.Scene when smoothing a bare Path, got {type(scene).__name__}")
        needle = Needle() if needle is None else check_needle(needle)
        target, path = scene.target, plan_or_path
    else:
        raise PathError(f"smooth needs a plan or path (needle_opt.Plan or Path), got {type(plan_or_path).__name__}")
    # N depends on the scene only (not on the seed's length: h is free), so one NLP serves all seeds
    depth = float(np.linalg.norm(target - scene.entry_center))
    n = max(2, math.ceil(1.15 * depth / options.segment_length))
    key = (scene.digest, n, options, needle)
    smoother = _CACHE.get(key)
    if smoother is None:
        smoother = _CACHE[key] = Smoother(scene, n, options, needle=needle)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return smoother.solve(path, target)


# ------------------------------------------------------------------------------------- seeds


def straight_seed(scene: Scene, spacing: float = 1.0) -> Path:
    """The straight line from the entry-zone centre to the target (ignores obstacles), as a Path."""
    entry = Pose.looking_along(scene.entry_center, scene.target - scene.entry_center)
    return Path.from_triplets(entry, [(0.0, float(np.linalg.norm(scene.target - scene.entry_center)), 0.0)]).interpolate(spacing)


def arc_seed(scene: Scene, bend: float = math.radians(15.0), direction: np.ndarray | None = None, spacing: float = 1.0) -> Path:
    """A single arc from the entry-zone centre to the target whose entry heading is tilted by ``bend`` rad.

    ``direction`` (3,) is the side the arc bulges to; by default, away from the obstacle closest to
    the straight line.
    """
    c, t = scene.entry_center, scene.target
    axis = (t - c) / np.linalg.norm(t - c)
    if direction is None:
        line = np.linspace(c, t, 200)
        if scene.obstacles:
            d = scene.obstacle_distances(line)
            i, j = np.unravel_index(np.argmin(d), d.shape)
            closest = scene.obstacles[j]
            center = closest.center if hasattr(closest, "center") else 0.5 * (closest.start + closest.end)
            direction = line[i] - center
        else:
            direction = np.array([0.0, 0.0, 1.0])
    side = np.asarray(direction, float) - np.dot(direction, axis) * axis
    if np.linalg.norm(side) < 1e-9:
        side = Pose.looking_along(c, axis).bending_direction
    side /= np.linalg.norm(side)
    heading = math.cos(bend) * axis + math.sin(bend) * side
    entry = Pose.looking_along(c, heading)
    return Path.from_triplets(entry, [get_triplet(entry, t)]).interpolate(spacing)
