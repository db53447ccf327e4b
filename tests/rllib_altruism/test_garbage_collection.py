"""`fewer_collections`: a raised young-generation threshold within our calls, the process's own
setting everywhere else."""

from __future__ import annotations

import gc

import pytest
from ray.rllib.algorithms.ppo import PPO
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

from rllib_altruism import ENV_NAME, IPPOConfig
from rllib_altruism.env import SlotEnvRunner
from rllib_altruism.garbage_collection import FEWER_COLLECTIONS_THRESHOLD, fewer_collections
from rllib_altruism.neighbour_ppo import NeighbourPPO


@pytest.fixture
def thresholds():
    """The test's collector thresholds are the process's again afterwards."""
    before = gc.get_threshold()
    yield before
    gc.set_threshold(*before)


def test_within_the_block_the_young_threshold_is_raised_then_restored(thresholds):
    gc.set_threshold(700, 10, 10)
    with fewer_collections():
        assert gc.get_threshold() == (FEWER_COLLECTIONS_THRESHOLD, 10, 10)
    assert gc.get_threshold() == (700, 10, 10)


def test_a_larger_setting_and_collection_off_are_kept(thresholds):
    gc.set_threshold(10 * FEWER_COLLECTIONS_THRESHOLD, 5, 7)
    with fewer_collections():
        assert gc.get_threshold() == (10 * FEWER_COLLECTIONS_THRESHOLD, 5, 7)
    gc.set_threshold(0, 10, 10)  # automatic collection off
    with fewer_collections():
        assert gc.get_threshold() == (0, 10, 10)
    assert gc.get_threshold() == (0, 10, 10)


def test_the_setting_comes_back_after_an_exception(thresholds):
    gc.set_threshold(700, 10, 10)
    with pytest.raises(RuntimeError), fewer_collections():
        raise RuntimeError("inside")
    assert gc.get_threshold() == (700, 10, 10)


def _recording(monkeypatch, owner, name):
    seen = []
    plain = getattr(owner, name)

    def record(self, *args, **kwargs):
        seen.append(gc.get_threshold()[0])
        return plain(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, record)
    return seen


def test_sampling_and_the_training_step_run_with_fewer_collections(
    ray_session, monkeypatch, thresholds
):
    gc.set_threshold(700, 10, 10)
    sampled = _recording(monkeypatch, SingleAgentEnvRunner, "sample")
    stepped = _recording(monkeypatch, PPO, "training_step")
    config = (
        IPPOConfig()
        .environment(ENV_NAME, env_config={"pair": "line_to_L", "max_steps": 5})
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
        .training(train_batch_size=24, minibatch_size=24, num_epochs=1)
        .rl_module(model_config={"fcnet_hiddens": [8]})
    )
    algorithm = config.build_algo()
    try:
        assert isinstance(algorithm, NeighbourPPO)
        assert isinstance(algorithm.env_runner, SlotEnvRunner)
        algorithm.train()
    finally:
        algorithm.stop()
    assert stepped == [FEWER_COLLECTIONS_THRESHOLD]
    assert sampled and set(sampled) == {FEWER_COLLECTIONS_THRESHOLD}
    assert gc.get_threshold() == (700, 10, 10)  # the process's own outside our calls
