"""The env-to-module observation fast path against RLlib's own pieces."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
import tree  # dm-tree, RLlib's dependency
from ray.rllib.connectors.common import BatchIndividualItems
from ray.rllib.connectors.env_to_module import AddObservationsFromEpisodesToBatch
from ray.rllib.connectors.module_to_env import (
    ListifyDataForVectorEnv,
    NormalizeAndClipActions,
    UnBatchToIndividualItems,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.spaces.space_utils import unbatch as rllib_unbatch

import freeform_reconfig
from rllib_altruism import ENV_NAME, AltruismPPOConfig, CoPOConfig, IPPOConfig, MFPPOConfig
from rllib_altruism import env as rllib_altruism_env
from rllib_altruism.connectors import observation_entry
from rllib_altruism.connectors.alpha_observation import AppendAlphaToObservation
from rllib_altruism.connectors.columns import INFO_MODULE_INDEX
from rllib_altruism.connectors.lcf_observation import AppendLCFToObservation
from rllib_altruism.connectors.observation_batch import (
    MAP_STRUCTURE_KEY,
    BatchAlreadyBatchedItems,
    LatestObservationsToBatch,
)
from rllib_altruism.connectors.unbatch import ListifyBatchedDataForVectorEnv
from rllib_altruism.env import SlotEnvRunner, unbatch_rows

PLAIN = (AddObservationsFromEpisodesToBatch, BatchIndividualItems)
FAST = (LatestObservationsToBatch, BatchAlreadyBatchedItems)
RLLIB_TAIL = (UnBatchToIndividualItems, NormalizeAndClipActions, ListifyDataForVectorEnv)


def episodes_with(observations_per_episode) -> list[SingleAgentEpisode]:
    """Running episodes holding the given observations (one reset, then steps)."""
    episodes = []
    for observations in observations_per_episode:
        episode = SingleAgentEpisode()
        episode.add_env_reset(observation=observations[0])
        for observation in observations[1:]:
            episode.add_env_step(observation=observation, action=np.zeros(2), reward=0.0)
        episodes.append(episode)
    return episodes


def through(pieces, episodes):
    """The batch and the recorded row structure of `pieces` run in order on `episodes`."""
    batch, shared = {}, {}
    for piece_class in pieces:
        batch = piece_class()(rl_module=None, batch=batch, episodes=episodes, shared_data=shared)
    return batch, shared.get(MAP_STRUCTURE_KEY)


def assert_same_batches(fast, plain):
    assert fast[0].keys() == plain[0].keys()
    tree.map_structure(np.testing.assert_array_equal, fast[0], plain[0])
    for column in plain[0]:
        assert type(fast[0][column]) is type(plain[0][column])
    assert fast[1] == plain[1]


@pytest.mark.parametrize("num_episodes", [1, 5, 240])
def test_latest_observations_batch_as_rllibs_pieces_do(num_episodes):
    rng = np.random.default_rng(num_episodes)
    lengths = rng.integers(1, 5, size=num_episodes)
    episodes = episodes_with(
        [rng.normal(size=(length, 7)).astype(np.float32) for length in lengths]
    )
    fast = through(FAST, episodes)
    assert isinstance(fast[0][Columns.OBS], np.ndarray)  # the fast path was taken
    assert_same_batches(fast, through(PLAIN, copy.deepcopy(episodes)))
    np.testing.assert_array_equal(
        fast[0][Columns.OBS], np.stack([e.get_observations(-1) for e in episodes])
    )


def _dict_observations():
    return episodes_with([[{"a": np.ones(2), "b": np.zeros(3)}] * 2] * 3)


def _numpy_episode():
    episodes = episodes_with([np.ones((3, 4))] * 2)
    episodes[1] = episodes[1].to_numpy()
    return episodes


@pytest.mark.parametrize(
    "make_episodes",
    [
        _dict_observations,
        lambda: episodes_with([np.ones((2, 3), np.float32), np.ones((2, 3), np.float64)]),
        lambda: episodes_with([np.ones((2, 2, 3))] * 2),  # an image-like observation
    ],
    ids=["dict_observation", "dtypes_differ", "not_flat"],
)
def test_anything_else_goes_to_rllibs_pieces(make_episodes):
    episodes = make_episodes()
    fast = through(FAST, episodes)
    assert_same_batches(fast, through(PLAIN, copy.deepcopy(episodes)))


def test_observations_of_different_shapes_fail_as_in_rllibs_pieces():
    episodes = episodes_with([np.ones((2, 3)), np.ones((2, 4))])
    for pieces in (FAST, PLAIN):
        with pytest.raises(ValueError, match="broadcast"):
            through(pieces, copy.deepcopy(episodes))


def test_a_numpyd_episode_goes_to_rllibs_piece_which_refuses_it():
    with pytest.raises(AssertionError):  # RLlib's own check: acting needs running episodes
        through(FAST, _numpy_episode())


def test_an_observation_already_in_the_batch_is_kept():
    episodes = episodes_with([np.ones((2, 3))] * 2)
    given = np.full((2, 3), 7.0)
    batch = LatestObservationsToBatch()(
        rl_module=None, batch={Columns.OBS: given}, episodes=episodes, shared_data={}
    )
    assert batch[Columns.OBS] is given


@pytest.mark.parametrize(
    "config, before_observations",
    [
        (IPPOConfig(), None),
        (MFPPOConfig(), None),
        (AltruismPPOConfig(), None),
        (AltruismPPOConfig().training(alpha_in_observation=True), AppendAlphaToObservation),
        (CoPOConfig(), AppendLCFToObservation),
    ],
    ids=["IPPO", "MFPPO", "AltruismPPO", "AltruismPPO_alpha_observed", "CoPO"],
)
def test_the_family_batches_observations_through_the_fast_pieces(config, before_observations):
    env = freeform_reconfig.vector_env(num_worlds=1)
    pipeline = config.environment(ENV_NAME).build_env_to_module_connector(env=env)
    pieces = [type(piece) for piece in pipeline.connectors]
    assert not set(PLAIN) & set(pieces)
    assert pieces.index(LatestObservationsToBatch) < pieces.index(BatchAlreadyBatchedItems)
    if before_observations is not None:
        assert pieces.index(before_observations) == pieces.index(LatestObservationsToBatch) - 1


class _AlphaModule:
    """What the alpha piece reads from an RLModule: its unwrapped self and alpha."""

    def __init__(self, alpha):
        self.alpha = np.asarray(alpha, dtype=np.float32)

    def unwrapped(self):
        return self

    def get_alpha(self):
        return self.alpha.copy()


def _robot_episodes(num_robots: int, steps: int, seed: int) -> list[SingleAgentEpisode]:
    """Running slot episodes, one per robot, the odd ones chunks cut from a longer episode
    (their first observation is lookback); every info names the robot."""
    rng = np.random.default_rng(seed)
    episodes = []
    for robot in range(num_robots):
        info = {INFO_MODULE_INDEX: robot}
        episode = SingleAgentEpisode()
        episode.add_env_reset(observation=rng.normal(size=5).astype(np.float32), infos=info)
        if robot % 2:
            episode = episode.cut(len_lookback_buffer=1)
        for _ in range(steps):
            episode.add_env_step(
                observation=rng.normal(size=5).astype(np.float32),
                action=np.zeros(3),
                reward=0.0,
                infos=info,
            )
        episodes.append(episode)
    return episodes


@pytest.mark.parametrize("steps", [0, 1, 3])
def test_the_alpha_piece_writes_what_rllibs_episode_api_writes(steps, monkeypatch):
    """The piece's list fast path against the episode API (get/set_observations), on fresh
    episodes, running ones and cut chunks; a second call leaves extended observations be."""
    env_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
    module = _AlphaModule(np.linspace(-0.9, 0.9, 6))

    def extended(fast: bool):
        episodes = _robot_episodes(6, steps, seed=steps)
        piece = AppendAlphaToObservation(input_observation_space=env_space)
        with monkeypatch.context() as patch:
            if not fast:
                patch.setattr(observation_entry, "list_observations", lambda episode: None)
            for _ in range(2):
                piece(rl_module=module, batch={}, episodes=episodes, shared_data={})
        return episodes, piece

    (fast, piece), (plain, _) = extended(True), extended(False)
    for a, b in zip(fast, plain, strict=True):
        assert a.observation_space == b.observation_space == piece.observation_space
        assert len(a.observations) == len(b.observations)
        latest_a, latest_b = a.get_observations(-1), b.get_observations(-1)
        assert latest_a.dtype == latest_b.dtype == np.float32
        np.testing.assert_array_equal(latest_a, latest_b)
        np.testing.assert_array_equal(a.observations.data[:-1], b.observations.data[:-1])
    robots = [episode.get_infos(-1)[INFO_MODULE_INDEX] for episode in fast]
    np.testing.assert_array_equal(
        [episode.get_observations(-1)[-1] for episode in fast], module.alpha[robots]
    )


@pytest.mark.parametrize(
    "batch",
    [
        np.arange(240 * 43, dtype=np.float32).reshape(240, 43),  # observations
        np.ones((7, 3), dtype=np.float64),  # actions
        np.array([1.5, -2.0, 0.0]),  # one value per slot
        np.array([True, False]),
        {"a": np.arange(3), "b": (np.arange(3.0), np.ones((3, 2)))},  # nested: RLlib's
    ],
)
def test_unbatch_rows_gives_rllibs_items(batch):
    fast, plain = unbatch_rows(batch), rllib_unbatch(batch)
    assert type(fast) is type(plain) and len(fast) == len(plain)
    for a, b in zip(fast, plain, strict=True):
        assert type(a) is type(b)
        tree.map_structure(np.testing.assert_array_equal, a, b)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape


def _with_rllibs_pieces(runner):
    """The runner's pipelines with RLlib's pieces back in place of our fast twins."""
    for pipeline in (runner._env_to_module, runner._module_to_env):
        for piece in list(pipeline.connectors):
            plain = next((c for c in PLAIN + RLLIB_TAIL if isinstance(piece, c)), None)
            if plain is None or type(piece) is plain:
                continue
            if plain is NormalizeAndClipActions:
                twin = plain(
                    normalize_actions=piece.normalize_actions, clip_actions=piece.clip_actions
                )
            else:
                twin = plain()
            pipeline.insert_before(type(piece), twin)
            pipeline.remove(type(piece))
        assert not any(
            type(c).__module__.startswith("rllib_altruism.connectors.unbatch") or type(c) in FAST
            for c in pipeline.connectors
        )


def _sampled(config, plain: bool, monkeypatch):
    """Episodes sampled, and how often RLlib's observation and listify code ran."""
    calls = []
    for rllib_piece in (AddObservationsFromEpisodesToBatch, ListifyDataForVectorEnv):

        def counted(self, _rllib_call=rllib_piece.__call__, **kwargs):
            calls.append(type(self))
            return _rllib_call(self, **kwargs)

        monkeypatch.setattr(rllib_piece, "__call__", counted)
    if plain:
        monkeypatch.setattr(observation_entry, "list_observations", lambda episode: None)
        monkeypatch.setattr(rllib_altruism_env, "unbatch_rows", rllib_unbatch)
    runner = SlotEnvRunner(config=config)
    try:
        if plain:
            _with_rllibs_pieces(runner)
        torch.manual_seed(0)  # the actions' draws
        return runner.sample(num_timesteps=3 * 24, random_actions=False), calls
    finally:
        runner.stop()
        monkeypatch.undo()


