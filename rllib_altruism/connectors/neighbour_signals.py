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

For MFPPO it also adds ``[mean neighbour observation, mean neighbour action]`` per row, the
input of the mean-field critic V(o_i, mean o_nb, mean a_nb) (Yang et al. 2018, with the
neighbours' observations as well); see `neighbour_mean_obs_actions` for its definition:

* the neighbours of row ``t`` are those reported with observation ``t`` (``get_infos(t)``; both
  env faces report them at reset too, so the first step has its own);
* their action is the one they took at step ``t``, from their own episode chunks;
* the bootstrap row stands for the final observation, at which no action was sampled (the next
  ``sample()`` call draws it, or the episode ended): it gets the mean over the neighbours of the
  current policy's mean action at their final observations (`policy_mean_actions`).

The neighbours' chunks are found per world: on the multi-agent path they are the agents of the
row's MultiAgentEpisode; on the vector path each slot is its own SingleAgentEpisode, and the
chunks of one world and time span are those with the same ``world_episode_id`` info and
``t_started`` (all slots of a world step together, and RLlib's sampling loop hands the learner
whole ``sample()`` calls). The robot id (``module_index`` info) then plays the agent id's part.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import scipy.sparse
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode
from ray.rllib.utils.annotations import override
from ray.rllib.utils.framework import try_import_torch

from rllib_altruism.connectors.columns import (
    GLOBAL_REWARDS,
    INFO_GLOBAL_REWARD,
    INFO_MEAN_FIELD_REWARD,
    INFO_MODULE_INDEX,
    INFO_NEIGHBOURS,
    INFO_WORLD_EPISODE_ID,
    MEAN_FIELD_REWARDS,
    NEIGHBOUR_MEAN_OBS_ACTIONS,
    ROBOT_INDEX,
)

torch, _ = try_import_torch()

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
        neighbour_features = (
            neighbour_features_by_chunk(episodes, rl_module, elongated)
            if self.add_neighbour_mean_obs_actions
            else None
        )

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
            if neighbour_features is not None:
                self.add_n_batch_items(
                    batch,
                    NEIGHBOUR_MEAN_OBS_ACTIONS,
                    neighbour_features[id(sa_episode)],
                    num_rows,
                    sa_episode,
                )
        return batch


# ---- MFPPO's critic input ----


def world_chunks(episodes: list) -> list[dict[int, Any]]:
    """The episodes' chunks, one dict robot id -> SingleAgentEpisode per world and time span.

    A MultiAgentEpisode is one world's chunk. Vector-path SingleAgentEpisodes (one per slot)
    are grouped by their ``world_episode_id`` info and ``t_started``.
    """
    chunks, by_world = [], {}
    for episode in episodes:
        if isinstance(episode, MultiAgentEpisode):
            chunks.append({robot_index(a): sa for a, sa in episode.agent_episodes.items()})
            continue
        info = episode.get_infos(0)
        if INFO_WORLD_EPISODE_ID not in info:
            raise KeyError(
                f"a single-agent episode's info lacks {INFO_WORLD_EPISODE_ID!r}: MFPPO on the "
                "vector path finds a world's slots by freeform_reconfig.vector_env's infos"
            )
        key = (info[INFO_WORLD_EPISODE_ID], episode.t_started)
        by_world.setdefault(key, {})[episode_robot_index(episode)] = episode
    return chunks + list(by_world.values())


def neighbour_features_by_chunk(episodes: list, rl_module, elongated: bool) -> dict[int, Any]:
    """``id(sa_episode)`` -> its rows' [mean neighbour obs, mean neighbour action].

    With `elongated` (RLlib's bootstrap row appended), the bootstrap rows' actions are the
    current policy's mean actions at the chunks' final observations (one forward pass per
    RLModule for all chunks).
    """
    chunks = [chunk for chunk in world_chunks(episodes) if _chunk_length(chunk)]
    bootstrap_actions = [None] * len(chunks)
    if elongated:
        by_module: dict[Any, list[int]] = {}
        for k, chunk in enumerate(chunks):
            by_module.setdefault(next(iter(chunk.values())).module_id, []).append(k)
        for module_id, members in by_module.items():
            final_obs = [
                np.asarray(sa.get_observations(-1), dtype=np.float32)
                for k in members
                for _, sa in sorted(chunks[k].items())
            ]
            actions = policy_mean_actions(rl_module, module_id, np.stack(final_obs))
            offset = 0
            for k in members:
                bootstrap_actions[k] = actions[offset : offset + len(chunks[k])]
                offset += len(chunks[k])
    features = {}
    for chunk, final_actions in zip(chunks, bootstrap_actions, strict=True):
        per_robot = neighbour_mean_obs_actions(chunk, final_actions)
        features.update({id(chunk[r]): per_robot[r] for r in chunk})
    return features


def _chunk_length(chunk: dict[int, Any]) -> int:
    lengths = {len(sa) for sa in chunk.values()}
    if len(lengths) != 1:
        raise ValueError(
            "MFPPO needs all robots of a world to step every env step; got chunk lengths "
            f"{sorted(lengths)} for robots {sorted(chunk)}"
        )
    return lengths.pop()


def policy_mean_actions(rl_module, module_id: Any, observations: np.ndarray) -> np.ndarray:
    """The mean (deterministic) action of `module_id`'s policy at each observation.

    The mean of the neighbours' mean actions is the exact expectation of their mean action
    under the policy (the mean is linear in the actions), which is what the mean-field value
    of an observation averages over.
    """
    if isinstance(rl_module, MultiRLModule):
        module_id = module_id or DEFAULT_MODULE_ID
        if module_id not in rl_module and len(rl_module) == 1:
            (module_id,) = rl_module.keys()
        rl_module = rl_module[module_id]
    module = rl_module.unwrapped()
    device = next(iter(module.parameters())).device
    with torch.no_grad():
        logits = module.forward_inference({Columns.OBS: torch.from_numpy(observations).to(device)})[
            Columns.ACTION_DIST_INPUTS
        ]
        actions = module.get_inference_action_dist_cls().from_logits(logits).to_deterministic()
        return actions.sample().cpu().numpy().reshape(len(observations), -1)


def neighbour_mean_obs_actions(
    chunk: dict[int, Any] | MultiAgentEpisode, bootstrap_actions: np.ndarray | None = None
) -> dict[Any, np.ndarray]:
    """Per robot of one world's chunk, the mean neighbour [observation, action] of each row.

    Row ``t``'s neighbours are the ids reported with observation ``t`` (``get_infos(t)``;
    -1 entries are the vector env's padding); their observation is their observation ``t``
    and their action the one they took at step ``t``. A robot without neighbours gets zeros.

    Args:
        chunk: Robot id -> SingleAgentEpisode of one world over one time span (all the same
            length), or a MultiAgentEpisode (then keyed by agent id).
        bootstrap_actions: If given, each robot's action of the last row, in ascending robot
            id order: the chunk's last row is RLlib's bootstrap row (the final observation,
            no action sampled), and these replace the action the elongation copied there.

    Returns:
        robot id (agent id for a MultiAgentEpisode) -> float32 (rows, obs_dim + action_dim).
    """
    if isinstance(chunk, MultiAgentEpisode):
        agents = dict(chunk.agent_episodes)
        by_index = neighbour_mean_obs_actions(
            {robot_index(a): sa for a, sa in agents.items()}, bootstrap_actions
        )
        return {a: by_index[robot_index(a)] for a in agents}
    robots = sorted(chunk)
    num_rows = _chunk_length(chunk)
    observations = np.stack(
        [
            np.asarray(chunk[r].get_observations(slice(0, num_rows)), dtype=np.float32).reshape(
                num_rows, -1
            )
            for r in robots
        ]
    )
    actions = np.stack(
        [
            np.asarray(chunk[r].get_actions(slice(0, num_rows)), dtype=np.float32).reshape(
                num_rows, -1
            )
            for r in robots
        ]
    )
    if bootstrap_actions is not None:
        actions[:, -1] = bootstrap_actions
    rows = np.concatenate([observations, actions], axis=-1).reshape(len(robots) * num_rows, -1)

    # One sparse averaging matrix: row (i, t) holds 1/count at the columns (j, t) of i's
    # neighbours j at t; rows are robot-major, as `rows`.
    position = np.full(max(robots) + 1, -1, dtype=np.int64)
    position[robots] = np.arange(len(robots))
    targets, sources = [], []
    for k, robot in enumerate(robots):
        ids = [
            _neighbour_ids(info, robot, t)
            for t, info in enumerate(chunk[robot].get_infos(slice(0, num_rows)))
        ]
        counts = np.fromiter(map(len, ids), dtype=np.int64, count=num_rows)
        flat = np.fromiter(itertools.chain.from_iterable(ids), dtype=np.int64, count=counts.sum())
        steps = np.repeat(np.arange(num_rows), counts)
        real = flat >= 0
        flat, steps = flat[real], steps[real]
        known = flat < len(position)
        neighbour = np.where(known, position[np.minimum(flat, len(position) - 1)], -1)
        if (neighbour < 0).any():
            missing = sorted(set(flat[neighbour < 0].tolist()))
            raise ValueError(
                f"robot {robot}'s neighbours {missing} have no episode chunk beside it: MFPPO "
                "needs all robots of a world in one learner batch (one Learner on the vector "
                "path)"
            )
        targets.append(k * num_rows + steps)
        sources.append(neighbour * num_rows + steps)
    targets, sources = np.concatenate(targets), np.concatenate(sources)
    size = len(robots) * num_rows
    counts = np.bincount(targets, minlength=size)
    weights = 1.0 / counts[targets]
    averaging = scipy.sparse.csr_matrix((weights, (targets, sources)), shape=(size, size))
    means = np.asarray(averaging @ rows, dtype=np.float32).reshape(len(robots), num_rows, -1)
    return {robot: means[k] for k, robot in enumerate(robots)}


def _neighbour_ids(info: dict, robot: int, t: int):
    try:
        return info[INFO_NEIGHBOURS]
    except KeyError as err:
        raise KeyError(
            f"robot {robot}'s info at row {t} lacks {INFO_NEIGHBOURS!r}: MFPPO's critic reads "
            "the neighbours reported with each observation (freeform_reconfig's infos; the "
            "reset infos of rllib_altruism's MultiAgentEnv and of the vector env have them)"
        ) from err
