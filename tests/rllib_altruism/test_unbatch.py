"""The module-to-env unbatching fast path against RLlib's own piece."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import tree  # dm-tree, RLlib's dependency
from ray.rllib.connectors.module_to_env import UnBatchToIndividualItems

import freeform_reconfig
from rllib_altruism import ENV_NAME, AltruismPPOConfig, IPPOConfig
from rllib_altruism.connectors.unbatch import FastUnBatchToIndividualItems


def unbatched(piece, batch, structure):
    shared = {"memorized_map_structure": structure}
    return piece(rl_module=None, batch=copy.deepcopy(batch), episodes=[], shared_data=shared)


def assert_same(fast, plain):
    assert fast.keys() == plain.keys()
    for column in plain:
        assert fast[column].keys() == plain[column].keys()
        for key in plain[column]:
            assert len(fast[column][key]) == len(plain[column][key])
            for a, b in zip(fast[column][key], plain[column][key], strict=True):
                tree.map_structure(np.testing.assert_array_equal, a, b)


@pytest.mark.parametrize("rows", [1, 7, 240])
def test_array_columns_unbatch_as_rllibs_piece_does(rows):
    rng = np.random.default_rng(rows)
    batch = {
        "actions": rng.normal(size=(rows, 2)).astype(np.float32),
        "action_logp": rng.normal(size=rows).astype(np.float32),
        "action_dist_inputs": rng.normal(size=(rows, 4)).astype(np.float32),
    }
    structure = [f"episode_{i}" for i in rng.permutation(rows)]
    assert_same(
        unbatched(FastUnBatchToIndividualItems(), batch, structure),
        unbatched(UnBatchToIndividualItems(), batch, structure),
    )


@pytest.mark.parametrize(
    "batch, structure",
    [
        # a nested column (a Dict action space)
        ({"actions": {"a": np.arange(3), "b": np.ones((3, 2))}}, ["x", "y", "z"]),
        # an episode with two rows
        ({"actions": np.arange(3)}, ["x", "x", "y"]),
    ],
    ids=["nested", "repeated_episode"],
)
def test_anything_else_goes_to_rllibs_piece(batch, structure):
    assert_same(
        unbatched(FastUnBatchToIndividualItems(), batch, structure),
        unbatched(UnBatchToIndividualItems(), batch, structure),
    )


@pytest.mark.parametrize("config_class", [AltruismPPOConfig, IPPOConfig])
def test_the_family_samples_through_the_fast_piece(config_class):
    env = freeform_reconfig.vector_env(num_worlds=1)
    pipeline = config_class().environment(ENV_NAME).build_module_to_env_connector(env=env)
    pieces = [type(piece) for piece in pipeline.connectors]
    assert FastUnBatchToIndividualItems in pieces
    assert UnBatchToIndividualItems not in pieces
