"""A lower bound on reconfiguration time from the paths module centres can travel.

Every step a module's centre moves at most ``MAX_STEP_DISTANCE`` along its arc, and arc length
is at least chord length, so the Euclidean distance to a slot over the largest step is a lower
bound on the steps a module needs (the bound the project quoted before). A rolling module
cannot take that straight line through the structure: it has to go round it. What is *sure*
to stand in its way for the whole episode are the modules that are done at reset: a done
module holds still to the end, and no module centre ever comes closer to another than
``MIN_CENTRE_DISTANCE`` (0.95; valid starts, settling, and the world stops a mover that closes
in below its collision distance). So a module's centre path avoids the open disks of radius
0.95 around the done modules, and it ends anywhere within ``slot_tolerance`` (0.25) of its
slot, where the env settles it.

Per module and free slot, the bound takes the shortest path around those disks, made
admissible twice over (when in doubt, the smaller estimate):

* the path to the settling disk is at least the path to the slot's centre less 0.25 around
  disks shrunk by 0.25 (radius 0.70): from any point within 0.25 of the slot, the straight
  segment to the slot stays 0.70 away from every done module, which sits on another slot at
  least 0.95 away;
* each disk is replaced by the regular polygon inscribed in it (``POLYGON_SIDES``), which the
  disk contains, so the shortest path among the polygons (a visibility graph over their
  corners, exact) is no longer than the one among the disks.

A module needs ``ceil(length / MAX_STEP_DISTANCE)`` steps; the episode ends only when every
module is done, so its time is at least the bottleneck (largest entry) of the assignment of
modules to free slots that makes the largest entry least: found by binary search over the
thresholds with a bipartite matching.

Why not the length of a roll over the start and the target structures: the modules a
mover rolls over are wherever they are at that moment, not at their start or target
positions, so a shortest roll over the start and target structures is an estimate, not a
bound (a mover can roll over a module in transit, or through a gap another module just left).
The bound holds for the env's distributed termination (and ``congruence_threshold`` = 1).

Proofs that no plan succeeds (:func:`infeasibility`). The same two facts (done modules never
move; no centre comes near one) can make the bound infinite: the done modules may wall in a
pocket of the plane, and a module can never leave its pocket nor a slot be reached from
outside it. An episode succeeds only when every module off its slot ends within
``SHAPE_CHECK_TOLERANCES`` slot tolerances (0.5) of a free slot of its own (all done, or the
shape formed a little off the slots), so if the modules cannot share the free slots among
them with each slot reachable from its module's pocket (a bipartite matching, scipy), no
sequence of actions succeeds, conflicts allowed. A proof of that, not an estimate:

* a centre keeps ``PROOF_CLEARANCE`` (0.975) from every done module along any motion: the
  world stops a mover before it comes closer than 0.98 at the end of any quarter step, and
  the chord between two quarter steps (0.05 long at most) dips below that by under 0.001,
  so the path joining its positions by chords never crosses a gap narrower than 1.95;
  settling moves a module up to 0.25 straight onto a slot, which ends its travel (it is
  done), so a slot it settles on is one within 0.5 of a point it rolled to;
* the pockets are found on a raster (``PROOF_CELL``): a cell is blocked only when all of it
  lies within the clearance of a done module, and free cells touching at an edge or a
  corner are joined (8-connectivity), so any continuous path runs through joined free
  cells: two cells in different pieces of the raster are in different pockets of the plane
  (the raster can only join pockets, never part them);
* it says nothing about connectivity or conflicts: a pair it does not prove infeasible may
  still be one (a planner's failure on it is not proven to be the planner's fault).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import label as label_cells
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra, maximum_bipartite_matching

from .configuration import MIN_CENTRE_DISTANCE
from .env import SHAPE_CHECK_TOLERANCES
from .world import MAX_STEP_DISTANCE

# Sides of the polygon that stands in for each done module's disk: more is tighter (the
# polygon's edges cut corners of the disk by radius x (1 - cos(pi / sides)), 3% at 12 sides)
# and costs more corners in the visibility graph.
POLYGON_SIDES = 12
# Slack on lengths and in the visibility test, far below any length that matters.
LENGTH_SLACK = 1e-9
# Steps that stand for a path that does not exist (a slot walled in by done modules): above
# any step limit, so a bottleneck assignment avoids them where it can.
UNREACHABLE_STEPS = np.iinfo(np.int64).max // 2
# Distance a module centre keeps from every done module along any motion, in the proofs of
# infeasibility: the world keeps 0.98 (MIN_CENTRE_DISTANCE) at the end of every quarter step,
# and the chord between two quarter steps (at most 0.05 long) comes no closer than
# sqrt(0.98^2 - 0.025^2) = 0.9797; 0.975 leaves room for rounding.
PROOF_CLEARANCE = MIN_CENTRE_DISTANCE - 0.005
# Raster cell of those proofs: fine enough that a gap the clearance leaves open between two
# done modules (1.95 apart) is resolved to within 0.03, and coarse enough to keep the raster
# of a 48-module structure small (its cost grows with the number of cells).
PROOF_CELL = 0.02
# Room round every module and slot in the raster: beyond the clearance, so that the raster's
# border is free and joins everything outside the structure.
PROOF_MARGIN = 2.0
# Why a reset cannot succeed (the first that holds, most specific first).
SHUT_SLOT = "a free slot is shut in by done modules: no module can reach it"
SHUT_MODULE = "a module still to move is shut in by done modules: it can reach no free slot"
POCKET_COUNT = "a pocket walled in by done modules holds more modules than free slots (or fewer)"


@dataclass
class TimeBound:
    """A lower bound on reconfiguration time and what it is made of."""

    # the bound: no episode of this reset can succeed in fewer steps; None when no sharing of
    # the slots gives every module a path round the done modules (none can succeed at all:
    # see infeasibility)
    steps: int | None
    euclidean_steps: int  # the same bottleneck with straight-line distances (a weaker bound)
    module_steps: np.ndarray  # per module off its slot: its steps under the bottleneck's sharing
    modules: np.ndarray  # the modules off their slots (rows of the cost matrices)
    slots: np.ndarray  # the free slots (columns)
    path_lengths: np.ndarray  # (modules x slots) admissible path lengths to the settling disks


def time_lower_bound(env) -> TimeBound:
    """The bound for the current episode of a reset ``parallel_env``.

    Reads the true state: positions, the done modules and the placed target slots
    (``env._target_slots`` and ``env._assignment``: the env exposes slots only per module).
    """
    state = _open_state(env)
    return lower_bound(
        state.starts,
        state.slots,
        state.fixed,
        slot_tolerance=env.slot_tolerance,
        modules=state.modules,
        slot_ids=state.slot_ids,
    )


@dataclass(frozen=True)
class _OpenState:
    """What is still to do in an env's episode: the modules not done (positions, ids), the
    slots no done module holds (positions, ids), and the done modules' positions."""

    starts: np.ndarray
    modules: np.ndarray
    slots: np.ndarray
    slot_ids: np.ndarray
    fixed: np.ndarray


