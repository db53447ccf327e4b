"""Another project's view: plain RLlib PPO on the env registered by ``import rllib_altruism``."""

import numpy as np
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
