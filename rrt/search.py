"""The improved planner's search: a backward tree from the target, a forward tree from the entry
zone (or a given start pose), grown in alternating batched rounds (``batch`` samples extend a tree
at once: parents for all samples × all nodes in one call, all arcs certified in one call), with
extension up to the first contact, greedy repeated extension (RRT-Connect's CONNECT as one longer
arc), one-arc connections into the entry zone, biarc connections between the trees (every pair of
a new tip and a node of the other tree screened in closed form, the shortest feasible checked), and
a share of samples drawn from a pool of points retracted into narrow passages; an extension towards
such a sample runs on past it, and in forward rounds it is also joined by straight insertions from
fresh entry-zone points (the forward tree's counterpart of the free-heading target).

Node storage, steering and connection are written once for both trees: a tree stores poses whose
body x is its *direction of growth* (backward tree: from the target towards the entry; forward
tree: the insertion direction), and an arc grown from a node is the same circle in both. A backward
node's forward tangent is minus its body x.

Nothing here validates input (the public planner does) or verifies the result (the planner runs
:func:`needle_opt.world.verify.verify_plan` on what :meth:`Search.run` returns).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from needle_opt.model.kinematics import Pose, move_arrays, triplets_arrays
from needle_opt.model.rotations import quat_rotate

from .arcs import ArcChecker, biarc_lengths, biarcs, frames_along, turning_angle

__all__ = ["SearchSettings", "Search", "SearchOutcome"]

_EX = np.array([1.0, 0.0, 0.0])
_ID = np.array([0.0, 0.0, 0.0, 1.0])
#: Biarc shapes tried per candidate pair (ratio of the two tangent lengths).
_RATIOS = (1.0, 0.5, 2.0)
#: Width (mm) of free space beyond which a retracted sample is not in a narrow passage.
_BRIDGE = 3.0
#: Shortest feasible biarcs collision-checked per connection attempt.
_CHECKED = 8
#: Uniform draws screened for narrow-passage points per pool growth, and the fewest passage draws between growths.
_POOL_BATCH, _POOL_EVERY = 1024, 8
#: Samples drawn before passage sampling starts: a query solved in the first rounds (an open scene)
#: never pays for screening passages.
_PASSAGE_AFTER = 64
#: How far (mm) an extension towards a passage sample runs on past it.
_THROUGH = 5.0
#: Fresh entry-zone points joined straight to each passage sample in a forward round.
_THREAD = 8


@dataclass(frozen=True)
class SearchSettings:
    """Inner-loop settings (the planner fills them from its options and needle)."""

    max_curvature: float
    segment_length: float
    goal_bias: float
    max_iterations: int
    time_limit: float | None
    max_arc_angle: float
    connect_candidates: int
    entry_dir: np.ndarray | None
    entry_cos: float
    bidirectional: bool = True
    partial: bool = True
    greedy: int = 4
    min_step: float = 0.5
    biarc_neighbours: int = 16
    passage: float = 0.0
    batch: int = 8
    forward_every: int = 3


@dataclass(frozen=True, eq=False)
class SearchOutcome:
    """What the search found: forward waypoints (entry → target) and the entry pose, or a message."""

    found: bool
    message: str
    iterations: int
    waypoints: np.ndarray | None
    entry: Pose | None
    backward: tuple[np.ndarray, np.ndarray, np.ndarray]
    forward: tuple[np.ndarray, np.ndarray, np.ndarray]


class _Tree:
    """Growable node storage: positions, growth-frame quaternions, parents, free-heading flags."""

    def __init__(self, capacity: int = 256) -> None:
        self.p = np.empty((capacity, 3))
        self.q = np.empty((capacity, 4))
        self.parent = np.empty(capacity, dtype=int)
        self.free = np.empty(capacity, dtype=bool)
        self.n = 0

    def add(self, p, q, parent: int, free: bool = False) -> int:
        if self.n == self.p.shape[0]:
            self.p = np.vstack([self.p, np.empty_like(self.p)])
            self.q = np.vstack([self.q, np.empty_like(self.q)])
            self.parent = np.concatenate([self.parent, np.empty_like(self.parent)])
            self.free = np.concatenate([self.free, np.empty_like(self.free)])
        self.p[self.n], self.q[self.n], self.parent[self.n], self.free[self.n] = p, q, parent, free
        self.n += 1
        return self.n - 1

    def chain(self, node: int) -> list[int]:
        """Node indices from ``node`` up to its root."""
        out = [node]
        while self.parent[out[-1]] >= 0:
            out.append(int(self.parent[out[-1]]))
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.p[: self.n].copy(), self.q[: self.n].copy(), self.parent[: self.n].copy()


def _looking_along(direction: np.ndarray) -> np.ndarray:
    return frames_along(direction[None])[0]


class Search:
    """One planning query's search state (built per :meth:`run`)."""

    def __init__(self, scene, checker: ArcChecker, settings: SearchSettings, sampling) -> None:
        self.scene = scene
        self.checker = checker
        self.s = settings
        self.sampling = sampling
        self._pool: np.ndarray | None = None  # narrow-passage points found so far (k, 3)
        self._draws = 0
        self._next_growth = 0

    # -------------------------------------------------------------------------------- helpers
    def _cone_ok(self, forward: np.ndarray) -> np.ndarray:
        if self.s.entry_dir is None:
            return np.ones(forward.shape[:-1], dtype=bool)
        return forward @ self.s.entry_dir >= self.s.entry_cos - 1e-12

    def _round(self, tree: _Tree, samples: np.ndarray, is_forward: bool, through: np.ndarray | None = None) -> list[int]:
        """Extend ``tree`` towards each of ``samples`` (B, 3) at once; the new tip nodes.

        Per sample, the parent is the node with the shortest feasible arc to it (reachability-aware
        nearest neighbour, all nodes × all samples in one call); when no node reaches a sample, the
        Euclidean-nearest fixed-heading node turns towards it at full curvature. Each arc runs up to
        ``1 + greedy`` segments towards its sample (RRT-Connect's repeated steps all lie on the same
        circle, so they are one arc), all arcs are checked in one batch, and a blocked arc is kept
        up to its first contact when ``partial``. Parents come from the tree as it was before the
        round. Nodes every ``segment_length``."""
        s, n, b = self.s, tree.n, samples.shape[0]
        P, Q, F = tree.p[:n], tree.q[:n], tree.free[:n]
        theta, length, curvature = triplets_arrays(P[:, None, :], Q[:, None, :], samples[None])
        if np.any(F):
            d = samples[None] - P[F][:, None, :]
            dist = np.linalg.norm(d, axis=-1)
            theta[F], length[F], curvature[F] = 0.0, dist, 0.0
            if is_forward:  # a free forward root starts the insertion: its heading must be in the cone
                length[F] = np.where(self._cone_ok(d / np.maximum(dist, 1e-12)[..., None]), dist, np.inf)
        cost = np.where((curvature <= s.max_curvature) & np.isfinite(length) & (length > 1e-6), length, np.inf)
        cols = np.arange(b)
        parent = np.argmin(cost, axis=0)
        reach = cost[parent, cols]
        kappa = curvature[parent, cols]
        lost = ~np.isfinite(reach)
        stranded = np.zeros(b, dtype=bool)  # no node to grow from at all
        if np.any(lost):  # nobody reaches these samples
            fixed = np.flatnonzero(~F)
            if fixed.size == 0:
                # only free roots, none of which may head there (the entry cone): skip the sample
                # (a free root turned towards it would start the insertion outside the cone)
                stranded = lost
            else:
                d = P[fixed][:, None, :] - samples[lost][None]
                parent[lost] = fixed[np.argmin(np.einsum("ijk,ijk->ij", d, d), axis=0)]
                kappa[lost] = s.max_curvature
        th = theta[parent, cols]
        q = Q[parent].copy()
        roots = F[parent]
        if np.any(roots):
            q[roots] = frames_along(samples[roots] - P[parent[roots]])
            th[roots] = 0.0
        seg = s.segment_length
        total = np.where(lost, seg, np.minimum(reach, (1 + s.greedy) * seg))
        if through is not None and _THROUGH > 0.0:
            # a passage sample sits inside a hole: run on past it, along the same circle, so that a
            # well-aligned arc leaves a node on the far side (kept up to the first contact)
            total = np.where(through & ~lost, np.minimum(reach + _THROUGH, (1 + s.greedy) * seg), total)
        total = np.where(stranded, 0.0, total)
        go = total > 1e-6
        free = np.zeros(b)
        if np.any(go):
            free[go] = self.checker.free_lengths(P[parent[go]], q[go], th[go], total[go], kappa[go])
        whole = go & (free >= total - 1e-9)
        if s.partial:
            usable = np.where(whole, total, np.where(go & (free >= np.minimum(s.min_step, total)), free, 0.0))
        else:
            usable = np.where(whole, total, np.floor(free / seg) * seg)
        tips = []
        for i in np.flatnonzero(usable > 0.0):
            stops = np.append(np.arange(1, math.ceil(usable[i] / seg - 1e-9)) * seg, usable[i])
            positions, quaternions = move_arrays(P[parent[i]], q[i], th[i], stops, kappa[i])
            node = int(parent[i])
            for pos, quat in zip(positions, quaternions):
                node = tree.add(pos, quat, node)
            tips.append(node)
        return tips

    def _passage_sample(self, rng: np.random.Generator) -> np.ndarray | None:
        """A point in a narrow passage (drawn from the run's passage pool), or None.

        The pool grows by one batch of :meth:`_passage_points` after ``max(_POOL_EVERY, pool size / 2)``
        draws, and each draw picks any pool point (with replacement): a passage found once keeps
        attracting samples, and the screening cost per draw falls as the pool fills."""
        if self._draws >= self._next_growth:
            found = self._passage_points(rng, _POOL_BATCH)
            if found.size:
                self._pool = found if self._pool is None else np.vstack([self._pool, found])
            size = 0 if self._pool is None else self._pool.shape[0]
            # where passages are rare (holes) the pool grows every _POOL_EVERY draws; where they are
            # common (a crowded tunnel) it is soon large, and growing it further pays less
            self._next_growth = self._draws + max(_POOL_EVERY, size // 2)
        self._draws += 1
        if self._pool is None:
            return None
        return self._pool[rng.integers(self._pool.shape[0])].copy()

    def _passage_points(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Narrow-passage points from ``n`` uniform draws (k, 3).

        Uniform points that fall inside the needle-inflated obstacles are pushed along the clearance
        gradient (Newton steps on the 1-Lipschitz distance) until they clear it by 0.25 mm; points
        near a hole's rim land inside the hole. Only points that pass a bridge test along the
        gradient (free space narrower than ``_BRIDGE``) are kept: retraction plus bridge-test
        sampling, the obstacle-based samplers of the narrow-passage literature."""
        x = self.sampling.sample(rng, n)
        f = self.checker.clearance_floor(x)
        x, f = x[f < 0.0], f[f < 0.0]
        eps = 0.05
        direction = np.zeros_like(x)
        for _ in range(3):
            if not x.size:
                break
            probes = (x[:, None, :] + eps * np.vstack([np.eye(3), -np.eye(3)])[None]).reshape(-1, 3)
            fp = self.checker.clearance_floor(probes).reshape(-1, 6)
            grad = (fp[:, :3] - fp[:, 3:]) / (2.0 * eps)
            norm = np.linalg.norm(grad, axis=1)
            ok = norm > 0.5
            x, f, grad, norm = x[ok], f[ok], grad[ok], norm[ok]
            direction = grad / norm[:, None]
            x = x + ((0.25 - f) / norm)[:, None] * direction
            f = self.checker.clearance_floor(x)
        if not x.size:
            return x.reshape(0, 3)
        # bridge test along the gradient: in a passage narrower than _BRIDGE mm the clearance stops
        # growing (the opposite wall is near); on an open surface it grows by _BRIDGE (evaluated
        # exactly that far: a large obstacle's bounding sphere says nothing about its surface)
        ahead = self.checker.clearance_floor(x + _BRIDGE * direction, exact_below=_BRIDGE)
        return x[(f >= 0.0) & (ahead < f + 0.5 * _BRIDGE)]

    # -------------------------------------------------------------------------------- connections
    def _connect_zone(self, back: _Tree, nodes: list[int], rng: np.random.Generator) -> int:
        """One arc from any of the backward ``nodes`` into the entry zone (to its centre or one of
        ``connect_candidates`` random zone points; each node's two shortest feasible arcs, all checked
        in one batch); the new backward node or -1."""
        s, zone = self.s, self.scene.entry_zone
        cands = np.vstack([zone.center[None], zone.sample(rng, s.connect_candidates)]) if s.connect_candidates else zone.center[None]
        nodes = np.asarray(nodes, dtype=int)
        P, Q = back.p[nodes], back.q[nodes]
        k = cands.shape[0]
        theta, length, curvature = triplets_arrays(P[:, None, :], Q[:, None, :], cands[None])
        Qk = np.broadcast_to(Q[:, None, :], (nodes.size, k, 4)).copy()
        roots = back.free[nodes]
        if np.any(roots):  # the free-heading target joins the zone by a straight segment
            d = cands[None] - P[roots][:, None, :]
            theta[roots], length[roots], curvature[roots] = 0.0, np.linalg.norm(d, axis=-1), 0.0
            Qk[roots] = frames_along(d.reshape(-1, 3)).reshape(-1, k, 4)
        ok = (curvature <= s.max_curvature) & np.isfinite(length) & (length > 1e-6) & (curvature * length <= s.max_arc_angle)
        if s.entry_dir is not None and np.any(ok):
            _, q_end = move_arrays(P[:, None, :], Qk, theta, length, curvature)
            ok &= self._cone_ok(-quat_rotate(q_end, _EX))
        if not np.any(ok):
            return -1
        order = np.argsort(np.where(ok, length, np.inf), axis=1)[:, :2]
        rows = np.repeat(np.arange(nodes.size), order.shape[1])
        cols = order.ravel()
        keep = ok[rows, cols]
        rows, cols = rows[keep], cols[keep]
        free = self.checker.free_lengths(P[rows], Qk[rows, cols], theta[rows, cols], length[rows, cols], curvature[rows, cols])
        hit = np.flatnonzero(free >= length[rows, cols] - 1e-9)
        if hit.size == 0:
            return -1
        r, c = rows[hit[0]], cols[hit[0]]
        p_new, q_new = move_arrays(P[r], Qk[r, c], theta[r, c], length[r, c], curvature[r, c])
        return back.add(p_new, q_new, int(nodes[r]))

    def _to_target(self, fwd: _Tree, nodes: list[int]) -> int:
        """A forward node among ``nodes`` with one free feasible arc to the target, or -1."""
        s = self.s
        nodes = np.asarray(nodes, dtype=int)
        theta, length, curvature = triplets_arrays(fwd.p[nodes], fwd.q[nodes], self.scene.target)
        ok = (curvature <= s.max_curvature) & np.isfinite(length) & (length > 1e-6) & (curvature * length <= s.max_arc_angle)
        if not np.any(ok):
            return -1
        idx = np.flatnonzero(ok)
        free = self.checker.free_lengths(fwd.p[nodes[idx]], fwd.q[nodes[idx]], theta[idx], length[idx], curvature[idx])
        hit = idx[free >= length[idx] - 1e-9]
        return int(nodes[hit[0]]) if hit.size else -1

    def _biarc(self, fwd: _Tree, back: _Tree, f_nodes: np.ndarray, b_nodes: np.ndarray):
        """First free biarc between forward nodes and backward nodes (pairs), shortest first: every
        pair and biarc shape is screened for curvature and turning angle at once, and only the
        ``_CHECKED`` shortest feasible biarcs are collision-checked (in one batch)."""
        s = self.s
        pa, pb = fwd.p[f_nodes], back.p[b_nodes]
        qa = fwd.q[f_nodes]
        ta = quat_rotate(qa, _EX)
        tb = -quat_rotate(back.q[b_nodes], _EX)
        found = []  # per shape: (pair index, joint, qm, th1, l1, k1, th2, l2, k2) of the feasible pairs
        for ratio in _RATIOS:
            joint, tm, d1 = biarcs(pa, ta, pb, tb, ratio)
            ok = np.isfinite(d1)
            if not np.any(ok):
                continue
            i = np.flatnonzero(ok)
            joint, tm = joint[i], tm[i]
            th1, l1, k1 = triplets_arrays(pa[i], qa[i], joint)
            qm = frames_along(tm)
            th2, l2, k2 = triplets_arrays(joint, qm, pb[i])
            good = (k1 <= s.max_curvature) & (k2 <= s.max_curvature) & np.isfinite(l1) & np.isfinite(l2)
            good &= (turning_angle(ta[i], tm) <= s.max_arc_angle) & (turning_angle(tm, tb[i]) <= s.max_arc_angle)
            good &= (l1 > 1e-6) & (l2 > 1e-6)
            g = np.flatnonzero(good)
            if g.size:
                found.append((i[g], joint[g], qm[g], th1[g], l1[g], k1[g], th2[g], l2[g], k2[g]))
        if not found:
            return None
        idx, joint, qm, th1, l1, k1, th2, l2, k2 = (np.concatenate(parts) for parts in zip(*found))
        best = np.argsort(l1 + l2, kind="stable")[:_CHECKED]
        P = np.stack([pa[idx[best]], joint[best]], axis=1).reshape(-1, 3)
        Q = np.stack([qa[idx[best]], qm[best]], axis=1).reshape(-1, 4)
        TH = np.stack([th1[best], th2[best]], axis=1).ravel()
        L = np.stack([l1[best], l2[best]], axis=1)
        K = np.stack([k1[best], k2[best]], axis=1).ravel()
        free = self.checker.free_lengths(P, Q, TH, L.ravel(), K).reshape(-1, 2)
        hit = np.flatnonzero(np.all(free >= L - 1e-9, axis=1))
        if hit.size == 0:
            return None
        j = best[hit[0]]
        return int(f_nodes[idx[j]]), int(b_nodes[idx[j]]), joint[j]

    def _nearest(self, tree: _Tree, point: np.ndarray, k: int, exclude_free: bool) -> np.ndarray:
        d = tree.p[: tree.n] - point
        dist = np.einsum("ij,ij->i", d, d)
        if exclude_free:
            dist = np.where(tree.free[: tree.n], np.inf, dist)
        order = np.argsort(dist)[:k]
        return order[np.isfinite(dist[order])]

    # -------------------------------------------------------------------------------- main loop
    def run(self, rng: np.random.Generator, start: Pose | None = None, t0: float | None = None) -> SearchOutcome:
        """Search from ``start`` (a fixed forward pose) or from the entry zone (``start=None``)."""
        s, scene = self.s, self.scene
        t0 = time.perf_counter() if t0 is None else t0
        back, fwd = _Tree(), _Tree(64)
        back.add(scene.target.copy(), _ID, -1, free=True)
        if start is not None:
            fwd.add(start.position.copy(), start.quaternion.copy(), -1)
            # one arc from the start pose straight to the target?
            th, ln, kp = (float(v) for v in triplets_arrays(start.position, start.quaternion, scene.target))
            if kp <= s.max_curvature and math.isfinite(ln) and ln > 1e-6:
                fl = self.checker.free_lengths(start.position[None], start.quaternion[None], np.array([th]), np.array([ln]), np.array([kp]))[0]
                if fl >= ln - 1e-9:
                    return self._outcome(True, "", 0, back, fwd, waypoints=np.array([start.position, scene.target]), entry=start)
        elif s.bidirectional:
            zone = scene.entry_zone
            for c in np.vstack([zone.center[None], zone.sample(rng, 7)]):
                fwd.add(c, _ID, -1, free=True)
        if start is None:
            node = self._connect_zone(back, [0], rng)
            if node >= 0:
                return self._zone_outcome(back, fwd, node, 0)
        iterations = 0
        two_trees = fwd.n > 0
        grow_back, rounds = True, 0
        while True:
            if iterations >= s.max_iterations:
                return self._outcome(False, f"iteration limit reached: {s.max_iterations} samples without a connection", iterations, back, fwd)
            if s.time_limit is not None and time.perf_counter() - t0 > s.time_limit:
                return self._outcome(False, f"time limit reached: {s.time_limit:g} s without a connection", iterations, back, fwd)
            b = min(s.batch, s.max_iterations - iterations)
            iterations += b
            samples = self.sampling.sample(rng, b)
            goal = rng.random(b) < s.goal_bias
            through = np.zeros(b, dtype=bool)
            if s.passage > 0.0 and iterations > _PASSAGE_AFTER:
                for i in np.flatnonzero(~goal & (rng.random(b) < s.passage)):
                    x = self._passage_sample(rng)
                    if x is not None:
                        samples[i], through[i] = x, True
            if np.any(goal):
                if not grow_back:
                    samples[goal] = scene.target
                elif start is not None:
                    samples[goal] = start.position + 5.0 * quat_rotate(start.quaternion, _EX)
                else:
                    samples[goal] = scene.entry_zone.sample(rng, int(goal.sum()))
            if grow_back:
                tips = self._round(back, samples, is_forward=False, through=through)
                if tips and start is None:
                    tip_p, tip_q = back.p[tips], back.q[tips]
                    done = np.flatnonzero(scene.in_entry_zone(tip_p) & self._cone_ok(-quat_rotate(tip_q, _EX)))
                    if done.size:
                        return self._zone_outcome(back, fwd, tips[done[0]], iterations)
                    hit = self._connect_zone(back, tips, rng)
                    if hit >= 0:
                        return self._zone_outcome(back, fwd, hit, iterations)
                if tips and two_trees:
                    found = self._biarc_batch(fwd, back, tips, from_forward=False)
                    if found is not None:
                        return self._joined(back, fwd, *found, iterations)
            else:
                tips = self._round(fwd, samples, is_forward=True, through=through)
                if start is None and np.any(through) and _THREAD:
                    tips += self._thread_zone(fwd, samples[through], rng)
                if tips:
                    hit = self._to_target(fwd, tips)
                    if hit >= 0:
                        return self._joined_target(back, fwd, hit, iterations)
                    found = self._biarc_batch(fwd, back, tips, from_forward=True)
                    if found is not None:
                        return self._joined(back, fwd, *found, iterations)
            rounds += 1
            grow_back = not two_trees or rounds % s.forward_every != 0

    def _thread_zone(self, fwd: _Tree, points: np.ndarray, rng: np.random.Generator) -> list[int]:
        """Straight insertions from fresh entry-zone points through passage ``points`` (k, 3).

        The backward tree's root (the target) has a free heading, so a straight segment from it
        threads any hole in line with it; the forward tree's roots are a few fixed zone points. Here
        each passage point is joined to ``_THREAD`` new zone points by straight segments that run on
        ``_THROUGH`` mm past it (heading inside the entry cone, reaching the point within one
        extension's length ``(1 + greedy) segment_length``); each one certified beyond the point
        becomes a new free root with its nodes. The new tips."""
        s, zone = self.s, self.scene.entry_zone
        k = points.shape[0]
        starts = zone.sample(rng, k * _THREAD)
        ends = np.repeat(points, _THREAD, axis=0)
        d = ends - starts
        dist = np.linalg.norm(d, axis=1)
        # one extension's reach, as in :meth:`_round` (a long straight insertion through a far
        # passage point is rarely free and costly to check)
        ok = (dist > 1e-6) & (dist <= (1 + s.greedy) * s.segment_length)
        direction = d / np.maximum(dist, 1e-12)[:, None]
        ok &= self._cone_ok(direction)
        if not np.any(ok):
            return []
        idx = np.flatnonzero(ok)
        q = frames_along(direction[idx])
        total = dist[idx] + _THROUGH
        free = self.checker.free_lengths(starts[idx], q, np.zeros(idx.size), total, np.zeros(idx.size))
        tips = []
        for j in np.flatnonzero(free >= dist[idx] + 0.5 * s.min_step):
            i = idx[j]
            node = fwd.add(starts[i], _ID, -1, free=True)
            stops = np.append(np.arange(1, math.ceil(free[j] / s.segment_length - 1e-9)) * s.segment_length, free[j])
            for stop in stops:
                node = fwd.add(starts[i] + stop * direction[i], q[j], node)
            tips.append(node)
        return tips

    def _biarc_batch(self, fwd: _Tree, back: _Tree, tips: list[int], from_forward: bool):
        """Biarcs from the new tips to the other tree: every (tip, node) pair is screened in closed
        form (:func:`rrt.arcs.biarc_lengths`, all shapes), and the shortest feasible pairs go to the
        exact construction and collision check. Euclidean nearness is a poor proxy here: between two
        trees that face each other, a biarc needs aligned headings, not close nodes."""
        other = back if from_forward else fwd
        tree = fwd if from_forward else back
        cand = np.flatnonzero(~other.free[: other.n])
        tips = np.asarray(tips, dtype=int)
        if cand.size == 0 or tips.size == 0:
            return None
        pt, tt = tree.p[tips], quat_rotate(tree.q[tips], _EX)
        po, to = other.p[cand], quat_rotate(other.q[cand], _EX)
        if from_forward:  # forward tangent of a backward node is minus its body x
            pa, ta, pb, tb = pt[:, None], tt[:, None], po[None], -to[None]
        else:
            pa, ta, pb, tb = po[None], to[None], pt[:, None], -tt[:, None]
        total = np.full((tips.size, cand.size), np.inf)
        for ratio in _RATIOS:
            total = np.minimum(total, biarc_lengths(pa, ta, pb, tb, ratio, self.s.max_curvature * (1 + 1e-9), self.s.max_arc_angle + 1e-9))
        flat = np.flatnonzero(np.isfinite(total))
        if flat.size == 0:
            return None
        flat = flat[np.argsort(total.ravel()[flat], kind="stable")[: self.s.biarc_neighbours]]
        rows, cols = np.unravel_index(flat, total.shape)
        t_nodes, o_nodes = tips[rows], cand[cols]
        return self._biarc(fwd, back, t_nodes, o_nodes) if from_forward else self._biarc(fwd, back, o_nodes, t_nodes)

    # -------------------------------------------------------------------------------- results
    def _outcome(self, found, message, iterations, back, fwd, waypoints=None, entry=None) -> SearchOutcome:
        return SearchOutcome(found, message, iterations, waypoints, entry, back.arrays(), fwd.arrays())

    def _zone_outcome(self, back: _Tree, fwd: _Tree, node: int, iterations: int) -> SearchOutcome:
        chain = back.chain(node)  # entry ... target
        tangent = -quat_rotate(back.q[node], _EX)
        entry = Pose.looking_along(back.p[node], tangent)
        return self._outcome(True, "", iterations, back, fwd, back.p[chain], entry)

    def _forward_part(self, fwd: _Tree, node: int) -> tuple[np.ndarray, Pose]:
        chain = fwd.chain(node)[::-1]  # root ... node
        root = chain[0]
        if fwd.free[root]:
            entry = Pose.looking_along(fwd.p[root], fwd.p[chain[1]] - fwd.p[root])
        else:
            entry = Pose(fwd.p[root], fwd.q[root])
        return fwd.p[chain], entry

    def _joined(self, back: _Tree, fwd: _Tree, f_node: int, b_node: int, joint: np.ndarray, iterations: int) -> SearchOutcome:
        points, entry = self._forward_part(fwd, f_node)
        waypoints = np.vstack([points, joint[None], back.p[back.chain(b_node)]])
        return self._outcome(True, "", iterations, back, fwd, waypoints, entry)

    def _joined_target(self, back: _Tree, fwd: _Tree, f_node: int, iterations: int) -> SearchOutcome:
        points, entry = self._forward_part(fwd, f_node)
        return self._outcome(True, "", iterations, back, fwd, np.vstack([points, self.scene.target[None]]), entry)
