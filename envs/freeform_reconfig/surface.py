"""The surface a freeform module rolls on: free arcs around still modules, and shortest crawls.

A mover's centre, rolling around a still pivot p, stays on the circle of radius |x - p| about
p; it may go on along that circle until it would come closer to another module than the
contact distance, where it touches that module and can take it as its next pivot (a hop).
The centre's reachable set is therefore a graph: its nodes are the points where two such
circles meet (and the start and goal points), its edges the free arcs between them, weighted
by arc length. This module builds that graph for one mover over a set of still modules and
finds its shortest crawl to a set of goal points (Dijkstra, scipy). A goal is reached on the
circle of a pivot near it or not at all, so a search first looks for the goals on those
circles: when no goal lies on a free arc of any (a goal in a pocket, or under other modules),
it answers at once, before any node or edge is made. Nodes and edges are made as arrays, all
the arc ends (or all the points of the circles) at once, numbered in the order a loop over
circles, arcs and ends would give them, so that Dijkstra breaks ties as it always has. A
search can also hand back what it reached (:class:`Reach`): a later search of the same mover
over as many obstacles or more, whose goals lie on none of those arcs, finds nothing, and the
planner does not make it.

Each obstacle o keeps a clearance ``D_o = min(HOP_DISTANCE, |x_start - o|)`` (less a hair):
the mover never comes closer to o than it is now or than the contact distance, so a module
that starts a little inside the contact distance (valid configurations allow down to 0.95)
can still roll away from it, but never toward it. The world blames a collision only on a
mover that closes in below its collision distance (0.98), so a crawl on these circles causes
none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from .configuration import BOND_DISTANCE

# Distance at which a crawling mover touches a module and may hop onto it: a module diameter.
# Above the world's collision distance (0.98) so that touching is never colliding, and below
# the bond distance (1.05) so that the module it touches is bonded and may serve as a pivot.
HOP_DISTANCE = 1.0
# How much closer than its current distance a mover is kept from a module it already sits
# near (so that its start point lies strictly outside every blocked arc).
CLEARANCE_SLACK = 1e-6
# Angles that differ by less than this are the same point of a circle.
ANGLE_SLACK = 1e-7
TWO_PI = 2.0 * np.pi
# The turns a point's angle is tried at to find it on an arc (arcs are unwrapped up to 4 pi).
_TURNS = np.array([-TWO_PI, 0.0, TWO_PI, 2 * TWO_PI])
# Circles kept in a search cache before it is emptied (a few MB).
CACHE_LIMIT = 100_000


@dataclass
class Arc:
    """One roll: around module ``pivot`` (centre ``centre``, radius ``radius``) from angle
    ``start`` to angle ``end`` (radians, unwrapped: ``end - start`` is the signed turn)."""

    pivot: int
    centre: np.ndarray
    radius: float
    start: float
    end: float

    @property
    def length(self) -> float:
        return self.radius * abs(self.end - self.start)

    def point(self, angle: float) -> np.ndarray:
        return self.centre + self.radius * np.array([np.cos(angle), np.sin(angle)])


def free_intervals(centre, radius, blockers, clearances, ids):
    """Free arcs of the circle (centre, radius) outside the disks (blockers, clearances).

    Returns a list of ``(a, b, id_a, id_b)`` with ``a < b`` (radians, ``b - a < 2 pi``): the
    arc from a counter-clockwise to b is free; ``id_a`` / ``id_b`` name the blocker whose
    disk bounds it at each end. A circle no disk touches is one arc ``(0, 2 pi, -1, -1)``; a
    circle covered entirely gives ``[]``.
    """
    offsets = blockers - centre
    d = np.hypot(offsets[:, 0], offsets[:, 1])
    reach = clearances
    near = (d < radius + reach) & (d + reach > radius)  # the disk cuts the circle
    if np.any(d + radius <= reach):  # the whole circle inside a disk
        return []
    if not near.any():
        return [(0.0, TWO_PI, -1, -1)]
    d, reach, offsets, ids = d[near], reach[near], offsets[near], np.asarray(ids)[near]
    half = np.arccos(np.clip((radius**2 + d**2 - reach**2) / (2 * radius * d), -1.0, 1.0))
    middle = np.arctan2(offsets[:, 1], offsets[:, 0])
    starts = np.mod(middle - half, TWO_PI)
    ends = starts + 2 * half
    order = np.argsort(starts)
    merged = []  # [start, end, start_id, end_id]
    for k in order:
        s, e, i = starts[k], ends[k], int(ids[k])
        if merged and s <= merged[-1][1]:
            if e > merged[-1][1]:
                merged[-1][1], merged[-1][3] = e, i
        else:
            merged.append([s, e, i, i])
    # the last blocked arc may run past 2 pi over the first ones
    while len(merged) > 1 and merged[-1][1] >= merged[0][0] + TWO_PI:
        first = merged.pop(0)
        if first[1] + TWO_PI > merged[-1][1]:
            merged[-1][1], merged[-1][3] = first[1] + TWO_PI, first[3]
    if merged[-1][1] - merged[-1][0] >= TWO_PI:
        return []
    gaps = []
    for k, (_, e, _, end_id) in enumerate(merged):
        nxt = merged[k + 1] if k + 1 < len(merged) else None
        b, b_id = (nxt[0], nxt[2]) if nxt is not None else (merged[0][0] + TWO_PI, merged[0][2])
        if b > e:
            gaps.append((float(e), float(b), end_id, b_id))
    return gaps


def _intervals(cache, centre, radius, blockers, clearances, ids):
    """:func:`free_intervals`, looked up in ``cache`` by the circle and the disks near it."""
    if cache is None:
        return free_intervals(centre, radius, blockers, clearances, ids)
    key = (centre.tobytes(), float(radius), blockers.tobytes(), clearances.tobytes())
    return _remap(_local_intervals(cache, key, centre, radius, blockers, clearances), ids)


def _local_intervals(cache, key, centre, radius, blockers, clearances):
    """The free arcs of a circle, their ends naming blockers by position in ``blockers``."""
    local = cache.get(key)
    if local is None:
        local = free_intervals(centre, radius, blockers, clearances, np.arange(len(blockers)))
        if len(cache) > CACHE_LIMIT:
            cache.clear()
        cache[key] = local
    return local


def _remap(local, ids):
    """Free arcs with their end blockers renamed by ``ids`` (a list or an array)."""
    return [
        (a, b, int(ids[i]) if i >= 0 else -1, int(ids[j]) if j >= 0 else -1) for a, b, i, j in local
    ]


class _Circle:
    """A circle a mover may roll on, its free arcs and the graph nodes placed on them."""

    def __init__(self, pivot: int, centre: np.ndarray, radius: float, intervals):
        self.pivot = pivot
        self.centre = centre
        self.radius = radius
        self.intervals = intervals

    def locate(self, angle: float):
        """(interval index, unwrapped angle) of a point of the circle on a free arc, or None."""
        for k, (a, b, _, _) in enumerate(self.intervals):
            for turn in (-TWO_PI, 0.0, TWO_PI, 2 * TWO_PI):
                theta = angle + turn
                if a - ANGLE_SLACK <= theta <= b + ANGLE_SLACK:
                    return k, min(max(theta, a), b)
        return None


class Crawl:
    """The shortest crawl found: its arcs, length and the goal it ends at.

    ``arcs`` may be given as a function that makes them: a search finds a crawl to every
    goal it reaches, and the planner schedules only the shortest ones (made on first use)."""

    def __init__(self, arcs, length: float, goal: int, end: np.ndarray):
        self._arcs = arcs
        self.length = length
        self.goal = goal  # index into the goals given to :func:`shortest_crawl`
        self.end = end  # where the centre ends

    @property
    def arcs(self) -> list[Arc]:
        if callable(self._arcs):
            self._arcs = self._arcs()
        return self._arcs


def shortest_crawls(
    start,
    pivots,
    pivot_ids,
    extra,
    extra_clearances,
    goals,
    goal_reach,
    start_pivots=None,
    forbidden=(),
    cache=None,
    reach_out=None,
):
    """Shortest crawls of a mover at ``start`` to each goal it can reach.

    Args:
        start: the mover's centre (2,).
        pivots: (K, 2) still modules: obstacles and possible pivots; ``pivot_ids`` their
            module ids (arcs name pivots by id).
        extra: (E, 2) obstacles that are no pivot (slots claimed by other movers, zones to
            keep off), with their clearances ``extra_clearances`` (E,), capped like the
            pivots' by the mover's current distance.
        goals: (G, 2) points to reach; a goal counts as reached on a circle of a pivot
            within ``goal_reach`` of it, at the circle's point nearest to it.
        start_pivots: optional (K,) bool, the bonded pivots the mover may start rolling
            around (default: all bonded ones).
        forbidden: ``(pivot id, point)`` pairs: the mover may not roll around that pivot from
            that point (where the world would take another pivot, see the planner).
        cache: optional dict kept across calls: a circle's free arcs depend only on its
            centre, radius and the disks near it, which most searches share.
        reach_out: optional list: a search that runs Dijkstra (with nothing ``forbidden``)
            appends the :class:`Reach` of its graph, to answer later searches of the same
            mover over as many obstacles or more without a search (:func:`reaches_none`).

    Returns ``{goal index: Crawl}``.
    """
    pivots = np.asarray(pivots, dtype=float).reshape(-1, 2)
    extra = np.asarray(extra, dtype=float).reshape(-1, 2)
    goals = np.asarray(goals, dtype=float).reshape(-1, 2)
    if len(pivots) == 0 or len(goals) == 0:
        return {}
    # most searches that fail place no goal on any free arc at all (the goals lie in pockets
    # or behind other modules): the circles near the goals tell before any node is made
    goal_offsets = goals[None] - pivots[:, None]
    to_goals = np.hypot(goal_offsets[..., 0], goal_offsets[..., 1])
    near_goals = ((to_goals <= goal_reach) & (to_goals > 0.5)).any(axis=1)
    if not near_goals.any():
        return {}
    graph = _CrawlGraph(start, pivots, extra, extra_clearances, start_pivots, cache)
    located = graph.locate_goals(goals, goal_reach, near_goals)
    if not located[2].any():
        return {}
    graph.join_start()
    graph.add_hops()
    goal_nodes = graph.add_goals(located)
    graph.add_arcs(graph.forbidden_nodes(forbidden, pivot_ids))
    distances, predecessors = graph.search()
    if reach_out is not None and not forbidden:
        reach_out.append(Reach.of(graph, distances))
    best = nearest_goal_nodes(goal_nodes, distances)
    circles, _, angles = graph.node_table()
    # the arcs of a crawl are made when the planner first asks for them (most never are)
    nodes = []  # (circle, angle) per node, as lists, made with the first crawl's arcs

    def arcs_to(node):
        def make():
            if not nodes:
                nodes.extend(zip(circles.tolist(), angles.tolist(), strict=True))
            return _arcs(node, predecessors, nodes, graph.circles, pivot_ids)

        return make

    crawls = {}
    for g, (length, node) in best.items():
        circle = graph.circles[circles[node]]
        angle = float(angles[node])
        end = circle.centre + circle.radius * np.array([np.cos(angle), np.sin(angle)])
        crawls[g] = Crawl(arcs_to(node), length, g, end)
    return crawls


def nearest_goal_nodes(goal_nodes: dict, distances: np.ndarray) -> dict[int, tuple[float, int]]:
    """Per goal reached, (its distance, its node): of the goal's nodes (``goal_nodes``: node
    -> goal, nodes ascending) the nearest, the first of equals; goals in the order of their
    first reached node. As a loop over the nodes keeping each goal's best, at array speed
    (parking searches have hundreds of goal points)."""
    nodes = np.fromiter(goal_nodes.keys(), dtype=int, count=len(goal_nodes))
    goals = np.fromiter(goal_nodes.values(), dtype=int, count=len(goal_nodes))
    lengths = distances[nodes]
    reached = np.isfinite(lengths)
    nodes, goals, lengths = nodes[reached], goals[reached], lengths[reached]
    if not len(nodes):
        return {}
    # by goal, then distance, then node order: each goal's first entry is its best
    order = np.lexsort((np.arange(len(nodes)), lengths, goals))
    first_of_goal = np.flatnonzero(np.r_[True, goals[order][1:] != goals[order][:-1]])
    picks = order[first_of_goal]
    # the goals in the order a loop over the nodes would first meet them
    _, first_seen = np.unique(goals, return_index=True)
    picks = picks[np.argsort(first_seen, kind="stable")]
    return {
        int(g): (float(length), int(node))
        for g, length, node in zip(goals[picks], lengths[picks], nodes[picks], strict=True)
    }


@dataclass
class Reach:
    """The free arcs a mover's crawl reaches from its start, in one search's graph.

    Goals only add points on arcs (no hop), so whether a goal is reached depends only on
    the arc it lies on: every point of an arc that holds a reached point is reached. And a
    graph over more obstacles (the same pivots and start, more disks to keep off) reaches
    no more: its free arcs lie within these, and its hops are hops here. So a goal this
    graph does not reach, no search of the same mover over as many obstacles or more
    reaches either (:func:`reaches_none`).
    """

    graph: _CrawlGraph
    reached: np.ndarray  # (circle, arc) bool: some node of that free arc is reached

    @classmethod
    def of(cls, graph: _CrawlGraph, distances: np.ndarray) -> Reach:
        circles, arcs, _ = graph.node_table()
        on = (circles >= 0) & np.isfinite(distances)
        reached = np.zeros(graph._interval_table()[0].shape, dtype=bool)
        reached[circles[on], arcs[on]] = True
        return cls(graph, reached)


def reaches_none(reach: Reach, pivots, goals, goal_reach) -> bool:
    """No goal lies on a free arc that ``reach`` reaches, where :func:`shortest_crawls`
    would place it (on the circle of a pivot within ``goal_reach`` of it): so a search of
    that mover over the same pivots and as many obstacles or more finds no crawl."""
    pivots = np.asarray(pivots, dtype=float).reshape(-1, 2)
    goals = np.asarray(goals, dtype=float).reshape(-1, 2)
    if len(pivots) == 0 or len(goals) == 0:
        return True
    goal_offsets = goals[None] - pivots[:, None]
    to_goals = np.hypot(goal_offsets[..., 0], goal_offsets[..., 1])
    near_goals = ((to_goals <= goal_reach) & (to_goals > 0.5)).any(axis=1)
    if not near_goals.any():
        return True
    circle_of, _, found, arc, _ = reach.graph.locate_goals(goals, goal_reach, near_goals)
    return not reach.reached[circle_of[found], arc[found]].any()


class _CrawlGraph:
    """The surface as a graph: nodes are points on the free arcs of the circles a mover's
    centre can roll along (one circle per pivot at the hop distance, and at the mover's own
    distance around the pivots it starts bonded to), edges the arcs between neighbouring
    points and the zero-length hops where an arc's end touches another pivot's circle."""

    SOURCE = 0  # node 0: the start, joined to every start circle

    def __init__(self, start, pivots, extra, extra_clearances, start_pivots, cache):
        self.start, k, e = start, len(pivots), len(extra)
        self.num_pivots = k
        blockers = np.vstack([pivots, extra])
        self.to_start = np.linalg.norm(blockers - start, axis=1)
        caps = np.concatenate([np.full(k, HOP_DISTANCE), np.asarray(extra_clearances, float)])
        clearances = np.minimum(caps, self.to_start - CLEARANCE_SLACK)
        ids = np.arange(k + e)  # blocker index; < k: a pivot
        self.circles: list[_Circle] = []
        self.regular: dict[int, int] = {}  # pivot -> its hop-distance circle
        # only circles near the structure's surface matter: a pivot circle fully covered by
        # its neighbours' disks is dropped by free_intervals. The disks that cut circle j
        # (radius clearances[j]) are those nearer than the two clearances: all at once.
        pair_offsets = pivots[:, None, :] - blockers[None, :, :]
        pair_d = np.hypot(pair_offsets[..., 0], pair_offsets[..., 1])
        cuts = pair_d < clearances[:k, None] + clearances[None, :] + 1e-12
        cuts[np.arange(k), np.arange(k)] = False
        rows, near = np.nonzero(cuts)  # row-major: each circle's disks in index order
        bounds = np.searchsorted(rows, np.arange(k + 1))
        near_positions, near_clearances = blockers[near], clearances[near]
        # the cache keys of the circles, cut from the bytes of all their disks at once (the
        # same bytes as each circle's own disks: one conversion per search, not per circle)
        position_bytes, clearance_bytes = near_positions.tobytes(), near_clearances.tobytes()
        row, item = near_positions.itemsize * 2, near_clearances.itemsize
        near_ids = near.tolist()
        # per circle as Python values, cut once (numpy scalars per circle cost more than the
        # cache look-up itself)
        bounds = bounds.tolist()
        radii = clearances[:k].tolist()
        centre_bytes = np.ascontiguousarray(pivots, dtype=float).tobytes()
        centre_row = 2 * 8
        for j in range(k):
            a, b = bounds[j], bounds[j + 1]
            if cache is None:
                intervals = free_intervals(
                    pivots[j], clearances[j], near_positions[a:b], near_clearances[a:b], near[a:b]
                )
            else:
                key = (
                    centre_bytes[j * centre_row : (j + 1) * centre_row],
                    radii[j],
                    position_bytes[a * row : b * row],
                    clearance_bytes[a * item : b * item],
                )
                local = cache.get(key)
                if local is None:
                    local = _local_intervals(
                        cache,
                        key,
                        pivots[j],
                        clearances[j],
                        near_positions[a:b],
                        near_clearances[a:b],
                    )
                intervals = _remap(local, near_ids[a:b])
            if intervals:
                self.regular[j] = len(self.circles)
                self.circles.append(_Circle(j, pivots[j], clearances[j], intervals))
        self.start_circles = []
        first = self.to_start[:k] <= BOND_DISTANCE
        if start_pivots is not None:
            first &= start_pivots
        for j in np.flatnonzero(first):
            keep = np.ones(k + e, dtype=bool)
            keep[j] = False
            radius = self.to_start[j]
            intervals = _intervals(
                cache, pivots[j], radius, blockers[keep], clearances[keep], ids[keep]
            )
            if intervals:
                self.start_circles.append(len(self.circles))
                self.circles.append(_Circle(int(j), pivots[j], radius, intervals))
        self._table = None  # the circles' arcs as arrays, made when first needed
        # nodes (circle, its arc, unwrapped angle; node 0 the start, on no circle) and edges
        # (from, to, length), kept as chunks of arrays in the order they were made
        self._node_chunks = [(np.array([-1]), np.array([-1]), np.array([0.0]))]
        self.num_nodes = 1
        self._edge_chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add_nodes(self, circles, arcs, angles) -> np.ndarray:
        """Nodes at these (circle, arc, unwrapped angle) points, numbered in order: their ids."""
        circles = np.asarray(circles, dtype=int)
        self._node_chunks.append(
            (circles, np.asarray(arcs, dtype=int), np.asarray(angles, dtype=float))
        )
        ids = self.num_nodes + np.arange(len(circles))
        self.num_nodes += len(circles)
        return ids

    def add_edges(self, rows, cols, lengths) -> None:
        self._edge_chunks.append(
            (np.asarray(rows, dtype=int), np.asarray(cols, dtype=int), np.asarray(lengths, float))
        )

    def node_table(self):
        """Every node's (circle, arc, unwrapped angle), as arrays indexed by node id."""
        if len(self._node_chunks) > 1:
            self._node_chunks = [
                tuple(np.concatenate(x) for x in zip(*self._node_chunks, strict=True))
            ]
        return self._node_chunks[0]

    def join_start(self) -> None:
        found = []
        for c in self.start_circles:
            circle = self.circles[c]
            offset = self.start - circle.centre
            where = circle.locate(np.arctan2(offset[1], offset[0]))
            if where is not None:
                found.append((c, where[0], where[1]))
        if found:
            ids = self.add_nodes(*zip(*found, strict=True))
            self.add_edges(np.full(len(ids), self.SOURCE), ids, np.zeros(len(ids)))

    def _interval_table(self):
        """Every circle's free arcs as padded arrays (circle, arc): starts, ends (NaN pad),
        and the blocker ids bounding them at each end (-2 pad)."""
        if self._table is None:
            counts = np.array([len(c.intervals) for c in self.circles], dtype=int)
            width = max(int(counts.max(initial=0)), 1)
            table = np.full((len(self.circles), width, 4), np.nan)
            if counts.sum():
                # all circles' arcs in one array, scattered to (circle, arc)
                flat = np.array([arc for c in self.circles for arc in c.intervals], dtype=float)
                circle_of = np.repeat(np.arange(len(self.circles)), counts)
                arc_of = np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)
                table[circle_of, arc_of] = flat
            ids = np.where(np.isnan(table[..., 2:]), -2, table[..., 2:]).astype(int)
            self._table = (table[..., 0], table[..., 1], ids[..., 0], ids[..., 1])
        return self._table

    def locate_many(self, circle_indices, angles):
        """:meth:`_Circle.locate` for many (circle, angle) queries at once: per query, found,
        the arc index and the unwrapped angle (the first arc, then the first turn, that
        holds it, as the one-by-one search takes them)."""
        starts, ends = self._interval_table()[:2]
        a, b = starts[circle_indices], ends[circle_indices]  # (Q, M)
        thetas = np.asarray(angles)[:, None] + _TURNS[None]  # (Q, 4)
        holds = (a[:, :, None] - ANGLE_SLACK <= thetas[:, None, :]) & (
            thetas[:, None, :] <= b[:, :, None] + ANGLE_SLACK
        )  # (Q, M, 4): arc-major, as the loop
        flat = holds.reshape(len(thetas), -1)
        found = flat.any(axis=1)
        first = np.argmax(flat, axis=1)
        arc, turn = np.divmod(first, len(_TURNS))
        rows = np.arange(len(thetas))
        theta = thetas[rows, turn]
        clamped = np.minimum(np.maximum(theta, a[rows, arc]), b[rows, arc])
        return found, arc, clamped

    def add_hops(self) -> None:
        """An arc's end where it touches a pivot joins that pivot's circle at that point.

        All arc ends at once; the nodes are numbered in the order of a loop over circles,
        arcs and ends (each end's node, then its hop's), so that the search breaks ties as
        it always has.
        """
        if not self.circles:
            return
        starts, ends, start_ids, end_ids = self._interval_table()
        circle_of, arc_of = np.nonzero(~np.isnan(starts))  # circle-major, then arc
        if not len(circle_of):
            return
        # per arc its start, then its end
        angle = np.stack([starts[circle_of, arc_of], ends[circle_of, arc_of]], 1).ravel()
        blocker = np.stack([start_ids[circle_of, arc_of], end_ids[circle_of, arc_of]], 1).ravel()
        circle_of = np.repeat(circle_of, 2)
        arc_of = np.repeat(arc_of, 2)
        regular = np.full(self.num_pivots + 1, -1)
        for pivot, index in self.regular.items():
            regular[pivot] = index
        is_pivot = (blocker >= 0) & (blocker < self.num_pivots)
        other = np.where(is_pivot, regular[np.where(is_pivot, blocker, self.num_pivots)], -1)
        hop = np.flatnonzero(other >= 0)
        found = np.zeros(len(angle), dtype=bool)
        where_arc = np.zeros(len(angle), dtype=int)
        where_angle = np.zeros(len(angle))
        if len(hop):
            centres = np.array([c.centre for c in self.circles])
            radii = np.array([c.radius for c in self.circles])
            c = circle_of[hop]
            points = centres[c] + radii[c][:, None] * np.stack(
                [np.cos(angle[hop]), np.sin(angle[hop])], axis=1
            )
            offsets = points - centres[other[hop]]
            located, arc, theta = self.locate_many(
                other[hop], np.arctan2(offsets[:, 1], offsets[:, 0])
            )
            found[hop], where_arc[hop], where_angle[hop] = located, arc, theta
        # each end's node, followed by its hop's where it has one
        count = 1 + found
        end_at = np.cumsum(count) - count  # position of each end's node among the new ones
        total = int(count.sum())
        circles = np.empty(total, dtype=int)
        arcs = np.empty(total, dtype=int)
        angles = np.empty(total)
        circles[end_at], arcs[end_at], angles[end_at] = circle_of, arc_of, angle
        hop_at = end_at[found] + 1
        circles[hop_at], arcs[hop_at] = other[found], where_arc[found]
        angles[hop_at] = where_angle[found]
        ids = self.add_nodes(circles, arcs, angles)
        self.add_edges(ids[end_at[found]], ids[hop_at], np.zeros(len(hop_at)))

    def locate_goals(self, goals, goal_reach, near_goals):
        """Where each circle of a pivot within ``goal_reach`` of a goal comes nearest to it,
        on a free arc: (circle, goal, found, arc, unwrapped angle) arrays, circle-major.
        ``near_goals``: (K,) bool, the pivots with a goal in reach (the others' circles are
        skipped). Nothing is added to the graph: no goal found, no graph needed."""
        empty = np.zeros(0, dtype=int)
        if not self.circles:
            return empty, empty, np.zeros(0, dtype=bool), empty, np.zeros(0)
        centres = np.array([c.centre for c in self.circles])
        offsets = goals[None] - centres[:, None]  # (C, G, 2)
        distances = np.hypot(offsets[..., 0], offsets[..., 1])
        reached = (distances <= goal_reach) & (distances > 0.5)
        reached &= np.asarray(near_goals)[[c.pivot for c in self.circles]][:, None]
        circle_of, goal_of = np.nonzero(reached)
        if not len(circle_of):
            return empty, empty, np.zeros(0, dtype=bool), empty, np.zeros(0)
        picked = offsets[circle_of, goal_of]
        found, arc, theta = self.locate_many(circle_of, np.arctan2(picked[:, 1], picked[:, 0]))
        return circle_of, goal_of, found, arc, theta

    def add_goals(self, located) -> dict[int, int]:
        """A node at each goal point ``locate_goals`` found: node -> goal index."""
        circle_of, goal_of, found, arc, theta = located
        ids = self.add_nodes(circle_of[found], arc[found], theta[found])
        return dict(zip(ids.tolist(), goal_of[found].tolist(), strict=True))

    def _node_points(self):
        """Every node's point (the start's: NaN), (nodes, 2)."""
        circles, _, angles = self.node_table()
        centres = np.array([c.centre for c in self.circles] + [[np.nan, np.nan]])
        radii = np.array([c.radius for c in self.circles] + [np.nan])
        return centres[circles] + radii[circles][:, None] * np.stack(
            [np.cos(angles), np.sin(angles)], axis=1
        )

    def forbidden_nodes(self, forbidden, pivot_ids) -> np.ndarray:
        """Per node: it is at one of the (pivot id, point) pairs the mover may not roll on
        from."""
        cut = np.zeros(self.num_nodes, dtype=bool)
        if not forbidden:
            return cut
        circles = self.node_table()[0]
        pivot_of = np.array([int(pivot_ids[c.pivot]) for c in self.circles] + [-1])[circles]
        points = self._node_points()
        for pivot, point in forbidden:
            near = np.linalg.norm(points - np.asarray(point), axis=1) < 1e-6
            cut |= (pivot_of == pivot) & near
        return cut

    def add_arcs(self, cut: np.ndarray) -> None:
        """Each free arc's neighbouring points joined by their arc length (not at a cut):
        the points sorted by circle, arc, angle and node, as the edges have always been
        made."""
        circles, arcs, angles = self.node_table()
        nodes = np.arange(self.num_nodes)
        on = circles >= 0
        order = nodes[on][np.lexsort((nodes[on], angles[on], arcs[on], circles[on]))]
        u, v = order[:-1], order[1:]
        same = (circles[u] == circles[v]) & (arcs[u] == arcs[v]) & ~cut[u] & ~cut[v]
        u, v = u[same], v[same]
        radii = np.array([c.radius for c in self.circles])
        self.add_edges(u, v, radii[circles[u]] * (angles[v] - angles[u]))

    def search(self):
        """Dijkstra from the start: distances and predecessors of every node."""
        n = self.num_nodes
        if self._edge_chunks:
            rows, cols, weights = (np.concatenate(x) for x in zip(*self._edge_chunks, strict=True))
        else:
            rows, cols, weights = np.zeros(0, int), np.zeros(0, int), np.zeros(0)
        # zero-length edges must survive the sparse matrix: a tiny positive weight
        weights = np.maximum(weights, 1e-12)
        # the CSR matrix made directly (rows, then columns, in order): the same arrays as
        # coo_matrix(...).tocsr() gives, at a third of the cost; with a repeated edge (whose
        # weights tocsr sums) the sparse conversion itself
        order = np.lexsort((cols, rows))
        rows, cols, weights = rows[order], cols[order], weights[order]
        if len(rows) > 1 and ((rows[1:] == rows[:-1]) & (cols[1:] == cols[:-1])).any():
            graph = coo_matrix((weights, (rows, cols)), shape=(n, n)).tocsr()
        else:
            indptr = np.zeros(n + 1, dtype=np.int32)
            np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
            graph = csr_matrix((weights, cols.astype(np.int32), indptr), shape=(n, n))
        return dijkstra(graph, directed=False, indices=self.SOURCE, return_predecessors=True)


def _arcs(goal_node, predecessors, nodes, circles, pivot_ids) -> list[Arc]:
    """The arcs of the shortest crawl to ``goal_node``, from the search's predecessors."""
    chain = [goal_node]
    while predecessors[chain[-1]] >= 0:
        chain.append(int(predecessors[chain[-1]]))
    chain.reverse()
    arcs: list[Arc] = []
    for u, v in zip(chain, chain[1:], strict=False):
        (cu, au), (cv, av) = nodes[u], nodes[v]
        if cu != cv or cu < 0 or abs(av - au) < 1e-12:
            continue
        circle = circles[cu]
        pivot = int(pivot_ids[circle.pivot])
        if arcs and arcs[-1].pivot == pivot and arcs[-1].radius == circle.radius:
            arcs[-1].end = av
        else:
            arcs.append(Arc(pivot, circle.centre, circle.radius, au, av))
    return arcs
