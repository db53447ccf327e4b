"""Learner connector piece: moves the env's neighbour signals from the infos into batch columns.

`freeform_reconfig` writes, with every step's reward, ``infos[agent]["mean_field_reward"]``
(mean reward of the robot's neighbours) and ``infos[agent]["global_reward"]`` (mean reward
of all robots). No agent can compute these from its own observation, so they travel in the
infos, and this piece turns them into per-row columns of the train batch, aligned row by row
with ``Columns.REWARDS``:

* row ``t`` of a SingleAgentEpisode chunk pairs with the info returned by the step that
  produced reward ``t``, i.e. ``episode.get_infos(t + 1)``;
* the artificial bootstrap row that `AddOneTsToEpisodesAndTruncate` appends gets 0.0 like its
  reward (it is masked out of the loss; only its value prediction is used);
* the robot id (`ROBOT_INDEX`, which indexes alpha) comes from the agent id
  (``"module_7"`` -> 7) on the multi-agent path, and from the slot's ``module_index`` info on
  the vector path (`freeform_reconfig.vector_env`; single-agent episodes have no agent id).

It is a learner piece (not an env-to-module piece) because only the learner needs these
numbers; the EnvRunners stay plain PPO samplers. `NeighbourPPOLearner.build` inserts it right
before RLlib's `AddColumnsFromEpisodesToTrainBatch`, so it sees the elongated episodes and
adds its items in the same episode order as RLlib's own columns.

For MFPPO it also adds ``[mean neighbour observation, mean neighbour action]`` at each row's
timestep (the critic input of mean-field PPO), with the neighbours of the row's observation
(``get_infos(t)``; zeros without neighbours).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode
from ray.rllib.utils.annotations import override

from rllib_altruism.connectors.columns import (
    GLOBAL_REWARDS,
    INFO_GLOBAL_REWARD,
    INFO_MEAN_FIELD_REWARD,
    INFO_MODULE_INDEX,
    INFO_NEIGHBOURS,
    MEAN_FIELD_REWARDS,
    NEIGHBOUR_MEAN_OBS_ACTIONS,
    ROBOT_INDEX,
)

# Key `AddOneTsToEpisodesAndTruncate` sets in `shared_data` once it has elongated the episodes.
_ELONGATED_FLAG = "_added_loss_mask_for_valid_episode_ts"


def robot_index(agent_id: Any) -> int:
    """The robot's integer id from its agent id: ``"module_7"`` -> 7 (``"robot_7"`` too)."""
    try:
        return int(str(agent_id).rsplit("_", 1)[-1])
    except ValueError as err:
        raise ValueError(
            f"agent id {agent_id!r} does not end in an integer robot id ('module_<k>')"
        ) from err


def episode_robot_index(sa_episode) -> int:
    """The robot a SingleAgentEpisode (chunk) belongs to: from its agent id, or on the vector
    path (no agent id) from the slot's ``module_index`` info (constant along a slot)."""
    if sa_episode.agent_id is not None:
        return robot_index(sa_episode.agent_id)
    try:
        return int(sa_episode.get_infos(0)[INFO_MODULE_INDEX])
    except KeyError as err:
        raise KeyError(
            f"a single-agent episode's info lacks {INFO_MODULE_INDEX!r}: on the vector path the "
            "NeighbourPPO learners read the robot id from freeform_reconfig.vector_env's infos"
        ) from err


def _info_value(info: dict, key: str, agent_id: Any, t: int) -> float:
    try:
        return float(info[key])
    except KeyError as err:
        raise KeyError(
            f"infos[{agent_id!r}] at step {t} lacks {key!r}; the NeighbourPPO learners need the "
            f"env to write {INFO_MEAN_FIELD_REWARD!r} and {INFO_GLOBAL_REWARD!r} every step"
        ) from err


