"""The compiled kernels (:mod:`freeform_reconfig.kernels`) against the plain numpy paths they
replace, step by step and bit for bit: the batched world's step and settling, the slot-sharing
certificate, the congruence search's rasters and slot look-ups, and the whole vector env."""

import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as npst

import freeform_reconfig
from freeform_reconfig import kernels, library, metrics
from freeform_reconfig.batched import BatchedWorld
from freeform_reconfig.env import (
    SHARING_CERTIFICATE_MAX_MODULES,
    SHARING_MARGIN,
    SHARING_ROUNDS,
    sharing_is_optimal,
)
from freeform_reconfig.library import random_configuration

OUTCOME_FIELDS = ("moving", "pivots", "collisions", "loops", "breaks", "contacts")
GEOMETRY_FIELDS = ("positions", "offsets", "distances", "adjacency")


def _twin_worlds(num_worlds, num_modules, rng):
    compiled, plain = (
        BatchedWorld(num_worlds, num_modules),
        BatchedWorld(num_worlds, num_modules, compiled=False),
    )
    for b in range(num_worlds):
        positions = random_configuration(num_modules, rng).positions
        target = np.zeros((num_modules, num_modules), dtype=bool)
        compiled.set_world(b, positions, target)
        plain.set_world(b, positions, target)
    return compiled, plain


@pytest.mark.parametrize("num_modules", [12, 40])
def test_compiled_step_is_the_numpy_step_bit_for_bit(num_modules):
    """Crowded scenes (every module pushed toward the centre, and random requests every third
    step): collisions, struck movers, landings, breaks and loops, all as the numpy path."""
    rng = np.random.default_rng(3)
    compiled, plain = _twin_worlds(4, num_modules, rng)
    conflicts = np.zeros(3)
    for step in range(50):
        toward = compiled.positions.mean(axis=1, keepdims=True) - compiled.positions
        velocities = toward / np.linalg.norm(toward, axis=-1, keepdims=True)
        velocities += rng.normal(scale=0.5, size=velocities.shape)
        if step % 3 == 0:
            velocities = rng.uniform(-1, 1, velocities.shape)
        wants = rng.random(velocities.shape[:2]) < 0.7
        fast, slow = compiled.step(velocities, wants), plain.step(velocities, wants)
        for field in OUTCOME_FIELDS:
            assert np.array_equal(getattr(fast, field), getattr(slow, field)), (field, step)
        for field in GEOMETRY_FIELDS:
            assert np.array_equal(getattr(compiled, field), getattr(plain, field)), (field, step)
        conflicts += [slow.collisions.sum(), slow.loops.sum(), slow.breaks.sum()]
    assert (conflicts > 0).all(), f"the scenes must exercise every conflict rule: {conflicts}"


def test_compiled_settling_is_the_numpy_settling():
    """Slots near the modules (some covered, some that would split the structure): the same
    modules settle, and the geometry after it is the same."""
    rng = np.random.default_rng(4)
    num_modules = 12
    refused = accepted = 0
    for _ in range(30):
        compiled, plain = _twin_worlds(6, num_modules, rng)
        slots = compiled.positions + rng.normal(scale=0.6, size=compiled.positions.shape)
        arrivals = rng.random((6, num_modules)) < 0.5
        fast, slow = compiled.settle(arrivals, slots), plain.settle(arrivals, slots)
        assert np.array_equal(fast, slow)
        for field in GEOMETRY_FIELDS:
            assert np.array_equal(getattr(compiled, field), getattr(plain, field)), field
        accepted += int(slow.sum())
        refused += int((arrivals & ~slow).sum())
    assert accepted > 20 and refused > 20


def _sharing_problems():
    """Batches of square cost matrices with free masks: continuous costs, or small integers
    (ties everywhere, the certificates' edge)."""

    def build(batch, size, integers):
        elements = (
            st.integers(0, 3).map(float)
            if integers
            else st.floats(0, 10, allow_nan=False, allow_infinity=False)
        )
        return st.tuples(
            npst.arrays(np.float64, (batch, size, size), elements=elements),
            npst.arrays(bool, (batch, size)),
        )

    return st.tuples(st.integers(1, 4), st.integers(1, 7), st.booleans()).flatmap(
        lambda shape: build(*shape)
    )


