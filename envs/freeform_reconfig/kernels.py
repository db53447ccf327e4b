"""Compiled loops (numba) for the batched worlds' hot paths: the same rules as the numpy code
they replace, one world at a time in plain loops.

At N = 12 the batched world's numpy path spends most of its time on the fixed cost of some
hundred numpy calls per step on arrays of a few dozen entries (the substep loop, its contact
judgement, stops and landings, the connectivity closures). A loop over the worlds that does
the same arithmetic scalar by scalar has no such cost. Each kernel here has a plain numpy
twin that stays in the code (``BatchedWorld(..., compiled=False)``, the vector env's
``compiled`` flag) and that the tests compare it with step by step, bit for bit.

Bit for bit, because every floating-point operation is the one numpy does, in the same
order: ``a * b - c * d``, ``sqrt(x * x + y * y)`` (numba compiles without fast-math, so no
fused multiply-adds and no reordering), comparisons and minima, which round nothing. The
trigonometry of the rolling arcs (``arctan2``, ``hypot``, ``cos``, ``sin``) is not here: numpy
and the C library may differ there in the last bit, so the arcs' substep goals are computed by
numpy, as ``World`` computes them, and handed to :func:`roll_worlds`. The one exception is
:func:`grow_shape`, whose ``cos`` and ``sin`` are the C library's: numpy's float64 loops call
the same functions on this project's machines (equal on 2 million angles when it was written),
and its test against the Python loop, with the digest of pinned shapes, would catch a numpy
that does not. ``tanh`` and the neighbours' sort of the observations stay numpy's too.

Each kernel's numpy twin, for the record of what it replaces: :func:`choose_pivots` and
:func:`roll_worlds` ``BatchedWorld.choose_pivots``/``_roll``/``_update_modules``/
``_count_breaks``/``_count_loops``; :func:`settle_worlds` ``BatchedWorld.settle``;
:func:`slot_costs` and :func:`uncertified_sharings` the vector env's distances and
:func:`freeform_reconfig.env.sharing_is_optimal`; :func:`slot_geometry` the vector env's
``_refresh_geometry``; :func:`raster_nearest` the k-d tree query of
``metrics._SlotRaster``; :func:`nearest_slots` ``metrics._inverse_apply`` then
``_BatchRows.nearest``; :func:`fit_moments` the sums of ``metrics._fit``;
:func:`hypothesis_bounds` the third bound of ``metrics._Search._hypotheses`` (``_pair_radius``
and ``_SlotRaster.lower_distance``); :func:`minimax_reweight` the reweighting of the minimax
passes of ``metrics._refine``; :func:`nearest_modules` and :func:`observe_worlds` the numpy
path of :func:`freeform_reconfig.observations.observe` (numpy still sorts the rows whose
order of equal distances shows in an observation, and computes every ``tanh``);
:func:`clip_actions` the vector env's action check; :func:`grow_shape` the Python loop of
``library.random_configuration`` (``library._grown_positions``).

``cache=True``: the compiled code is kept beside this file (``__pycache__``), so only the first
process after a change of this file pays the compilation of all kernels (the slow part of
such a first start); later processes load the compiled code. ``nogil``: nothing here needs
the interpreter.
"""

from __future__ import annotations

import numba
import numpy as np

from .configuration import BOND_DISTANCE
from .world import MIN_ROLLING_SPEED, PENETRATION_DISTANCE, ROUNDING_SLACK

_compile = numba.njit(cache=True, nogil=True)


@_compile
def choose_pivots(offsets, distances, adjacency, velocities, wants_to_move, pivots, speeds):
    """As :meth:`freeform_reconfig.world.World.choose_pivots`, for (B, N) modules: fills
    ``pivots`` (-1: none) and ``speeds`` (signed tangential speed)."""
    num_worlds, n = wants_to_move.shape
    tangential = np.empty(n)
    movers = np.zeros(n, dtype=np.bool_)
    for b in range(num_worlds):
        for i in range(n):
            movers[i] = False
            if not wants_to_move[b, i]:
                continue
            vx, vy = velocities[b, i, 0], velocities[b, i, 1]
            reachable = 0.0
            for j in range(n):
                if adjacency[b, i, j]:
                    t = offsets[b, i, j, 1] * vx - offsets[b, i, j, 0] * vy
                    t = abs(t / distances[b, i, j])
                    if t > reachable:
                        reachable = t
            movers[i] = reachable >= MIN_ROLLING_SPEED
        for i in range(n):
            pivots[b, i] = -1
            speeds[b, i] = 0.0
            if not movers[i]:
                continue
            vx, vy = velocities[b, i, 0], velocities[b, i, 1]
            best, pivot = -1.0, 0
            for j in range(n):
                tangential[j] = (offsets[b, i, j, 1] * vx - offsets[b, i, j, 0] * vy) / distances[
                    b, i, j
                ]
                score = abs(tangential[j]) if adjacency[b, i, j] and not movers[j] else -1.0
                if score > best:  # the first of equal maxima, as np.argmax
                    best, pivot = score, j
            if best >= MIN_ROLLING_SPEED:
                pivots[b, i] = pivot
                speeds[b, i] = tangential[pivot]


