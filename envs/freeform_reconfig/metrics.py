"""Congruence between two configurations, invariant to rigid motion and to labels.

Congruence is the largest share of modules that lie within ``tolerance`` of a slot, over all
rotations + translations (no reflection) of the target and all one-to-one assignments of
modules to slots. Topological congruence is the Jaccard index of the bond sets under the same
assignment.

How the optimum is found
------------------------
Modules (and slots) are at least ``MIN_CENTRE_DISTANCE`` apart and ``tolerance`` is below half
of it, so a module is within tolerance of at most one slot and a slot of at most one module:
for a fixed motion the best assignment simply takes every module that has a slot within
tolerance, and the count of such modules is the score of the motion.

Let T* be an optimal motion with k >= 2 modules in place (k = 1 is always possible: any module
onto any slot), and let (a, b) be the two of them farthest apart, on slots (s, t). Then

* the gaps agree: |gap(a, b) - gap(s, t)| <= 2 tolerance;
* every module in place lies in the lens of (a, b), within gap(a, b) of both;
* the *pair hypothesis* h(a, b, s, t), the motion that lays the midpoint of (s, t) on the
  midpoint of (a, b) and the direction s -> t along a -> b, differs from T* by a rotation of at
  most asin(2 tol / gap) and a shift of at most tol at that midpoint. So under h every module in
  place is within ``_pair_radius`` of some slot.

The search enumerates every pair hypothesis (every module pair against every slot pair of
matching gap) plus the identity (so the env's own placement is a lower bound), and skips a
hypothesis only when an upper bound on the count of *every* motion that has its pair in place
cannot beat the best count found so far. The bounds, cheapest first: the modules in the lens
of (a, b) (module pairs are taken big lenses first, so the whole search stops once a lens is
too small); the slots within gap(a, b) + 2 tol of both s and t; the lens modules within
``_pair_radius`` of a slot under h. The hypotheses left are refined, best bound first, from h:
trimmed ICP (nearest slots within a shrinking cap, closed-form 2D Kabsch), then minimax
passes (a least-squares fit can leave one of the modules in place just beyond tolerance where
the fit that minimises the largest residual holds them all). Every motion visited is counted
and the best is kept. Nothing is sampled away: what is skipped provably cannot do better than
the best, so the result is the optimum as soon as refining the optimum's own farthest pair
reaches it, and it does not depend on the labels. The tests compare it with a plain
exhaustive search (every pair hypothesis and a grid of rotations, each refined).

A budget (``max_refinements``, opt-in) stops the search after that many hypotheses were refined
and says so: the result is then a lower bound (``exact=False``), the best of the hypotheses
with the largest bounds. The env uses one for the metrics of every episode end (see
``freeform_reconfig.env.EPISODE_CONGRUENCE_REFINEMENTS``); evaluation computes the optimum.

Several searches can run side by side (:func:`congruence_many`, the vector env's worlds that
end on the same step): each keeps its own course, and the refinements that they have pending
are made in one batched call per round, row by row the arithmetic of a lone search, so the
results are bit for bit those of :func:`congruence` (the tests compare them) at a fraction of
the numpy calls.

Cost: cheap when most modules are in place (a high best count prunes nearly everything; a few
ms at N = 12, tens of ms at N = 96), dear when few are (end states of random policies: the
bounds prune little and every hypothesis of a big lens is refined). See
``benchmarks/env_throughput.py`` for the measured figures.
"""

from __future__ import annotations

import collections
import functools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from . import kernels
from .configuration import MIN_CENTRE_DISTANCE, Configuration

# A module counts as in place within a quarter diameter of its slot: well above the numerical
# noise of rolling, well below the one-diameter spacing of neighbouring slots.
CONGRUENCE_TOLERANCE = 0.25
# Slots are looked up in a raster of this cell size (diameters): each cell stores its nearest
# slot. Fine enough that for any point within tolerance of a slot, that slot is its cell's
# nearest (see MAX_TOLERANCE), coarse enough that the raster of a 96-module shape stays small.
RASTER_CELL = 0.1
# Tolerances must stay below half the smallest centre distance, so that a module is within
# tolerance of one slot at most (the search relies on it; see the module docstring), less half
# a raster cell's diagonal, so that a cell's nearest slot is the one in reach of all its points.
MAX_TOLERANCE = MIN_CENTRE_DISTANCE / 2 - RASTER_CELL / np.sqrt(2)
# Trimmed ICP caps, in tolerances: the first pass catches the modules a pair hypothesis leaves
# up to ~3 tolerances off (see _pair_radius), later passes fit only the modules in place.
REFINE_CAPS = (3.0, 2.0)
# Minimax passes after ICP, on the modules within MINIMAX_CAPS tolerances of a slot (each
# cap a branch): the tight set when ICP left one of them just beyond tolerance, the wide one
# when the optimum is a compromise that ICP's best few do not point to (see _Search._refine).
MINIMAX_CAPS = (1.5, 3.0)
MINIMAX_PASSES = 8
# The motions of every second minimax pass are counted (each count is a slot look-up per
# module; the iteration moves little between two passes).
MINIMAX_COUNT_EVERY = 2
# Module pairs taken together, big lenses first: a small first chunk finds a good best count
# early (so later bounds prune), then chunks double up to the largest.
FIRST_PAIR_CHUNK = 4
MAX_PAIR_CHUNK = 256
# Hypotheses bounded together in one batch (memory: some 100 bytes x N each).
HYPOTHESIS_BATCH = 4096
# Hypotheses refined together in one batched ICP.
REFINE_BATCH = 128