def _open_state(env) -> _OpenState:
    done = np.asarray(env.done_mask, dtype=bool)
    held = np.zeros(len(env._target_slots), dtype=bool)
    held[env._assignment[done]] = True
    return _OpenState(
        starts=env.world.positions[~done],
        modules=np.flatnonzero(~done),
        slots=env._target_slots[~held],
        slot_ids=np.flatnonzero(~held),
        fixed=env.world.positions[done],
    )


def lower_bound(
    starts, slots, fixed, *, slot_tolerance=0.25, modules=None, slot_ids=None
) -> TimeBound:
    """The bound for modules at ``starts`` that must fill ``slots`` (one each) around the
    still modules ``fixed``: see the module docstring. ``modules`` and ``slot_ids`` only
    label the rows and columns of the result."""
    starts = np.asarray(starts, dtype=float).reshape(-1, 2)
    slot_positions = np.asarray(slots, dtype=float).reshape(-1, 2)
    fixed = np.asarray(fixed, dtype=float).reshape(-1, 2)
    if len(starts) != len(slot_positions):
        raise ValueError(
            f"{len(starts)} modules and {len(slot_positions)} slots: one slot per module"
        )
    modules = np.arange(len(starts)) if modules is None else np.asarray(modules)
    slot_ids = np.arange(len(slot_positions)) if slot_ids is None else np.asarray(slot_ids)
    if not len(starts):
        empty = np.zeros((0, 0))
        return TimeBound(0, 0, np.zeros(0, dtype=int), modules, slot_ids, empty)
    radius = MIN_CENTRE_DISTANCE - slot_tolerance
    lengths = shortest_paths_around(starts, slot_positions, fixed, radius)
    lengths = np.maximum(lengths - slot_tolerance, 0.0)
    straight = np.linalg.norm(starts[:, None] - slot_positions[None], axis=-1)
    straight = np.maximum(straight - slot_tolerance, 0.0)
    steps = steps_for(lengths)
    bound, columns = bottleneck_assignment(steps)
    return TimeBound(
        steps=None if bound >= UNREACHABLE_STEPS else bound,
        euclidean_steps=bottleneck_assignment(steps_for(straight))[0],
        module_steps=steps[np.arange(len(steps)), columns],
        modules=modules,
        slots=slot_ids,
        path_lengths=lengths,
    )


