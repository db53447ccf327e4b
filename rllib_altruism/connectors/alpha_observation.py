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

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.utils.annotations import override

from rllib_altruism.connectors.neighbour_signals import episode_robot_index
from rllib_altruism.connectors.observation_entry import (
    AppendEntryToObservation,
    acting_module,
)

# alpha_i lies in (-1, 1): the appended entry's bounds.
ALPHA_OBSERVATION_BOUNDS = (-1.0, 1.0)
# Episodes whose robot is remembered (a slot's robot is read from its first info once).
_ROBOT_INDEX_CACHE_SIZE = 1 << 16


class AppendAlphaToObservation(AppendEntryToObservation):
    """Env-to-module piece: ``obs_i -> [obs_i, alpha_i]`` (see the module docstring)."""

    ENTRY_BOUNDS = ALPHA_OBSERVATION_BOUNDS
    ENTRY_NAME = "alpha_in_observation's alpha"

    def __init__(self, input_observation_space=None, input_action_space=None, **kwargs):
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self._robot_of_episode: dict[str, int] = {}

    @override(AppendEntryToObservation)
    def entries(
        self, rl_module: Any, sa_episodes: Sequence[Any], spaces: Sequence[gym.Space]
    ) -> np.ndarray:
        # each acting module's alpha vector, read once; then one gather per module
        rows: dict[Any, tuple[np.ndarray, list[int], list[int]]] = {}
        for k, sa_episode in enumerate(sa_episodes):
            module_rows = rows.get(sa_episode.module_id)
            if module_rows is None:
                alpha = acting_module(rl_module, sa_episode).get_alpha()
                module_rows = rows[sa_episode.module_id] = (alpha, [], [])
            module_rows[1].append(k)
            module_rows[2].append(self._robot_index(sa_episode))
        values = np.empty(len(sa_episodes))
        for alpha, positions, robots in rows.values():
            values[positions] = alpha[robots]
        return values

    def _robot_index(self, sa_episode: Any) -> int:
        if sa_episode.agent_id is not None:  # the multi-agent path: the agent id says it
            return episode_robot_index(sa_episode)
        robot = self._robot_of_episode.get(sa_episode.id_)
        if robot is None:
            if len(self._robot_of_episode) >= _ROBOT_INDEX_CACHE_SIZE:
                self._robot_of_episode.clear()
            robot = self._robot_of_episode[sa_episode.id_] = episode_robot_index(sa_episode)
        return robot
