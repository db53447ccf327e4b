"""RLlib's module-to-env pieces with fast paths for the vector path's common case.

On the vector path the module-to-env pipeline hands every step's batch of all slots (every
robot of every world) back to the slots' episodes. RLlib's pieces do it row by row:
`UnBatchToIndividualItems` splits every column into one item per episode with dm-tree
(``tree.unflatten_as`` per item, which for a plain array returns ``column[i]``),
`NormalizeAndClipActions` unsquashes each action on its own, and `ListifyDataForVectorEnv`
gathers the items back into lists and re-stacks the actions for the vector env. At 240 slots
the round trip took about a fifth of a ``sample()`` call, to give back the arrays it began
with.

Fast paths, each falling back to RLlib's code outside its case, each with RLlib's output
(tested against RLlib's pieces, and end to end on a sampling EnvRunner):

- `FastUnBatchToIndividualItems`: when the batch's rows are the EnvRunner's episodes in
  order, one each (``memorized_map_structure`` equals the episodes' ids), no time rank was
  added (stateless module) and every column is one array, the arrays stay as they are: row
  i is episode i's, which is all the EnvRunner's ``column[env_index]`` reads need. It marks
  the batch as such (`ROWS_ARE_EPISODES_KEY`). With the rows in another order, each row is
  taken directly into RLlib's per-episode form.
- `BatchNormalizeAndClipActions`: for a marked batch and a flat Box action space, unsquashes
  (or clips) all actions in one broadcast numpy call: the same elementwise arithmetic.
- `ListifyBatchedDataForVectorEnv`: a marked batch is already what the vector env and the
  EnvRunner take (its actions one array, the other columns indexable by slot).
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.connectors.module_to_env import (
    ListifyDataForVectorEnv,
    NormalizeAndClipActions,
    UnBatchToIndividualItems,
)
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from ray.rllib.utils.spaces.space_utils import clip_action, unsquash_action

from rllib_altruism.connectors.observation_batch import MAP_STRUCTURE_KEY

# shared_data: the batch's rows are the EnvRunner's episodes in order, as arrays
ROWS_ARE_EPISODES_KEY = "rllib_altruism_rows_are_episodes"
# RLlib's shared-data key: whether a time rank was added (stateful modules)
TIME_RANK_KEY = "_added_single_ts_time_rank"


def _rows_are_episodes(batch: dict, shared_data: dict | None) -> bool:
    return (
        bool(shared_data)
        and shared_data.get(ROWS_ARE_EPISODES_KEY, False)
        and all(isinstance(column, np.ndarray) for column in batch.values())
    )


def _as_items(batch: dict, structure: list) -> dict:
    """Array columns in RLlib's unbatched form: ``{(episode_id,): [row]}`` per column."""
    keys = [(episode_id,) for episode_id in structure]
    for column, data in batch.items():
        batch[column] = {key: [item] for key, item in zip(keys, data, strict=True)}
    return batch


class FastUnBatchToIndividualItems(UnBatchToIndividualItems):
    """`UnBatchToIndividualItems` with the vector path's cases taken directly (see the
    module docstring); the same output as RLlib's piece, or its arrays left whole."""

    @override(UnBatchToIndividualItems)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        shared_data = shared_data if shared_data is not None else {}
        shared_data[ROWS_ARE_EPISODES_KEY] = False
        structure = shared_data.get(MAP_STRUCTURE_KEY)
        if (
            isinstance(structure, list)
            and all(isinstance(column, np.ndarray) for column in batch.values())
            and len(set(structure)) == len(structure)
        ):
            if not shared_data.get(TIME_RANK_KEY) and structure == [
                getattr(episode, "id_", None) for episode in episodes
            ]:
                shared_data[ROWS_ARE_EPISODES_KEY] = True
                return batch
            return _as_items(batch, structure)
        return super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )


class BatchNormalizeAndClipActions(NormalizeAndClipActions):
    """`NormalizeAndClipActions`, a marked batch's flat Box actions in one call."""

    @override(NormalizeAndClipActions)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        if (
            _rows_are_episodes(batch, shared_data)
            and isinstance(self._action_space_struct, gym.spaces.Box)
            and batch[Columns.ACTIONS].shape[1:] == self._action_space_struct.shape
        ):
            if self.normalize_actions or self.clip_actions:
                actions = copy.deepcopy(batch[Columns.ACTIONS])
                if self.normalize_actions:
                    batch[Columns.ACTIONS_FOR_ENV] = unsquash_action(
                        actions, self._action_space_struct
                    )
                else:
                    batch[Columns.ACTIONS_FOR_ENV] = clip_action(actions, self._action_space_struct)
            return batch
        if _rows_are_episodes(batch, shared_data):  # another action space: RLlib's items
            batch = _as_items(batch, shared_data[MAP_STRUCTURE_KEY])
            shared_data[ROWS_ARE_EPISODES_KEY] = False
        return super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )


class ListifyBatchedDataForVectorEnv(ListifyDataForVectorEnv):
    """`ListifyDataForVectorEnv`, a marked batch passed on as it is."""

    @override(ListifyDataForVectorEnv)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        if _rows_are_episodes(batch, shared_data):
            return batch
        return super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )


def fast_module_to_env_piece(piece: ConnectorV2) -> ConnectorV2 | None:
    """This module's fast twin of one of RLlib's module-to-env pieces, None for the others."""
    if type(piece) is UnBatchToIndividualItems:
        return FastUnBatchToIndividualItems()
    if type(piece) is NormalizeAndClipActions:
        return BatchNormalizeAndClipActions(
            normalize_actions=piece.normalize_actions, clip_actions=piece.clip_actions
        )
    if type(piece) is ListifyDataForVectorEnv:
        return ListifyBatchedDataForVectorEnv()
    return None
