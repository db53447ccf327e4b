"""RLlib's `UnBatchToIndividualItems` with a fast path for the vector path's common case.

On the vector path the module-to-env pipeline hands every step's batch of all slots (every
robot of every world) back to the slots' episodes. RLlib's piece does it with its tree-based
``unbatch``: per item and column, a ``tree.unflatten_as`` call, which for a plain array
returns just ``column[i]``; at 240 slots it took 14% of a ``sample()`` call. When each
episode holds one row and every column is one array (a flat Box action, its log-prob, the
distribution inputs), ``column[i]`` is taken directly; anything else goes to RLlib's piece.
"""

from __future__ import annotations

import numpy as np
from ray.rllib.connectors.module_to_env import UnBatchToIndividualItems
from ray.rllib.utils.annotations import override


class FastUnBatchToIndividualItems(UnBatchToIndividualItems):
    """`UnBatchToIndividualItems`, one array per column and one row per episode taken
    directly (see the module docstring); the same output as RLlib's piece."""

    @override(UnBatchToIndividualItems)
    def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None, **kwargs):
        structure = (shared_data or {}).get("memorized_map_structure")
        if (
            isinstance(structure, list)
            and all(isinstance(column, np.ndarray) for column in batch.values())
            and len(set(structure)) == len(structure)
        ):
            keys = [(episode_id,) for episode_id in structure]
            for column, data in batch.items():
                batch[column] = {key: [item] for key, item in zip(keys, data, strict=True)}
            return batch
        return super().__call__(
            rl_module=rl_module,
            batch=batch,
            episodes=episodes,
            explore=explore,
            shared_data=shared_data,
            **kwargs,
        )
