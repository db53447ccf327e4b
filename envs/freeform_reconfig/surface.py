"""The surface a freeform module rolls on: free arcs around still modules, and shortest crawls.

A mover's centre, rolling around a still pivot p, stays on the circle of radius |x - p| about
p; it may go on along that circle until it would come closer to another module than the
contact distance, where it touches that module and can take it as its next pivot (a hop).
The centre's reachable set is therefore a graph: its nodes are the points where two such
circles meet (and the start and goal points), its edges the free arcs between them, weighted
by arc length. This module builds that graph for one mover over a set of still modules and
finds its shortest crawl to a set of goal points (Dijkstra, scipy). A goal is reached on the
circle of a pivot near it or not at all, so a search first builds only those circles: when no
goal lies on a free arc of any (a goal in a pocket, or under other modules: most searches that
fail), it answers at once, without the whole graph.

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
from scipy.sparse import coo_matrix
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
    local = cache.get(key)
    if local is None:
        local = free_intervals(centre, radius, blockers, clearances, np.arange(len(blockers)))
        if len(cache) > CACHE_LIMIT:
            cache.clear()
        cache[key] = local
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
        self.points: list[list[tuple[float, int]]] = [[] for _ in intervals]

    def locate(self, angle: float):
        """(interval index, unwrapped angle) of a point of the circle on a free arc, or None."""
        for k, (a, b, _, _) in enumerate(self.intervals):
            for turn in (-TWO_PI, 0.0, TWO_PI, 2 * TWO_PI):
                theta = angle + turn
                if a - ANGLE_SLACK <= theta <= b + ANGLE_SLACK:
                    return k, min(max(theta, a), b)
        return None


@dataclass
class Crawl:
    """The shortest crawl found: its arcs, length and the goal it ends at."""

    arcs: list[Arc]
    length: float
    goal: int  # index into the goals given to :func:`shortest_crawl`
    end: np.ndarray  # where the centre ends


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

    Returns ``{goal index: Crawl}``.
    """
    pivots = np.asarray(pivots, dtype=float).reshape(-1, 2)
    extra = np.asarray(extra, dtype=float).reshape(-1, 2)
    goals = np.asarray(goals, dtype=float).reshape(-1, 2)
    if len(pivots) == 0 or len(goals) == 0:
        return {}
    # most searches that fail place no goal on any free arc at all (the goals lie in pockets
    # or behind other modules): the circles near the goals alone tell, at a fraction of the
    # cost of the whole graph
    goal_offsets = goals[None] - pivots[:, None]
    to_goals = np.hypot(goal_offsets[..., 0], goal_offsets[..., 1])
    near_goals = ((to_goals <= goal_reach) & (to_goals > 0.5)).any(axis=1)
    if not near_goals.any():
        return {}
    part = _CrawlGraph(start, pivots, extra, extra_clearances, start_pivots, cache, near_goals)
    if not part.add_goals(goals, goal_reach):
        return {}
    graph = _CrawlGraph(start, pivots, extra, extra_clearances, start_pivots, cache)
    graph.join_start()
    graph.add_hops()
    goal_nodes = graph.add_goals(goals, goal_reach, near_goals)
    graph.add_arcs(graph.forbidden_nodes(forbidden, pivot_ids))
    distances, predecessors = graph.search()
    best: dict[int, tuple[float, int]] = {}
    for node, g in goal_nodes.items():
        if np.isfinite(distances[node]) and (g not in best or distances[node] < best[g][0]):
            best[g] = (float(distances[node]), node)
    return {
        g: _crawl(node, g, length, predecessors, graph.nodes, graph.circles, pivot_ids)
        for g, (length, node) in best.items()
    }


