"""rllib_altruism: Altruism PPO and its baselines for self-reconfiguring freeform modules.

Importing the package registers the simulator with Ray Tune's registry as
``"FreeformReconfig-v0"`` (an RLlib ``MultiAgentEnv``), so ``PPOConfig().environment(
"FreeformReconfig-v0", env_config={...})`` works in any project after ``import rllib_altruism``.
"""

from ray.tune.registry import register_env

from .env import ENV_NAME, FreeformReconfigMultiAgentEnv, make_env

register_env(ENV_NAME, make_env)

__all__ = ["ENV_NAME", "FreeformReconfigMultiAgentEnv", "make_env"]
