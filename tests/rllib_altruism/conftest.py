"""Shared fixtures of the rllib_altruism tests."""

import pytest
import ray


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the whole test session: a Ray start costs seconds on this machine.

    Bound to loopback with the dashboard off (the project's safety default).
    """
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        address="local",
        _node_ip_address="127.0.0.1",
    )
    yield
    ray.shutdown()
