"""Another project's view: plain RLlib PPO on the env registered by ``import rllib_altruism``."""

import subprocess
import sys

import numpy as np
import pytest
from ray.rllib.algorithms.ppo import PPOConfig

import rllib_altruism


def test_plain_ppo_trains_on_the_registered_env_by_name(ray_session):
    config = (
        PPOConfig()
        .environment(rllib_altruism.ENV_NAME, env_config={"pair": "line_to_arch", "max_steps": 20})
        .env_runners(num_env_runners=0)
        .training(train_batch_size=240, minibatch_size=120, num_epochs=1)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *a, **k: "shared")
    )
    algorithm = config.build_algo()
    try:
        result = algorithm.train()
    finally:
        algorithm.stop()
    sampled = result["env_runners"]["num_agent_steps_sampled_lifetime"]
    total = sum(sampled.values()) if isinstance(sampled, dict) else sampled
    assert total >= 240
    assert np.isfinite(result["env_runners"]["episode_return_mean"])


def test_the_registered_creator_gives_the_vector_env_for_a_number_of_slots():
    from gymnasium.vector import VectorEnv

    env_config = {"num_modules": 4, "max_steps": 20}
    assert isinstance(
        rllib_altruism.make_env(env_config), rllib_altruism.FreeformReconfigMultiAgentEnv
    )
    # what RLlib's SingleAgentEnvRunner asks a vector entry point for: num_envs slots
    vector = rllib_altruism.make_env(env_config | {"num_envs": 12})
    assert isinstance(vector, VectorEnv)
    assert (vector.num_worlds, vector.num_envs) == (3, 12)
    with pytest.raises(ValueError, match="multiple of num_modules"):
        rllib_altruism.make_env(env_config | {"num_envs": 6})


def test_plain_ppo_samples_the_vector_env_with_rllibs_own_runner(ray_session):
    # RLlib's stock SingleAgentEnvRunner: there num_envs_per_env_runner counts slots
    config = (
        PPOConfig()
        .environment(rllib_altruism.ENV_NAME, env_config={"num_modules": 4, "max_steps": 20})
        .env_runners(
            num_env_runners=0,
            num_envs_per_env_runner=8,
            gym_env_vectorize_mode="vector_entry_point",
        )
        .training(train_batch_size=160, minibatch_size=80, num_epochs=1)
    )
    algorithm = config.build_algo()
    try:
        result = algorithm.train()
        assert algorithm.env_runner.env.unwrapped.num_worlds == 2
    finally:
        algorithm.stop()
    assert result["env_runners"]["num_env_steps_sampled"] >= 160


def test_slot_infos_are_gymnasiums_dict_info_to_list_in_python_values():
    from gymnasium.wrappers.vector import DictInfoToList

    import freeform_reconfig
    from rllib_altruism.env import SlotInfoList

    def vector():
        return freeform_reconfig.vector_env(num_worlds=2, num_modules=4, max_steps=3)

    reference, lean = DictInfoToList(vector()), SlotInfoList(vector())
    steps = [(reference.reset(seed=1)[1], lean.reset(seed=1)[1])]
    rng = np.random.default_rng(0)
    for _ in range(4):  # the third step ends both worlds: episode_metrics on every slot
        actions = rng.uniform(-1, 1, (8, 3))
        steps.append((reference.step(actions)[4], lean.step(actions)[4]))
    assert "episode_metrics" in steps[3][1][0]

    def check(expected, got):
        assert expected.keys() == got.keys()
        for key, value in expected.items():
            if isinstance(value, dict):
                check(value, got[key])
            elif key == "world_episode_id":  # drawn unseeded by each env: only its form
                assert isinstance(got[key], int)
            else:
                np.testing.assert_allclose(got[key], value, err_msg=key)
                assert not isinstance(got[key], np.generic), f"{key} is a numpy scalar"

    for expected_slots, got_slots in steps:
        for expected, got in zip(expected_slots, got_slots, strict=True):
            check(expected, got)


BUILD_A_PPO_MODULE = """
import gymnasium as gym
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
DefaultPPOTorchRLModule(
    observation_space=gym.spaces.Box(-1, 1, (3,)),
    action_space=gym.spaces.Box(-1, 1, (2,)),
    model_config={"fcnet_hiddens": [8]},
)
"""


@pytest.mark.parametrize("import_package", [False, True])
def test_rllibs_own_module_config_notice_is_kept_off_the_terminal(import_package):
    # RLlib logs it for every RLModule it builds; importing our package filters that one line.
    script = ("import rllib_altruism\n" if import_package else "") + BUILD_A_PPO_MODULE
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    shown = "RLModule(config=[RLModuleConfig object])" in run.stdout + run.stderr
    assert shown != import_package
