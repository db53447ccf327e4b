"""B independent worlds stepped together: the fast path of :class:`freeform_reconfig.world.World`.

Same rules as ``World`` (read its docstring: rolling around a still pivot in ``SUBSTEPS``,
``MIN_ROLLING_SPEED``, collisions blamed on the module whose own motion closed the gap and
stopping the struck mover too, breaks that really split the structure, loops counted), with
every array carrying a leading world axis, so one numpy call serves all B worlds where
``World`` serves one. ``World`` stays the reference: the tests
step B single worlds and one batch with the same actions and compare everything.

Contacts are pymunk's, as in ``World``, read without pymunk: pymunk's circle-circle narrow
phase reports a pair when the centres are closer than the collision shapes' diameter
(``PENETRATION_DISTANCE``), and that is the test the batch makes directly, per substep, between
each rolling mover and the modules of its world (the only contacts that can stop anyone).
Writing B * N positions into a shared pymunk space, stepping it and reading its arbiters cost
more than the test itself; :meth:`BatchedWorld.pymunk_contacts` keeps that plain path, and the
tests hold the two to each other.

The resolution loop of ``World`` (stopping colliders and the movers that land on them) repeats
until nothing changes; here each round acts on all worlds at once, and a world with nothing
left to resolve is unchanged by further rounds, so each world ends exactly where ``World``
would.

The substeps test only candidate pairs: a mover stays within its arc length of its start,
so only the pairs whose centres start within ``PENETRATION_DISTANCE`` plus twice the longest
arc of the step can touch (a handful per mover instead of N; ``prune_pairs`` off tests every
pair, the plain path the tests compare it with).

Where the time goes (N = 12, B = 32, random actions in the vector env; a profile of the CPU
time per vector step on the project's shared 2-core machine, of which no results file was
committed, so only its order is given here; the vector env's speed is
``benchmarks/results/env_throughput.json``'s). The step runs by the compiled kernels of
:mod:`freeform_reconfig.kernels` (``compiled=True``, the default): the arcs' substep goals
(numpy's trigonometry, kept in numpy so that the places are ``World``'s bit for bit) are the
largest part, then the substeps, the movers' geometry, breaks and loops
(:func:`kernels.roll_worlds`, one loop per world), then the pivots, the rest the calls and
arrays around them; settling arrivals (:func:`kernels.settle_worlds`) are a small part. The
numpy path (``compiled=False``, kept as the kernels' reference, and the tests hold the two to
each other bit for bit) is several times slower for both: about a hundred numpy calls per
substep on arrays of a few dozen entries (the contacts' culprits, stops and landings, the
candidate pairs), then the connectivity closures of loops and breaks. Before that (8734e36;
``benchmarks/results/env_throughput_fast_paths.json`` measures the vector env against it),
pymunk was a large part of the substeps.

Cheaper than ``World`` where it can be, with the same outcome bit for bit (the tests hold each
shortcut to the plain computation): the pairwise geometry is recomputed only in the rows and
columns of the modules that moved; connectivity is one labelling of all worlds' bond graphs
(:func:`component_labels`), skipped where every bond in question has a common neighbour left
(:func:`_triangle_held`: its two ends stay connected through it); collision stops pair movers
within a world only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from . import kernels
from .configuration import BOND_DISTANCE, MODULE_RADIUS
from .world import (
    COLLISION_MARGIN,
    MAX_STEP_DISTANCE,
    MIN_ROLLING_SPEED,
    MODULE_COLLISION_TYPE,
    PENETRATION_DISTANCE,
    SUBSTEP_SECONDS,
    SUBSTEPS,
    collision_culprits,
)

# Gap between the origins of neighbouring worlds in the shared pymunk space, per module: a
# connected structure of N unit disks spans at most N, and a start sits near its origin, so
# 4N leaves room for every world to drift during an episode without meeting the next one.
WORLD_SPACING_PER_MODULE = 4.0
# Connectivity by the dense closure up to this many modules, by sparse components beyond:
# the closure grows with the square of N, the sparse call has a fixed cost and grows slowly;
# a side-by-side timing of the two (not committed) put their break-even near 24 modules.
DENSE_CONNECTIVITY_MAX_MODULES = 24
# Rounding slack of the candidate pairs' reach (see BatchedWorld._candidate_pairs), in
# diameters: far above the rounding of the arcs' and the distances' arithmetic.
CANDIDATE_SLACK = 1e-6


@dataclass
class BatchedStepOutcome:
    """What happened to each module of each world in one step (arrays of shape (B, N))."""

    moving: np.ndarray
    pivots: np.ndarray
    collisions: np.ndarray
    loops: np.ndarray
    breaks: np.ndarray
    contacts: np.ndarray  # (B, N, N) bool, as World's StepOutcome.contacts


def reachability(adjacency: np.ndarray) -> np.ndarray:
    """Boolean (..., N, N): j is connected to i through bonds (i reaches itself).

    The plain closure by repeated squaring, O(N^3 log N) per graph: the reference that the
    tests hold :func:`component_labels` to.
    """
    n = adjacency.shape[-1]
    reach = adjacency.astype(np.float32)
    reach[..., np.arange(n), np.arange(n)] = 1.0
    for _ in range(max(1, int(np.ceil(np.log2(max(n, 2)))))):
        reach = np.minimum(reach @ reach, 1.0)
    return reach > 0


def component_labels(adjacency: np.ndarray) -> np.ndarray:
    """(..., N) int: the connected component of each module, one label per component.

    j is reachable from i exactly when ``labels[..., i] == labels[..., j]``; labels are unique
    across the graphs of the leading axes too. Up to ``DENSE_CONNECTIVITY_MAX_MODULES`` the
    closure (:func:`reachability`) is cheapest; beyond, its N^3 loses to one
    ``scipy.sparse.csgraph.connected_components`` call on all graphs as the blocks of one
    block-diagonal sparse graph (linear in the bonds, plus a fixed cost per call).
    """
    lead, n = adjacency.shape[:-2], adjacency.shape[-1]
    flat = adjacency.reshape(-1, n, n)
    if n <= DENSE_CONNECTIVITY_MAX_MODULES:
        # a component's label: its first module, offset by the graph's
        first = np.argmax(reachability(flat), axis=-1)
        return (first + n * np.arange(len(flat))[:, None]).reshape(*lead, n)
    # the rows of all graphs stacked: row g * N + i holds module i of graph g, its columns
    # offset by g * N; np.nonzero lists them in row order, as CSR wants them
    rows, columns = np.nonzero(flat.reshape(-1, n))
    size = len(flat) * n
    indptr = np.zeros(size + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=size), out=indptr[1:])
    indices = (columns + rows // n * n).astype(np.int32)
    graph = csr_matrix((np.ones(len(rows)), indices, indptr), shape=(size, size))
    # bonds are symmetric, so the strong components are the components, and the strong
    # search needs no transposed copy (the undirected one builds it)
    _, labels = connected_components(graph, directed=True, connection="strong")
    return labels.reshape(*lead, n)


def is_whole(labels: np.ndarray) -> np.ndarray:
    """(...) bool: every module of the graph lies in one component (labels of
    :func:`component_labels`)."""
    return np.all(labels == labels[..., :1], axis=-1)


def _triangle_held(adjacency: np.ndarray, worlds, us, vs) -> np.ndarray:
    """Per pair (worlds, us, vs): u and v share a bonded neighbour, so they are connected
    through it whatever becomes of a bond between them.

    It lets the connectivity checks skip the closure: a lost bond so held split nothing (its
    ends stay connected through the neighbour), and a new bond so held closes a cycle. Both
    hold whether or not the graph is whole (a split structure is a legal state).
    """
    return np.any(adjacency[worlds, us] & adjacency[worlds, vs], axis=-1)


def _geometry(positions: np.ndarray):
    """Offsets, distances (inf diagonal) and bond graph of worlds' positions (W, N, 2)."""
    offsets = positions[:, None, :, :] - positions[:, :, None, :]
    distances = np.sqrt(np.einsum("bijk,bijk->bij", offsets, offsets))
    diagonal = np.arange(positions.shape[1])
    distances[:, diagonal, diagonal] = np.inf
    return offsets, distances, distances <= BOND_DISTANCE