class AddNeighbourSignalsToBatch(ConnectorV2):
    """Adds `MEAN_FIELD_REWARDS`, `GLOBAL_REWARDS`, `ROBOT_INDEX` (and, for MFPPO,
    `NEIGHBOUR_MEAN_OBS_ACTIONS`) to the learner batch from the episodes' infos."""

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        add_neighbour_mean_obs_actions: bool = False,
        **kwargs,
    ):
        """Initialises the piece.

        Args:
            add_neighbour_mean_obs_actions: Also add the mean of the neighbours' observations
                and actions at each row's timestep (MFPPO's critic input).
        """
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.add_neighbour_mean_obs_actions = add_neighbour_mean_obs_actions

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module,
        batch: dict[str, Any],
        episodes: list,
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs,
    ) -> Any:
        elongated = bool(shared_data and shared_data.get(_ELONGATED_FLAG))
        multi_agent_by_id = {
            episode.id_: episode for episode in episodes if isinstance(episode, MultiAgentEpisode)
        }
        neighbour_features_cache: dict[str, dict[Any, np.ndarray]] = {}

        for sa_episode in self.single_agent_episode_iterator(
            episodes, agents_that_stepped_only=False
        ):
            num_rows = len(sa_episode)
            num_real = num_rows - 1 if elongated else num_rows
            step_infos = sa_episode.get_infos(slice(1, num_real + 1))
            agent_id = sa_episode.agent_id

            mean_field = np.zeros(num_rows, dtype=np.float32)
            global_ = np.zeros(num_rows, dtype=np.float32)
            for t, info in enumerate(step_infos):
                mean_field[t] = _info_value(info, INFO_MEAN_FIELD_REWARD, agent_id, t)
                global_[t] = _info_value(info, INFO_GLOBAL_REWARD, agent_id, t)
            index = np.full(num_rows, episode_robot_index(sa_episode), dtype=np.int64)

            self.add_n_batch_items(batch, MEAN_FIELD_REWARDS, mean_field, num_rows, sa_episode)
            self.add_n_batch_items(batch, GLOBAL_REWARDS, global_, num_rows, sa_episode)
            self.add_n_batch_items(batch, ROBOT_INDEX, index, num_rows, sa_episode)

            if self.add_neighbour_mean_obs_actions:
                ma_id = sa_episode.multi_agent_episode_id
                if ma_id not in neighbour_features_cache:
                    neighbour_features_cache[ma_id] = neighbour_mean_obs_actions(
                        multi_agent_by_id[ma_id]
                    )
                features = neighbour_features_cache[ma_id][agent_id]
                self.add_n_batch_items(
                    batch, NEIGHBOUR_MEAN_OBS_ACTIONS, features, num_rows, sa_episode
                )
        return batch


def neighbour_mean_obs_actions(episode: MultiAgentEpisode) -> dict[Any, np.ndarray]:
    """Per agent, the mean neighbour [observation, action] at each timestep of the chunk.

    All robots stay agents for the whole episode and act every step, so the agents' chunks are
    aligned in time. The neighbours of timestep ``t`` are those reported with observation
    ``t`` (``get_infos(t)``); a reset info without neighbour ids falls back to the info of the
    first step.

    Returns:
        agent id -> float32 array (chunk length, obs_dim + action_dim).
    """
    agents = episode.agent_episodes
    lengths = {len(sa) for sa in agents.values()}
    if len(lengths) != 1:
        raise ValueError(
            "MFPPO needs all agents to step every env step; got agent chunk lengths "
            f"{sorted(lengths)} in episode {episode.id_}"
        )
    num_rows = lengths.pop()
    agent_by_index = {robot_index(aid): aid for aid in agents}
    obs_actions = {
        aid: np.concatenate(
            [
                np.asarray(sa.get_observations(slice(0, num_rows)), dtype=np.float32),
                np.asarray(sa.get_actions(slice(0, num_rows)), dtype=np.float32).reshape(
                    num_rows, -1
                ),
            ],
            axis=1,
        )
        for aid, sa in agents.items()
    }
    features = {}
    for aid, sa in agents.items():
        own = np.zeros_like(obs_actions[aid])
        infos = sa.get_infos(slice(0, num_rows + 1))
        for t in range(num_rows):
            neighbour_ids = infos[t].get(INFO_NEIGHBOURS)
            if neighbour_ids is None:
                neighbour_ids = infos[t + 1].get(INFO_NEIGHBOURS, ())
            rows = [obs_actions[agent_by_index[j]][t] for j in neighbour_ids if j in agent_by_index]
            if rows:
                own[t] = np.mean(rows, axis=0)
        features[aid] = own
    return features
