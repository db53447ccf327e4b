"""benchmarks/deterministic_rules.py: each hand-written rule reads what it means to read from a
module's observation (checked against the world's own state) and decides as its docstring
says; the benchmark's JSON reports what it measured."""

import numpy as np
import pytest
from test_readme_figures import _benchmark

import freeform_reconfig
from freeform_reconfig.policies import GO, greedy_policy

rules = _benchmark("deterministic_rules")


def env_after_a_greedy_step(pair="blob_to_line", seed=3, with_actions=False):
    env = freeform_reconfig.parallel_env(pair=pair, max_steps=50, turn_taking_observations=True)
    observations, _ = env.reset(seed=seed)
    actions = greedy_policy(observations)
    observations = env.step(actions)[0]
    return (env, observations, actions) if with_actions else (env, observations)


def test_the_layout_reads_the_envs_priorities_and_requests():
    env, observations, greedy_actions = env_after_a_greedy_step(with_actions=True)
    layout = rules.Layout(env.max_neighbours, env.sensing_radius)
    turns = env.unwrapped._turns
    requested = [layout.requested(obs) for obs in observations.values()]
    assert any(requested) and not all(requested)
    for agent, obs in observations.items():
        index = env.possible_agents.index(agent)
        assert layout.priority(obs) == pytest.approx(turns.priority[index])
        assert layout.requested(obs) == (greedy_actions[agent][2] == GO)


def test_mutex_lets_no_module_go_beside_a_contender_of_higher_priority():
    env, observations = env_after_a_greedy_step()
    policy = rules.rule_policy("mutex", env)
    actions = policy(observations)
    world = env.unwrapped.world
    priority = env.unwrapped._turns.priority
    index = {agent: i for i, agent in enumerate(env.possible_agents)}
    went = [index[a] for a, action in actions.items() if action[2] == GO]
    held = [index[a] for a, action in actions.items() if action[2] != GO]
    assert went and held, "a greedy step leaves contenders: some must yield, some go"
    for i in went:
        in_contact = np.flatnonzero(world.distances[i] <= rules.CONTACT_RANGE)
        rivals = [
            j for j in in_contact if j != i and not env.done_mask[j] and priority[j] > priority[i]
        ]
        assert not rivals, (i, rivals)
    for i in held:
        if env.done_mask[i]:
            continue
        in_contact = np.flatnonzero(world.distances[i] <= rules.CONTACT_RANGE)
        assert any(
            j != i and not env.done_mask[j] and priority[j] > priority[i] for j in in_contact
        )


def test_the_tangent_is_at_right_angles_to_a_bonded_neighbour_and_leans_to_the_slot():
    env, observations = env_after_a_greedy_step()
    rule = rules.rule_policy("tangent", env)
    layout = rule.layout
    for obs in observations.values():
        neighbours = layout.neighbours(obs)
        bonded = neighbours[(neighbours[:, rules.PRESENT] > 0) & (neighbours[:, rules.BONDED] > 0)]
        if obs[2] <= 0 or not len(bonded):
            continue
        direction = rule.direction(obs)
        assert np.linalg.norm(direction) == pytest.approx(1.0)
        assert np.min(np.abs(bonded[:, :2] @ direction)) == pytest.approx(0.0, abs=1e-6)
        assert direction @ obs[:2] >= -1e-6  # of the two senses, the one toward the slot


def test_the_clock_asks_half_of_every_period_with_a_phase_from_the_priority():
    env, observations = env_after_a_greedy_step()
    rule = rules.rule_policy("clock_10", env)
    agent = next(a for a, obs in observations.items() if obs[2] > 0)
    asks = []
    for _ in range(30):
        asks.append(rule(observations)[agent][2] == GO)
    assert sum(asks[:10]) == sum(asks[10:20]) == 5
    assert asks[:10] == asks[10:20] == asks[20:]


def test_a_rule_plays_the_same_episode_twice():
    make = lambda env, _seed: rules.rule_policy("mutex_backoff", env)  # noqa: E731
    first = rules.play("line_to_U", make, episodes=1, seed=7)
    second = rules.play("line_to_U", make, episodes=1, seed=7)
    assert first == second


def test_the_hashed_rule_asks_when_the_envs_schedule_number_is_below_zero():
    env = freeform_reconfig.parallel_env(
        pair="line_to_U", max_steps=50, turn_taking_observations=True, schedule_observation=True
    )
    observations, _ = env.reset(seed=2)
    rule = rules.rule_policy("hashed", env)
    asked = []
    for _ in range(20):
        actions = rule(observations)
        for agent, obs in observations.items():
            if obs[2] > 0:  # off its slot: the rule decides by the schedule the env shows
                assert (actions[agent][2] == GO) == (obs[-1] < 0.0)
                asked.append(actions[agent][2] == GO)
        observations = env.step(actions)[0]
    assert 0.3 < np.mean(asked) < 0.7