class BatchedWorld:
    """Positions (B, N, 2) of B worlds of N modules, their bond graphs, one pymunk space."""

    def __init__(self, num_worlds: int, num_modules: int, compiled: bool = True):
        """``compiled``: step with the compiled kernels of :mod:`freeform_reconfig.kernels`
        (the default), else with the plain numpy path that the tests hold them to."""
        self.num_worlds, self.num_modules = num_worlds, num_modules
        self.compiled = compiled
        self.positions = np.zeros((num_worlds, num_modules, 2))
        self.target_adjacency = np.zeros((num_worlds, num_modules, num_modules), dtype=bool)
        self._row_starts = num_modules * np.arange(num_worlds * num_modules)  # of (B, N, N)
        # test only the pairs that can touch within a step (see _candidate_pairs)
        self.prune_pairs = True
        self._update_geometry()

    # --- scene -----------------------------------------------------------------------------

    def pymunk_contacts(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index pairs (b * N + i) of the modules whose collision shapes pymunk finds
        overlapping at ``positions`` (B, N, 2): the plain path that :meth:`_touching` replaces.

        One ``Space`` holds the B * N modules (built on first use), world b laid
        ``b * WORLD_SPACING_PER_MODULE * N`` along x so that worlds never meet; all positions
        are written and the arbiters read with one ``pymunk.batch`` call each. pymunk keeps an
        arbiter a few steps after its shapes part, so a pair counts when its centres are closer
        than the collision shapes' diameter, the test of pymunk's narrow phase.
        """
        if not hasattr(self, "space"):
            self._build_space()
        placed = np.ascontiguousarray(positions + self._world_origin, dtype=np.float64)
        self._position_buffer.set_float_buf(placed.tobytes())
        pymunk.batch.set_space_bodies(
            self.space, pymunk.batch.BodyFields.POSITION, self._position_buffer
        )
        self.space.step(SUBSTEP_SECONDS)
        self._arbiter_buffer.clear()
        pymunk.batch.get_space_arbiters(self.space, self._arbiter_fields, self._arbiter_buffer)
        ids = np.frombuffer(self._arbiter_buffer.int_buf(), dtype=np.int64).reshape(-1, 2)
        if not len(ids):
            return ids[:, 0], ids[:, 1]
        first, second = self._id_order[np.searchsorted(self._sorted_ids, ids.T)]
        flat = positions.reshape(-1, 2)
        touching = np.linalg.norm(flat[first] - flat[second], axis=1) < PENETRATION_DISTANCE
        return first[touching], second[touching]

    def _build_space(self) -> None:
        shift = WORLD_SPACING_PER_MODULE * self.num_modules * np.arange(self.num_worlds)
        self._world_origin = np.stack([shift, np.zeros(self.num_worlds)], axis=-1)[:, None, :]
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        for _ in range(self.num_worlds * self.num_modules):
            body = pymunk.Body(mass=1.0, moment=pymunk.moment_for_circle(1.0, 0, MODULE_RADIUS))
            shape = pymunk.Circle(body, MODULE_RADIUS - COLLISION_MARGIN)
            shape.collision_type = MODULE_COLLISION_TYPE
            shape.sensor = True  # contacts are reported, never resolved by pymunk
            self.space.add(body, shape)
        # arbiters name bodies by id: map ids back to flat indices b * N + i (body order)
        ids = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, ids)
        body_ids = np.frombuffer(ids.int_buf(), dtype=np.int64).copy()
        self._id_order = np.argsort(body_ids)
        self._sorted_ids = body_ids[self._id_order]
        self._position_buffer = pymunk.batch.Buffer()
        self._arbiter_buffer = pymunk.batch.Buffer()
        self._arbiter_fields = (
            pymunk.batch.ArbiterFields.BODY_A_ID | pymunk.batch.ArbiterFields.BODY_B_ID
        )

    def set_world(self, world: int, positions: np.ndarray, target_adjacency: np.ndarray) -> None:
        """Start world ``world`` anew from ``positions`` (N x 2)."""
        self.positions[world] = positions
        self.target_adjacency[world] = target_adjacency
        self._update_geometry(np.arange(self.num_worlds) == world)

    def _update_geometry(self, worlds: np.ndarray | None = None) -> None:
        """``offsets[b, i, j]`` = p_j - p_i, ``distances`` (inf diagonal), ``adjacency``.

        All worlds into new arrays (``step`` keeps the old bond graph), or only the worlds of
        a mask in place (the others did not move).
        """
        if worlds is None:
            self.offsets, self.distances, self.adjacency = _geometry(self.positions)
            return
        (index,) = np.nonzero(worlds)
        if len(index):
            offsets, distances, adjacency = _geometry(self.positions[index])
            self.offsets[index], self.distances[index] = offsets, distances
            self.adjacency[index] = adjacency

    def _update_modules(self, worlds: np.ndarray, modules: np.ndarray) -> None:
        """The geometry of the modules that moved (flat lists of (world, module)), in place.

        Their rows and columns only, each entry computed as ``_geometry`` computes it (p_i - p_j
        is exactly -(p_j - p_i) in floating point, but for the sign of a zero: so the columns
        are subtracted anew), so distances stay symmetric bit for bit.
        """
        if not len(modules):
            return
        others, moved = self.positions[worlds], self.positions[worlds, modules][:, None, :]
        offsets = others - moved
        distances = np.sqrt(np.einsum("mjk,mjk->mj", offsets, offsets))
        distances[np.arange(len(modules)), modules] = np.inf
        adjacency = distances <= BOND_DISTANCE
        self.offsets[worlds, modules] = offsets
        self.offsets[worlds, :, modules] = moved - others
        self.distances[worlds, modules] = self.distances[worlds, :, modules] = distances
        self.adjacency[worlds, modules] = self.adjacency[worlds, :, modules] = adjacency

    # --- motion ----------------------------------------------------------------------------

    def choose_pivots(self, velocities: np.ndarray, wants_to_move: np.ndarray):
        """As :meth:`World.choose_pivots`, for all worlds: (B, N) pivots and speeds."""
        offsets = self.offsets
        tangential = (
            offsets[..., 1] * velocities[..., 0:1] - offsets[..., 0] * velocities[..., 1:2]
        ) / self.distances
        reachable_speed = np.where(self.adjacency, np.abs(tangential), 0.0).max(axis=-1)
        movers = wants_to_move & (reachable_speed >= MIN_ROLLING_SPEED)
        usable = self.adjacency & movers[..., :, None] & ~movers[..., None, :]
        score = np.where(usable, np.abs(tangential), -1.0)
        pivots = np.argmax(score, axis=-1)
        # each row's entry at its pivot, by flat index (np.take_along_axis's values)
        flat = pivots.reshape(-1) + self._row_starts
        best = score.reshape(-1)[flat].reshape(pivots.shape)
        rolls = best >= MIN_ROLLING_SPEED
        speeds = tangential.reshape(-1)[flat].reshape(pivots.shape)
        return np.where(rolls, pivots, -1), np.where(rolls, speeds, 0.0)

    def step(self, velocities: np.ndarray, wants_to_move: np.ndarray) -> BatchedStepOutcome:
        """Roll every module that wants to move and has a pivot, in all worlds at once."""
        if self.compiled:
            return self._compiled_step(velocities, wants_to_move)
        shape = (self.num_worlds, self.num_modules)
        pivots, speeds = self.choose_pivots(velocities, wants_to_move)
        worlds, movers = np.nonzero(pivots >= 0)
        collisions = np.zeros(shape, dtype=np.int64)
        contacts = np.zeros((*shape, self.num_modules), dtype=bool)
        start_positions = self.positions.copy()
        old_adjacency = self.adjacency
        if len(movers):
            old_adjacency = self.adjacency.copy()
            self._roll(
                worlds, movers, pivots[worlds, movers], speeds[worlds, movers], collisions, contacts
            )
            self._update_modules(worlds, movers)
        moving = np.zeros(shape, dtype=bool)
        moving[worlds, movers] = np.any(
            self.positions[worlds, movers] != start_positions[worlds, movers], axis=-1
        )
        breaks = self._count_breaks(old_adjacency, moving)
        loops = self._count_loops(old_adjacency, moving)
        pivots[~moving] = -1
        return BatchedStepOutcome(moving, pivots, collisions, loops, breaks, contacts)

    def _compiled_step(self, velocities, wants_to_move) -> BatchedStepOutcome:
        """:meth:`step` by the kernels: the pivots, the arcs' goals (numpy: see the kernels'
        docstring on trigonometry), then the substeps, the geometry and the conflicts."""
        shape = (self.num_worlds, self.num_modules)
        pivots, speeds = np.empty(shape, dtype=np.int64), np.empty(shape)
        kernels.choose_pivots(
            self.offsets,
            self.distances,
            self.adjacency,
            np.ascontiguousarray(velocities, dtype=np.float64),
            np.ascontiguousarray(wants_to_move, dtype=bool),
            pivots,
            speeds,
        )
        worlds, movers = np.nonzero(pivots >= 0)
        moving = np.zeros(shape, dtype=bool)
        collisions = np.zeros(shape, dtype=np.int64)
        loops, breaks = np.zeros(shape, dtype=np.int64), np.zeros(shape, dtype=np.int64)
        contacts = np.zeros((*shape, self.num_modules), dtype=bool)
        if len(movers):
            goals = self._goals(worlds, movers, pivots[worlds, movers], speeds[worlds, movers])
            mover_starts = np.zeros(self.num_worlds + 1, dtype=np.int64)
            np.cumsum(np.bincount(worlds, minlength=self.num_worlds), out=mover_starts[1:])
            kernels.roll_worlds(
                self.positions,
                self.offsets,
                self.distances,
                self.adjacency,
                self.target_adjacency,
                mover_starts,
                movers,
                np.ascontiguousarray(goals),
                pivots,
                moving,
                collisions,
                loops,
                breaks,
                contacts,
            )
        return BatchedStepOutcome(moving, pivots, collisions, loops, breaks, contacts)

    def _goals(self, worlds, movers, pivots, speeds) -> np.ndarray:
        """(SUBSTEPS, M, 2): each mover's place after each substep of its arc, if unstopped
        (the arithmetic of ``World._roll``, so the places are the same bit for bit)."""
        centres = self.positions[worlds, pivots]
        arms = self.positions[worlds, movers] - centres
        radii = np.hypot(arms[:, 0], arms[:, 1])
        angles = np.arctan2(arms[:, 1], arms[:, 0])
        turn_per_substep = speeds * MAX_STEP_DISTANCE / radii / SUBSTEPS
        thetas = angles + turn_per_substep * np.arange(1, SUBSTEPS + 1)[:, None]
        return centres + radii[:, None] * np.stack([np.cos(thetas), np.sin(thetas)], axis=-1)

    def _roll(self, worlds, movers, pivots, speeds, collisions, contacts) -> None:
        """Roll the movers (flat lists of (world, module)) in SUBSTEPS, stopping colliders."""
        n = self.num_modules
        goals = self._goals(worlds, movers, pivots, speeds)
        rolling = np.ones(len(movers), dtype=bool)
        current = self.positions[worlds, movers].copy()
        state = self.positions.copy()
        flat_state = state.reshape(-1, 2)  # a view: row b * N + i is module i of world b
        before = flat_state.copy()  # every module where the substep finds it
        flat_movers = worlds * n + movers
        pairs = self._candidate_pairs(worlds, movers, speeds)
        for goal in goals:
            flat_state[flat_movers] = np.where(rolling[:, None], goal, current)
            first, second = self._touching(flat_state, pairs, rolling)
            if len(first):
                blocked, struck = self._closing_contacts(
                    flat_movers, rolling, before, flat_state, first, second, contacts
                )
                if blocked.any():
                    self._stop(
                        flat_state,
                        pairs,
                        worlds,
                        movers,
                        blocked,
                        struck,
                        rolling,
                        current,
                        collisions,
                        contacts,
                    )
            current[rolling] = goal[rolling]
            if not rolling.any():
                break
            before[flat_movers] = current
        self.positions[worlds, movers] = current

    def _candidate_pairs(self, worlds, movers, speeds):
        """(mover k, its flat index, flat index of a module j of its world, the world) for the
        pairs that may touch during this step: the only ones the substeps test.

        Every place of a mover during the step lies on its arc, within its arc length
        ``|speed| * MAX_STEP_DISTANCE`` of its start (a chord is no longer than its arc); a
        module that holds still stays put. So two modules whose centres start farther apart
        than ``PENETRATION_DISTANCE`` plus twice the longest arc never come within
        ``PENETRATION_DISTANCE`` (``CANDIDATE_SLACK`` covers rounding): only the pairs closer
        at the start are candidates, a handful per mover instead of N. With ``prune_pairs``
        off, every pair of a mover and another module of its world is one (the plain path:
        the tests compare the two).
        """
        n = self.num_modules
        start = self.distances[worlds, movers]  # (M, N), inf on the mover itself
        if self.prune_pairs:
            longest = MAX_STEP_DISTANCE * float(np.abs(speeds).max())
            reach = start < PENETRATION_DISTANCE + 2 * longest + CANDIDATE_SLACK
        else:
            reach = np.isfinite(start)
        mover, module = np.nonzero(reach)
        return mover, worlds[mover] * n + movers[mover], worlds[mover] * n + module, worlds[mover]

    def _touching(self, flat_state, pairs, rolling):
        """Flat index pairs (first: a rolling mover, second: a module of its world) whose
        collision shapes overlap in ``flat_state`` (B * N, 2): the centres closer than
        ``PENETRATION_DISTANCE``, the test of pymunk's circle-circle narrow phase.

        The contacts that can stop anyone: a pair with no rolling end is no collision (still
        pairs may overlap within the margin for good), and pairs of two worlds never meet.
        A pair of two rolling movers comes twice, once from each end (the judgement of
        :meth:`_closing_contacts` sets flags, so twice is once). The plain path, pymunk's
        arbiters, is :meth:`pymunk_contacts`; the tests hold the two to each other.
        """
        mover, first, second, _ = pairs
        live = rolling[mover]
        first, second = first[live], second[live]
        gaps = flat_state[second] - flat_state[first]
        touching = np.sqrt(gaps[:, 0] * gaps[:, 0] + gaps[:, 1] * gaps[:, 1]) < PENETRATION_DISTANCE
        return first[touching], second[touching]

    def _closing_contacts(self, flat_movers, rolling, before, after, first, second, contacts):
        """Per mover: (blocked) rolling, and its own motion this substep took it into a contact;
        (struck) rolling, not to blame, and a blocked module ran into it.

        The same judgement as :meth:`World._closing_contacts`, on the contacts of all worlds
        (pairs of one world with a rolling end, from :meth:`_touching`); ``before`` and
        ``after``: every module's place (flat rows b * N + i) before and after the substep.
        """
        n = self.num_modules
        culprits = collision_culprits(before, after, first, second)
        hit = culprits[first] | culprits[second]
        world_of, a, b = first[hit] // n, first[hit] % n, second[hit] % n
        contacts[world_of, a, b] = contacts[world_of, b, a] = True
        struck = np.zeros(len(before), dtype=bool)
        struck[second[culprits[first]]] = True
        struck[first[culprits[second]]] = True
        blocked = culprits[flat_movers] & rolling
        return blocked, struck[flat_movers] & rolling & ~blocked

    def _stop(
        self,
        flat_state,
        pairs,
        worlds,
        movers,
        blocked,
        struck,
        rolling,
        current,
        collisions,
        contacts,
    ):
        """Put blocked and struck movers back (in ``flat_state``) and stop them; then any
        rolling mover of the same world that landed on a stopped one, until none does (as
        :meth:`World._stop`, which checks only the worlds with a new stop)."""
        n = self.num_modules
        flat_movers = worlds * n + movers
        pair_mover, pair_first, pair_second, pair_world = pairs
        stopped_mover = np.zeros(self.num_worlds * n, dtype=bool)
        stopped_mover[flat_movers[~rolling]] = True
        stopping = blocked | struck
        while stopping.any():
            rolling &= ~stopping
            np.add.at(collisions, (worlds[blocked], movers[blocked]), 1)
            flat_state[flat_movers[stopping]] = current[stopping]
            stopped_mover[flat_movers[stopping]] = True
            # the rolling movers of the worlds with a new stop, against their worlds' stopped
            # movers
            concerned = np.zeros(self.num_worlds, dtype=bool)
            concerned[worlds[stopping]] = True
            live = rolling[pair_mover] & concerned[pair_world] & stopped_mover[pair_second]
            lander, a, b = pair_mover[live], pair_first[live], pair_second[live]
            gaps = flat_state[a] - flat_state[b]
            near = np.sqrt(gaps[:, 0] * gaps[:, 0] + gaps[:, 1] * gaps[:, 1])
            near = near < PENETRATION_DISTANCE
            world_of, a, b = pair_world[live][near], a[near] % n, b[near] % n
            contacts[world_of, a, b] = contacts[world_of, b, a] = True
            blocked = np.zeros_like(blocked)
            blocked[lander[near]] = True
            stopping = blocked

    def _count_breaks(self, old_adjacency: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """Per mover, 1 when it split its structure this step (as :meth:`World._count_breaks`):
        only worlds with a lost bond that no common neighbour holds need the closure."""
        breaks = np.zeros(moving.shape, dtype=np.int64)
        lost = old_adjacency & ~self.adjacency
        lost_worlds, lost_us, lost_vs = np.nonzero(lost)
        held = _triangle_held(self.adjacency, lost_worlds, lost_us, lost_vs)
        doubtful = np.zeros(self.num_worlds, dtype=bool)
        doubtful[lost_worlds[~held]] = True
        if doubtful.any():
            labels = component_labels(self.adjacency[doubtful])
            apart = labels[:, :, None] != labels[:, None, :]
            split = (lost[doubtful] & apart).any(axis=-1)
            breaks[doubtful] = split & moving[doubtful]
        return breaks

    def _count_loops(self, old_adjacency: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """Per mover, the new non-target bonds it made that close a cycle (as ``World``)."""
        loops = np.zeros(moving.shape, dtype=np.int64)
        gained = np.triu(self.adjacency & ~old_adjacency & ~self.target_adjacency, k=1)
        if not gained.any():
            return loops
        worlds, us, vs = np.nonzero(gained)
        # a bond whose ends share a neighbour closes a triangle; only the others need the
        # connectivity of the graph without them
        closes = _triangle_held(self.adjacency, worlds, us, vs)
        (doubtful,) = np.nonzero(~closes)
        if len(doubtful):
            without = self.adjacency[worlds[doubtful]]  # a copy (fancy indexing)
            edges = np.arange(len(doubtful))
            u, v = us[doubtful], vs[doubtful]
            without[edges, u, v] = without[edges, v, u] = False
            labels = component_labels(without)
            closes[doubtful] = labels[edges, u] == labels[edges, v]
        np.add.at(loops, (worlds[closes], us[closes]), moving[worlds[closes], us[closes]])
        np.add.at(loops, (worlds[closes], vs[closes]), moving[worlds[closes], vs[closes]])
        return loops

    def settle(self, arrivals: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Settle arriving modules (B, N mask) onto their slots (B, N, 2) where legal.

        As :meth:`World.settle` applied to a world's arrivals in module order: round k tries
        every world's k-th arrival at once. The overlap test comes first (a slot still covered
        by another module is the common refusal, and it is cheap); only modules that pass it
        pay for the break test, on their world's bonds with just their row changed.
        Returns the (B, N) mask of modules that settled.
        """
        if self.compiled:
            settled = np.zeros(arrivals.shape, dtype=bool)
            kernels.settle_worlds(
                self.positions,
                self.offsets,
                self.distances,
                self.adjacency,
                np.ascontiguousarray(arrivals, dtype=bool),
                np.ascontiguousarray(slots, dtype=np.float64),
                settled,
            )
            return settled
        settled = np.zeros_like(arrivals)
        order = np.cumsum(arrivals, axis=-1) - 1  # rank of each arrival within its world
        for rank in range(int(arrivals.sum(axis=-1).max(initial=0))):
            worlds, modules = np.nonzero(arrivals & (order == rank))
            goals = slots[worlds, modules]
            gaps = self.positions[worlds] - goals[:, None, :]
            # np.linalg.norm(gaps, axis=-1): the same sum and root, without its wrapper
            gaps = np.sqrt(gaps[..., 0] * gaps[..., 0] + gaps[..., 1] * gaps[..., 1])
            gaps[np.arange(len(worlds)), modules] = np.inf
            bonds = gaps <= BOND_DISTANCE
            clear = (gaps.min(axis=-1) >= PENETRATION_DISTANCE) & bonds.any(axis=-1)
            clear &= self.adjacency[worlds, modules].any(axis=-1)  # something to roll on
            worlds, modules, goals = worlds[clear], modules[clear], goals[clear]
            bonds = bonds[clear]
            if not len(worlds):
                continue
            adjacency = self.adjacency[worlds]
            rows = np.arange(len(worlds))
            # no break: each bond the module gives up leads to a module bonded to one of its
            # new neighbours (or it gives up none); otherwise ask the labels
            lost = adjacency[rows, modules] & ~bonds
            relinked = np.einsum("mij,mj->mi", adjacency.astype(np.uint8), bonds.astype(np.uint8))
            legal = ~np.any(lost & (relinked == 0), axis=-1)
            adjacency[rows, modules, :] = adjacency[rows, :, modules] = bonds
            (doubtful,) = np.nonzero(~legal)
            if len(doubtful):
                labels = component_labels(adjacency[doubtful])
                own = labels[np.arange(len(doubtful)), modules[doubtful]]
                legal[doubtful] = ~np.any(lost[doubtful] & (labels != own[:, None]), axis=-1)
            worlds, modules = worlds[legal], modules[legal]
            self.positions[worlds, modules] = goals[legal]
            self.adjacency[worlds] = adjacency[legal]  # the next round sees these bonds
            settled[worlds, modules] = True
        self._update_modules(*np.nonzero(settled))
        return settled
