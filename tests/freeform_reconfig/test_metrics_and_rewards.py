"""Reward eq. (1) and the episode metrics on hand-computed cases (congruence itself:
test_congruence.py)."""

import json
import re

import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig.env import CONFLICT_KINDS
from freeform_reconfig.policies import (
    RandomPolicy,
    greedy_policy,
    hold_still_policy,
    scripted_policy,
)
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
        neighbours = np.flatnonzero(env.last_step_neighbours[int(agent[7:])])
        expected = values[neighbours].mean() if len(neighbours) else 0.0
        assert info["mean_field_reward"] == pytest.approx(expected), agent
        assert set(info["neighbours"]) <= set(neighbours)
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


def _pairs_file(tmp_path, start, target):
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps({"pairs": {"scene": {"start": start, "target": target}}}))
    return str(path)


def test_a_broken_off_neighbour_still_counts_in_the_mean_field(tmp_path):
    # the line 0-1-2-3 into a vertical line: only module 1 starts on its slot; module 2 rolls
    # up around 1 and cuts module 3 off
    line, vertical = [[0, 0], [1, 0], [2, 0], [3, 0]], [[0, 0], [0, 1], [0, 2], [0, 3]]
    env = freeform_reconfig.parallel_env(
        num_modules=4, pairs_file=_pairs_file(tmp_path, line, vertical), reassign_slots=False
    )
    env.reset(seed=0)
    assert env.done_mask.tolist() == [False, True, False, False]
    actions = {agent: np.array([0.0, 0.0, -1.0]) for agent in env.possible_agents}
    actions["module_2"] = np.array([-0.6, 0.8, 1.0])
    for _ in range(5):
        _, rewards, _, _, infos = env.step(actions)
        if infos["module_2"]["conflicts"]["break"]:
            break
    else:
        pytest.fail("module 2 never broke away from module 3")
    assert infos["module_2"]["neighbours"] == (1,), "no longer bonded to 3 after the step"
    assert env.last_step_neighbours[2, 3] and env.last_step_neighbours[3, 2]
    expected = (rewards["module_1"] + rewards["module_3"]) / 2
    assert infos["module_2"]["mean_field_reward"] == pytest.approx(expected)
    # and module 3, cut off alone, still sees the one that cut it off
    assert infos["module_3"]["neighbours"] == ()
    assert infos["module_3"]["mean_field_reward"] == pytest.approx(rewards["module_2"])


def test_the_mean_field_averages_over_the_step_neighbourhood():
    env = freeform_reconfig.parallel_env(pair="zigzag_to_line")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        bonded_before = env.world.adjacency.copy()
        actions = {a: rng.uniform(-1, 1, 3) for a in env.possible_agents}
        _, rewards, _, _, infos = env.step(actions)
        values = np.array([rewards[a] for a in env.possible_agents])
        neighbourhood = env.last_step_neighbours
        assert (neighbourhood >= (bonded_before | env.world.adjacency)).all()
        for i, agent in enumerate(env.possible_agents):
            members = np.flatnonzero(neighbourhood[i])
            expected = values[members].mean() if len(members) else 0.0
            assert infos[agent]["mean_field_reward"] == pytest.approx(expected), agent
            assert set(infos[agent]["neighbours"]) == set(np.flatnonzero(env.world.adjacency[i]))


def test_conflict_penalty_charges_the_culprit_per_conflict_and_kind():
    costs = {"collision": 0.1, "loop": 0.2, "break": 0.5}
    plain = freeform_reconfig.parallel_env(pair="blob_to_line")
    charged = freeform_reconfig.parallel_env(pair="blob_to_line", conflict_penalty=costs)
    plain.reset(seed=1)
    charged.reset(seed=1)
    rng = np.random.default_rng(1)
    seen = np.zeros(3)
    while plain.agents:
        actions = {a: rng.uniform(-1, 1, 3) for a in plain.possible_agents}
        _, plain_rewards, _, _, infos = plain.step(actions)
        _, charged_rewards, _, _, _ = charged.step(actions)
        for agent, info in infos.items():
            counts = np.array([info["conflicts"][kind] for kind in CONFLICT_KINDS])
            seen += counts
            charge = counts @ np.array([costs[kind] for kind in CONFLICT_KINDS])
            assert charged_rewards[agent] == pytest.approx(plain_rewards[agent] - charge)
    assert (seen > 0).all(), f"the episode must hold every kind of conflict: {seen}"