@settings(max_examples=200, deadline=None)
@given(problem=_sharing_problems())
def test_compiled_sharing_certificate_is_sharing_is_optimal(problem):
    costs, free = problem
    worlds = np.ones(len(costs), dtype=bool)
    uncertified = kernels.uncertified_sharings(
        np.ascontiguousarray(costs),
        free,
        worlds,
        SHARING_MARGIN,
        SHARING_ROUNDS,
        SHARING_CERTIFICATE_MAX_MODULES,
    )
    expected = free.any(axis=-1) & ~sharing_is_optimal(costs, free)
    assert np.array_equal(uncertified, expected)


def test_compiled_rasters_and_congruence_search_are_the_plain_ones():
    """Rasters of random and lattice shapes (the lattice's cells tie between slots), then
    congruence searches side by side with and without a budget: every result the same."""
    rng = np.random.default_rng(1)
    shapes = [random_configuration(n, rng).positions for n in (3, 12, 24, 48)]
    shapes += [library.shape(name).positions for name in sorted(library.SHAPES)]
    shapes += [slots + rng.uniform(-3, 3, 2) for slots in shapes]
    for slots in shapes:
        fast = metrics._SlotRaster(slots, 1.75, compiled=True)
        slow = metrics._SlotRaster(slots, 1.75)
        assert np.array_equal(fast.cell_nearest, slow.cell_nearest)
        assert np.array_equal(fast.cell_lower, slow.cell_lower)
    for num_modules, budget in ((12, 64), (12, None), (20, 40)):
        pairs = [library.random_pair(num_modules, rng) for _ in range(5)]
        metrics._RASTER_CACHE.clear()
        fast = metrics.congruence_many(pairs, max_refinements=budget, compiled=True)
        metrics._RASTER_CACHE.clear()
        slow = metrics.congruence_many(pairs, max_refinements=budget)
        for a, b in zip(fast, slow, strict=True):
            assert (a.congruence, a.topological_congruence, a.exact) == (
                b.congruence,
                b.topological_congruence,
                b.exact,
            )
            assert np.array_equal(a.rotation, b.rotation)
            assert np.array_equal(a.translation, b.translation)
            assert np.array_equal(a.assignment, b.assignment)


def _same(fast, slow, where):
    if isinstance(fast, dict):
        assert fast.keys() == slow.keys(), where
        for key in fast:
            if key != "world_episode_id":  # drawn from the OS's entropy on purpose
                _same(fast[key], slow[key], f"{where}/{key}")
    elif isinstance(fast, tuple):
        for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
            _same(a, b, f"{where}[{k}]")
    else:
        assert np.array_equal(np.asarray(fast), np.asarray(slow), equal_nan=True), where


@pytest.mark.parametrize(
    "kwargs", [{"pair": "random", "max_steps": 40}, {"num_modules": 9, "max_steps": 30}]
)
def test_compiled_vector_env_is_the_numpy_vector_env(kwargs):
    """Everything a step returns (observations, rewards, ends, infos with the episode
    metrics), the slot assignment and the positions, over several episodes."""
    envs = [
        freeform_reconfig.vector_env(num_worlds=5, compiled=compiled, **kwargs)
        for compiled in (True, False)
    ]
    outputs = [env.reset(seed=3) for env in envs]
    _same(*outputs, "reset")
    rng = np.random.default_rng(0)
    for step in range(100):
        actions = rng.uniform(-1, 1, (envs[0].num_envs, 3)).astype(np.float32)
        fast, slow = (
            env.step(actions) + (env._assignment.copy(), env.world.positions.copy()) for env in envs
        )
        _same(fast, slow, f"step {step}")


# sha256 of random_configuration(n, default_rng(seed)).positions for n in (12, 24), seeds 0-7,
# by the implementation before its loop moved to Python floats (commit 816d1bd)
RANDOM_SHAPES_DIGEST = "1f64579d341085cf3171d954ae6bb9bbdf51256dcc85ad5c8c9e9f7eb420bf7e"


def test_random_configurations_are_the_shapes_they_always_were():
    digest = hashlib.sha256()
    for num_modules in (12, 24):
        for seed in range(8):
            shape = random_configuration(num_modules, np.random.default_rng(seed))
            digest.update(shape.positions.tobytes())
            assert shape == library.Configuration.from_positions(shape.positions)  # valid
            assert shape.bonds == library.Configuration.from_positions(shape.positions).bonds
    assert digest.hexdigest() == RANDOM_SHAPES_DIGEST