def steps_for(lengths: np.ndarray) -> np.ndarray:
    """Fewest env steps to travel each length at MAX_STEP_DISTANCE per step
    (``UNREACHABLE_STEPS`` for an infinite length: no path at all)."""
    lengths = np.asarray(lengths, dtype=float)
    steps = np.full(lengths.shape, UNREACHABLE_STEPS, dtype=np.int64)
    finite = np.isfinite(lengths)
    steps[finite] = np.ceil(lengths[finite] / MAX_STEP_DISTANCE - LENGTH_SLACK).clip(0)
    return steps


def bottleneck_assignment(costs: np.ndarray) -> tuple[int, np.ndarray]:
    """The least threshold t such that every row can be matched to its own column with cost
    at most t, and one such matching (column per row). Binary search over the distinct
    costs, a maximum bipartite matching per threshold."""
    costs = np.asarray(costs)
    n = len(costs)
    if n == 0:
        return 0, np.zeros(0, dtype=int)
    values = np.unique(costs)
    low, high = 0, len(values) - 1
    best = None
    while low <= high:
        middle = (low + high) // 2
        graph = csr_matrix((costs <= values[middle]).astype(np.int8))
        matching = maximum_bipartite_matching(graph, perm_type="column")
        if np.all(matching >= 0):
            best, high = (values[middle], matching), middle - 1
        else:
            low = middle + 1
    if best is None:  # cannot happen: the largest cost admits every matching
        raise RuntimeError("no perfect matching of modules to slots")
    return int(best[0]), best[1]


def shortest_paths_around(sources, targets, centres, radius) -> np.ndarray:
    """(S x T) lengths of the shortest paths from sources to targets that avoid the interior of
    the regular POLYGON_SIDES-gons inscribed in the circles (centres, radius).

    Exact for the polygons: a shortest path among convex polygons is a chain of straight
    segments between the source, polygon corners and the target, so Dijkstra over the
    visibility graph of those points finds it. Corners inside another polygon are dropped
    (no shortest path uses them). Sources and targets must lie outside every polygon.
    """
    sources = np.asarray(sources, dtype=float).reshape(-1, 2)
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    if not len(centres):
        return np.linalg.norm(sources[:, None] - targets[None], axis=-1)
    angles = 2 * np.pi * np.arange(POLYGON_SIDES) / POLYGON_SIDES
    ring = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    corners = (centres[:, None, :] + ring[None]).reshape(-1, 2)
    # inside polygon k: on the inner side of all its edges (the edge normals point outward)
    middles = angles + np.pi / POLYGON_SIDES
    normals = np.stack([np.cos(middles), np.sin(middles)], axis=1)
    apothem = radius * np.cos(np.pi / POLYGON_SIDES)
    corners = corners[~_inside_any(corners, centres, normals, apothem)]
    points = np.vstack([sources, targets, corners])
    n = len(points)
    first, second = np.triu_indices(n, k=1)
    visible = _visible(points[first], points[second], centres, normals, apothem, radius)
    first, second = first[visible], second[visible]
    weights = np.linalg.norm(points[first] - points[second], axis=1)
    graph = csr_matrix((np.maximum(weights, LENGTH_SLACK), (first, second)), shape=(n, n))
    distances = dijkstra(graph, directed=False, indices=np.arange(len(sources)))
    return distances[:, len(sources) : len(sources) + len(targets)]


