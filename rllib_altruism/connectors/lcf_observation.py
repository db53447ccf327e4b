"""An env-to-module piece that draws CoPO's LCF once per robot and episode and appends it to
the robot's observation.

CoPO (Peng et al. 2021; decisionforce/CoPO, its LCF env wrapper) gives each agent, when its
episode starts, a local coordination factor phi drawn from the current LCF distribution
``N(mean, std)`` (units of pi/2, clipped into [-1, 1]); the agent keeps it for the whole
episode and observes it, so one shared policy can act differently as a selfish (phi = 0) or a
cooperative (phi = 0.5, 45 degrees) agent. The learner then mixes each row's advantage with
that row's phi, ``cos(phi pi/2) A_i + sin(phi pi/2) A_nb``.

Here the env and its spaces stay as they are: on every env-to-module call this piece writes
``[obs_i, phi_i]`` back into the episode as its latest observation (as
`rllib_altruism.connectors.alpha_observation` does for alpha), so the episode itself stores
the draw and the learner reads exactly the phi the policy saw from the observation column
(`LCF_OBSERVATION_INDEX`, the last entry; `NeighbourAdvantages`). The RLModule's observation
space is the env's with one more entry, in [-1, 1].

When the draw happens (one SingleAgentEpisode per robot and episode on both sampling paths:
a vector slot's episode is one robot's episode in one world; on the multi-agent path each
agent of the MultiAgentEpisode has its own):

* the episode's first observation (``t_started == 0`` and no step yet): a new draw from the
  acting RLModule's LCF distribution (the EnvRunner's copy, synced with the weights);
* any later observation: the phi of the episode's previous observation, which this piece
  already extended. That holds across `sample()` calls too: RLlib's ``cut()`` starts the next
  chunk with the last (already extended) observation, and a new episode after a reset starts
  at ``t_started == 0`` again, so it draws anew.

The reference observes ``(phi + 1) / 2`` in [0, 1] (its observations lie in [0, 1]); ours
are not normalised that way, so phi is appended as it is, in [-1, 1].

Randomness: a generator of the piece, seeded on its first call from numpy's global generator,
which RLlib seeds per EnvRunner from ``debugging(seed=...)`` and the runner's index (so runs
repeat, and EnvRunners do not draw the same sequence).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.utils.annotations import override

from rllib_altruism.connectors.observation_entry import (
    AppendEntryToObservation,
    acting_module,
    space_with_entry,
)

# phi lies in [-1, 1] (units of pi/2): the appended entry's bounds and the clip of a draw.
LCF_BOUNDS = (-1.0, 1.0)
# Where the observation carries phi: the entry this piece appends.
LCF_OBSERVATION_INDEX = -1
# Seeds drawn from numpy's global generator are below this (any 63-bit value would do).
_SEED_RANGE = 2**63 - 1


def with_lcf_entry(space: gym.Space) -> gym.Space:
    """A robot's observation space (a flat Box) with one more entry for phi; a Dict of them
    (the multi-agent path) agent by agent."""
    return space_with_entry(space, LCF_BOUNDS, "CoPO's LCF")


def draw_lcf(rng: np.random.Generator, mean: float, std: float, size=None) -> np.ndarray:
    """Draws from CoPO's LCF distribution: ``clip(N(mean, std), -1, 1)`` (units of pi/2)."""
    return np.clip(rng.normal(mean, std, size=size), *LCF_BOUNDS)


class AppendLCFToObservation(AppendEntryToObservation):
    """Env-to-module piece: ``obs_i -> [obs_i, phi_i]``, phi_i drawn once per episode (see
    the module docstring)."""

    ENTRY_BOUNDS = LCF_BOUNDS
    ENTRY_NAME = "CoPO's LCF"

    def __init__(self, input_observation_space=None, input_action_space=None, **kwargs):
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self._rng: np.random.Generator | None = None

    @override(AppendEntryToObservation)
    def entries(
        self, rl_module: Any, sa_episodes: Sequence[Any], spaces: Sequence[gym.Space]
    ) -> np.ndarray:
        values = np.empty(len(sa_episodes))
        distributions: dict[Any, tuple[float, float]] = {}  # per acting module, read once
        for k, (sa_episode, space) in enumerate(zip(sa_episodes, spaces, strict=True)):
            if sa_episode.t_started == 0 and len(sa_episode) == 0:  # a new episode: draw
                if sa_episode.module_id not in distributions:
                    distributions[sa_episode.module_id] = _lcf_distribution(rl_module, sa_episode)
                values[k] = draw_lcf(self._generator(), *distributions[sa_episode.module_id])
            else:
                values[k] = self._previous_lcf(sa_episode, space)
        return values

    def _generator(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = np.random.default_rng(np.random.randint(_SEED_RANGE, dtype=np.int64))
        return self._rng

    @staticmethod
    def _previous_lcf(sa_episode: Any, space: gym.Space) -> float:
        previous = np.asarray(sa_episode.get_observations(-2))
        if previous.shape != space.shape:
            raise ValueError(
                f"episode {sa_episode.id_} (t={sa_episode.t}) continues from an observation "
                f"without its LCF (shape {previous.shape}, expected {space.shape}): the LCF "
                "piece must process every observation of the episode"
            )
        return float(previous[LCF_OBSERVATION_INDEX])


def _lcf_distribution(rl_module: Any, sa_episode: Any) -> tuple[float, float]:
    """The acting RLModule's LCF (mean, std)."""
    mean, std = acting_module(rl_module, sa_episode).lcf_mean_std()
    return float(mean), float(std)
