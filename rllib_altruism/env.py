"""The simulator as an RLlib ``MultiAgentEnv``, registered as ``"FreeformReconfig-v0"``.

RLlib's own ``ParallelPettingZooEnv`` keeps a stale ``agents`` list and renders with a mode
argument PettingZoo no longer takes, so this thin adapter forwards the parallel env directly.
``env_config`` holds the keyword arguments of :func:`freeform_reconfig.parallel_env`.
"""

from __future__ import annotations

import gymnasium as gym
from ray.rllib.env.multi_agent_env import MultiAgentEnv

import freeform_reconfig

ENV_NAME = freeform_reconfig.ENV_NAME


class FreeformReconfigMultiAgentEnv(MultiAgentEnv):
    def __init__(self, config: dict | None = None):
        super().__init__()
        self.par_env = freeform_reconfig.parallel_env(**dict(config or {}))
        self.possible_agents = list(self.par_env.possible_agents)
        self.agents = []
        self.observation_spaces = {
            a: self.par_env.observation_space(a) for a in self.possible_agents
        }
        self.action_spaces = {a: self.par_env.action_space(a) for a in self.possible_agents}
        self.observation_space = gym.spaces.Dict(self.observation_spaces)
        self.action_space = gym.spaces.Dict(self.action_spaces)
        self.render_mode = self.par_env.render_mode

    def reset(self, *, seed=None, options=None):
        observations, infos = self.par_env.reset(seed=seed, options=options)
        self.agents = list(self.par_env.agents)
        return observations, infos

    def step(self, action_dict):
        observations, rewards, terminateds, truncateds, infos = self.par_env.step(action_dict)
        self.agents = list(self.par_env.agents)
        # all robots stay until the episode ends, so "__all__" is any agent's flag
        terminateds["__all__"] = all(terminateds.values())
        truncateds["__all__"] = all(truncateds.values()) and not terminateds["__all__"]
        return observations, rewards, terminateds, truncateds, infos

    def render(self):
        return self.par_env.render()

    def close(self):
        self.par_env.close()


def make_env(config) -> FreeformReconfigMultiAgentEnv:
    return FreeformReconfigMultiAgentEnv(dict(config or {}))