def test_sampling_with_the_fast_pieces_gives_rllibs_episodes(ray_session, monkeypatch):
    """An EnvRunner samples the same episodes, action for action, with either pipeline."""
    config = (
        AltruismPPOConfig()
        .environment(ENV_NAME, env_config={"pair": "line_to_U", "max_steps": 2})
        .env_runners(num_envs_per_env_runner=2)
        .training(alpha_in_observation=True)
        .debugging(seed=3)
    )
    (fast, fallbacks), (plain, plain_calls) = (
        _sampled(config, plain=False, monkeypatch=monkeypatch),
        _sampled(config, plain=True, monkeypatch=monkeypatch),
    )
    # Every call took the fast paths but the first step's module-to-env call: at its reset
    # RLlib hands that call new episodes whose ids are not the batched rows' (its own
    # pieces map the rows back by position; ours leave such a batch to them).
    assert fallbacks in ([], [ListifyBatchedDataForVectorEnv]) and len(plain_calls) > 6
    assert len(fast) == len(plain) > 24  # episodes of both worlds, finished and running
    for a, b in zip(fast, plain, strict=True):
        assert len(a) == len(b)
        for get in ("get_observations", "get_actions", "get_rewards"):
            np.testing.assert_array_equal(getattr(a, get)(), getattr(b, get)())
        np.testing.assert_array_equal(
            a.get_extra_model_outputs(Columns.ACTION_LOGP),
            b.get_extra_model_outputs(Columns.ACTION_LOGP),
        )
    # observed: alpha appended (the env's 1-D observation plus one entry)
    env_space = freeform_reconfig.vector_env(num_worlds=1).single_observation_space
    assert isinstance(env_space, gym.spaces.Box)
    assert fast[0].get_observations().shape[-1] == env_space.shape[0] + 1
