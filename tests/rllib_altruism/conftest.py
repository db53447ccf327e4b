"""Shared fixtures of the rllib_altruism tests."""

import pytest
import ray
import torch


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the whole test session: a Ray start costs seconds on this machine.

    Bound to loopback with the dashboard off (the project's safety default). Torch in this
    process (learners and EnvRunners built with ``num_env_runners=0``) gets one thread: with
    more it spins against the Ray workers on this two-core machine, many times slower.
    """
    torch.set_num_threads(1)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        address="local",
        _node_ip_address="127.0.0.1",
    )
    yield
    ray.shutdown()