@_compile
def _gap(ax, ay, bx, by):
    """The distance of two points, as ``np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])``."""
    dx, dy = ax - bx, ay - by
    return np.sqrt(dx * dx + dy * dy)


@_compile
def _refresh_geometry(positions, offsets, distances, adjacency, b, m):
    """Module m's rows and columns of world b's offsets, distances and bonds, after it moved."""
    for j in range(positions.shape[1]):
        if j == m:
            continue
        dx = positions[b, j, 0] - positions[b, m, 0]
        dy = positions[b, j, 1] - positions[b, m, 1]
        offsets[b, m, j, 0], offsets[b, m, j, 1] = dx, dy
        offsets[b, j, m, 0] = positions[b, m, 0] - positions[b, j, 0]
        offsets[b, j, m, 1] = positions[b, m, 1] - positions[b, j, 1]
        distance = np.sqrt(dx * dx + dy * dy)
        distances[b, m, j] = distances[b, j, m] = distance
        adjacency[b, m, j] = adjacency[b, j, m] = distance <= BOND_DISTANCE


@_compile
def _labels(adjacency, b, skip_u, skip_v, labels, queue):
    """Connected components of world b's bond graph (without the bond skip_u - skip_v, if
    skip_u >= 0), by breadth-first search: ``labels[i]`` is the first module of i's part."""
    n = labels.shape[0]
    for i in range(n):
        labels[i] = -1
    for root in range(n):
        if labels[root] >= 0:
            continue
        labels[root] = root
        queue[0], head, tail = root, 0, 1
        while head < tail:
            i = queue[head]
            head += 1
            for j in range(n):
                if labels[j] < 0 and adjacency[b, i, j]:
                    if (i == skip_u and j == skip_v) or (i == skip_v and j == skip_u):
                        continue
                    labels[j] = root
                    queue[tail] = j
                    tail += 1


