"""Reward eq. (1) and the episode metrics on hand-computed cases (congruence itself:
test_congruence.py)."""

import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig.rewards import (
    RewardCoefficients,
    mean_field_rewards,
    module_rewards,
    target_bond_share,
)
from freeform_reconfig.world import MAX_STEP_DISTANCE


def test_reward_eq_1_by_hand():
    coefficients = RewardCoefficients(topology=2.0, geometry=0.5, time=0.1)
    rewards = module_rewards(
        coefficients,
        slot_distance_before=np.array([1.0, 1.0, 2.0]),
        slot_distance_after=np.array([0.9, 1.0, 2.1]),
        bond_share_before=np.array([0.5, 0.0, 1.0]),
        bond_share_after=np.array([1.0, 0.0, 0.5]),
    )
    step = MAX_STEP_DISTANCE
    expected = [
        2.0 * 0.5 + 0.5 * (0.1 / step) - 0.1,
        -0.1,
        2.0 * -0.5 + 0.5 * (-0.1 / step) - 0.1,
    ]
    assert rewards == pytest.approx(expected)


def test_target_bond_share_counts_held_target_bonds():
    adjacency = np.array([[0, 1, 1], [1, 0, 0], [1, 0, 0]], dtype=bool)
    target = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)
    assert target_bond_share(adjacency, target).tolist() == [1.0, 0.5, 0.0]
    assert target_bond_share(adjacency, np.zeros_like(target)).tolist() == [1.0, 1.0, 1.0]


def test_mean_field_reward_is_the_neighbours_mean_and_zero_alone():
    rewards = np.array([1.0, 2.0, 4.0, 8.0])
    neighbours = np.array([[0, 1, 1, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=bool)
    assert mean_field_rewards(rewards, neighbours).tolist() == [3.0, 1.0, 1.0, 0.0]


def test_env_infos_carry_the_learning_signals():
    env = freeform_reconfig.parallel_env(pair="line_to_hook", neighbour_radius=1.5)
    env.reset(seed=0)
    # the leaf rolls up toward its slot; everyone else holds still
    actions = {agent: np.zeros(3) for agent in env.agents}
    actions["module_11"] = np.array([-1.0, 1.0, 1.0])
    _, rewards, _, _, infos = env.step(actions)
    values = np.array([rewards[a] for a in env.possible_agents])
    assert infos["module_0"]["global_reward"] == pytest.approx(values.mean())
    for agent, info in infos.items():
        neighbours = info["neighbours"]
        expected = values[list(neighbours)].mean() if neighbours else 0.0
        assert info["mean_field_reward"] == pytest.approx(expected), agent
        assert int(agent.split("_")[1]) not in neighbours
        assert info["conflicts"] == {"collision": 0, "loop": 0, "break": 0}
    assert rewards["module_11"] > 0 > rewards["module_5"], "the mover gained, the idle paid c_t"
    assert rewards["module_5"] == pytest.approx(-env.coefficients.time)


def test_scripted_policy_solves_the_easiest_pair_and_metrics_say_so():
    from freeform_reconfig.policies import scripted_policy

    env = freeform_reconfig.parallel_env(pair="line_to_hook")
    observations, _ = env.reset(seed=0)
    while env.agents:
        observations, _, terminations, _, infos = env.step(scripted_policy(observations))
    metrics = infos["module_0"]["episode_metrics"]
    assert all(terminations.values())
    assert metrics["congruence"] == 1.0 and metrics["success"] == 1.0
    # success is the shape with its bonds: the last arrival settled onto its slot
    assert metrics["topological_congruence"] == 1.0
    assert env.configuration().bonds == env.target_configuration().bonds
    assert metrics["conflict_rate"] == 0.0
    assert metrics["reconfiguration_time"] == env.steps < env.max_steps


def _on_slot_count(points, slots) -> int:
    """Modules within tolerance of a distinct slot, the best one-to-one way (plain reference)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    near = cdist(points, slots) <= freeform_reconfig.metrics.CONGRUENCE_TOLERANCE
    rows, columns = linear_sum_assignment(-near.astype(float))
    return int(near[rows, columns].sum())


@pytest.mark.parametrize("seed", range(6))
def test_the_first_placement_leaves_the_most_modules_on_slots(seed):
    from freeform_reconfig.env import _place_target
    from freeform_reconfig.library import random_pair

    rng = np.random.default_rng(seed)
    start, target = random_pair(int(rng.integers(4, 16)), rng)
    placed, assignment = _place_target(start, target)
    on_slots = np.linalg.norm(start.positions - placed[assignment], axis=1) <= 0.25
    # every translation that lays one module exactly on one slot, counted one-to-one
    best = max(
        _on_slot_count(start.positions, target.positions + p - s)
        for p in start.positions
        for s in target.positions
    )
    assert on_slots.sum() == best
    assert sorted(assignment.tolist()) == list(range(start.num_modules)), "one slot each"


def test_congruence_termination_stops_at_the_threshold():
    env = freeform_reconfig.parallel_env(
        pair="line_to_arch", termination="congruence", congruence_threshold=11 / 12
    )
    observations, _ = env.reset(seed=0)
    actions = {agent: np.zeros(3) for agent in env.agents}
    actions["module_11"] = np.array([-1.0, 1.0, 1.0])
    while env.agents:
        _, _, terminations, truncations, infos = env.step(actions)
    assert all(terminations.values()) and not any(truncations.values())
    assert np.mean(env.done_mask) == pytest.approx(11 / 12)