def _inside_any(points, centres, normals, apothem) -> np.ndarray:
    # (P, C, sides): signed distance of each point beyond each edge of each polygon
    beyond = np.einsum("pcd,sd->pcs", points[:, None, :] - centres[None], normals) - apothem
    return np.any(np.all(beyond < -LENGTH_SLACK, axis=2), axis=1)


def _visible(a, b, centres, normals, apothem, radius) -> np.ndarray:
    """Per segment a-b: it does not cross the interior of any polygon (touching is fine)."""
    visible = np.ones(len(a), dtype=bool)
    direction = b - a
    length2 = np.einsum("nd,nd->n", direction, direction)
    for centre in centres:
        # only segments that come within the circumradius of this centre can cross
        along = np.einsum("nd,nd->n", centre - a, direction) / np.maximum(length2, 1e-300)
        t = np.clip(along, 0, 1)
        closest = a + t[:, None] * direction
        near = np.flatnonzero(visible & (np.linalg.norm(closest - centre, axis=1) < radius))
        if not len(near):
            continue
        # Cyrus-Beck: the part of the segment on the inner side of every edge
        start = np.einsum("nd,sd->ns", a[near] - centre, normals) - apothem  # < 0: inside
        rate = np.einsum("nd,sd->ns", direction[near], normals)
        with np.errstate(divide="ignore", invalid="ignore"):
            crossing = -start / rate
        enter = np.where(rate < 0, crossing, -np.inf)
        leave = np.where(rate > 0, crossing, np.inf)
        # parallel to an edge and outside it (or on it): never inside
        outside = np.any((rate == 0) & (start >= -LENGTH_SLACK), axis=1)
        low = np.maximum(enter.max(axis=1), 0.0)
        high = np.minimum(leave.min(axis=1), 1.0)
        crosses = ~outside & (high - low > LENGTH_SLACK * 1e3)
        # a segment that only runs along an edge (or through a corner) stays on the boundary:
        # its midpoint inside the polygon tells a real crossing
        middle = a[near] + direction[near] * ((low + high) / 2)[:, None]
        depth = np.einsum("nd,sd->ns", middle - centre, normals) - apothem
        crosses &= np.all(depth < -1e-7, axis=1)
        visible[near[crosses]] = False
    return visible


# --- proofs that no plan succeeds ----------------------------------------------------------


@dataclass
class Infeasibility:
    """A proof that no sequence of actions succeeds from this state: its reason, and the
    modules and free slots it is about (module ids and slot indices of the env)."""

    reason: str
    modules: np.ndarray
    slots: np.ndarray


def infeasibility(env) -> Infeasibility | None:
    """A proof that the current state of a reset ``parallel_env`` can no longer succeed, or
    None when there is none (which does not prove it feasible). See the module docstring."""
    state = _open_state(env)
    return pocket_infeasibility(
        state.starts,
        state.slots,
        state.fixed,
        reach=SHAPE_CHECK_TOLERANCES * env.slot_tolerance,
        modules=state.modules,
        slot_ids=state.slot_ids,
    )


def pocket_infeasibility(
    starts, slots, fixed, *, reach, modules=None, slot_ids=None
) -> Infeasibility | None:
    """A proof that modules at ``starts`` cannot each end within ``reach`` of a slot of their
    own among ``slots`` while the modules ``fixed`` never move, or None. ``modules`` and
    ``slot_ids`` only label the result."""
    starts = np.asarray(starts, dtype=float).reshape(-1, 2)
    slots = np.asarray(slots, dtype=float).reshape(-1, 2)
    fixed = np.asarray(fixed, dtype=float).reshape(-1, 2)
    modules = np.arange(len(starts)) if modules is None else np.asarray(modules)
    slot_ids = np.arange(len(slots)) if slot_ids is None else np.asarray(slot_ids)
    reachable = pocket_reach(starts, slots, fixed, reach)
    matching = maximum_bipartite_matching(csr_matrix(reachable.astype(np.int8)), perm_type="column")
    if np.all(matching >= 0):
        return None
    shut_slots = ~reachable.any(axis=0)
    if shut_slots.any():
        return Infeasibility(SHUT_SLOT, modules[:0], slot_ids[shut_slots])
    shut_modules = ~reachable.any(axis=1)
    if shut_modules.any():
        return Infeasibility(SHUT_MODULE, modules[shut_modules], slot_ids[:0])
    # Hall's condition fails on some set of modules: the unmatched ones and every slot they
    # reach are the pocket to name
    unmatched = matching < 0
    return Infeasibility(
        POCKET_COUNT, modules[unmatched], slot_ids[reachable[unmatched].any(axis=0)]
    )


