"""The learner's torch threads: the CPUs of the sampling loop it alternates with.

PPO samples, then learns; the local learner takes the CPUs that the algorithm's process and
its training EnvRunners hold on this machine (`learner_threads`), read from the Tune trial's
placement group when there is one.
"""

from __future__ import annotations

import os

import pytest
import ray
import torch
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from rllib_altruism import IPPOConfig
from rllib_altruism.torch.learner import cpus_of_the_sampling_loop, learner_threads

CORES = len(os.sched_getaffinity(0))


def config(**learners) -> IPPOConfig:
    env_runners = learners.pop("num_env_runners", 1)
    return IPPOConfig().env_runners(num_env_runners=env_runners).learners(**learners)


def test_a_number_of_learner_cpus_is_taken_as_it_is():
    assert learner_threads(config(num_cpus_per_learner=3)) == 3
    assert learner_threads(config(num_cpus_per_learner=0.5)) == 1


def test_a_remote_learner_keeps_its_one_cpu():
    assert learner_threads(config(num_learners=2)) == 1


@pytest.mark.parametrize(("env_runners", "cpus"), [(0, 1), (1, 2), (3, 4)])
def test_the_local_learner_takes_its_process_and_its_env_runners_cpus(env_runners, cpus):
    assert learner_threads(config(num_env_runners=env_runners)) == min(cpus, CORES)


def test_the_local_learner_takes_no_more_than_the_cores_it_may_run_on():
    many = IPPOConfig().env_runners(num_env_runners=4 * CORES, num_cpus_per_env_runner=1)
    assert cpus_of_the_sampling_loop(many) == CORES


@ray.remote(num_cpus=0)
def _sampling_loop_cpus_in_the_group(config) -> int:
    return cpus_of_the_sampling_loop(config)


@pytest.mark.parametrize(
    ("bundle_cpus", "env_runners", "cpus"),
    [([1, 1], 0, 1), ([1, 1], 1, 2), ([1, 1], 3, 2), ([1, 0.5], 1, 1)],
)
def test_in_a_placement_group_its_bundles_count_not_the_config(
    ray_session, bundle_cpus, env_runners, cpus
):
    """A trial's group of [main, EnvRunner] bundles: the learner counts the main bundle and
    as many EnvRunner bundles as the config has, none beyond the group's, with the CPUs the
    group holds (half a CPU for the EnvRunner: 1.5 in all, one thread; the config alone
    would say 2)."""
    group = ray.util.placement_group([{"CPU": c} for c in bundle_cpus])
    try:
        ray.get(group.ready(), timeout=60)
        strategy = PlacementGroupSchedulingStrategy(group, placement_group_bundle_index=0)
        counted = ray.get(
            _sampling_loop_cpus_in_the_group.options(scheduling_strategy=strategy).remote(
                config(num_env_runners=env_runners)
            )
        )
    finally:
        ray.util.remove_placement_group(group)
    assert counted == min(cpus, CORES)


def test_the_learner_sets_torch_to_its_threads(ray_session):
    tiny = (
        IPPOConfig()
        .environment("FreeformReconfig-v1", env_config={"num_modules": 4, "max_steps": 20})
        .env_runners(num_env_runners=1)
        .training(train_batch_size=200, minibatch_size=100, num_epochs=1)
    )
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    algo = tiny.build_algo()
    try:
        # The local learner was built in this process.
        assert torch.get_num_threads() == min(2, CORES)
    finally:
        algo.stop()
        torch.set_num_threads(before)