class _CrawlGraph:
    """The surface as a graph: nodes are points on the free arcs of the circles a mover's
    centre can roll along (one circle per pivot at the hop distance, and at the mover's own
    distance around the pivots it starts bonded to), edges the arcs between neighbouring
    points and the zero-length hops where an arc's end touches another pivot's circle."""

    SOURCE = 0  # node 0: the start, joined to every start circle

    def __init__(self, start, pivots, extra, extra_clearances, start_pivots, cache, only=None):
        """``only``: optional (K,) bool, the pivots whose circles are built (default all;
        a part of the graph, the same circles as in the whole)."""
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
        # its neighbours' disks is dropped by free_intervals
        built = np.ones(k, dtype=bool) if only is None else np.asarray(only, dtype=bool)
        pair_offsets = pivots[built][:, None, :] - blockers[None, :, :]
        pair_d = np.full((k, k + e), np.inf)
        pair_d[built] = np.hypot(pair_offsets[..., 0], pair_offsets[..., 1])
        for j in np.flatnonzero(built):
            radius = clearances[j]
            near = pair_d[j] < radius + clearances + 1e-12
            near[j] = False
            intervals = _intervals(
                cache, pivots[j], radius, blockers[near], clearances[near], ids[near]
            )
            if intervals:
                self.regular[j] = len(self.circles)
                self.circles.append(_Circle(j, pivots[j], radius, intervals))
        self.start_circles = []
        first = (self.to_start[:k] <= BOND_DISTANCE) & built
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
        self.nodes: list[tuple[int, float]] = [(-1, 0.0)]  # (circle, unwrapped angle)
        self.edges: list[tuple[int, int, float]] = []

    def add_node(self, circle_index: int, interval: int, angle: float) -> int:
        self.nodes.append((circle_index, angle))
        self.circles[circle_index].points[interval].append((angle, len(self.nodes) - 1))
        return len(self.nodes) - 1

    def join_start(self) -> None:
        for c in self.start_circles:
            circle = self.circles[c]
            offset = self.start - circle.centre
            where = circle.locate(np.arctan2(offset[1], offset[0]))
            if where is not None:
                self.edges.append((self.SOURCE, self.add_node(c, where[0], where[1]), 0.0))

    def _interval_table(self):
        """Every circle's free arcs as padded arrays (circle, arc): starts, ends (NaN pad)."""
        if self._table is None:
            width = max((len(c.intervals) for c in self.circles), default=0)
            starts = np.full((len(self.circles), max(width, 1)), np.nan)
            ends = np.full_like(starts, np.nan)
            for c, circle in enumerate(self.circles):
                for k, (a, b, _, _) in enumerate(circle.intervals):
                    starts[c, k], ends[c, k] = a, b
            self._table = (starts, ends)
        return self._table

    def locate_many(self, circle_indices, angles):
        """:meth:`_Circle.locate` for many (circle, angle) queries at once: per query, found,
        the arc index and the unwrapped angle (the first arc, then the first turn, that
        holds it, as the one-by-one search takes them)."""
        starts, ends = self._interval_table()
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

        The points and their places on the other circles are computed for all arc ends at
        once; the nodes are then numbered in the order of a loop over circles, arcs and ends
        (each end's node, then its hop's), so that the search breaks ties as it always has.
        """
        ends = [
            (c, interval, angle, blocker)
            for c, circle in enumerate(self.circles)
            for interval, (a, b, id_a, id_b) in enumerate(circle.intervals)
            for angle, blocker in ((a, id_a), (b, id_b))
        ]
        if not ends:
            return
        circle_of = np.array([e[0] for e in ends])
        angle = np.array([e[2] for e in ends])
        blocker = np.array([e[3] for e in ends])
        regular = np.full(self.num_pivots + 1, -1)
        for pivot, index in self.regular.items():
            regular[pivot] = index
        is_pivot = (blocker >= 0) & (blocker < self.num_pivots)
        other = np.where(is_pivot, regular[np.where(is_pivot, blocker, self.num_pivots)], -1)
        hop = np.flatnonzero(other >= 0)
        found = np.zeros(len(ends), dtype=bool)
        where_arc = np.zeros(len(ends), dtype=int)
        where_angle = np.zeros(len(ends))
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
        for k, (c, interval, end_angle, _) in enumerate(ends):
            node = self.add_node(c, interval, end_angle)
            if found[k]:
                target = self.add_node(int(other[k]), int(where_arc[k]), where_angle[k])
                self.edges.append((node, target, 0.0))

    def add_goals(self, goals, goal_reach, near_goals=None) -> dict[int, int]:
        """A node where each circle comes nearest a goal within reach: node -> goal index.
        ``near_goals``: optional (K,) bool, the pivots with a goal in reach (the others'
        circles are skipped)."""
        goal_nodes: dict[int, int] = {}
        if not self.circles:
            return goal_nodes
        centres = np.array([c.centre for c in self.circles])
        offsets = goals[None] - centres[:, None]  # (C, G, 2)
        distances = np.hypot(offsets[..., 0], offsets[..., 1])
        reached = (distances <= goal_reach) & (distances > 0.5)
        if near_goals is not None:
            reached &= np.asarray(near_goals)[[c.pivot for c in self.circles]][:, None]
        circle_of, goal_of = np.nonzero(reached)  # circle-major, as the loop
        if not len(circle_of):
            return goal_nodes
        picked = offsets[circle_of, goal_of]
        found, arc, theta = self.locate_many(circle_of, np.arctan2(picked[:, 1], picked[:, 0]))
        for k in np.flatnonzero(found):
            goal_nodes[self.add_node(int(circle_of[k]), int(arc[k]), theta[k])] = int(goal_of[k])
        return goal_nodes

    def forbidden_nodes(self, forbidden, pivot_ids) -> set[int]:
        """The nodes at the (pivot id, point) pairs the mover may not roll on from."""
        cut = set()
        for pivot, point in forbidden:
            for circle in self.circles:
                if int(pivot_ids[circle.pivot]) != pivot:
                    continue
                for points in circle.points:
                    for angle, node in points:
                        here = circle.centre + circle.radius * np.array(
                            [np.cos(angle), np.sin(angle)]
                        )
                        if np.linalg.norm(here - point) < 1e-6:
                            cut.add(node)
        return cut

    def add_arcs(self, cut: set[int]) -> None:
        """Each free arc's neighbouring points joined by their arc length (not at a cut)."""
        for circle in self.circles:
            for points in circle.points:
                points.sort()
                for (a, u), (b, v) in zip(points, points[1:], strict=False):
                    if u not in cut and v not in cut:
                        self.edges.append((u, v, circle.radius * (b - a)))

    def search(self):
        """Dijkstra from the start: distances and predecessors of every node."""
        n = len(self.nodes)
        edges = self.edges
        rows, cols, weights = (
            (np.array(x) for x in zip(*edges, strict=True)) if edges else ([], [], [])
        )
        # zero-length edges must survive the sparse matrix: a tiny positive weight
        graph = coo_matrix((np.maximum(weights, 1e-12), (rows, cols)), shape=(n, n)).tocsr()
        return dijkstra(graph, directed=False, indices=self.SOURCE, return_predecessors=True)


def _crawl(goal_node, goal, length, predecessors, nodes, circles, pivot_ids) -> Crawl:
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
    circle_index, angle = nodes[goal_node]
    circle = circles[circle_index]
    end = circle.centre + circle.radius * np.array([np.cos(angle), np.sin(angle)])
    return Crawl(arcs, length, goal, end)