def pocket_reach(starts, slots, fixed, reach) -> np.ndarray:
    """(modules x slots) bool: some point of the module's pocket (the piece of the plane its
    centre can reach keeping ``PROOF_CLEARANCE`` from every ``fixed`` centre) lies within
    ``reach`` of the slot. A superset of what any motion reaches (see the module docstring)."""
    starts = np.asarray(starts, dtype=float).reshape(-1, 2)
    slots = np.asarray(slots, dtype=float).reshape(-1, 2)
    fixed = np.asarray(fixed, dtype=float).reshape(-1, 2)
    if not len(fixed) or not len(starts) or not len(slots):
        return np.ones((len(starts), len(slots)), dtype=bool)
    everything = np.vstack([starts, slots, fixed])
    low = everything.min(axis=0) - PROOF_MARGIN
    high = everything.max(axis=0) + PROOF_MARGIN
    shape = tuple(np.ceil((high - low) / PROOF_CELL).astype(int) + 1)
    half_diagonal = PROOF_CELL * np.sqrt(0.5)
    # a cell (the square round its centre) is blocked when all of it lies within the
    # clearance of one fixed centre: its centre within the clearance less half a diagonal
    blocked = _cells_within(fixed, PROOF_CLEARANCE - half_diagonal, low, shape)
    pieces, _ = label_cells(~blocked, structure=np.ones((3, 3), dtype=bool))
    cells = np.rint((starts - low) / PROOF_CELL).astype(int)
    start_piece = pieces[cells[:, 0], cells[:, 1]]
    if np.any(start_piece == 0):  # a module within the clearance of a done one
        raise ValueError("a module centre lies within PROOF_CLEARANCE of a fixed module")
    reachable = np.zeros((len(starts), len(slots)), dtype=bool)
    # the cells any of whose points lies within reach of the slot: their centres lie within
    # reach plus half a diagonal of it, and so within reach plus a diagonal of the centre of
    # the slot's own cell (its offsets are exact)
    di, dj = _disk_offsets(reach + 2 * half_diagonal)
    slot_cells = np.rint((slots - low) / PROOF_CELL).astype(int)
    for k, (i, j) in enumerate(slot_cells):
        rows = np.clip(i + di, 0, shape[0] - 1)
        near = np.unique(pieces[rows, np.clip(j + dj, 0, shape[1] - 1)])
        reachable[:, k] = np.isin(start_piece, near[near > 0])
    return reachable


def _disk_offsets(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (rows, columns) of the cells whose centres lie within ``radius`` of a cell's."""
    span = int(np.ceil(radius / PROOF_CELL))
    di, dj = np.meshgrid(np.arange(-span, span + 1), np.arange(-span, span + 1), indexing="ij")
    inside = (di * di + dj * dj) * PROOF_CELL**2 <= radius**2
    return di[inside], dj[inside]


def _cells_within(centres, radius, low, shape) -> np.ndarray:
    """Bool raster: cells whose centres lie within ``radius`` of some centre (exactly)."""
    blocked = np.zeros(shape, dtype=bool)
    span = int(np.ceil(radius / PROOF_CELL)) + 1
    offsets = np.arange(-span, span + 1)
    for centre in centres:
        base = np.rint((centre - low) / PROOF_CELL).astype(int)
        rows = np.clip(base[0] + offsets, 0, shape[0] - 1)
        cols = np.clip(base[1] + offsets, 0, shape[1] - 1)
        x = low[0] + PROOF_CELL * rows - centre[0]
        y = low[1] + PROOF_CELL * cols - centre[1]
        blocked[np.ix_(rows, cols)] |= x[:, None] ** 2 + y[None, :] ** 2 <= radius**2
    return blocked
