"""The local observation of each module: fixed size, independent of the number of modules.

Layout of one module's observation vector (all entries in [-1, 1]):

======  ==========================================================================
index   meaning
======  ==========================================================================
0, 1    unit vector from the module to its target slot (0, 0 when on the slot)
2       distance to the slot, squashed: tanh(distance / SLOT_DISTANCE_SCALE)
3       number of bonds / MAX_BONDS
4       1 if the module is done (on its slot, holding still), else 0
5       share of the module's target bonds that hold now (1 if it has none)
6       1 if the module rolled in the last step, else 0
7 + 6k  for the k-th nearest module within the sensing radius (k < max_neighbours),
        nearest first: relative x / sensing_radius, relative y / sensing_radius,
        bonded to me (0/1), moved last step (0/1), done (0/1), present (1; a padded
        slot is all zeros)
======  ==========================================================================

Positions are relative (translation invariant) and in the world frame, like the action.

With ``turn_taking_observations`` (an env option, off by default) the vector goes on after the
neighbours' block with what a module needs to take turns with the neighbours it shares its
pivots with:

==========================  ===============================================================
index (K = max_neighbours)  meaning
==========================  ===============================================================
7 + 6K                      1 if the module asked to go in the last step (it may not have
                            moved: no pivot, a collision), else 0
8 + 6K                      how long it has waited: tanh(steps since it last rolled / 10)
9 + 6K                      its priority: a number drawn uniformly in [-1, 1] per module
                            and episode
10 + 6K                     1 if it is a cut vertex of its sensed neighbourhood: two modules
                            bonded to it are not joined by bonds among the modules it senses,
                            so its roll would split what it sees
11 + 6K + 2k                for the k-th nearest module (the same order as above): asked to
                            go last step (0/1), its priority (0 for a padded slot)
==========================  ===============================================================

With ``schedule_observation`` (an env option, off by default; it needs the turn-taking block,
whose priority keys it) one more entry ends the vector: `schedule_numbers`, a number in
[-1, 1) hashed from the module's priority and the step count, a pseudo-random schedule that
lets a deterministic policy decorrelate its choices from its neighbours' and over time.

With ``observation_frame="slot"`` (an env option; the default ``"world"`` is v1's) every
vector a module observes (its neighbours' offsets) is given in its own *slot frame*: x points
from the module to its slot, y a quarter turn counter-clockwise from it (a module on its slot,
with no direction, keeps the world frame); its slot direction is then (1, 0), and its action's
velocity is read in the same frame. The world is isotropic (no gravity, disks, rolling), so
the same situation then looks the same and asks for the same action whatever its orientation
in the world: what a policy learns on one pair's orientation carries over to every other.

Why the turn-taking block. A deterministic shared policy cannot break a tie between two modules
that see the same thing: when neither moves the world stands still, their next observations
repeat and so do their choices (the classic impossibility of symmetry breaking among anonymous
deterministic processes, which distributed algorithms solve with identities or coin flips).
Sampling breaks such ties by chance; a robot deployed with its policy's mode needs a difference
to act on, and a per-episode priority is one that real modules have (a hardware id, or a number
drawn once). The request bit tells a module who is contending for the pivot it would roll on,
waiting says how long it has yielded, and the cut-vertex bit says whether its roll would cause
a break, which v1 makes costly.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import kernels

# Slot distances are squashed so that near slots are resolved finely and far ones saturate;
# two diameters is about where a module starts to arrive.
SLOT_DISTANCE_SCALE = 2.0
MAX_BONDS = 6  # kissing number of equal disks: no module has more bonds
OWN_FEATURES = 7
NEIGHBOUR_FEATURES = 6
# The turn-taking block (module docstring): own request, waited, priority, cut vertex; then
# per neighbour its request and priority.
TURN_OWN_FEATURES = 4
TURN_NEIGHBOUR_FEATURES = 2
# The schedule entry (``schedule_observation``): one number, last in the vector.
SCHEDULE_FEATURES = 1
# SplitMix64's constants (Steele, Lea and Flood 2014): a bijective mix of 64 bits whose output
# bits each depend on every input bit, so neighbouring inputs give unrelated outputs.
_SPLITMIX_INCREMENT = np.uint64(0x9E3779B97F4A7C15)
_SPLITMIX_MULTIPLIERS = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))
# Steps of waiting that the squashed wait resolves: a few rolls' time (a roll across one
# neighbour takes about 1 / MAX_STEP_DISTANCE = 5 steps).
WAIT_SCALE = 10.0
# Where the module's own features sit in its observation (the table above), for the floor
# policies and the learners (a row whose DONE flag is set is a step the env ignored).
SLOT_DIRECTION, SLOT_DISTANCE, BOND_COUNT, DONE, TARGET_BOND_SHARE, MOVED = (
    slice(0, 2),
    2,
    3,
    4,
    5,
    6,
)


FRAMES = ("world", "slot")


def slot_frames(slot_offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., N) cosines and sines of each module's slot frame (module docstring): the unit
    vector to its slot, or (1, 0) on the slot."""
    distance = np.sqrt(slot_offsets[..., 0] ** 2 + slot_offsets[..., 1] ** 2)
    away = distance > 0
    safe = np.where(away, distance, 1.0)
    return np.where(away, slot_offsets[..., 0] / safe, 1.0), slot_offsets[..., 1] / safe


