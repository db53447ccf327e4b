"""RLlib's env-to-module observation pieces with a fast path for the vector path's common case.

On the vector path every env-to-module call batches the latest observation of every slot's
episode (every robot of every world). RLlib's `AddObservationsFromEpisodesToBatch` reads each
one through ``SingleAgentEpisode.get_observations(-1)`` (its general lookback indexing) into
a per-episode dict, and `BatchIndividualItems` then concatenates those dicts and stacks the
items: at 240 slots a profile found the two a visible share of a ``sample()`` call (not
committed), for one ``np.stack``.

`LatestObservationsToBatch` takes the common case directly: an EnvRunner's pipeline (not a
learner's), single-agent episodes that are still lists (not numpy'd), each with a flat array
observation of one shape. It stacks the latest observations in episode order into the batch
and records that order as `BatchIndividualItems` would (``memorized_map_structure``, which
the module-to-env pipeline uses to hand the rows back). `BatchAlreadyBatchedItems` is
`BatchIndividualItems` that leaves such an already-batched column as it is. Anything else
goes through RLlib's code unchanged; the outputs are the same (tested against RLlib's pieces).
"""

from __future__ import annotations

import numpy as np
from ray.rllib.connectors.common import BatchIndividualItems
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.connectors.env_to_module import AddObservationsFromEpisodesToBatch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.annotations import override

# The shared-data key under which `BatchIndividualItems` records each batch row's episode id.
MAP_STRUCTURE_KEY = "memorized_map_structure"


def latest_observations(episodes) -> np.ndarray | None:
    """The episodes' latest observations stacked in order, or None outside the common case."""
    if not episodes:
        return None
    latest = []
    for episode in episodes:
        if type(episode) is not SingleAgentEpisode or episode.is_numpy:
            return None
        data = episode.observations.data  # a list while the episode runs
        if not isinstance(data, list) or not data:
            return None
        latest.append(data[-1])
    first = latest[0]
    if not isinstance(first, np.ndarray) or first.ndim != 1:
        return None
    if any(
        not isinstance(item, np.ndarray) or item.shape != first.shape or item.dtype != first.dtype
        for item in latest
    ):
        return None
    return np.stack(latest)


class LatestObservationsToBatch(AddObservationsFromEpisodesToBatch):
    """`AddObservationsFromEpisodesToBatch` with the common case batched at once (see the
    module docstring); the same batch as RLlib's piece and `BatchIndividualItems` make."""

    @override(AddObservationsFromEpisodesToBatch)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        if (
            not self._as_learner_connector
            and Columns.OBS not in batch
            and shared_data is not None
            and not isinstance(rl_module, MultiRLModule)
        ):
            observations = latest_observations(episodes)
            if observations is not None:
                batch[Columns.OBS] = observations
                shared_data[MAP_STRUCTURE_KEY] = [episode.id_ for episode in episodes]
                return batch
        return super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )


class BatchAlreadyBatchedItems(BatchIndividualItems):
    """`BatchIndividualItems` that keeps a column `LatestObservationsToBatch` already batched
    (a plain array where RLlib's pieces leave a dict or list of items)."""

    @override(BatchIndividualItems)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        batched = {}
        if not self._multi_agent and not isinstance(rl_module, MultiRLModule):
            batched = {c: v for c, v in batch.items() if isinstance(v, np.ndarray)}
            for column in batched:
                del batch[column]
        batch = super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )
        batch.update(batched)
        return batch


def fast_env_to_module_piece(piece: ConnectorV2) -> ConnectorV2 | None:
    """This module's fast twin of one of RLlib's env-to-module pieces, None for the others."""
    if type(piece) is AddObservationsFromEpisodesToBatch:
        return LatestObservationsToBatch(as_learner_connector=piece._as_learner_connector)
    if type(piece) is BatchIndividualItems:
        return BatchAlreadyBatchedItems(multi_agent=piece._multi_agent)
    return None