@_compile
def roll_worlds(
    positions,
    offsets,
    distances,
    adjacency,
    target_adjacency,
    mover_starts,
    movers,
    goals,
    pivots,
    moving,
    collisions,
    loops,
    breaks,
    contacts,
):
    """Roll every world's movers through the substeps and count the step's conflicts, as
    ``BatchedWorld.step``'s numpy path does after the pivots (see ``World`` for the rules).

    ``movers``: the rolling modules of all worlds, world by world and ascending within a
    world (``np.nonzero``'s order), world b's being ``movers[mover_starts[b]:mover_starts[b +
    1]]``; ``goals[s, k]``: mover k's place after substep s if nothing stops it. Updates
    ``positions``, ``offsets``, ``distances`` and ``adjacency`` in place, sets ``pivots`` of
    the modules that did not move to -1, and fills the (zeroed) outcome arrays.
    """
    num_worlds, n = moving.shape
    num_substeps = goals.shape[0]
    state = np.empty((n, 2))
    before = np.empty((n, 2))
    current = np.empty((n, 2))  # row k: mover k of the world (local numbering)
    rolling = np.zeros(n, dtype=np.bool_)
    culprit = np.zeros(n, dtype=np.bool_)  # per module of the world
    struck = np.zeros(n, dtype=np.bool_)
    blocked = np.zeros(n, dtype=np.bool_)  # per local mover
    stopping = np.zeros(n, dtype=np.bool_)
    pair_first = np.empty(n * n, dtype=np.int64)
    pair_second = np.empty(n * n, dtype=np.int64)
    old_adjacency = np.empty((n, n), dtype=np.bool_)
    labels = np.empty(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    for b in range(num_worlds):
        first_mover, end = mover_starts[b], mover_starts[b + 1]
        count = end - first_mover
        if count == 0:
            continue
        for i in range(n):
            state[i, 0], state[i, 1] = positions[b, i, 0], positions[b, i, 1]
            before[i, 0], before[i, 1] = state[i, 0], state[i, 1]
        for k in range(count):
            m = movers[first_mover + k]
            current[k, 0], current[k, 1] = positions[b, m, 0], positions[b, m, 1]
            rolling[k] = True
        # --- the substeps: move, find the contacts, judge them, stop colliders and landers
        for s in range(num_substeps):
            for k in range(count):
                m = movers[first_mover + k]
                if rolling[k]:
                    state[m, 0], state[m, 1] = (
                        goals[s, first_mover + k, 0],
                        goals[s, first_mover + k, 1],
                    )
                else:
                    state[m, 0], state[m, 1] = current[k, 0], current[k, 1]
            num_pairs = 0
            for k in range(count):
                if not rolling[k]:
                    continue
                a = movers[first_mover + k]
                for j in range(n):
                    if j != a and _gap(state[j, 0], state[j, 1], state[a, 0], state[a, 1]) < (
                        PENETRATION_DISTANCE
                    ):
                        pair_first[num_pairs], pair_second[num_pairs] = a, j
                        num_pairs += 1
            if num_pairs:
                # collision_culprits: each end judged against the other's place before
                for i in range(n):
                    culprit[i] = struck[i] = False
                for p in range(num_pairs):
                    f, g = pair_first[p], pair_second[p]
                    gap_before = (
                        _gap(before[f, 0], before[f, 1], before[g, 0], before[g, 1])
                        - ROUNDING_SLACK
                    )
                    first_closes = (
                        _gap(state[f, 0], state[f, 1], before[g, 0], before[g, 1]) < gap_before
                    )
                    second_closes = (
                        _gap(before[f, 0], before[f, 1], state[g, 0], state[g, 1]) < gap_before
                    )
                    pair_closes = (
                        _gap(state[f, 0], state[f, 1], state[g, 0], state[g, 1]) < gap_before
                    )
                    neither = pair_closes and not first_closes and not second_closes
                    if first_closes or neither:
                        culprit[f] = True
                    if second_closes or neither:
                        culprit[g] = True
                any_blocked = False
                for p in range(num_pairs):
                    f, g = pair_first[p], pair_second[p]
                    if culprit[f] or culprit[g]:
                        contacts[b, f, g] = contacts[b, g, f] = True
                    if culprit[f]:
                        struck[g] = True
                    if culprit[g]:
                        struck[f] = True
                for k in range(count):
                    m = movers[first_mover + k]
                    blocked[k] = culprit[m] and rolling[k]
                    stopping[k] = blocked[k] or (struck[m] and rolling[k])
                    any_blocked = any_blocked or blocked[k]
                # the stops, then whoever landed on a stopped mover, until nobody does
                while any_blocked:
                    any_stopping = False
                    for k in range(count):
                        if stopping[k]:
                            rolling[k] = False
                            m = movers[first_mover + k]
                            if blocked[k]:
                                collisions[b, m] += 1
                            state[m, 0], state[m, 1] = current[k, 0], current[k, 1]
                    for k in range(count):
                        blocked[k] = False
                        if not rolling[k]:
                            continue
                        a = movers[first_mover + k]
                        for r in range(count):
                            if rolling[r]:
                                continue
                            c = movers[first_mover + r]
                            near = _gap(state[a, 0], state[a, 1], state[c, 0], state[c, 1])
                            if near < PENETRATION_DISTANCE:
                                contacts[b, a, c] = contacts[b, c, a] = True
                                blocked[k] = True
                    for k in range(count):
                        stopping[k] = blocked[k]
                        any_stopping = any_stopping or blocked[k]
                    any_blocked = any_stopping
            still_rolling = False
            for k in range(count):
                if rolling[k]:
                    current[k, 0], current[k, 1] = (
                        goals[s, first_mover + k, 0],
                        goals[s, first_mover + k, 1],
                    )
                    still_rolling = True
            if not still_rolling:
                break
            for k in range(count):
                m = movers[first_mover + k]
                before[m, 0], before[m, 1] = current[k, 0], current[k, 1]
        # --- the movers' new geometry (rows and columns), as BatchedWorld._update_modules
        for i in range(n):
            for j in range(n):
                old_adjacency[i, j] = adjacency[b, i, j]
        for k in range(count):
            m = movers[first_mover + k]
            moved = current[k, 0] != positions[b, m, 0] or current[k, 1] != positions[b, m, 1]
            moving[b, m] = moved
            positions[b, m, 0], positions[b, m, 1] = current[k, 0], current[k, 1]
        for k in range(count):
            m = movers[first_mover + k]
            if not moving[b, m]:
                continue  # unchanged: its rows hold its geometry already
            _refresh_geometry(positions, offsets, distances, adjacency, b, m)
        # --- breaks: a mover that lost a bond whose ends now lie in different parts
        lost_any = False
        for i in range(n):
            for j in range(n):
                if old_adjacency[i, j] and not adjacency[b, i, j]:
                    lost_any = True
        if lost_any:
            _labels(adjacency, b, -1, -1, labels, queue)
            for i in range(n):
                if not moving[b, i]:
                    continue
                for j in range(n):
                    if old_adjacency[i, j] and not adjacency[b, i, j] and labels[i] != labels[j]:
                        breaks[b, i] = 1
                        break
        # --- loops: a new bond the target lacks whose ends were joined without it
        for u in range(n):
            for v in range(u + 1, n):
                if not adjacency[b, u, v] or old_adjacency[u, v] or target_adjacency[b, u, v]:
                    continue
                _labels(adjacency, b, u, v, labels, queue)
                if labels[u] == labels[v]:
                    if moving[b, u]:
                        loops[b, u] += 1
                    if moving[b, v]:
                        loops[b, v] += 1
        for k in range(count):
            m = movers[first_mover + k]
            if not moving[b, m]:
                pivots[b, m] = -1


@_compile
def slot_costs(positions, slots, worlds, costs):
    """``costs[b, i, j]``: the distance from module i to slot j of world b (the worlds of the
    mask), as ``np.sqrt(np.einsum("bijk,bijk->bij", gaps, gaps))`` of the gaps."""
    num_worlds, n = positions.shape[0], positions.shape[1]
    for b in range(num_worlds):
        if worlds[b]:
            for i in range(n):
                for j in range(n):
                    dx = positions[b, i, 0] - slots[b, j, 0]
                    dy = positions[b, i, 1] - slots[b, j, 1]
                    costs[b, i, j] = np.sqrt(dx * dx + dy * dy)


@_compile
def uncertified_sharings(costs, free, worlds, margin, max_rounds, unique_up_to):
    """(B,) bool: the worlds of the mask ``worlds`` with a free module whose sharing of the
    free modules' slots neither certificate of :func:`freeform_reconfig.env.sharing_is_optimal`
    proves optimal, so that the solver must run: ``~sharing_is_optimal(costs, free & worlds)``
    where a module is free.

    ``costs[b, i, j]``: from module i to the slot module j holds. The certificates: every
    free module holds the nearest free slot; or (up to ``unique_up_to`` modules) no cycle of
    slot exchanges among the free modules gains more than ``margin`` per exchange, by
    ``max_rounds`` rounds of Bellman-Ford (synchronous rounds, as the numpy version's, so the
    verdict is the same).
    """
    num_worlds, n = free.shape
    potentials = np.empty(n)
    relaxed = np.empty(n)
    weights = np.empty((n, n))
    uncertified = np.zeros(num_worlds, dtype=np.bool_)
    for b in range(num_worlds):
        if not worlds[b]:
            continue
        # each free module holds the nearest free slot (vacuous without a free module)
        nearest_held = True
        for i in range(n):
            if not free[b, i]:
                continue
            for j in range(n):
                if free[b, j] and costs[b, i, j] < costs[b, i, i]:
                    nearest_held = False
                    break
            if not nearest_held:
                break
        if nearest_held:
            continue
        if n > unique_up_to:
            uncertified[b] = True
            continue
        # weights[i, j]: the change of the total when i takes j's slot; inf off the free
        # modules and on the diagonal
        for i in range(n):
            for j in range(n):
                if i != j and free[b, i] and free[b, j]:
                    weights[i, j] = costs[b, i, j] - costs[b, j, j] - margin
                else:
                    weights[i, j] = np.inf
        certified = True
        for i in range(n):
            for j in range(n):
                if weights[i, j] + weights[j, i] < 0:  # a cheaper swap of two slots
                    certified = False
                    break
            if not certified:
                break
        if certified:
            for j in range(n):
                potentials[j] = 0.0
            settled = False
            for _ in range(min(n, max_rounds)):
                dropped = False
                for j in range(n):
                    best = potentials[j]
                    for i in range(n):
                        through = potentials[i] + weights[i, j]
                        if through < best:
                            best = through
                    relaxed[j] = best
                    dropped = dropped or best < potentials[j]
                if not dropped:
                    settled = True
                    break
                for j in range(n):
                    potentials[j] = relaxed[j]
            certified = settled
        uncertified[b] = not certified
    return uncertified


@_compile
def raster_nearest(slots, origin, shape, cell_size, nearest, distances):
    """Per cell of a grid (row-major, ``shape`` cells from ``origin``, ``cell_size`` wide):
    the nearest slot to the cell's centre and its distance. Returns the mask of cells where
    two slots are equally near (the caller asks the k-d tree of the plain path there, so that
    ties fall as they always fell).

    Each squared distance is ``dx * dx + dy * dy`` as the plain path computes it; the slots
    are tried in the order of their ``dx * dx`` to the cell's row, up to the first whose
    ``dx * dx`` alone exceeds the best (an addition of a square never makes a sum smaller, so
    no slot left is as near). So the nearest slot of a cell with one is the one that trying
    every slot finds, and a tie is a tie."""
    rows, columns = shape[0], shape[1]
    count = slots.shape[0]
    tied = np.zeros(rows * columns, dtype=np.bool_)
    y_squares = np.empty((columns, count))  # dy * dy per column and slot: the same every row
    for column in range(columns):
        y = origin[1] + (column + 0.5) * cell_size
        for k in range(count):
            dy = y - slots[k, 1]
            y_squares[column, k] = dy * dy
    x_squares = np.empty(count)
    order = np.empty(count, dtype=np.int64)
    for row in range(rows):
        x = origin[0] + (row + 0.5) * cell_size
        for k in range(count):
            dx = x - slots[k, 0]
            x_squares[k] = dx * dx
            place = k  # insertion into the order of dx * dx
            while place > 0 and x_squares[order[place - 1]] > x_squares[k]:
                order[place] = order[place - 1]
                place -= 1
            order[place] = k
        for column in range(columns):
            cell = row * columns + column
            best, index, attained = np.inf, 0, 0
            for r in range(count):
                k = order[r]
                if x_squares[k] > best:
                    break
                squared = x_squares[k] + y_squares[column, k]
                if squared < best:
                    best, index, attained = squared, k, 1
                elif squared == best:
                    attained += 1
            nearest[cell] = index
            distances[cell] = np.sqrt(best)
            tied[cell] = attained > 1
    return tied


@_compile
def nearest_slots(
    rotations,
    translations,
    points,
    world_of_row,
    origins,
    shapes,
    columns,
    cell_bases,
    cell_nearest,
    slots,
    cell_size,
    cap,
    distances,
    nearest,
):
    """For every row h (a motion of search ``world_of_row[h]``) and module: the module taken
    into the target's frame, R^T (p - t), and its raster cell's nearest slot (``nearest``) at
    ``distances`` (inf beyond ``cap`` or outside the raster), as ``_inverse_apply`` then
    ``_BatchRows.nearest`` compute them. ``points`` (W, N, 2): each search's modules."""
    num_rows, n = nearest.shape
    for h in range(num_rows):
        w = world_of_row[h]
        r00, r01 = rotations[h, 0, 0], rotations[h, 0, 1]
        r10, r11 = rotations[h, 1, 0], rotations[h, 1, 1]
        tx, ty = translations[h, 0], translations[h, 1]
        for i in range(n):
            x = points[w, i, 0] - tx
            y = points[w, i, 1] - ty
            local_x = r00 * x + r10 * y
            local_y = r01 * x + r11 * y
            cell_x = np.floor((local_x - origins[w, 0]) / cell_size)
            cell_y = np.floor((local_y - origins[w, 1]) / cell_size)
            inside = 0 <= cell_x < shapes[w, 0] and 0 <= cell_y < shapes[w, 1]
            flat = int(cell_x) * columns[w] + int(cell_y) if inside else 0
            slot = cell_nearest[flat + cell_bases[w]]
            gx = local_x - slots[slot + w * n, 0]
            gy = local_y - slots[slot + w * n, 1]
            distance = np.sqrt(gx * gx + gy * gy)
            nearest[h, i] = slot
            distances[h, i] = distance if inside and distance <= cap else np.inf


@_compile
def settle_worlds(positions, offsets, distances, adjacency, arrivals, slots, settled):
    """As ``BatchedWorld.settle``'s numpy path: each world's arriving modules (mask
    ``arrivals``), in module order, put onto their slots where that is a legal end of a move
    (something to roll on, no overlap, a bond at the slot, no bond given up whose two ends
    fall apart); fills ``settled`` and updates the geometry of those that settled in place."""
    num_worlds, n = arrivals.shape
    bonds = np.zeros(n, dtype=np.bool_)
    labels = np.empty(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    for b in range(num_worlds):
        any_settled = False
        for m in range(n):
            if not arrivals[b, m]:
                continue
            gx, gy = slots[b, m, 0], slots[b, m, 1]
            clear, bonded, has_bond = True, False, False
            for j in range(n):
                has_bond = has_bond or adjacency[b, m, j]
                if j == m:
                    bonds[j] = False
                    continue
                dx, dy = positions[b, j, 0] - gx, positions[b, j, 1] - gy
                gap = np.sqrt(dx * dx + dy * dy)
                if gap < PENETRATION_DISTANCE:
                    clear = False
                bonds[j] = gap <= BOND_DISTANCE
                bonded = bonded or bonds[j]
            if not (clear and bonded and has_bond):
                continue
            # the bond graph with m at its slot; the bonds it gives up must stay joined
            lost_any = False
            for j in range(n):
                lost_any = lost_any or (adjacency[b, m, j] and not bonds[j])
            old_row = adjacency[b, m].copy()
            for j in range(n):
                adjacency[b, m, j] = adjacency[b, j, m] = bonds[j]
            legal = True
            if lost_any:
                _labels(adjacency, b, -1, -1, labels, queue)
                for j in range(n):
                    if old_row[j] and not bonds[j] and labels[j] != labels[m]:
                        legal = False
            if not legal:
                for j in range(n):
                    adjacency[b, m, j] = adjacency[b, j, m] = old_row[j]
                continue
            positions[b, m, 0], positions[b, m, 1] = gx, gy
            settled[b, m] = any_settled = True
        if not any_settled:
            continue
        # the settled modules' rows and columns, as BatchedWorld._update_modules
        for m in range(n):
            if not settled[b, m]:
                continue
            _refresh_geometry(positions, offsets, distances, adjacency, b, m)


@_compile
def slot_geometry(positions, slots, adjacency, target_adjacency, offsets, distances, shares):
    """Each module's offset to its slot (``slots - positions``), its distance, and the share
    of its target bonds that hold (1 with none), as the vector env's ``_refresh_geometry``
    and :func:`freeform_reconfig.rewards.target_bond_share` compute them."""
    num_worlds, n = distances.shape
    for b in range(num_worlds):
        for i in range(n):
            dx = slots[b, i, 0] - positions[b, i, 0]
            dy = slots[b, i, 1] - positions[b, i, 1]
            offsets[b, i, 0], offsets[b, i, 1] = dx, dy
            distances[b, i] = np.sqrt(dx * dx + dy * dy)
            wanted = held = 0
            for j in range(n):
                if target_adjacency[b, i, j]:
                    wanted += 1
                    if adjacency[b, i, j]:
                        held += 1
            shares[b, i] = held / wanted if wanted > 0 else 1.0


# numpy sums a contiguous row of up to this many entries with eight accumulators; beyond, it
# halves the row first (the kernels leave longer rows to numpy: the congruence of more than
# 128 modules keeps the numpy fit)
PAIRWISE_BLOCK = 128


@_compile
def _pairwise_sum(values, count):
    """numpy's sum of a contiguous row of at most ``PAIRWISE_BLOCK`` entries
    (``np.add.reduce``): eight accumulators, the rest one by one, the reduction started from
    0.0 (so that -0.0 sums to +0.0, as numpy's does)."""
    if count < 8:
        total = 0.0
        for i in range(count):
            total += values[i]
        return 0.0 + total
    r0, r1, r2, r3 = values[0], values[1], values[2], values[3]
    r4, r5, r6, r7 = values[4], values[5], values[6], values[7]
    i = 8
    while i < count - count % 8:
        r0 += values[i]
        r1 += values[i + 1]
        r2 += values[i + 2]
        r3 += values[i + 3]
        r4 += values[i + 4]
        r5 += values[i + 5]
        r6 += values[i + 6]
        r7 += values[i + 7]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < count:
        total += values[i]
        i += 1
    return 0.0 + total


@_compile
def fit_moments(weights, source, points, point_row, epsilon, means, products):
    """The sums of a weighted rigid fit, per row h, as ``metrics._fit`` computes them with
    numpy: ``means[h]`` = (source mean x, y, destination mean x, y), ``products[h]`` = (dot,
    cross) of the centred pairs. ``points[point_row[h]]``: row h's modules (N, 2), N at most
    ``PAIRWISE_BLOCK``; the weighted means sum the modules in order, as numpy's einsum, the
    rest as its add.reduce."""
    num_rows, n = weights.shape
    terms = np.empty(n)
    for h in range(num_rows):
        p = point_row[h]
        for i in range(n):
            terms[i] = weights[h, i]
        total = max(_pairwise_sum(terms, n), epsilon)
        sx = sy = dx = dy = 0.0
        for i in range(n):
            sx += weights[h, i] * source[h, i, 0]
            sy += weights[h, i] * source[h, i, 1]
            dx += weights[h, i] * points[p, i, 0]
            dy += weights[h, i] * points[p, i, 1]
        sx, sy, dx, dy = sx / total, sy / total, dx / total, dy / total
        means[h, 0], means[h, 1], means[h, 2], means[h, 3] = sx, sy, dx, dy
        for i in range(n):
            a0, a1 = source[h, i, 0] - sx, source[h, i, 1] - sy
            b0, b1 = points[p, i, 0] - dx, points[p, i, 1] - dy
            terms[i] = weights[h, i] * ((0.0 + a0 * b0) + a1 * b1)
        products[h, 0] = _pairwise_sum(terms, n)
        for i in range(n):
            a0, a1 = source[h, i, 0] - sx, source[h, i, 1] - sy
            b0, b1 = points[p, i, 0] - dx, points[p, i, 1] - dy
            terms[i] = weights[h, i] * (a0 * b1 - a1 * b0)
        products[h, 1] = _pairwise_sum(terms, n)


@_compile
def neighbour_ids(adjacency, distances, radius, ids):
    """Each module's neighbours (bonded, or within ``radius``) as world-local ids, ascending,
    in row b * N + i of ``ids`` (B * N, N), padded with -1; returns the largest count, the
    width that :func:`freeform_reconfig.vector_env.padded_neighbour_ids` gives its rows."""
    num_worlds, n = adjacency.shape[0], adjacency.shape[1]
    widest = 0
    for b in range(num_worlds):
        for i in range(n):
            row, count = b * n + i, 0
            for j in range(n):
                if adjacency[b, i, j] or distances[b, i, j] <= radius:
                    ids[row, count] = j
                    count += 1
            for j in range(count, n):
                ids[row, j] = -1
            widest = max(widest, count)
    return widest


@_compile
def observe_worlds(
    offsets,
    distances,
    adjacency,
    slot_offsets,
    squashed_slot_distance,
    done,
    moved,
    target_bond_share,
    nearest,
    sensing_radius,
    max_neighbours,
    layout,
    slot_frame,
    turn_taking,
    requested,
    squashed_wait,
    priority,
    observations,
):
    """The observations of (W, N) modules into ``observations`` (W, N, size), zeroed, as
    :func:`freeform_reconfig.observations.observe` computes them (its docstring has the
    layout). What rounds differently in numba or needs numpy's own order is handed in:
    ``squashed_slot_distance`` and ``squashed_wait`` (numpy's ``tanh``) and ``nearest``
    (numpy's ``argsort`` of each row of ``distances``, cut to the neighbours observed: its
    order among equal distances is that of numpy's sort). Each value is computed in float64
    by the operations ``observe`` does, then stored as float32; vectors in the slot frame are
    rotated from their float32 values, as ``into_frames`` rotates the stored ones.
    ``max_neighbours``: the observation's neighbour slots (``nearest`` may fill fewer);
    ``layout``: (own entries, entries per neighbour, most bonds), the observations module's
    constants, handed in so that this module imports nothing of it."""
    num_worlds, n = done.shape
    k = nearest.shape[2]
    own, per_neighbour, max_bonds = layout
    turn_block = own + per_neighbour * max_neighbours
    bonded = np.zeros(k, dtype=np.bool_)
    seen = np.zeros(k, dtype=np.bool_)
    reached = np.zeros(k, dtype=np.bool_)
    queue = np.empty(k, dtype=np.int64)
    for w in range(num_worlds):
        for i in range(n):
            row = observations[w, i]
            ox, oy = slot_offsets[w, i, 0], slot_offsets[w, i, 1]
            distance = np.sqrt(ox * ox + oy * oy)
            safe = distance if distance > 0 else 1.0
            row[0], row[1] = ox / safe, oy / safe
            cos, sin = (ox / safe if distance > 0 else 1.0), oy / safe
            if slot_frame:
                x, y = np.float64(row[0]), np.float64(row[1])
                row[0], row[1] = cos * x + sin * y, -sin * x + cos * y
            row[2] = squashed_slot_distance[w, i]
            bonds = 0
            for j in range(n):
                if adjacency[w, i, j]:
                    bonds += 1
            row[3] = bonds / max_bonds
            row[4], row[5], row[6] = done[w, i], target_bond_share[w, i], moved[w, i]
            if turn_taking:
                row[turn_block] = requested[w, i]
                row[turn_block + 1] = squashed_wait[w, i]
                row[turn_block + 2] = priority[w, i]
            for r in range(k):
                j = nearest[w, i, r]
                seen[r] = distances[w, i, j] <= sensing_radius
                bonded[r] = seen[r] and adjacency[w, i, j]
                if not seen[r]:
                    continue  # a padded slot: all zeros, as observe leaves it
                at = own + per_neighbour * r
                row[at] = offsets[w, i, j, 0] / sensing_radius
                row[at + 1] = offsets[w, i, j, 1] / sensing_radius
                if slot_frame:
                    x, y = np.float64(row[at]), np.float64(row[at + 1])
                    row[at], row[at + 1] = cos * x + sin * y, -sin * x + cos * y
                row[at + 2] = adjacency[w, i, j]
                row[at + 3], row[at + 4], row[at + 5] = moved[w, j], done[w, j], 1.0
                if turn_taking:
                    at = turn_block + 4 + 2 * r
                    row[at], row[at + 1] = requested[w, j], priority[w, j]
            if not turn_taking:
                continue
            # cut vertex (observations.local_cut_vertex): the bonded, sensed neighbours are
            # not all joined by bonds among the sensed ones; a search from the first of them
            first = -1
            for r in range(k):
                reached[r] = False
                if bonded[r] and first < 0:
                    first = r
            cut = False
            if first >= 0:
                reached[first] = True
                queue[0], head, tail = first, 0, 1
                while head < tail:
                    a = queue[head]
                    head += 1
                    for c in range(k):
                        joined = adjacency[w, nearest[w, i, a], nearest[w, i, c]]
                        if joined and seen[c] and not reached[c]:
                            reached[c] = True
                            queue[tail] = c
                            tail += 1
                for r in range(k):
                    if bonded[r] and not reached[r]:
                        cut = True
            row[turn_block + 3] = cut


@_compile
def nearest_modules(distances, sensing_radius, nearest):
    """Each row's ``k = nearest.shape[2]`` nearest modules, nearest first, into ``nearest``
    (W, N, k), by a stable insertion: ``np.argsort(distances, axis=-1)[..., :k]`` wherever
    the order of equal distances does not show in an observation. numpy's sort is not stable
    (its order among equal distances is its own), so the rows where it may show are
    returned, (W, N) bool, for numpy to sort: two equal distances within ``sensing_radius``
    among the k nearest, or one at the k-th place shared with the next module (which of the
    two is observed). Equal distances beyond the radius do not show: those neighbours are
    all zeros whatever their order."""
    num_worlds, n = distances.shape[0], distances.shape[1]
    k = nearest.shape[2]
    kept = min(k + 1, n)  # the k nearest and the next, to see a tie at the k-th place
    order = np.empty(kept, dtype=np.int64)
    near = np.empty(kept)  # their distances
    ambiguous = np.zeros((num_worlds, n), dtype=np.bool_)
    for w in range(num_worlds):
        for i in range(n):
            size = 0
            for j in range(n):
                d = distances[w, i, j]
                if size == kept and d >= near[size - 1]:
                    continue  # not among the kept (ties keep the earlier module, stably)
                place = size if size < kept else kept - 1
                while place > 0 and near[place - 1] > d:
                    order[place], near[place] = order[place - 1], near[place - 1]
                    place -= 1
                if size < kept:
                    size += 1
                order[place], near[place] = j, d
            for r in range(k):
                nearest[w, i, r] = order[r]
            for r in range(min(k, size - 1)):
                if near[r] <= sensing_radius and near[r] == near[r + 1]:
                    ambiguous[w, i] = True
    return ambiguous


@_compile
def hypothesis_bounds(
    rotations,
    translations,
    points,
    module_mid,
    gap,
    lens,
    first,
    second,
    tolerance,
    epsilon,
    origin,
    shape,
    cell_size,
    cell_lower,
    margin,
    counts,
):
    """The congruence search's third bound of each pair hypothesis h (``metrics._Search.
    _hypotheses``): ``counts[h]``, the lens modules (mask ``lens[h]``) whose raster lower
    bound on their distance to a slot under the motion (R_h, t_h) is within their
    ``metrics._pair_radius``, the pair (``first[h]``, ``second[h]``) counted anyway. Each
    radius and lower bound by numpy's operations in numpy's order, so each comparison, and
    the count, is numpy's; the raster: ``origin``, ``shape`` (cells), ``cell_size``,
    ``cell_lower`` (row-major) and ``margin`` (the bound outside)."""
    num_rows, n = lens.shape
    two_tolerances = 2 * tolerance
    for h in range(num_rows):
        g = gap[h]
        wide = max(g, epsilon)
        largest = min(1.0, two_tolerances / wide)
        kappa = np.sqrt(2 - 2 * np.sqrt(1 - largest * largest)) / largest
        r00, r01 = rotations[h, 0, 0], rotations[h, 0, 1]
        r10, r11 = rotations[h, 1, 0], rotations[h, 1, 1]
        tx, ty = translations[h, 0], translations[h, 1]
        count = 0
        for i in range(n):
            if i == first[h] or i == second[h]:
                count += 1
                continue
            if not lens[h, i]:
                continue
            dx, dy = points[i, 0] - module_mid[h, 0], points[i, 1] - module_mid[h, 1]
            reach = np.sqrt(dx * dx + dy * dy) + two_tolerances
            if g > two_tolerances:
                stretch = 2 * kappa * reach / wide
                spread = tolerance * np.sqrt(1 + stretch * stretch)
            else:
                spread = tolerance + 2 * reach
            radius = tolerance + spread + epsilon
            x, y = points[i, 0] - tx, points[i, 1] - ty
            cell_x = np.floor((r00 * x + r10 * y - origin[0]) / cell_size)
            cell_y = np.floor((r01 * x + r11 * y - origin[1]) / cell_size)
            lower = margin
            if 0 <= cell_x < shape[0] and 0 <= cell_y < shape[1]:
                lower = cell_lower[int(cell_x) * shape[1] + int(cell_y)]
            if lower <= radius:
                count += 1
        counts[h] = count


@_compile
def minimax_reweight(rotations, translations, points, point_row, source, weights, epsilon):
    """One reweighting of the congruence refinement's minimax passes (``metrics._refine``),
    in place: each weight times its module's residual under row h's motion, |R_h^T (p -
    t_h) - s| (``_inverse_apply`` less ``source``, as numpy computes it), then each row
    divided by its sum (numpy's, :func:`_pairwise_sum`) or ``epsilon`` if larger.
    ``points[point_row[h]]``: row h's modules (N at most ``PAIRWISE_BLOCK``)."""
    num_rows, n = weights.shape
    for h in range(num_rows):
        p = point_row[h]
        r00, r01 = rotations[h, 0, 0], rotations[h, 0, 1]
        r10, r11 = rotations[h, 1, 0], rotations[h, 1, 1]
        tx, ty = translations[h, 0], translations[h, 1]
        row = weights[h]
        for i in range(n):
            x, y = points[p, i, 0] - tx, points[p, i, 1] - ty
            gx = r00 * x + r10 * y - source[h, i, 0]
            gy = r01 * x + r11 * y - source[h, i, 1]
            row[i] = row[i] * np.sqrt(gx * gx + gy * gy)
        total = max(_pairwise_sum(row, n), epsilon)
        for i in range(n):
            row[i] = row[i] / total


@_compile
def clip_actions(commands):
    """The vector env's action check, in place on ``commands`` (slots, 3): returns the first
    slot with a value that is not finite (-1 if none; then nothing is changed), else clips
    every value to [-1, 1] and divides each velocity (the first two values) by its norm
    where that exceeds 1, as ``np.clip`` then the division by ``np.maximum(norm, 1.0)``."""
    slots, size = commands.shape
    for slot in range(slots):
        for k in range(size):
            if not np.isfinite(commands[slot, k]):
                return slot
    for slot in range(slots):
        for k in range(size):
            value = commands[slot, k]
            if value < -1.0:
                commands[slot, k] = -1.0
            elif value > 1.0:
                commands[slot, k] = 1.0
        x, y = commands[slot, 0], commands[slot, 1]
        divisor = max(np.sqrt(x * x + y * y), 1.0)
        commands[slot, 0], commands[slot, 1] = x / divisor, y / divisor
    return -1


@_compile
def grow_shape(rng, contact_distance, closest, full_turn, positions):
    """``library.random_configuration``'s growth, into ``positions`` (N, 2): module 0 at the
    origin, then each new module touching a uniformly drawn placed one at a uniform angle,
    refused if it comes closer than ``closest`` to any placed module. The same draws from
    ``rng`` in the same order (numba's ``Generator.integers`` and ``random`` are numpy's, on
    the same bit generator, its buffered half-words included) and the same arithmetic (the
    C library's ``cos`` and ``sin``, which numpy's float64 loops call too), so the same
    shape and the same generator state after it (the tests hold it to the Python loop)."""
    n = positions.shape[0]
    positions[0, 0], positions[0, 1] = 0.0, 0.0
    placed = 1
    while placed < n:
        anchor = rng.integers(0, placed)
        angle = full_turn * rng.random()
        x = positions[anchor, 0] + contact_distance * np.cos(angle)
        y = positions[anchor, 1] + contact_distance * np.sin(angle)
        clear = True
        for k in range(placed):
            dx, dy = positions[k, 0] - x, positions[k, 1] - y
            if not np.sqrt(dx * dx + dy * dy) >= closest:
                clear = False
                break
        if clear:
            positions[placed, 0], positions[placed, 1] = x, y
            placed += 1
