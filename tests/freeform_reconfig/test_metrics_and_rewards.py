"""Congruence, topological congruence and reward eq. (1) on hand-computed cases."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist

import freeform_reconfig
from freeform_reconfig.configuration import MIN_CENTRE_DISTANCE
from freeform_reconfig.library import shape
from freeform_reconfig.metrics import congruence, kabsch
from freeform_reconfig.rewards import (
    RewardCoefficients,
    mean_field_rewards,
    module_rewards,
    target_bond_share,
)
from freeform_reconfig.world import MAX_STEP_DISTANCE


def _rigid(points, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, -s], [s, c]]).T + shift


@pytest.mark.parametrize("name", ["L", "T", "ring", "blob", "zigzag"])
@pytest.mark.parametrize("angle", [0.0, 0.7, 2.5, -1.9])
def test_rotated_translated_relabelled_copy_is_fully_congruent(name, angle):
    target = shape(name)
    order = np.random.default_rng(0).permutation(target.num_modules)
    moved = _rigid(target.positions, angle, [4.2, -7.5])[order]
    result = congruence(moved, target)
    assert result.congruence == 1.0
    assert result.topological_congruence == 1.0
    if name in ("L", "T"):  # no rotational symmetry: the assignment is unique
        assert np.array_equal(result.assignment, order), "module i must map to its own slot"


@pytest.mark.parametrize("displaced", [0, 4, 11])
def test_one_displaced_module_costs_one_twelfth(displaced):
    target = shape("L")
    positions = target.positions.copy()
    positions[displaced] += [0.3, 3.0]  # lifted off the L, clear of every slot
    result = congruence(_rigid(positions, 1.1, [3.3, -2.0]), target)
    assert result.congruence == pytest.approx(11 / 12)


def test_mirror_image_is_not_a_rigid_motion():
    target = shape("L")
    mirrored = target.positions * [-1, 1]
    assert congruence(mirrored, target).congruence < 1.0


def test_topological_congruence_is_the_jaccard_of_bond_sets():
    # a line of three against a triangle: bonds {01, 12} vs {01, 12, 02}
    line = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    triangle = np.array([[0, 0], [1, 0], [0.5, np.sqrt(3) / 2]])
    result = congruence(line, triangle)
    assert result.topological_congruence == pytest.approx(2 / 3)


def test_congruence_rejects_size_mismatch():
    with pytest.raises(ValueError, match="12 modules but target has 11"):
        congruence(shape("L"), shape("L").positions[:11])


def test_kabsch_recovers_a_known_motion():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(6, 2))
    rotation, translation = kabsch(points, _rigid(points, 0.4, [1.0, 2.0]))
    assert np.allclose(rotation, [[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    assert np.allclose(translation, [1.0, 2.0])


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
    assert metrics["conflict_rate"] == 0.0
    assert metrics["reconfiguration_time"] == env.steps < env.max_steps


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


@pytest.mark.parametrize("name", ["L", "T", "U", "ring", "blob", "zigzag", "stairs"])
def test_any_single_misplaced_module_costs_exactly_one_twelfth(name):
    target = shape(name)
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 12:
        positions = target.positions.copy()
        module = rng.integers(12)
        positions[module] += rng.uniform(-5, 5, 2)
        clear_of_slots = np.linalg.norm(target.positions - positions[module], axis=1).min() > 0.6
        if not clear_of_slots or pdist(positions).min() < MIN_CENTRE_DISTANCE:
            continue
        moved = _rigid(positions, rng.uniform(0, 2 * np.pi), rng.uniform(-9, 9, 2))
        assert congruence(moved, target).congruence == pytest.approx(11 / 12), (module, positions)
        checked += 1


def test_a_misplaced_module_beside_the_chain_does_not_shift_the_others():
    # module 11 of the L rests at (7, 1), touching the base: a squared-distance assignment
    # would rather slide the column's modules one slot along than leave slot (8, 3) empty
    target = shape("L")
    positions = target.positions.copy()
    positions[11] = [7.0, 1.0]
    assert congruence(positions, target).congruence == pytest.approx(11 / 12)