def _observation_scenes(rng):
    """Batches of worlds to observe: random shapes after a few random steps (no ties between
    distances), and library shapes on their lattices (ties everywhere: the neighbours whose
    order numpy's sort decides), with random slots, flags and turn-taking state."""
    from freeform_reconfig.observations import TurnTaking

    for num_modules, lattice in ((12, False), (3, False), (12, True)):
        world = BatchedWorld(4, num_modules)
        names = sorted(library.SHAPES)
        for b in range(4):
            if lattice:
                positions = library.shape(names[b % len(names)], num_modules).positions
            else:
                positions = random_configuration(num_modules, rng).positions
            world.set_world(b, positions, np.zeros((num_modules, num_modules), dtype=bool))
        if not lattice:
            for _ in range(3):
                shape = (4, num_modules)
                world.step(rng.uniform(-1, 1, (*shape, 2)), rng.random(shape) < 0.6)
        shape = (4, num_modules)
        slot_offsets = rng.normal(size=(*shape, 2))
        slot_offsets[0, 0] = 0.0  # on its slot: no slot frame
        slot_offsets[1, 0] = -0.0
        turns = TurnTaking(
            requested=rng.random(shape) < 0.5,
            waited=rng.integers(0, 30, shape),
            priority=rng.uniform(-1, 1, shape).astype(np.float32),
        )
        yield (
            world,
            {
                "offsets": world.offsets,
                "distances": world.distances,
                "adjacency": world.adjacency,
                "slot_offsets": slot_offsets,
                "done": rng.random(shape) < 0.3,
                "moved": rng.random(shape) < 0.5,
                "target_bond_share": rng.random(shape),
            },
            turns,
        )


@pytest.mark.parametrize("frame", ["world", "slot"])
@pytest.mark.parametrize("turn_taking", [False, True])
def test_compiled_observations_are_the_numpy_observations_bit_for_bit(frame, turn_taking):
    """Every entry, to the bit (the sign of zeros included), for sensing radii that see
    nothing, some and everything, and for neighbour counts below, at and above N - 1; the
    same for one world without a leading axis (the parallel env's call)."""
    from freeform_reconfig.observations import TurnTaking, observe

    rng = np.random.default_rng(7)
    tied = 0
    for world, state, turns in _observation_scenes(rng):
        for radius, neighbours in ((0.5, 6), (2.5, 2), (2.5, 6), (50.0, 20)):
            arguments = {
                **state,
                "sensing_radius": radius,
                "max_neighbours": neighbours,
                "turn_taking": turns if turn_taking else None,
                "frame": frame,
            }
            plain = observe(**arguments)
            assert observe(**arguments, compiled=True).tobytes() == plain.tobytes()
            single = {**arguments, **{key: value[0] for key, value in state.items()}}
            if turn_taking:
                single["turn_taking"] = TurnTaking(
                    turns.requested[0], turns.waited[0], turns.priority[0]
                )
            assert observe(**single, compiled=True).tobytes() == observe(**single).tobytes()
            k = min(neighbours, world.num_modules - 1)
            nearest = np.empty((*world.distances.shape[:2], k), dtype=np.int64)
            tied += int(kernels.nearest_modules(world.distances, radius, nearest).sum())
    assert tied > 0, "some rows must have tied distances for numpy to order"


def _random_motions(count, rng):
    angles = rng.uniform(-np.pi, np.pi, count)
    return metrics._rotations(angles), rng.uniform(-3, 3, (count, 2))


def test_compiled_hypothesis_bounds_are_the_numpy_bounds():
    """The third bound of the pair hypotheses, count by count: random motions and pairs
    (gaps below and above two tolerances), lenses of every kind, modules inside and outside
    the raster."""
    rng = np.random.default_rng(11)
    tolerance = metrics.CONGRUENCE_TOLERANCE
    for num_modules in (3, 12, 24):
        slots = random_configuration(num_modules, rng).positions
        points = random_configuration(num_modules, rng).positions
        raster = metrics._SlotRaster(slots, metrics.REFINE_CAPS[0] * tolerance + 1.0)
        count = 500
        rotations, translations = _random_motions(count, rng)
        first = rng.integers(num_modules, size=count)
        second = (first + rng.integers(1, num_modules, size=count)) % num_modules
        module_mid = (points[first] + points[second]) / 2
        gap = np.linalg.norm(points[second] - points[first], axis=1)
        gap[:50] = rng.uniform(0, 2 * tolerance, 50)  # pairs too short to fix a rotation
        lens = rng.random((count, num_modules)) < 0.7
        radius = metrics._pair_radius(
            gap[:, None], np.linalg.norm(points[None] - module_mid[:, None], axis=2), tolerance
        )
        near = lens & (
            raster.lower_distance(metrics._inverse_apply(rotations, translations, points)) <= radius
        )
        near[np.arange(count), first] = near[np.arange(count), second] = True
        counts = np.empty(count, dtype=np.int64)
        kernels.hypothesis_bounds(
            rotations,
            translations,
            points,
            module_mid,
            gap,
            lens,
            first,
            second,
            tolerance,
            metrics.EPSILON,
            raster.origin,
            raster.shape,
            metrics.RASTER_CELL,
            raster.cell_lower,
            float(raster.margin),
            counts,
        )
        assert np.array_equal(counts, near.sum(axis=1))
        assert 0 < counts.min() < counts.max(), "the scenes must bound some hypotheses apart"


