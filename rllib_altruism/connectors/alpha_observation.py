"""An env-to-module piece that appends each robot's altruism factor to its observation.

The shared policy never sees alpha_i by default (nor the robot's id), so a "personalised"
alpha only reweights that robot's rows of one shared gradient: robots cannot act differently
because their altruism differs. CoPO's reference feeds each agent its LCF; this piece does
the same for AltruismPPO (``AltruismPPOConfig.training(alpha_in_observation=True)``, off by
default until the ablation in ``benchmarks/meta_alpha.py`` says otherwise).

On every env-to-module call the piece reads the alpha vector of the RLModule that acts (the
EnvRunner's copy, synced with the weights) and writes ``[obs, alpha_i]`` back into the episode
as its latest observation, so the learner trains on exactly what the policy saw (alpha at the
time of acting, not alpha at training time). The env and its spaces stay as they are; the
RLModule's observation space is the env's with one more entry, in [-1, 1]. Robot ids come
from the agent id (multi-agent path) or the slot's ``module_index`` info (vector path).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.utils.annotations import override

from rllib_altruism.connectors.neighbour_signals import episode_robot_index

# alpha_i lies in (-1, 1): the appended entry's bounds.
ALPHA_OBSERVATION_BOUNDS = (-1.0, 1.0)


def with_alpha_entry(space: gym.Space) -> gym.Space:
    """A robot's observation space (a flat Box) with one more entry for alpha; a Dict of
    them (the multi-agent path) agent by agent."""
    if isinstance(space, gym.spaces.Dict):
        return gym.spaces.Dict({key: with_alpha_entry(sub) for key, sub in space.spaces.items()})
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"alpha_in_observation needs a flat Box observation space, got {space}")
    low, high = ALPHA_OBSERVATION_BOUNDS
    return gym.spaces.Box(
        np.append(space.low, low).astype(space.dtype),
        np.append(space.high, high).astype(space.dtype),
        dtype=space.dtype,
    )


class AppendAlphaToObservation(ConnectorV2):
    """Env-to-module piece: ``obs_i -> [obs_i, alpha_i]`` (see the module docstring)."""

    @override(ConnectorV2)
    def recompute_output_observation_space(
        self, input_observation_space: gym.Space, input_action_space: gym.Space
    ) -> gym.Space:
        return with_alpha_entry(input_observation_space)

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        for sa_episode in self.single_agent_episode_iterator(episodes):
            observation = np.asarray(sa_episode.get_observations(-1))
            space = self._space_of(self.observation_space, sa_episode)
            if observation.shape == space.shape:
                continue  # already carries alpha (this step was processed before)
            alpha = _alpha_of(rl_module, sa_episode)[episode_robot_index(sa_episode)]
            new_observation = np.append(observation, observation.dtype.type(alpha))
            sa_episode.set_observations(at_indices=-1, new_data=new_observation)
            sa_episode.observation_space = space
        return batch

    @staticmethod
    def _space_of(space: gym.Space, sa_episode: Any) -> gym.Space:
        if isinstance(space, gym.spaces.Dict):
            return space[sa_episode.agent_id]
        return space


def _alpha_of(rl_module: Any, sa_episode: Any) -> np.ndarray:
    """The acting RLModule's alpha vector (a MultiRLModule: the episode's module)."""
    if isinstance(rl_module, MultiRLModule):
        module_id = sa_episode.module_id
        if module_id is None or module_id not in rl_module:
            module_id = (
                DEFAULT_MODULE_ID if DEFAULT_MODULE_ID in rl_module else next(iter(rl_module))
            )
        rl_module = rl_module[module_id]
    return rl_module.unwrapped().get_alpha()
