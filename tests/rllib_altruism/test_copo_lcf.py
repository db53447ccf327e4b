"""CoPO's LCF: drawn once per robot and episode on the sampling side, observed by the policy,
and the very value the learner mixes that robot's advantages with (both sampling paths).

Runs are tiny (4 robots, 20-step episodes, EnvRunners in this process); one Ray session for
the file (conftest's `ray_session`).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from test_sampling_paths import train_batch

import rllib_altruism
from rllib_altruism import CoPOConfig
from rllib_altruism.callbacks import LCF_DRAWN_MEAN, LCF_METRICS_KEY
from rllib_altruism.connectors.columns import (
    ACTED,
    LCF_RADIANS,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.connectors.lcf_observation import LCF_BOUNDS
from rllib_altruism.connectors.neighbour_signals import episode_robot_index
from rllib_altruism.learner import META_GRADIENT_NORM_KEY
from rllib_altruism.neighbour_ppo import shared_module
from rllib_altruism.rl_module import LCF_BUFFER
from rllib_altruism.torch.learner import _reparameterised_lcf

NUM_ROBOTS = 4
MAX_STEPS = 20
ENV_CONFIG = {"num_modules": NUM_ROBOTS, "max_steps": MAX_STEPS}
# A wide LCF distribution: every draw differs from the others and from the mean.
LCF_MEAN, LCF_STD = 0.2, 0.4
PATHS = pytest.mark.parametrize("vector_sampling", [True, False], ids=["vector", "multi_agent"])


def copo(vector_sampling: bool, **training) -> CoPOConfig:
    return (
        CoPOConfig()
        .environment("FreeformReconfig-v1", env_config=ENV_CONFIG)
        # one world, as the draws below are counted for (the family's default is 20)
        .env_runners(num_env_runners=0, vector_sampling=vector_sampling, num_envs_per_env_runner=1)
        .training(
            train_batch_size=100,
            minibatch_size=100,
            num_epochs=1,
            initial_lcf_mean=LCF_MEAN,
            initial_lcf_std=LCF_STD,
            **training,
        )
        .debugging(seed=0)
    )


def sample_world_steps(algo, world_steps: int) -> list:
    """One `sample()` call of the local EnvRunner, `world_steps` steps of its world."""
    return algo.env_runner.sample(
        num_timesteps=world_steps * algo.config.slots_per_env_step, random_actions=False
    )


def robot_chunks(episodes):
    """(episode key, robot, SingleAgentEpisode chunk) for every robot of every episode: the
    key is the robot's episode (a vector slot's episode, or an agent of a multi-agent one),
    the same for all chunks of that episode."""
    for episode in episodes:
        agents = getattr(episode, "agent_episodes", None)
        for sa_episode in agents.values() if agents is not None else [episode]:
            yield (episode.id_, sa_episode.agent_id), episode_robot_index(sa_episode), sa_episode


@PATHS
def test_each_robot_draws_its_lcf_once_per_episode_and_observes_it(ray_session, vector_sampling):
    algo = copo(vector_sampling).build_algo()
    try:
        env = rllib_altruism.make_env(ENV_CONFIG)
        (env_obs_dim,) = env.observation_space["module_0"].shape
        module = shared_module(algo.env_runner)
        assert module.observation_space.shape == (env_obs_dim + 1,)

        # Two sample calls of 1.5 episodes each: finished episodes, episodes cut between
        # the calls (two chunks) and episodes started after a reset.
        episodes = sample_world_steps(algo, 30) + sample_world_steps(algo, 30)
        lcf_of = {}
        chunks = defaultdict(int)
        starts = defaultdict(list)  # world episode -> the robots' draws
        for key, robot, sa_episode in robot_chunks(episodes):
            observations = np.asarray(sa_episode.get_observations())
            assert observations.shape[1] == env_obs_dim + 1
            phi = observations[:, -1]
            # constant within the episode, across chunks
            assert np.all(phi == phi[0]), (key, phi)
            assert lcf_of.setdefault(key, phi[0]) == phi[0], key
            assert LCF_BOUNDS[0] <= phi[0] <= LCF_BOUNDS[1]
            chunks[key] += 1
            if sa_episode.t_started == 0:
                world = key[0] if not vector_sampling else None
                starts[world].append((robot, float(phi[0])))
        assert max(chunks.values()) == 2, "no episode continued across the two sample calls"
        draws = np.array(list(lcf_of.values()))
        # every robot episode has its own draw: across robots and across episodes
        assert len(np.unique(draws)) == len(draws) >= 3 * NUM_ROBOTS
        assert not np.allclose(draws, LCF_MEAN)
        if not vector_sampling:  # the robots of one world episode drew different LCFs
            for robots in starts.values():
                assert len({phi for _, phi in robots}) == NUM_ROBOTS
    finally:
        algo.stop()


@PATHS
def test_the_learner_mixes_each_row_with_the_lcf_the_policy_observed(ray_session, vector_sampling):
    algo = copo(vector_sampling, done_row_keep_share=1.0).build_algo()
    try:
        episodes = sample_world_steps(algo, 30)
        drawn = {}
        for _, robot, sa_episode in robot_chunks(episodes):
            drawn.setdefault(robot, set()).add(float(sa_episode.get_observations(0)[-1]))

        rows = train_batch(algo.learner_group._learner, episodes)

        phi = rows[Columns.OBS][:, -1].astype(np.float64)  # the LCF each row's policy saw
        np.testing.assert_allclose(rows[LCF_RADIANS], phi * np.pi / 2, rtol=1e-6)
        for robot, values in drawn.items():  # the batch's LCFs are the episodes' draws
            assert set(phi[rows[ROBOT_INDEX] == robot].astype(np.float32)) <= {
                np.float32(v) for v in values
            }

        # numpy reference: mix the raw advantages per row with the row's phi, then PPO's
        # standardisation over the rows that acted
        acted = rows[ACTED].astype(bool) & rows[Columns.LOSS_MASK].astype(bool)
        own = rows[OWN_ADVANTAGES].astype(np.float64)
        neighbour = rows[NEIGHBOUR_ADVANTAGES].astype(np.float64)

        def standardised(mixed):
            return (mixed - mixed[acted].mean()) / max(1e-4, mixed[acted].std())

        angle = phi * np.pi / 2
        reference = standardised(np.cos(angle) * own + np.sin(angle) * neighbour)
        got = rows[Postprocessing.ADVANTAGES]
        np.testing.assert_allclose(got[acted], reference[acted], atol=1e-4)
        # the test tells the drawn LCFs from the distribution's mean
        at_mean = standardised(
            np.cos(LCF_MEAN * np.pi / 2) * own + np.sin(LCF_MEAN * np.pi / 2) * neighbour
        )
        assert np.abs(got[acted] - at_mean[acted]).max() > 1e-2

        # a whole iteration trains on them (with the meta step) and logs the drawn LCFs
        result = algo.train()
        lcf_metrics = result["env_runners"][LCF_METRICS_KEY]
        assert -1 <= lcf_metrics[LCF_DRAWN_MEAN] <= 1
        assert lcf_metrics[LCF_DRAWN_MEAN] != pytest.approx(LCF_MEAN, abs=1e-6)
        assert np.isfinite(result["learners"][algo.config.module_id][META_GRADIENT_NORM_KEY])
    finally:
        algo.stop()


def test_the_meta_step_differentiates_each_rows_own_draw():
    mean, std = 0.3, 0.2
    parameter = torch.tensor([np.arctanh(mean), np.log(std)], requires_grad=True)
    drawn = torch.tensor([0.1, 0.5, 1.0, -1.0, 0.3], dtype=torch.float32)
    batch = {LCF_RADIANS: drawn * np.pi / 2}
    lcf = _reparameterised_lcf(parameter, batch)
    # at the current distribution each row's LCF is the one it drew
    np.testing.assert_allclose(lcf.detach().numpy(), batch[LCF_RADIANS].numpy(), atol=1e-6)

    gradients = []
    for row in range(len(drawn)):
        (gradient,) = torch.autograd.grad(_reparameterised_lcf(parameter, batch)[row], parameter)
        gradients.append(gradient.numpy() / (np.pi / 2))
    gradients = np.array(gradients)
    noise = (drawn.numpy() - mean) / std
    # d phi / d atanh(mean) = 1 - mean^2; d phi / d log(std) = std * eps; clipped rows: 0
    moving = np.abs(drawn.numpy()) < 1
    np.testing.assert_allclose(gradients[moving, 0], 1 - mean**2, rtol=1e-5)
    np.testing.assert_allclose(gradients[moving, 1], std * noise[moving], atol=1e-6)
    np.testing.assert_array_equal(gradients[~moving], 0.0)


def test_draws_are_clipped_into_the_lcf_range(ray_session):
    algo = copo(True).training(initial_lcf_mean=0.8, initial_lcf_std=2.0).build_algo()
    try:
        phi = np.array(
            [
                float(sa.get_observations(0)[-1])
                for _, _, sa in robot_chunks(sample_world_steps(algo, 25))
            ]
        )
        assert np.all((phi >= -1) & (phi <= 1))
        assert np.any(np.abs(phi) == 1.0)
    finally:
        algo.stop()


def test_a_checkpoint_restores_the_lcf_distribution(ray_session, tmp_path):
    config = copo(True)
    algo = config.build_algo()
    module_id = config.module_id
    # a distribution no fresh algorithm has: mean 0.6, std 1e-3 (draws all ~0.6)
    chosen = torch.tensor([np.arctanh(0.6), np.log(1e-3)], dtype=torch.float32)

    def set_lcf(learner):
        getattr(learner.module[module_id].unwrapped(), LCF_BUFFER).copy_(chosen)

    try:
        algo.learner_group.foreach_learner(set_lcf)
        checkpoint = algo.save_to_path(tmp_path / "checkpoint")
    finally:
        algo.stop()
    restored = config.build_algo()
    try:
        restored.restore_from_path(checkpoint)

        def lcf_of(learner):
            return learner.module[module_id].unwrapped().lcf_mean_std()

        (learner_lcf,) = [r.get() for r in restored.learner_group.foreach_learner(lcf_of)]
        runner_lcf = shared_module(restored.env_runner).lcf_mean_std()
        for mean, std in (learner_lcf, runner_lcf):
            assert float(mean) == pytest.approx(0.6, abs=1e-6)
            assert float(std) == pytest.approx(1e-3, rel=1e-4)
        # and the restored EnvRunner draws from it
        phi = [
            float(sa.get_observations(-1)[-1])
            for _, _, sa in robot_chunks(
                restored.env_runner.sample(num_timesteps=2 * NUM_ROBOTS, random_actions=False)
            )
        ]
        np.testing.assert_allclose(phi, 0.6, atol=1e-2)
    finally:
        restored.stop()


def test_evaluate_feeds_a_copo_policy_its_lcf_mean(ray_session, tmp_path):
    import freeform_reconfig
    from rllib_altruism.studies.evaluation import Task, evaluate, load_policy, run_episode

    algo = copo(True).build_algo()
    try:
        algo.train()
        checkpoint = algo.save_to_path(tmp_path / "checkpoint")
        mean, _ = shared_module(algo.env_runner).lcf_mean_std()
    finally:
        algo.stop()
    policy = load_policy(checkpoint)
    assert policy.lcf_observed and not policy.alpha_observed
    env = freeform_reconfig.parallel_env(**ENV_CONFIG)
    policy.check_env(env, "the training env")
    seen = []
    forward = policy.module.forward_inference

    def spy(batch, **kwargs):
        seen.append(batch["obs"][:, -1].numpy().copy())
        return forward(batch, **kwargs)

    policy.module.forward_inference = spy
    record = run_episode(env, policy, seed=0)
    assert seen and record is not None
    np.testing.assert_allclose(np.concatenate(seen), float(mean), rtol=1e-6)
    # the batched path (all worlds' robots in one forward pass) appends the same entry
    seen.clear()
    task = Task("training", {**ENV_CONFIG, "max_steps": 5})
    evaluate(policy, [task], episodes=3, progress=False, batched=True)
    assert sum(len(rows) for rows in seen) == 3 * 5 * env.num_modules
    np.testing.assert_allclose(np.concatenate(seen), float(mean), rtol=1e-6)
