"""The learner's torch threads: the CPUs it was given, one by default.

Not the CPUs of the EnvRunners that wait while it updates: on a shared 2-core machine two
threads made the comparison's learning half five times slower
(`rllib_altruism.torch.learner.learner_threads` gives the measurement).
"""

from __future__ import annotations

import torch

from rllib_altruism import IPPOConfig
from rllib_altruism.torch.learner import learner_threads


def test_a_number_of_learner_cpus_is_taken_as_it_is():
    assert learner_threads(IPPOConfig().learners(num_cpus_per_learner=3)) == 3
    assert learner_threads(IPPOConfig().learners(num_cpus_per_learner=0.5)) == 1


def test_by_default_a_learner_takes_one_thread_whatever_its_env_runners():
    for env_runners in (0, 1, 3):
        assert learner_threads(IPPOConfig().env_runners(num_env_runners=env_runners)) == 1


def test_the_learner_sets_torch_to_its_threads(ray_session):
    tiny = (
        IPPOConfig()
        .environment("FreeformReconfig-v1", env_config={"num_modules": 4, "max_steps": 20})
        .env_runners(num_env_runners=1)
        .training(train_batch_size=200, minibatch_size=100, num_epochs=1)
        .learners(num_cpus_per_learner=2)
    )
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    algo = tiny.build_algo()
    try:
        assert torch.get_num_threads() == 2  # the local learner was built in this process
    finally:
        algo.stop()
        torch.set_num_threads(before)