@pytest.mark.parametrize("num_modules", [3, 12, 40])
def test_compiled_minimax_reweighting_is_the_numpy_reweighting(num_modules):
    """The minimax passes' weights times residuals, normalised per row, bit for bit: rows of
    one search (one set of modules) and of several, zero weights and zero rows included."""
    rng = np.random.default_rng(12)
    rows = 64
    for searches in (1, 5):
        points = rng.normal(scale=4, size=(searches, num_modules, 2))
        point_row = rng.integers(searches, size=rows) if searches > 1 else np.zeros(rows, int)
        rotations, translations = _random_motions(rows, rng)
        source = rng.normal(scale=4, size=(rows, num_modules, 2))
        weights = rng.random((rows, num_modules)) * (rng.random((rows, num_modules)) < 0.6)
        weights[0] = 0.0
        motion_points = points[point_row]
        residual = metrics._inverse_apply(rotations, translations, motion_points) - source
        expected = weights * np.sqrt(
            residual[..., 0] * residual[..., 0] + residual[..., 1] * residual[..., 1]
        )
        expected /= np.maximum(np.add.reduce(expected, 1, keepdims=True), metrics.EPSILON)
        kernels.minimax_reweight(
            rotations, translations, points, point_row, source, weights, metrics.EPSILON
        )
        assert weights.tobytes() == expected.tobytes()


def test_compiled_action_check_is_the_numpy_check():
    """Clipped and capped as np.clip then the division by max(norm, 1), to the bit (values
    far out of range, on the bounds, signed zeros); a value that is not finite is found, first
    slot first, and leaves the actions as they were."""
    rng = np.random.default_rng(13)
    actions = rng.normal(scale=2.0, size=(500, 3))
    actions[:10] = [[1.0, 0.0, -1.0], [-0.0, -0.0, 0.0], [0.6, 0.8, 1.0]] + [[3.0, -4.0, 5.0]] * 7
    expected = np.clip(actions, -1.0, 1.0)
    norms = np.sqrt(expected[:, 0] * expected[:, 0] + expected[:, 1] * expected[:, 1])
    expected[:, :2] /= np.maximum(norms, 1.0)[:, None]
    clipped = actions.copy()
    assert kernels.clip_actions(clipped) == -1
    assert clipped.tobytes() == expected.tobytes()
    for fault in (np.nan, np.inf, -np.inf):
        faulty = actions.copy()
        faulty[[7, 300], [2, 0]] = fault
        before = faulty.copy()
        assert kernels.clip_actions(faulty) == 7
        assert faulty.tobytes() == before.tobytes()


def test_compiled_growth_is_the_python_growth():
    """Random shapes grown by the kernel and by the Python loop from generators in the same
    state: the same positions to the bit, and the generators left in the same state (the
    next draw, and the next shape, are the same too), for every size up to 30."""
    for num_modules in range(1, 31):
        for seed in range(3):
            fast, slow = np.random.default_rng(seed), np.random.default_rng(seed)
            for _ in range(2):
                grown = random_configuration(num_modules, fast)
                plain = random_configuration(num_modules, slow, compiled=False)
                assert grown.positions.tobytes() == plain.positions.tobytes()
                assert grown.bonds == plain.bonds
            assert fast.bit_generator.state == slow.bit_generator.state
            assert fast.random() == slow.random()


def test_random_shapes_bonds_are_those_of_their_bond_matrix():
    """The bonds of a grown shape, found from the condensed distances, are ``bonds_of`` its
    bond matrix: shapes of every size up to 30, and lattice shapes (many exact contacts)."""
    from freeform_reconfig.configuration import bond_matrix, bonds_of

    rng = np.random.default_rng(14)
    shapes = [random_configuration(n, rng).positions for n in range(1, 31) for _ in range(3)]
    shapes += [library.shape(name).positions for name in sorted(library.SHAPES)]
    for positions in shapes:
        assert library._touching_pairs(positions) == bonds_of(bond_matrix(positions))
