"""The module-to-env fast paths (unbatch, normalise/clip, listify) against RLlib's pieces."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import tree  # dm-tree, RLlib's dependency
from ray.rllib.connectors.module_to_env import (
    ListifyDataForVectorEnv,
    NormalizeAndClipActions,
    UnBatchToIndividualItems,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

import freeform_reconfig
from rllib_altruism import ENV_NAME, AltruismPPOConfig, IPPOConfig
from rllib_altruism.connectors.unbatch import (
    ROWS_ARE_EPISODES_KEY,
    BatchNormalizeAndClipActions,
    FastUnBatchToIndividualItems,
    ListifyBatchedDataForVectorEnv,
)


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


# The whole module-to-env tail on the vector path: unbatch, normalise/clip, listify.
ACTION_SPACE = gym.spaces.Box(-2.0, 3.0, shape=(2,), dtype=np.float32)
RLLIB_TAIL = (UnBatchToIndividualItems, NormalizeAndClipActions, ListifyDataForVectorEnv)
FAST_TAIL = (
    FastUnBatchToIndividualItems,
    BatchNormalizeAndClipActions,
    ListifyBatchedDataForVectorEnv,
)


def _piece(piece_class, normalize_actions, clip_actions, action_space):
    if issubclass(piece_class, NormalizeAndClipActions):
        piece = piece_class(normalize_actions=normalize_actions, clip_actions=clip_actions)
    else:
        piece = piece_class()
    piece.input_action_space = action_space  # as the pipeline sets it
    return piece


def through_tail(pieces, batch, episodes, structure, action_space, normalize, clip):
    shared = {"memorized_map_structure": structure}
    batch = copy.deepcopy(batch)
    for piece_class in pieces:
        piece = _piece(piece_class, normalize, clip, action_space)
        batch = piece(rl_module=None, batch=batch, episodes=episodes, shared_data=shared)
    return batch, shared


def fast_tail():
    env = freeform_reconfig.vector_env(num_worlds=1)
    pipeline = IPPOConfig().environment(ENV_NAME).build_module_to_env_connector(env=env)
    pieces = [type(piece) for piece in pipeline.connectors]
    return tuple(p for p in pieces if p in FAST_TAIL + RLLIB_TAIL)


def assert_same_for_the_env_runner(fast, plain, num_slots):
    """What the EnvRunner reads: the actions for the env whole, every column by slot."""
    assert fast.keys() == plain.keys()
    for column in plain:
        if column in (Columns.ACTIONS, Columns.ACTIONS_FOR_ENV):
            np.testing.assert_array_equal(fast[column], plain[column])
            assert fast[column].dtype == plain[column].dtype
        for slot in range(num_slots):
            tree.map_structure(
                np.testing.assert_array_equal, fast[column][slot], plain[column][slot]
            )


@pytest.mark.parametrize("normalize, clip", [(True, False), (False, True), (False, False)])
@pytest.mark.parametrize("rows", [1, 24])
def test_rows_in_episode_order_stay_arrays_with_rllibs_results(rows, normalize, clip):
    rng = np.random.default_rng(rows)
    batch = {
        Columns.ACTIONS: rng.normal(scale=2.0, size=(rows, 2)).astype(np.float32),
        Columns.ACTION_LOGP: rng.normal(size=rows).astype(np.float32),
        Columns.ACTION_DIST_INPUTS: rng.normal(size=(rows, 4)).astype(np.float32),
    }
    episodes = [SingleAgentEpisode() for _ in range(rows)]
    structure = [episode.id_ for episode in episodes]
    fast, shared = through_tail(
        FAST_TAIL, batch, episodes, structure, ACTION_SPACE, normalize, clip
    )
    assert shared[ROWS_ARE_EPISODES_KEY] and isinstance(fast[Columns.ACTION_LOGP], np.ndarray)
    plain, _ = through_tail(RLLIB_TAIL, batch, episodes, structure, ACTION_SPACE, normalize, clip)
    assert_same_for_the_env_runner(fast, plain, rows)
    if normalize:  # the actions were unsquashed into the space's bounds, the sampled ones kept
        assert not np.array_equal(fast[Columns.ACTIONS_FOR_ENV], fast[Columns.ACTIONS])
        np.testing.assert_array_equal(fast[Columns.ACTIONS], batch[Columns.ACTIONS])


def test_the_family_uses_the_fast_tail():
    assert fast_tail() == FAST_TAIL


@pytest.mark.parametrize(
    "action_space, batch",
    [
        # not a flat Box: the rows go on as RLlib's items from the normalising piece
        (gym.spaces.Discrete(3), {Columns.ACTIONS: np.array([0, 2, 1])}),
        (ACTION_SPACE, {Columns.ACTIONS: np.zeros((3, 2), np.float32), "nested": {"a": 1}}),
    ],
    ids=["discrete_actions", "a_nested_column"],
)
def test_outside_the_fast_case_the_tail_gives_rllibs_results(action_space, batch):
    episodes = [SingleAgentEpisode() for _ in range(3)]
    structure = [episode.id_ for episode in episodes]
    if "nested" in batch:
        batch["nested"] = {"a": np.arange(3)}
    fast, _ = through_tail(FAST_TAIL, batch, episodes, structure, action_space, True, False)
    plain, _ = through_tail(RLLIB_TAIL, batch, episodes, structure, action_space, True, False)
    assert_same_for_the_env_runner(fast, plain, 3)


def test_rows_in_another_order_are_handed_back_by_episode_id():
    episodes = [SingleAgentEpisode() for _ in range(3)]
    structure = [episodes[i].id_ for i in (2, 0, 1)]
    batch = {Columns.ACTIONS: np.arange(6, dtype=np.float32).reshape(3, 2)}
    fast, shared = through_tail(FAST_TAIL, batch, episodes, structure, ACTION_SPACE, True, False)
    assert not shared[ROWS_ARE_EPISODES_KEY]
    plain, _ = through_tail(RLLIB_TAIL, batch, episodes, structure, ACTION_SPACE, True, False)
    assert_same_for_the_env_runner(fast, plain, 3)