def into_frames(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """World-frame vectors (..., 2) in frames given by (cos, sin) broadcast to (...)."""
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x + sin * y, -sin * x + cos * y], axis=-1)


def out_of_frames(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """The inverse of `into_frames`: frame vectors (..., 2) back in the world frame."""
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)


def observation_size(max_neighbours: int, turn_taking: bool = False, schedule: bool = False) -> int:
    size = OWN_FEATURES + NEIGHBOUR_FEATURES * max_neighbours
    if turn_taking:
        size += TURN_OWN_FEATURES + TURN_NEIGHBOUR_FEATURES * max_neighbours
    if schedule:
        size += SCHEDULE_FEATURES
    return size


@dataclasses.dataclass
class TurnTaking:
    """What the turn-taking block reads, per module (leading axes as the world's)."""

    requested: np.ndarray  # bool: asked to go in the last step
    waited: np.ndarray  # int: steps since the module last rolled
    priority: np.ndarray  # float in [-1, 1], drawn per module and episode


def schedule_numbers(priority: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(..., N) numbers in [-1, 1), one per module: a hash of its priority (its float32 bits)
    and the episode's step count ``steps`` (...,), by SplitMix64.

    A pseudo-random schedule: the same module at the same step always reads the same number,
    so a policy that acts on it is a deterministic function of its observation, yet the
    numbers of two modules, and of one module at two steps, are unrelated, as coin flips are.
    What a deployed robot computes from its own id and clock; what the turn-taking block
    alone does not give a deterministic policy (benchmarks/deterministic_rules.py: a rule that
    asks when this number is low scores as the coin flip, the rules that reason about the
    state below it).
    """
    bits = np.ascontiguousarray(priority, dtype=np.float32).view(np.uint32).astype(np.uint64)
    step = np.asarray(steps, dtype=np.int64).astype(np.uint64)[..., None] & np.uint64(0xFFFFFFFF)
    with np.errstate(over="ignore"):  # the mix is arithmetic modulo 2**64
        x = ((bits << np.uint64(32)) | step) + _SPLITMIX_INCREMENT
        x = (x ^ (x >> np.uint64(30))) * _SPLITMIX_MULTIPLIERS[0]
        x = (x ^ (x >> np.uint64(27))) * _SPLITMIX_MULTIPLIERS[1]
        x = x ^ (x >> np.uint64(31))
    # the top 53 bits, exactly representable, as a number in [0, 1), then [-1, 1)
    return ((x >> np.uint64(11)).astype(np.float64) * 2.0**-52 - 1.0).astype(np.float32)


def observe(
    *,
    offsets: np.ndarray,
    distances: np.ndarray,
    adjacency: np.ndarray,
    slot_offsets: np.ndarray,
    done: np.ndarray,
    moved: np.ndarray,
    target_bond_share: np.ndarray,
    sensing_radius: float,
    max_neighbours: int,
    turn_taking: TurnTaking | None = None,
    frame: str = "world",
    compiled: bool = False,
) -> np.ndarray:
    """All modules' observations as one (..., N, observation_size) float32 array.

    ``offsets[..., i, j]`` is the position of j minus that of i; ``distances`` its norm with
    an infinite diagonal. Leading axes (worlds of a batch) are carried through. With
    ``turn_taking`` the turn-taking block follows; with ``frame="slot"`` the vectors are in
    each module's slot frame (module docstring). ``compiled``: by the kernel
    :func:`freeform_reconfig.kernels.observe_worlds` (the same array, bit for bit; the tests
    hold the two to each other), else by the numpy code below, its reference.
    """
    n = distances.shape[-1]
    lead = distances.shape[:-2]
    size = observation_size(max_neighbours, turn_taking is not None)
    obs = np.zeros((*lead, n, size), dtype=np.float32)
    # np.linalg.norm(slot_offsets, axis=-1): the same sum and root, without its wrapper
    slot_distance = np.sqrt(
        slot_offsets[..., 0] * slot_offsets[..., 0] + slot_offsets[..., 1] * slot_offsets[..., 1]
    )
    if compiled:
        return _observe_compiled(
            obs,
            offsets,
            distances,
            adjacency,
            slot_offsets,
            slot_distance,
            done,
            moved,
            target_bond_share,
            sensing_radius,
            max_neighbours,
            turn_taking,
            frame,
        )
    safe = np.where(slot_distance > 0, slot_distance, 1.0)
    obs[..., SLOT_DIRECTION] = slot_offsets / safe[..., None]
    if frame == "slot":
        cos, sin = slot_frames(slot_offsets)
        obs[..., SLOT_DIRECTION] = into_frames(obs[..., SLOT_DIRECTION], cos, sin)
    obs[..., SLOT_DISTANCE] = np.tanh(slot_distance / SLOT_DISTANCE_SCALE)
    obs[..., BOND_COUNT] = adjacency.sum(axis=-1) / MAX_BONDS
    obs[..., DONE] = done
    obs[..., TARGET_BOND_SHARE] = target_bond_share
    obs[..., MOVED] = moved

    k = min(max_neighbours, n - 1)
    turn_block = OWN_FEATURES + NEIGHBOUR_FEATURES * max_neighbours
    if turn_taking is not None:
        obs[..., turn_block] = turn_taking.requested
        obs[..., turn_block + 1] = np.tanh(turn_taking.waited / WAIT_SCALE)
        obs[..., turn_block + 2] = turn_taking.priority
    if k <= 0:
        return obs
    # a full sort of each row is cheaper than partition-then-sort at these sizes
    nearest = np.argsort(distances, axis=-1)[..., :k]
    # the neighbours' entries by flat index into the (..., N, N) arrays (row r starts at r * N)
    # and into the (..., N) per-module flags (world w starts at w * N): the values of
    # np.take_along_axis, without its index broadcasting
    worlds = int(np.prod(lead, dtype=np.int64))
    pair_index = nearest + (n * np.arange(worlds * n)).reshape(*lead, n, 1)
    module_index = nearest + (n * np.arange(worlds)).reshape(*lead, 1, 1)
    seen = distances.reshape(-1)[pair_index] <= sensing_radius
    features = np.zeros((*lead, n, k, NEIGHBOUR_FEATURES), dtype=np.float32)
    features[..., 0:2] = offsets.reshape(-1, 2)[pair_index] / sensing_radius
    if frame == "slot":
        features[..., 0:2] = into_frames(features[..., 0:2], cos[..., None], sin[..., None])
    features[..., 2] = adjacency.reshape(-1)[pair_index]
    features[..., 3] = moved.reshape(-1)[module_index]
    features[..., 4] = done.reshape(-1)[module_index]
    features[..., 5] = 1.0
    features[~seen] = 0.0
    obs[..., OWN_FEATURES : OWN_FEATURES + NEIGHBOUR_FEATURES * k] = features.reshape(*lead, n, -1)
    if turn_taking is None:
        return obs
    obs[..., turn_block + 3] = local_cut_vertex(adjacency, pair_index, nearest, seen)
    turns = np.zeros((*lead, n, k, TURN_NEIGHBOUR_FEATURES), dtype=np.float32)
    turns[..., 0] = turn_taking.requested.reshape(-1)[module_index]
    turns[..., 1] = turn_taking.priority.reshape(-1)[module_index]
    turns[~seen] = 0.0
    start = turn_block + TURN_OWN_FEATURES
    obs[..., start : start + TURN_NEIGHBOUR_FEATURES * k] = turns.reshape(*lead, n, -1)
    return obs


def _observe_compiled(
    obs,
    offsets,
    distances,
    adjacency,
    slot_offsets,
    slot_distance,
    done,
    moved,
    target_bond_share,
    sensing_radius,
    max_neighbours,
    turn_taking,
    frame,
):
    """`observe` by the kernels, into ``obs`` (zeroed): numpy computes what the kernels must
    not (``tanh``, whose last bit may differ in numba, and the order of the neighbours whose
    equal distances numpy's sort orders its own way) and the kernels the rest, world by
    world."""

    n = distances.shape[-1]
    worlds = math.prod(distances.shape[:-2])
    k = max(0, min(max_neighbours, n - 1))
    distances = np.ascontiguousarray(distances, dtype=np.float64).reshape(worlds, n, n)
    nearest = np.empty((worlds, n, k), dtype=np.int64)
    if k > 0:
        ambiguous = kernels.nearest_modules(distances, float(sensing_radius), nearest)
        if ambiguous.any():  # as the numpy path sorts them (numpy sorts each row alone)
            rows = np.nonzero(ambiguous)
            nearest[rows] = np.argsort(distances[rows], axis=-1)[:, :k]
    if turn_taking is None:  # nothing to read: the kernel skips the block
        requested = np.zeros((worlds, n), dtype=bool)
        squashed_wait, priority = np.zeros((worlds, n)), np.zeros((worlds, n), dtype=np.float32)
    else:
        requested = np.ascontiguousarray(turn_taking.requested, dtype=bool).reshape(worlds, n)
        squashed_wait = np.tanh(turn_taking.waited / WAIT_SCALE).reshape(worlds, n)
        priority = np.ascontiguousarray(turn_taking.priority, dtype=np.float32)
        priority = priority.reshape(worlds, n)
    kernels.observe_worlds(
        np.ascontiguousarray(offsets, dtype=np.float64).reshape(worlds, n, n, 2),
        distances,
        np.ascontiguousarray(adjacency, dtype=bool).reshape(worlds, n, n),
        np.ascontiguousarray(slot_offsets, dtype=np.float64).reshape(worlds, n, 2),
        np.tanh(slot_distance / SLOT_DISTANCE_SCALE).reshape(worlds, n),
        np.ascontiguousarray(done, dtype=bool).reshape(worlds, n),
        np.ascontiguousarray(moved, dtype=bool).reshape(worlds, n),
        np.ascontiguousarray(target_bond_share, dtype=np.float64).reshape(worlds, n),
        nearest,
        float(sensing_radius),
        int(max_neighbours),
        (OWN_FEATURES, NEIGHBOUR_FEATURES, MAX_BONDS),
        frame == "slot",
        turn_taking is not None,
        requested,
        squashed_wait,
        priority,
        obs.reshape(worlds, n, -1),
    )
    return obs


def local_cut_vertex(
    adjacency: np.ndarray, pair_index: np.ndarray, nearest: np.ndarray, seen: np.ndarray
) -> np.ndarray:
    """(..., N) bool: the module's bonded, sensed neighbours fall apart without it, judged on
    the bonds among the modules it senses (what it can know; a path through modules beyond
    its sensing is not seen, so this errs toward "cut").

    ``pair_index`` / ``nearest`` / ``seen`` are `observe`'s: the flat (i, nearest_k) index
    into the adjacency, the neighbours' module indices and which of them are sensed.
    """
    n = adjacency.shape[-1]
    k = nearest.shape[-1]
    bonded = adjacency.reshape(-1)[pair_index] & seen  # (..., N, k): bonded to me, sensed
    # bonds among my sensed neighbours: adjacency[nearest_a, nearest_b] in my world's block
    row_start = pair_index[..., :1] - nearest[..., :1]  # n * (my flat row), (..., N, 1)
    block_start = row_start - row_start % (n * n)  # where my world's (N, N) block starts
    rows = block_start[..., None] + nearest[..., :, None] * n + nearest[..., None, :]
    among = adjacency.reshape(-1)[rows] & seen[..., :, None] & seen[..., None, :]
    # reachability among them: the closure of (I | among) by repeated squaring
    reach = among | np.eye(k, dtype=bool)
    for _ in range(max(1, int(np.ceil(np.log2(max(k, 2)))))):
        reach = np.matmul(reach.astype(np.float32), reach.astype(np.float32)) > 0
    # cut: two of my bonded neighbours that do not reach each other
    pairs = bonded[..., :, None] & bonded[..., None, :] & ~reach
    return pairs.any(axis=(-2, -1))
