"""The turn-taking block of the observation (``turn_taking_observations=True``): each entry
against what happened, and the cut-vertex bit against a plain graph computation; and the
schedule entry (``schedule_observation=True``) against its hash."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

import freeform_reconfig
from freeform_reconfig.observations import (
    NEIGHBOUR_FEATURES,
    OWN_FEATURES,
    SCHEDULE_FEATURES,
    TURN_NEIGHBOUR_FEATURES,
    WAIT_SCALE,
    observation_size,
    schedule_numbers,
)

K = 6  # max_neighbours, the default
TURNS = OWN_FEATURES + NEIGHBOUR_FEATURES * K
REQUESTED, WAITED, PRIORITY, CUT = TURNS, TURNS + 1, TURNS + 2, TURNS + 3
NEIGHBOUR_TURNS = TURNS + 4


def make(**kwargs):
    return freeform_reconfig.parallel_env(turn_taking_observations=True, **kwargs)


def as_rows(env, observations):
    return np.stack([observations[a] for a in env.possible_agents])


def plain_cut_vertices(env) -> np.ndarray:
    """Module i is cut if two modules bonded to it lie in different components of the bond
    graph restricted to the K nearest modules within the sensing radius, i removed."""
    world = env.unwrapped.world
    adjacency, distances = world.adjacency, world.distances
    cut = np.zeros(env.num_modules, dtype=bool)
    for i in range(env.num_modules):
        order = np.argsort(distances[i])[:K]
        sensed = [j for j in order if distances[i, j] <= env.sensing_radius]
        bonded = [a for a, j in enumerate(sensed) if adjacency[i, j]]
        _, labels = connected_components(adjacency[np.ix_(sensed, sensed)], directed=False)
        cut[i] = len({labels[a] for a in bonded}) > 1
    return cut


def test_the_option_adds_its_block_and_leaves_the_rest_as_v1():
    plain = freeform_reconfig.parallel_env(pair="line_to_L")
    turns = make(pair="line_to_L")
    assert turns.observation_space("module_0").shape == (observation_size(K, True),)
    assert observation_size(K, True) == observation_size(K) + 4 + TURN_NEIGHBOUR_FEATURES * K
    first, second = plain.reset(seed=5)[0], turns.reset(seed=5)[0]
    rng = np.random.default_rng(0)
    for _ in range(40):
        for agent in plain.possible_agents:
            assert np.array_equal(second[agent][:TURNS], first[agent])
        actions = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in plain.possible_agents}
        first = plain.step(actions)[0]
        second = turns.step(actions)[0]


def test_requests_waits_and_priorities_follow_the_episode():
    env = make(pair="line_to_L")
    rows = as_rows(env, env.reset(seed=1)[0])
    priorities = rows[:, PRIORITY].copy()
    assert np.all(np.abs(priorities) <= 1) and len(set(priorities.tolist())) == env.num_modules
    assert not rows[:, REQUESTED].any() and not rows[:, WAITED].any()
    rng = np.random.default_rng(2)
    waited = np.zeros(env.num_modules)
    for _ in range(30):
        actions = rng.uniform(-1, 1, (env.num_modules, 3)).astype(np.float32)
        done = rows[:, 4] > 0
        rows = as_rows(env, env.step(dict(zip(env.possible_agents, actions, strict=True)))[0])
        asked = (actions[:, 2] > 0) & ~done
        assert np.array_equal(rows[:, REQUESTED] > 0, asked)
        waited = np.where(env.unwrapped.last_moved, 0, waited + 1)
        np.testing.assert_allclose(rows[:, WAITED], np.tanh(waited / WAIT_SCALE), rtol=1e-6)
        assert np.array_equal(rows[:, PRIORITY], priorities), "drawn once per episode"
        # each neighbour's entries are that module's own, in the neighbour block's order
        for i in range(env.num_modules):
            present = rows[i, OWN_FEATURES + 5 : TURNS : NEIGHBOUR_FEATURES] > 0
            their = rows[i, NEIGHBOUR_TURNS:].reshape(K, TURN_NEIGHBOUR_FEATURES)[present]
            order = np.argsort(env.unwrapped.world.distances[i])[: int(present.sum())]
            assert np.array_equal(their[:, 0] > 0, asked[order])
            assert np.array_equal(their[:, 1], priorities[order])
    assert not np.array_equal(as_rows(env, env.reset(seed=9)[0])[:, PRIORITY], priorities)


@pytest.mark.parametrize("pair", ["line_to_L", "blob_to_line", "square_to_blob", "random"])
def test_cut_vertex_bit_is_the_plain_graph_computation(pair):
    env = make(pair=pair, num_modules=12)
    rows = as_rows(env, env.reset(seed=3)[0])
    rng = np.random.default_rng(4)
    seen_cut = seen_uncut = 0
    for _ in range(60):
        expected = plain_cut_vertices(env)
        assert np.array_equal(rows[:, CUT] > 0, expected)
        seen_cut, seen_uncut = seen_cut + expected.sum(), seen_uncut + (~expected).sum()
        actions = rng.uniform(-1, 1, (env.num_modules, 3)).astype(np.float32)
        observations, *_ = env.step(dict(zip(env.possible_agents, actions, strict=True)))
        if not env.agents:
            observations, _ = env.reset()
        rows = as_rows(env, observations)
    assert seen_cut and seen_uncut, "both cases occur"


def test_a_line_s_ends_are_not_cut_and_its_inside_is():
    env = make(pair="line_to_L")
    rows = as_rows(env, env.reset(seed=0)[0])
    line = env.unwrapped.world.positions
    order = np.argsort(line[:, 0] + line[:, 1] * 1e-3)
    assert rows[order[0], CUT] == 0 and rows[order[-1], CUT] == 0
    assert np.all(rows[order[1:-1], CUT] == 1)


def test_the_option_must_be_a_bool():
    with pytest.raises(ValueError, match="turn_taking_observations"):
        freeform_reconfig.parallel_env(turn_taking_observations="yes")


# ---- the schedule entry (schedule_observation) ----


def test_the_schedule_entry_ends_the_vector_and_is_the_hash_of_priority_and_step():
    env = make(pair="line_to_U", schedule_observation=True)
    plain = make(pair="line_to_U")
    assert env.observation_space("module_0").shape == (observation_size(K, True, True),)
    assert observation_size(K, True, True) == observation_size(K, True) + SCHEDULE_FEATURES
    observations, _ = env.reset(seed=4)
    reference, _ = plain.reset(seed=4)
    rng = np.random.default_rng(1)
    for step in range(30):
        priority = env.unwrapped._turns.priority
        expected = schedule_numbers(priority, np.asarray(step))
        rows = as_rows(env, observations)
        assert np.array_equal(rows[:, -1], expected)
        # everything before it is the turn-taking observation as it was
        assert np.array_equal(rows[:, :-1], as_rows(plain, reference))
        actions = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.possible_agents}
        observations = env.step(actions)[0]
        reference = plain.step(actions)[0]


def test_schedule_numbers_are_fixed_unrelated_and_spread_over_the_interval():
    priority = np.random.default_rng(0).uniform(-1, 1, 12).astype(np.float32)
    numbers = np.stack([schedule_numbers(priority, np.asarray(t)) for t in range(500)])
    assert np.array_equal(
        numbers, np.stack([schedule_numbers(priority, np.asarray(t)) for t in range(500)])
    )
    assert numbers.dtype == np.float32 and numbers.min() >= -1.0 and numbers.max() < 1.0
    assert abs(float(np.mean(numbers < 0)) - 0.5) < 0.03  # below 0 half the time, as a coin
    # unrelated across modules and across steps: correlations near 0
    across_modules = np.corrcoef(numbers.T)[np.triu_indices(12, 1)]
    assert np.max(np.abs(across_modules)) < 0.2
    assert abs(np.corrcoef(numbers[:-1].ravel(), numbers[1:].ravel())[0, 1]) < 0.1
    # batched (worlds, modules) with one step count per world, as the vector env asks
    batch = schedule_numbers(np.stack([priority, priority]), np.array([3, 7]))
    assert np.array_equal(batch[0], numbers[3]) and np.array_equal(batch[1], numbers[7])


def test_the_schedule_needs_the_turn_taking_block_and_a_bool():
    with pytest.raises(ValueError, match="schedule_observation needs turn_taking_observations"):
        freeform_reconfig.parallel_env(schedule_observation=True)
    with pytest.raises(ValueError, match="schedule_observation"):
        make(schedule_observation="yes")
