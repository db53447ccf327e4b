"""The turn-taking block of the observation (``turn_taking_observations=True``): each entry
against what happened, and the cut-vertex bit against a plain graph computation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

import freeform_reconfig
from freeform_reconfig.observations import (
    NEIGHBOUR_FEATURES,
    OWN_FEATURES,
    TURN_NEIGHBOUR_FEATURES,
    WAIT_SCALE,
    observation_size,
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
