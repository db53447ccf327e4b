"""The shared machinery of the env-to-module pieces that append one entry to each robot's
observation: AltruismPPO's alpha_i (`alpha_observation`) and CoPO's LCF phi_i
(`lcf_observation`).

On every env-to-module call a piece finds the episodes whose latest observation does not yet
carry the entry, asks its subclass for all their entries at once (`entries`), and writes
``[obs, entry]`` back into each episode as its latest observation, so the episode itself
stores what the policy saw and the learner reads it from the observation column. The env and
its spaces stay as they are; the RLModule's observation space is the env's with one more
entry. It runs for every robot of every world on every step, so the per-episode work is kept
to the least: in the vector path's common case (`list_observations`: a `SingleAgentEpisode`
still holding its observations as a list) the piece reads and replaces the list's last item
directly, which is what ``get_observations(-1)`` / ``set_observations(at_indices=-1)`` do
there through RLlib's general lookback indexing (three quarters of the piece's time), and
builds all the extended observations with one array operation; other episodes go through the
episode API (tested against each other).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.annotations import override


def space_with_entry(space: gym.Space, bounds: tuple[float, float], what: str) -> gym.Space:
    """A robot's observation space (a flat Box) with one more entry in ``bounds``; a Dict of
    them (the multi-agent path) agent by agent. ``what`` names the entry in the error."""
    if isinstance(space, gym.spaces.Dict):
        return gym.spaces.Dict(
            {key: space_with_entry(sub, bounds, what) for key, sub in space.spaces.items()}
        )
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{what} is appended to a flat Box observation space, got {space}")
    low, high = bounds
    return gym.spaces.Box(
        np.append(space.low, low).astype(space.dtype),
        np.append(space.high, high).astype(space.dtype),
        dtype=space.dtype,
    )


def acting_module(rl_module: Any, sa_episode: Any) -> Any:
    """The (unwrapped) RLModule that acts for ``sa_episode``: ``rl_module`` itself, or in a
    MultiRLModule the episode's module (else the default one)."""
    if isinstance(rl_module, MultiRLModule):
        module_id = sa_episode.module_id
        if module_id is None or module_id not in rl_module:
            module_id = (
                DEFAULT_MODULE_ID if DEFAULT_MODULE_ID in rl_module else next(iter(rl_module))
            )
        rl_module = rl_module[module_id]
    return rl_module.unwrapped()


class AppendEntryToObservation(ConnectorV2):
    """Env-to-module piece: ``obs_i -> [obs_i, entry_i]`` for every episode's latest
    observation not yet extended; subclasses give the entries (`entries`)."""

    #: The appended entry's bounds, and its name in errors.
    ENTRY_BOUNDS: tuple[float, float] = (-1.0, 1.0)
    ENTRY_NAME: str = "the entry"

    @override(ConnectorV2)
    def recompute_output_observation_space(
        self, input_observation_space: gym.Space, input_action_space: gym.Space
    ) -> gym.Space:
        return space_with_entry(input_observation_space, self.ENTRY_BOUNDS, self.ENTRY_NAME)

    @abc.abstractmethod
    def entries(
        self, rl_module: Any, sa_episodes: Sequence[Any], spaces: Sequence[gym.Space]
    ) -> np.ndarray:
        """The entry of each episode's latest observation (``spaces``: each episode's
        extended observation space)."""

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        pending, observations, spaces, lists = [], [], [], []
        space = self.observation_space
        per_agent = isinstance(space, gym.spaces.Dict)  # the multi-agent path's spaces
        for sa_episode in self.single_agent_episode_iterator(episodes):
            data = list_observations(sa_episode)
            if data is None:
                observation = np.asarray(sa_episode.get_observations(-1))
            else:
                observation = np.asarray(data[-1])
            if per_agent:
                space = self.observation_space[sa_episode.agent_id]
            if observation.shape == space.shape:
                continue  # already carries the entry (this step was processed before)
            pending.append(sa_episode)
            observations.append(observation)
            spaces.append(space)
            lists.append(data)
        if not pending:
            return batch
        values = self.entries(rl_module, pending, spaces)
        extended = _extended_observations(observations, values)
        for sa_episode, data, space, observation in zip(
            pending, lists, spaces, extended, strict=True
        ):
            if data is None:
                sa_episode.set_observations(at_indices=-1, new_data=observation)
            else:
                data[-1] = observation
            if sa_episode.observation_space is not space:
                sa_episode.observation_space = space
        return batch


def list_observations(sa_episode: Any) -> list | None:
    """The episode's observation list when ``data[-1]`` is its latest observation (a
    `SingleAgentEpisode`, not numpy'd, holding at least one observation), else None."""
    if type(sa_episode) is not SingleAgentEpisode or sa_episode.is_numpy:
        return None
    data = sa_episode.observations.data
    return data if isinstance(data, list) and data else None


def _extended_observations(observations: Sequence[np.ndarray], values: np.ndarray) -> list:
    """``[obs_k, values[k]]`` for each k, in the observation's dtype; one array operation when
    all observations share a flat shape and dtype (rows of one array), else one by one."""
    first = observations[0]
    if first.ndim == 1 and all(
        o.shape == first.shape and o.dtype == first.dtype for o in observations
    ):
        extended = np.empty((len(observations), first.shape[0] + 1), dtype=first.dtype)
        extended[:, :-1] = observations
        extended[:, -1] = values
        return list(extended)
    rows = []
    for observation, value in zip(observations, values, strict=True):
        row = np.empty(observation.shape[0] + 1, dtype=observation.dtype)
        row[:-1] = observation
        row[-1] = value
        rows.append(row)
    return rows