@pytest.mark.parametrize(
    ("penalty", "message"),
    [
        ({"crash": 1.0}, "unknown conflict kind"),
        (-0.1, "conflict_penalty must be a finite number >= 0"),
        ({"break": float("nan")}, "conflict_penalty['break'] must be a finite number"),
        ({"loop": 1e7}, "conflict_penalty['loop'] must be at most"),
    ],
)
def test_a_bad_conflict_penalty_is_refused_by_name(penalty, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        freeform_reconfig.parallel_env(conflict_penalty=penalty)


def test_success_is_termination_and_time_is_the_episode_length():
    cases = [("line_to_hook", scripted_policy, 200), ("line_to_T", hold_still_policy, 30)]
    for pair, policy, steps in cases:
        env = freeform_reconfig.parallel_env(pair=pair, max_steps=steps)
        observations, _ = env.reset(seed=0)
        while env.agents:
            observations, _, terminations, truncations, infos = env.step(policy(observations))
        metrics = infos["module_0"]["episode_metrics"]
        terminated = terminations["module_0"]
        assert metrics["success"] == float(terminated), pair
        assert metrics["reconfiguration_time"] == env.steps
        if terminated:
            assert env.done_mask.all() and metrics["congruence"] == 1.0
        else:
            assert truncations["module_0"] and env.steps == steps


def test_avoidance_metrics_match_hand_counts():
    env = freeform_reconfig.parallel_env(pair="zigzag_to_line", max_steps=60)
    env.reset(seed=2)
    policy = RandomPolicy(4)
    observations, _ = env.reset(seed=2)
    attempts, travelled, open_steps = np.zeros(12), np.zeros(12), np.zeros(12)
    counts = np.zeros((12, 3))
    last_roll = 0
    while env.agents:
        actions = policy(observations)
        done_before, before = env.done_mask.copy(), env.world.positions.copy()
        observations, _, _, _, infos = env.step(actions)
        if env.last_moved.any():
            last_roll = env.steps
        asked = np.array([actions[a][2] > 0 for a in env.possible_agents])
        attempts += asked & ~done_before
        open_steps += ~done_before
        travelled += np.linalg.norm(env.world.positions - before, axis=1)
        counts += [[infos[a]["conflicts"][k] for k in CONFLICT_KINDS] for a in env.possible_agents]
    metrics = infos["module_0"]["episode_metrics"]
    moved = travelled > 0
    assert metrics["attempts"] == attempts.sum()
    assert metrics["go_request_rate"] == pytest.approx(attempts.sum() / open_steps.sum())
    assert 0 < metrics["go_request_rate"] < 1  # random play both asks and holds
    assert metrics["frozen_tail"] == pytest.approx((env.steps - last_roll) / env.steps)
    assert metrics["diameters_travelled"] == pytest.approx(travelled.sum())
    assert metrics["conflicts_per_attempt"] == pytest.approx(counts.sum() / attempts.sum())
    assert metrics["conflicts_per_diameter"] == pytest.approx(counts.sum() / travelled.sum())
    assert metrics["moved_conflict_rate"] == pytest.approx((counts.sum(1) > 0)[moved].mean())
    for k, kind in enumerate(CONFLICT_KINDS):
        assert metrics[f"{kind}_count"] == counts[:, k].sum()
        assert metrics[f"{kind}_rate"] == pytest.approx((counts[:, k] > 0).mean())
        assert metrics[f"{kind}_per_attempt"] == pytest.approx(counts[:, k].sum() / attempts.sum())
        assert metrics[f"{kind}_per_diameter"] == pytest.approx(
            counts[:, k].sum() / travelled.sum()
        )
        assert metrics[f"moved_{kind}_rate"] == pytest.approx((counts[:, k] > 0)[moved].mean())
    assert counts.sum() > 0 and moved.any()


def _form_the_shape_off_its_slots(env, shift):
    """Put the modules off their slots on ``line_to_L``'s column 0.28 to the side: the shape
    (bonds included) stands within congruence's tolerance, yet none of them can settle."""
    slots = env.target_configuration().positions
    column = np.flatnonzero(~env.done_mask)
    env.world.positions[column] = slots[column] + shift
    env.world._update_geometry()
    for module in column:
        env.world.bodies[module].position = tuple(env.world.positions[module])
    env._refresh_geometry()
    return column


def test_a_shape_formed_off_its_slots_ends_the_episode_as_a_success():
    env = freeform_reconfig.parallel_env(pair="line_to_L")
    env.reset(seed=0)
    column = _form_the_shape_off_its_slots(env, [0.28, 0.0])
    assert (env._slot_distance[column] > env.slot_tolerance).all(), "none can settle"
    hold = {agent: np.array([0.0, 0.0, -1.0]) for agent in env.possible_agents}
    _, _, terminations, truncations, infos = env.step(hold)
    metrics = infos["module_0"]["episode_metrics"]
    assert terminations["module_0"] and not truncations["module_0"]
    assert metrics["success"] == 1.0 and metrics["reconfiguration_time"] == 1
    assert metrics["congruence"] == metrics["topological_congruence"] == 1.0


def test_a_shape_short_of_its_bonds_goes_on():
    env = freeform_reconfig.parallel_env(pair="line_to_L", max_steps=3)
    env.reset(seed=0)
    _form_the_shape_off_its_slots(env, [0.0, 0.3])  # the column lifted off the line: no bond
    hold = {agent: np.array([0.0, 0.0, -1.0]) for agent in env.possible_agents}
    _, _, terminations, _, _ = env.step(hold)
    assert not terminations["module_0"]


@pytest.mark.parametrize(("policy", "rate"), [(greedy_policy, 1.0), (hold_still_policy, 0.0)])
def test_the_go_request_rate_is_one_for_always_going_and_zero_for_holding(policy, rate):
    env = freeform_reconfig.parallel_env(pair="line_to_U", max_steps=30)
    observations, _ = env.reset(seed=0)
    while env.agents:
        observations, _, _, _, infos = env.step(policy(observations))
    assert infos["module_0"]["episode_metrics"]["go_request_rate"] == rate


def test_the_frozen_tail_counts_the_steps_after_the_last_roll():
    """Hold still: nothing ever rolls, the whole episode is frozen (1). Greedy on line_to_U
    goes for a while and then stands still for good: the share of steps after its last roll,
    counted by hand (the deterministic stall the metric is there to show)."""
    env = freeform_reconfig.parallel_env(pair="line_to_U", max_steps=40)
    observations, _ = env.reset(seed=0)
    while env.agents:
        observations, _, _, _, infos = env.step(hold_still_policy(observations))
    assert infos["module_0"]["episode_metrics"]["frozen_tail"] == 1.0
    observations, _ = env.reset(seed=0)
    rolled_at = []
    while env.agents:
        observations, _, _, _, infos = env.step(greedy_policy(observations))
        if env.last_moved.any():
            rolled_at.append(env.steps)
    assert rolled_at, "greedy rolls at first"
    expected = (env.steps - rolled_at[-1]) / env.steps
    assert 0 < expected < 1
    assert infos["module_0"]["episode_metrics"]["frozen_tail"] == pytest.approx(expected)