# Lengths equal up to float noise compare as equal (lens membership, gap windows).
EPSILON = 1e-9
# ndarray.sum without its Python wrapper (the same reduction: the refinement's hot path)
_sum = np.add.reduce


@dataclass(frozen=True)
class CongruenceResult:
    congruence: float  # share of modules within tolerance of their slot, in [0, 1]
    topological_congruence: float  # Jaccard of bond sets under the assignment, in [0, 1]
    assignment: np.ndarray  # assignment[i] = target slot of module i
    rotation: np.ndarray  # 2 x 2, maps target coordinates onto the configuration's frame
    translation: np.ndarray  # 2
    # False when a refinement budget stopped the search: congruence is then a lower bound
    exact: bool = True


def kabsch(source: np.ndarray, destination: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (no reflection) and translation t minimising sum |R s + t - d|^2."""
    source_mean, destination_mean = source.mean(axis=0), destination.mean(axis=0)
    covariance = (source - source_mean).T @ (destination - destination_mean)
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, sign]) @ u.T
    return rotation, destination_mean - rotation @ source_mean


def congruence(
    configuration: Configuration | np.ndarray,
    target: Configuration | np.ndarray,
    *,
    tolerance: float = CONGRUENCE_TOLERANCE,
    max_refinements: int | None = None,
) -> CongruenceResult:
    """Best share of modules within ``tolerance`` of a slot over rigid motions and assignments.

    Accepts :class:`Configuration` objects or bare (N x 2) position arrays (bonds are then
    inferred from contact). Both must hold the same number of modules. ``max_refinements``
    (default: none) caps the hypotheses refined; a search it stops reports ``exact=False``
    and a lower bound.
    """
    configuration = _as_configuration(configuration, "configuration")
    target = _as_configuration(target, "target")
    if configuration.num_modules != target.num_modules:
        raise ValueError(
            f"congruence: configuration has {configuration.num_modules} modules but target has "
            f"{target.num_modules}"
        )
    _check_search_arguments(tolerance, max_refinements)
    search = _Search(configuration.positions, target.positions, tolerance, max_refinements)
    search.run()
    return _result(configuration, target, search)


def congruence_many(
    pairs,
    *,
    tolerance: float = CONGRUENCE_TOLERANCE,
    max_refinements: int | None = None,
    compiled: bool = False,
) -> list[CongruenceResult]:
    """``[congruence(c, t, ...) for c, t in pairs]``, bit for bit, the searches run side by side.

    ``pairs``: (configuration, target) of the same number of modules each (Configuration
    objects). Each search runs its own course (its bounds, its best count, its budget); only
    the refinements are batched: every round refines the hypotheses that each search has
    pending in one call over all their rows (a refinement's row depends on its own start
    motion and search alone), so the numpy calls of a round are paid once, not per search.
    The vector env scores the worlds that end on the same step with it.

    ``compiled``: the slot look-ups, fit sums and minimax reweighting of the refinements, the
    pair hypotheses' third bound and the searches' slot rasters by the compiled kernels of
    :mod:`freeform_reconfig.kernels` (the same results bit for bit; the tests compare the two
    paths).
    """
    pairs = [
        (_as_configuration(c, "configuration"), _as_configuration(t, "target")) for c, t in pairs
    ]
    if len(pairs) <= 1:
        return [
            congruence(c, t, tolerance=tolerance, max_refinements=max_refinements) for c, t in pairs
        ]
    _check_search_arguments(tolerance, max_refinements)
    sizes = {c.num_modules for c, _ in pairs} | {t.num_modules for _, t in pairs}
    if len(sizes) != 1:
        raise ValueError(
            f"congruence_many: all configurations and targets must hold the same number of "
            f"modules, got {sorted(sizes)}"
        )
    searches = [
        _Search(c.positions, t.positions, tolerance, max_refinements, compiled=compiled)
        for c, t in pairs
    ]
    batch = _SearchBatch(searches, compiled=compiled)
    requests = [search.requests() for search in searches]
    pending = {}
    for w, request in enumerate(requests):
        pending[w] = next(request)
    while pending:
        worlds = list(pending)
        rotations = np.concatenate([pending[w][0] for w in worlds])
        translations = np.concatenate([pending[w][1] for w in worlds])
        sizes = [len(pending[w][0]) for w in worlds]
        _refine(batch.rows(np.repeat(worlds, sizes)), rotations, translations)
        for w in worlds:
            try:
                pending[w] = next(requests[w])
            except StopIteration:
                del pending[w]
    for search in searches:
        search._polish()
    return [_result(c, t, search) for (c, t), search in zip(pairs, searches, strict=True)]


def _check_search_arguments(tolerance, max_refinements) -> None:
    if not 0 < tolerance < MAX_TOLERANCE:
        raise ValueError(
            f"congruence: tolerance must lie in (0, {MAX_TOLERANCE}) (half the smallest centre "
            f"distance), got {tolerance}"
        )
    if max_refinements is not None and (
        isinstance(max_refinements, bool)
        or not isinstance(max_refinements, (int, np.integer))
        or max_refinements < 1
    ):
        raise ValueError(
            f"congruence: max_refinements must be a whole number >= 1 or None, "
            f"got {max_refinements!r}"
        )


def _result(configuration: Configuration, target: Configuration, search) -> CongruenceResult:
    """The congruence result of a finished search: its best motion, the assignment under it."""
    points, slots, tolerance = configuration.positions, target.positions, search.tolerance
    rotation, translation = search.best_motion
    placed = slots @ rotation.T + translation
    assignment = _assignment(points, placed, tolerance)
    inliers = np.linalg.norm(points - placed[assignment], axis=1) <= tolerance
    return CongruenceResult(
        congruence=int(inliers.sum()) / configuration.num_modules,
        topological_congruence=topological_congruence(configuration, target, assignment),
        assignment=assignment,
        rotation=rotation,
        translation=translation,
        exact=not search.exhausted,
    )


def topological_congruence(
    configuration: Configuration, target: Configuration, assignment: np.ndarray
) -> float:
    """Jaccard index of the bond sets, with module i standing in for slot assignment[i]."""
    mapped = {
        tuple(sorted((int(assignment[i]), int(assignment[j])))) for i, j in configuration.bonds
    }
    union = mapped | target.bonds
    return len(mapped & target.bonds) / len(union) if union else 1.0


def _assignment(points: np.ndarray, placed: np.ndarray, tolerance: float) -> np.ndarray:
    """One-to-one assignment with the most modules within tolerance, then the least distance.

    A module off every slot costs 1 wherever it goes; in place it costs its distance scaled so
    that all of them together stay below 1: one more module in place always wins. Among equal
    counts, the modules off their slots go to the nearest free slots (capped at a few
    tolerances, so one far module does not pull the others along a chain).
    """
    distances = cdist(points, placed)
    cap = REFINE_CAPS[0] * tolerance
    share = 1.0 / (len(points) + 1)
    costs = (distances > tolerance) + share * np.minimum(distances, cap) / cap
    _, assignment = linear_sum_assignment(costs)
    return assignment


def _rotations(angles: np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices, filled in place (no stacking: it is a hot path)."""
    c, s = np.cos(angles), np.sin(angles)
    rotations = np.empty((*np.shape(angles), 2, 2))
    rotations[..., 0, 0], rotations[..., 0, 1] = c, -s
    rotations[..., 1, 0], rotations[..., 1, 1] = s, c
    return rotations


def _inverse_apply(rotations: np.ndarray, translations: np.ndarray, points: np.ndarray):
    """R_h^T (p - t_h) for every motion h and point p: (H, N, 2), without einsum's overhead."""
    x = points[..., 0] - translations[:, None, 0]  # points (N, 2), or (H, N, 2) per motion
    y = points[..., 1] - translations[:, None, 1]
    r = rotations[:, None]
    local = np.empty((*x.shape, 2))
    local[..., 0] = r[..., 0, 0] * x + r[..., 1, 0] * y
    local[..., 1] = r[..., 0, 1] * x + r[..., 1, 1] * y
    return local


def _pair_radius(gap: np.ndarray, from_midpoint: np.ndarray, tolerance: float) -> np.ndarray:
    """How far from every slot, under a pair hypothesis h, a module can be that is in place
    under some motion T which also has the pair in place.

    T puts a and b within tol of s and t: a -> s off by u1, b -> t by u2. At the slots'
    midpoint m, T is off h by (u1 + u2) / 2; its rotation differs by phi, with
    sin(phi) <= |u2 - u1| / gap. With e = |u2 - u1| / 2, the parallelogram law gives
    |u1 + u2| / 2 <= sqrt(tol^2 - e^2), and 2 sin(phi / 2) <= kappa 2 e / gap (kappa: the
    ratio at the largest e, >= 1), so a slot x at r = |x - m| moves by at most
    sqrt(tol^2 - e^2) + kappa (2 r / gap) e <= tol sqrt(1 + (2 kappa r / gap)^2) (Cauchy-Schwarz
    over e). r is at most the module's distance from the modules' midpoint plus 2 tol. Plus the
    tolerance itself. A pair shorter than 2 tol fixes no rotation: then only |x - m| bounds it.
    """
    largest = np.minimum(1.0, 2 * tolerance / np.maximum(gap, EPSILON))
    kappa = np.sqrt(2 - 2 * np.sqrt(1 - largest**2)) / largest
    reach = from_midpoint + 2 * tolerance
    spread = tolerance * np.sqrt(1 + (2 * kappa * reach / np.maximum(gap, EPSILON)) ** 2)
    spread = np.where(gap > 2 * tolerance, spread, tolerance + 2 * reach)
    return tolerance + spread + EPSILON


class _SlotRaster:
    """The nearest slot of every cell of a grid over the target (plus a margin)."""

    def __init__(self, slots: np.ndarray, margin: float, compiled: bool = False):
        """``compiled``: each cell's nearest slot by the kernel that tries every slot (the
        k-d tree's answer where two slots tie, so the raster is the same), else by the k-d
        tree alone (the plain path)."""
        self.slots, self.margin = slots, margin
        self.origin = slots.min(axis=0) - margin
        self.shape = np.ceil((slots.max(axis=0) + margin - self.origin) / RASTER_CELL).astype(int)
        self._unsigned_shape = self.shape.astype(np.uintp)
        if compiled:
            nearest = np.empty(int(self.shape[0]) * int(self.shape[1]), dtype=np.intp)
            distances = np.empty(len(nearest))
            tied = kernels.raster_nearest(
                np.ascontiguousarray(slots, dtype=np.float64),
                self.origin,
                self.shape.astype(np.intp),
                RASTER_CELL,
                nearest,
                distances,
            )
            if tied.any():
                cells = np.stack(np.unravel_index(np.flatnonzero(tied), self.shape), axis=-1)
                centres = self.origin + (cells + 0.5) * RASTER_CELL
                distances[tied], nearest[tied] = cKDTree(slots).query(centres)
        else:
            cells = np.indices(self.shape).reshape(2, -1).T
            distances, nearest = cKDTree(slots).query(self.origin + (cells + 0.5) * RASTER_CELL)
        self.cell_nearest = nearest.astype(np.intp)
        # no point of a cell is nearer to any slot than its centre less half the diagonal
        self.cell_lower = np.maximum(distances - RASTER_CELL / np.sqrt(2), 0.0)

    def _cells(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cell = np.floor((local - self.origin) / RASTER_CELL).astype(np.intp)
        # a negative cell index wraps to a huge unsigned one: one comparison per axis
        below = cell.view(np.uintp) < self._unsigned_shape
        inside = below[..., 0] & below[..., 1]
        flat = np.where(inside, cell[..., 0] * self.shape[1] + cell[..., 1], 0)
        return inside, flat

    def nearest(self, local: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
        """(distance, slot) per point of ``local`` (..., 2); inf distance beyond ``cap``."""
        inside, flat = self._cells(local)
        slot = self.cell_nearest[flat]
        gaps = local - self.slots[slot]
        # |gap| as np.linalg.norm computes it (x * x + y * y, then the root), without its
        # Python-level overhead
        distance = np.sqrt(gaps[..., 0] * gaps[..., 0] + gaps[..., 1] * gaps[..., 1])
        inside &= distance <= cap
        return np.where(inside, distance, np.inf), slot

    def lower_distance(self, local: np.ndarray) -> np.ndarray:
        """A lower bound of each point's distance to the nearest slot (the margin outside)."""
        inside, flat = self._cells(local)
        return np.where(inside, self.cell_lower[flat], self.margin)


# Rasters of recent targets: a training run scores every episode end against the same few
# target configurations, and building the raster was a large share of a congruence call.
_RASTER_CACHE: collections.OrderedDict = collections.OrderedDict()
_RASTER_CACHE_SIZE = 64


def _slot_raster(slots: np.ndarray, margin: float, compiled: bool = False) -> _SlotRaster:
    """`_SlotRaster(slots, margin, compiled)`, shared between calls with the same slots and
    margin (both ways of building it give the same raster)."""
    key = (slots.shape, slots.dtype.str, slots.tobytes(), float(margin))
    raster = _RASTER_CACHE.get(key)
    if raster is None:
        # a copy: the caller may change its array
        raster = _SlotRaster(slots.copy(), margin, compiled=compiled)
        _RASTER_CACHE[key] = raster
        if len(_RASTER_CACHE) > _RASTER_CACHE_SIZE:
            _RASTER_CACHE.popitem(last=False)
    else:
        _RASTER_CACHE.move_to_end(key)
    return raster


@functools.lru_cache(maxsize=16)
def _module_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n, k=1)``: the pairs (a, b), a < b, row by row (kept per size, read
    only: every search of that size asks for them)."""
    return _read_only(np.triu_indices(n, k=1))


@functools.lru_cache(maxsize=16)
def _ordered_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero(~np.eye(n, dtype=bool))``: the ordered pairs (s, t), s != t, row by row
    (kept per size, read only)."""
    return _read_only(np.nonzero(~np.eye(n, dtype=bool)))


def _read_only(arrays):
    for array in arrays:
        array.flags.writeable = False
    return arrays


class _Search:
    """Best-first search over pair hypotheses, pruned by upper bounds (module docstring)."""

    def __init__(
        self,
        points,
        slots,
        tolerance: float,
        max_refinements: int | None = None,
        compiled: bool = False,
    ):
        self.points, self.slots, self.tolerance = points, slots, tolerance
        self.n = len(points)
        # the third bound of the pair hypotheses by a kernel (the same counts as numpy's)
        self.compiled = compiled
        self.refinements_left = np.inf if max_refinements is None else max_refinements
        self.exhausted = False  # the budget stopped the search before the bounds did
        margin = REFINE_CAPS[0] * tolerance + 1.0
        self.raster = _slot_raster(slots, margin=margin, compiled=compiled)
        self.best_count = 0
        self.best_motion = (np.eye(2), np.zeros(2))

    def run(self) -> tuple[np.ndarray, np.ndarray]:
        for rotations, translations in self.requests():
            _refine(self, rotations, translations)
        self._polish()
        return self.best_motion

    def requests(self):
        """The search, as a generator of the start motions (H x 2 x 2, H x 2) to refine next:
        whoever drives it refines each batch (its motions offered to this search) before
        asking for the next, which may depend on the best count found (``run``, or
        :func:`congruence_many` with the batches of several searches in one call)."""
        # one module onto one slot: at least one in place
        self._offer(np.eye(2), self.points[0] - self.slots[0], 1)
        # the identity: the env's own placement is a lower bound
        yield np.eye(2)[None], np.zeros((1, 2))
        if self.n >= 2:
            yield from self._pairs()

    # --- the rows of a refinement (see _refine): here one search's, _SearchBatch's for many

    @property
    def motion_points(self) -> np.ndarray:
        """The modules, broadcast against a batch of motions: (1, N, 2)."""
        return self.points[None]

    def nearest(self, local: np.ndarray, cap: float):
        return self.raster.nearest(local, cap)

    def locate(self, rotations, translations, cap: float):
        """(distance, slot) of each module's nearest slot under each motion, (H, N) each."""
        return self.raster.nearest(_inverse_apply(rotations, translations, self.points), cap)

    def source(self, nearest: np.ndarray) -> np.ndarray:
        return self.slots[np.minimum(nearest, self.n - 1)]

    def tiled(self, reps: int):
        return self

    def joined(self, other):
        return self

    def offer_best(self, rotations, translations, gaps=None) -> None:
        self._offer_best(rotations, translations, gaps)

    def _offer(self, rotation: np.ndarray, translation: np.ndarray, count: int) -> None:
        if count > self.best_count:
            self.best_count, self.best_motion = int(count), (rotation, translation)

    def _count(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """Modules within tolerance of a slot under each motion, (H,)."""
        gaps, _ = self._nearest(rotations, translations, self.tolerance)
        return np.isfinite(gaps).sum(axis=1)

    def _nearest(self, rotations, translations, cap):
        """Distance (inf beyond ``cap``) and index of each module's nearest slot, (H, N).

        Exact within tolerance, the raster cell's nearest slot beyond (ICP needs no more).
        """
        # the modules taken into the target's frame, R^T (p - t), batched over hypotheses
        return self.raster.nearest(_inverse_apply(rotations, translations, self.points), cap)

    def _pairs(self):
        """Every module pair (a, b) against every slot pair (s, t) of matching gap (a generator
        of the batches to refine, as ``requests``)."""
        points, slots, tol, n = self.points, self.slots, self.tolerance, self.n
        module_gaps, slot_gaps = cdist(points, points), cdist(slots, slots)
        first, second = _module_pairs(n)
        gaps = module_gaps[first, second]
        # bound 1: the modules in the lens of (a, b), a and b included; big lenses first
        lens = (module_gaps[first] <= gaps[:, None] + EPSILON) & (
            module_gaps[second] <= gaps[:, None] + EPSILON
        )
        lens_counts = lens.sum(axis=1)
        order = np.argsort(-lens_counts, kind="stable")
        # ordered slot pairs sorted by gap, for the windows |gap(a, b) - gap(s, t)| <= 2 tol
        slot_from, slot_to = _ordered_pairs(n)
        by_gap = np.argsort(slot_gaps[slot_from, slot_to], kind="stable")
        slot_from, slot_to = slot_from[by_gap], slot_to[by_gap]
        sorted_slot_gaps = slot_gaps[slot_from, slot_to]
        # bound 2, the slots' lens: the slot of a module in place lies within gap(a, b) + 2 tol
        # of both s and t; per slot pair, the sorted larger of its slots' two distances
        # flattened with a row offset larger than any query, so one searchsorted serves all
        reach = np.sort(np.maximum(slot_gaps[slot_from], slot_gaps[slot_to]), axis=1)
        self._reach_stride = 2 * (float(reach.max()) + 1.0)
        self._reach = (reach + self._reach_stride * np.arange(len(reach))[:, None]).ravel()
        start, size = 0, FIRST_PAIR_CHUNK
        while start < len(order):
            chunk = order[start : start + size]
            start, size = start + size, min(2 * size, MAX_PAIR_CHUNK)
            chunk = chunk[lens_counts[chunk] > self.best_count]
            if len(chunk) == 0:
                break  # sorted: no later pair can beat the best either
            if self.exhausted:
                break
            low = np.searchsorted(sorted_slot_gaps, gaps[chunk] - 2 * tol - EPSILON, "left")
            high = np.searchsorted(sorted_slot_gaps, gaps[chunk] + 2 * tol + EPSILON, "right")
            sizes = high - low
            pair = np.repeat(chunk, sizes)
            slot_pair = np.repeat(low - np.cumsum(sizes) + sizes, sizes) + np.arange(sizes.sum())
            for part in range(0, len(pair), HYPOTHESIS_BATCH):
                if self.exhausted:
                    break
                rows = slice(part, part + HYPOTHESIS_BATCH)
                yield from self._hypotheses(
                    first[pair[rows]],
                    second[pair[rows]],
                    slot_pair[rows],
                    gaps[pair[rows]],
                    lens[pair[rows]],
                    slot_from,
                    slot_to,
                )

    def _hypotheses(self, a, b, slot_pair, gap, lens, slot_from, slot_to):
        """Bound every hypothesis h(a, b, s, t) of a batch; refine those that can win (yields
        them, as ``requests``)."""
        points, slots, tol = self.points, self.slots, self.tolerance
        queries = slot_pair * self._reach_stride + gap + 2 * tol + EPSILON
        slot_lens = np.searchsorted(self._reach, queries, "right") - slot_pair * self.n
        keep = np.nonzero(slot_lens > self.best_count)[0]
        if len(keep) == 0:
            return
        a, b, gap, lens = a[keep], b[keep], gap[keep], lens[keep]
        s, t = slot_from[slot_pair[keep]], slot_to[slot_pair[keep]]
        along_points, along_slots = points[b] - points[a], slots[t] - slots[s]
        angles = np.arctan2(along_points[:, 1], along_points[:, 0]) - np.arctan2(
            along_slots[:, 1], along_slots[:, 0]
        )
        rotations = _rotations(angles)
        module_mid, slot_mid = (points[a] + points[b]) / 2, (slots[s] + slots[t]) / 2
        translations = module_mid - np.einsum("hij,hj->hi", rotations, slot_mid)
        # bound 3: lens modules within their radius of a slot under h (a and b count anyway)
        if self.compiled:
            near_counts = np.empty(len(a), dtype=np.int64)
            raster = self.raster
            kernels.hypothesis_bounds(
                rotations,
                translations,
                points,
                module_mid,
                gap,
                lens,
                a,
                b,
                tol,
                EPSILON,
                raster.origin,
                raster.shape,
                RASTER_CELL,
                raster.cell_lower,
                float(raster.margin),
                near_counts,
            )
        else:
            radius = _pair_radius(
                gap[:, None], np.linalg.norm(points[None] - module_mid[:, None], axis=2), tol
            )
            local = _inverse_apply(rotations, translations, points)
            near = lens & (self.raster.lower_distance(local) <= radius)
            rows = np.arange(len(a))
            near[rows, a] = near[rows, b] = True
            near_counts = near.sum(axis=1)
        bounds = np.minimum(near_counts, slot_lens[keep])
        candidates = np.nonzero(bounds > self.best_count)[0]
        candidates = candidates[np.argsort(-bounds[candidates], kind="stable")]
        for start in range(0, len(candidates), REFINE_BATCH):
            batch = candidates[start : start + REFINE_BATCH]
            batch = batch[bounds[batch] > self.best_count]
            if len(batch) == 0:
                break  # sorted by bound
            if len(batch) > self.refinements_left:
                self.exhausted = True
                batch = batch[: int(self.refinements_left)]
                if len(batch) == 0:
                    return
            self.refinements_left -= len(batch)
            yield rotations[batch], translations[batch]
            if self.exhausted:
                return

    def _offer_best(self, rotations, translations, gaps=None) -> None:
        """Offer the motion of the batch with the most modules within tolerance."""
        if gaps is None:
            gaps, _ = self._nearest(rotations, translations, self.tolerance)
        counts = (gaps <= self.tolerance).sum(axis=1)
        winner = int(np.argmax(counts))
        self._offer(rotations[winner], translations[winner], counts[winner])

    def _polish(self) -> None:
        """Least-squares fit of the best motion's modules in place, kept if none is lost.

        Does not change the count; it centres the reported motion in its tolerance window.
        """
        rotation, translation = self.best_motion
        gaps, nearest = self._nearest(rotation[None], translation[None], self.tolerance)
        inside = np.isfinite(gaps[0])
        if inside.sum() < 2:
            return
        fitted = kabsch(self.slots[nearest[0, inside]], self.points[inside])
        if self._count(fitted[0][None], fitted[1][None])[0] >= self.best_count:
            self.best_motion = fitted


class _SearchBatch:
    """The searches of :func:`congruence_many` side by side: their modules, slots and slot
    rasters stacked, so that one refinement serves rows of all of them."""

    def __init__(self, searches, compiled: bool = False):
        self.searches, self.compiled = searches, compiled
        self.tolerance, self.n = searches[0].tolerance, searches[0].n
        self.points = np.stack([search.points for search in searches])  # (W, N, 2)
        self.slots = np.concatenate([search.slots for search in searches])  # row w * N + slot
        rasters = [search.raster for search in searches]
        self.origins = np.stack([raster.origin for raster in rasters])
        self.unsigned_shapes = np.stack([raster._unsigned_shape for raster in rasters])
        self.columns = np.array([raster.shape[1] for raster in rasters])
        self.signed_shapes = np.stack([raster.shape for raster in rasters]).astype(np.intp)
        cells = [len(raster.cell_nearest) for raster in rasters]
        self.cell_bases = np.cumsum([0, *cells[:-1]])
        self.cell_nearest = np.concatenate([raster.cell_nearest for raster in rasters])

    def rows(self, world: np.ndarray) -> _BatchRows:
        """The rows of a refinement whose row h is a start motion of search ``world[h]``."""
        return _BatchRows(self, world)


class _BatchRows:
    """Rows of a refinement from several searches: what :func:`_refine` asks of a
    :class:`_Search`, row by row in that row's search (the same arithmetic per row)."""

    def __init__(self, batch: _SearchBatch, world: np.ndarray):
        self.batch, self.world = batch, world
        self.compiled = batch.compiled
        self.tolerance, self.n = batch.tolerance, batch.n
        self.motion_points = batch.points[world]  # (H, N, 2)
        self._origin = batch.origins[world][:, None, :]
        self._shape = batch.unsigned_shapes[world][:, None, :]
        self._columns = batch.columns[world][:, None]
        self._cell_base = batch.cell_bases[world][:, None]
        self._slot_base = (world * batch.n)[:, None]

    def nearest(self, local: np.ndarray, cap: float):
        """As :meth:`_SlotRaster.nearest`, each row in its own search's raster."""
        cell = np.floor((local - self._origin) / RASTER_CELL).astype(np.intp)
        below = cell.view(np.uintp) < self._shape
        inside = below[..., 0] & below[..., 1]
        flat = np.where(inside, cell[..., 0] * self._columns + cell[..., 1], 0)
        slot = self.batch.cell_nearest[flat + self._cell_base]
        gaps = local - self.batch.slots[slot + self._slot_base]
        distance = np.sqrt(gaps[..., 0] * gaps[..., 0] + gaps[..., 1] * gaps[..., 1])
        inside &= distance <= cap
        return np.where(inside, distance, np.inf), slot

    def locate(self, rotations, translations, cap: float):
        """As :meth:`_Search.locate`, each row in its own search: by the compiled kernel
        (the same arithmetic, without the temporaries) unless the batch is plain."""
        batch = self.batch
        if not batch.compiled:
            return self.nearest(_inverse_apply(rotations, translations, self.motion_points), cap)
        distances = np.empty((len(self.world), self.n))
        nearest = np.empty((len(self.world), self.n), dtype=np.intp)
        kernels.nearest_slots(
            np.ascontiguousarray(rotations),
            np.ascontiguousarray(translations),
            batch.points,
            self.world,
            batch.origins,
            batch.signed_shapes,
            batch.columns,
            batch.cell_bases,
            batch.cell_nearest,
            batch.slots,
            RASTER_CELL,
            float(cap),
            distances,
            nearest,
        )
        return distances, nearest

    def source(self, nearest: np.ndarray) -> np.ndarray:
        return self.batch.slots[np.minimum(nearest, self.n - 1) + self._slot_base]

    def tiled(self, reps: int) -> _BatchRows:
        return _BatchRows(self.batch, np.tile(self.world, reps))

    def joined(self, other: _BatchRows) -> _BatchRows:
        return _BatchRows(self.batch, np.concatenate([self.world, other.world]))

    def offer_best(self, rotations, translations, gaps=None) -> None:
        """As :meth:`_Search._offer_best` for each search: its first row with the most
        modules within tolerance."""
        if gaps is None:
            gaps, _ = self.locate(rotations, translations, self.tolerance)
        counts = (gaps <= self.tolerance).sum(axis=1)
        searches = self.batch.searches
        most = np.full(len(searches), -1)
        np.maximum.at(most, self.world, counts)
        best = np.array([search.best_count for search in searches])
        (better,) = np.nonzero(most > best)
        if not len(better):
            return
        (at_most,) = np.nonzero(counts == most[self.world])
        first = np.full(len(searches), len(counts))
        np.minimum.at(first, self.world[at_most], at_most)
        for w in better:
            row = first[w]
            searches[w]._offer(rotations[row], translations[row], counts[row])


def _refine(rows, rotations: np.ndarray, translations: np.ndarray) -> None:
    """Trimmed ICP from each start motion, then minimax passes; every motion is counted.

    ICP (least squares on the modules within a shrinking cap) settles on the modules that
    agree; it can leave one of them just beyond tolerance where a fit that minimises the
    largest residual instead would hold them all. So the last passes reweight the
    modules near a slot toward that minimax fit (Lawson's iteration: weights times
    residuals).

    ``rows``: the search whose start motions these are (a :class:`_Search`), or the rows of
    several searches (:meth:`_SearchBatch.rows`), which provide the modules, the slot look-up
    and the offers per row; each row's arithmetic is the same either way.
    """
    tol = rows.tolerance
    for cap in REFINE_CAPS:
        gaps, nearest = rows.locate(rotations, translations, tol * cap)
        rows.offer_best(rotations, translations, gaps)
        weights = np.isfinite(gaps).astype(float)
        rotations, translations = _fit(rows, weights, nearest, rotations, translations)
    # on in several ways: least squares on the modules within tolerance, and minimax on
    # the modules within each of MINIMAX_CAPS, each followed by the same least-squares pass
    gaps, nearest = rows.locate(rotations, translations, tol * max(MINIMAX_CAPS))
    rows.offer_best(rotations, translations, gaps)
    trimmed, branches = (rotations, translations), len(MINIMAX_CAPS)
    trimmed_rows, rows = rows, rows.tiled(branches)
    rotations, translations = (
        np.tile(rotations, (branches, 1, 1)),
        np.tile(translations, (branches, 1)),
    )
    caps = np.repeat(tol * np.asarray(MINIMAX_CAPS), len(gaps))[:, None]
    gaps, nearest = np.tile(gaps, (branches, 1)), np.tile(nearest, (branches, 1))
    weights = (gaps <= caps).astype(float)
    source = rows.source(nearest)
    # the reweighting by a kernel (the same weights) where the fit has one too
    reweight_compiled = rows.compiled and weights.shape[1] <= kernels.PAIRWISE_BLOCK
    for step in range(1, MINIMAX_PASSES + 1):
        rotations, translations = _fit(rows, weights, nearest, rotations, translations, source)
        if step % MINIMAX_COUNT_EVERY == 0:  # the count of these motions
            rows.offer_best(rotations, translations, rows.locate(rotations, translations, tol)[0])
        # residual of each module from its slot: |p - (R s + t)| = |R^T (p - t) - s|
        if reweight_compiled:
            points = rows.motion_points
            kernels.minimax_reweight(
                np.ascontiguousarray(rotations),
                np.ascontiguousarray(translations),
                points,
                np.arange(len(weights)) if len(points) > 1 else np.zeros(len(weights), int),
                source,
                weights,
                EPSILON,
            )
            continue
        residual = _inverse_apply(rotations, translations, rows.motion_points) - source
        weights = weights * np.sqrt(
            residual[..., 0] * residual[..., 0] + residual[..., 1] * residual[..., 1]
        )
        weights /= np.maximum(_sum(weights, 1, keepdims=True), EPSILON)
    rows = trimmed_rows.joined(rows)
    rotations = np.concatenate([trimmed[0], rotations])
    translations = np.concatenate([trimmed[1], translations])
    gaps, nearest = rows.locate(rotations, translations, tol)
    rotations, translations = _fit(
        rows, np.isfinite(gaps).astype(float), nearest, rotations, translations
    )
    rows.offer_best(rotations, translations)


def _fit(rows, weights, nearest, rotations, translations, source=None):
    """Weighted least-squares rigid fit of slots[nearest] onto the modules, per motion
    (closed-form 2D Kabsch); motions with fewer than two weighted pairs stay.
    ``source``: slots[nearest] when the caller has it already."""
    points = rows.motion_points  # (1 or H, N, 2)
    enough = _sum((weights > 0), 1) >= 2
    if source is None:
        source = rows.source(nearest)
    if rows.compiled and weights.shape[1] <= kernels.PAIRWISE_BLOCK:
        means, products = np.empty((len(weights), 4)), np.empty((len(weights), 2))
        point_row = np.arange(len(weights)) if len(points) > 1 else np.zeros(len(weights), int)
        kernels.fit_moments(
            np.ascontiguousarray(weights),
            np.ascontiguousarray(source),
            points,
            point_row,
            EPSILON,
            means,
            products,
        )
        source_mean, destination_mean = means[:, :2], means[:, 2:]
        dot, cross = products[:, 0], products[:, 1]
    else:
        total = np.maximum(_sum(weights, 1, keepdims=True), EPSILON)
        # the weighted means: einsum's sums run over the modules in order, as the reduction
        # of the weighted products along axis 1 does (the same values, without the products)
        source_mean = np.einsum("hn,hnk->hk", weights, source) / total
        if len(points) == 1:
            destination_mean = np.einsum("hn,nk->hk", weights, points[0]) / total
        else:
            destination_mean = np.einsum("hn,hnk->hk", weights, points) / total
        src = source - source_mean[:, None]
        dst = points - destination_mean[:, None]
        dot = _sum(weights * _sum(src * dst, 2), 1)
        cross = _sum(weights * (src[..., 0] * dst[..., 1] - src[..., 1] * dst[..., 0]), 1)
    fitted = _rotations(np.arctan2(cross, dot))
    fitted_t = destination_mean - np.einsum("hij,hj->hi", fitted, source_mean)
    if enough.all():
        return fitted, fitted_t
    return (
        np.where(enough[:, None, None], fitted, rotations),
        np.where(enough[:, None], fitted_t, translations),
    )


def _as_configuration(value, name: str) -> Configuration:
    if isinstance(value, Configuration):
        return value
    return Configuration.from_positions(value, source=name, require_connected=False)
