"""PettingZoo's and RLlib's own checkers, the registries, and same-seed determinism."""

import functools

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, render_test

import freeform_reconfig

PAIRS_UNDER_TEST = ["line_to_hook", "line_to_L", "blob_to_line"]


@pytest.mark.parametrize("pair", PAIRS_UNDER_TEST)
def test_parallel_api(pair):
    parallel_api_test(freeform_reconfig.parallel_env(pair=pair, max_steps=60), num_cycles=200)


def test_parallel_api_with_random_pairs_of_other_sizes():
    parallel_api_test(freeform_reconfig.parallel_env(num_modules=7, max_steps=40), num_cycles=100)


def test_parallel_api_and_seeding_with_the_observation_options():
    make = functools.partial(
        freeform_reconfig.parallel_env,
        pair=PAIRS_UNDER_TEST,
        turn_taking_observations=True,
        schedule_observation=True,
        observation_frame="slot",
    )
    parallel_api_test(make(max_steps=60), num_cycles=100)
    parallel_seed_test(make, 60)


def test_aec_api():
    api_test(freeform_reconfig.env(max_steps=30), num_cycles=60)


def test_parallel_seed():
    parallel_seed_test(functools.partial(freeform_reconfig.parallel_env, pair=PAIRS_UNDER_TEST), 60)


def test_render_modes():
    render_test(functools.partial(freeform_reconfig.env, max_steps=5))


def test_pettingzoo_registry_builds_both_faces():
    parallel = pettingzoo.make("parallel", freeform_reconfig.ENV_NAME, num_modules=24)
    parallel.reset(seed=0)
    assert len(parallel.agents) == 24
    aec = pettingzoo.make("aec", freeform_reconfig.ENV_NAME, num_modules=12)
    aec.reset(seed=0)
    assert len(aec.agents) == 12


def test_rllib_checker_accepts_the_registered_env():
    from ray.rllib.utils.pre_checks.env import check_multiagent_environments
    from ray.tune.registry import ENV_CREATOR, _global_registry

    import rllib_altruism

    creator = _global_registry.get(ENV_CREATOR, rllib_altruism.ENV_NAME)
    env = creator({"pair": "line_to_L", "max_steps": 20})
    check_multiagent_environments(env)
    observations, _ = env.reset(seed=1)
    assert set(observations) == set(env.possible_agents)
    # run to the end: "__all__" must flip exactly when the episode ends
    for step in range(20):
        actions = {agent: env.action_spaces[agent].sample() for agent in env.agents}
        _, _, terminateds, truncateds, _ = env.step(actions)
        ended = terminateds["__all__"] or truncateds["__all__"]
        assert ended == (not env.agents), f"__all__ out of step with agents at step {step}"
        if ended:
            break
    assert ended


def _rollout(seed: int, steps: int, **kwargs):
    env = freeform_reconfig.parallel_env(**kwargs)
    observations, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = []
    for _ in range(steps):
        if not env.agents:
            observations, _ = env.reset()
        actions = {agent: rng.uniform(-1, 1, 3) for agent in env.agents}
        observations, rewards, *_ = env.step(actions)
        trace.append((env.world.positions.copy(), np.array(list(rewards.values()))))
    return trace


@pytest.mark.parametrize("kwargs", [{"pair": "zigzag_to_line"}, {"num_modules": 16}])
def test_two_envs_with_one_seed_agree_step_by_step(kwargs):
    first, second = _rollout(3, 150, **kwargs), _rollout(3, 150, **kwargs)
    for step, ((pos_a, rew_a), (pos_b, rew_b)) in enumerate(zip(first, second, strict=True)):
        assert np.array_equal(pos_a, pos_b), f"positions differ at step {step}"
        assert np.array_equal(rew_a, rew_b), f"rewards differ at step {step}"


def test_different_seeds_give_different_random_pairs():
    first, second = _rollout(1, 1, num_modules=16), _rollout(2, 1, num_modules=16)
    assert not np.array_equal(first[0][0], second[0][0])


def test_spaces_do_not_depend_on_the_number_of_modules():
    small = freeform_reconfig.parallel_env(num_modules=12)
    large = freeform_reconfig.parallel_env(num_modules=24)
    assert small.observation_space("module_0") == large.observation_space("module_0")
    assert small.action_space("module_0") == large.action_space("module_0")


def test_the_retired_v0_name_refuses_naming_v1():
    import pettingzoo

    with pytest.raises(
        ValueError, match=r"FreeformReconfig-v0: version 0 .* 'FreeformReconfig-v1'"
    ):
        pettingzoo.make("parallel", "FreeformReconfig-v0")
    assert freeform_reconfig.FreeformReconfigEnv.metadata["name"] == "freeform_reconfig_v1"
