"""SlotEnvRunner skips RLlib's per-slot on_episode_step calls only when nothing defines them."""

from __future__ import annotations

import ray.rllib.env.single_agent_env_runner as rllib_runner_module
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

from rllib_altruism import ENV_NAME, IPPOConfig
from rllib_altruism.callbacks import NeighbourPPOMetricsCallback
from rllib_altruism.env import SlotEnvRunner

STEPS = 3 * 24  # 3 world steps of 2 worlds of 12 robots


class CountingSteps(NeighbourPPOMetricsCallback):
    calls = 0

    def on_episode_step(self, **kwargs):
        type(self).calls += 1


def config(**callbacks):
    return (
        IPPOConfig()
        .environment(ENV_NAME, env_config={"pair": "line_to_U", "max_steps": 2})
        .env_runners(num_envs_per_env_runner=2)
        .callbacks(**callbacks)
        .debugging(seed=0)
    )


def sample(config):
    runner = SlotEnvRunner(config=config)
    try:
        runner.sample(num_timesteps=STEPS, random_actions=True)
    finally:
        runner.stop()


def made_callbacks(monkeypatch) -> list[str]:
    made = []
    rllib_make_callback = rllib_runner_module.make_callback

    def recording(which, *args, **kwargs):
        made.append(which)
        return rllib_make_callback(which, *args, **kwargs)

    monkeypatch.setattr(rllib_runner_module, "make_callback", recording)
    return made


def test_no_on_episode_step_is_made_when_no_callback_defines_it(monkeypatch):
    made = made_callbacks(monkeypatch)
    sample(config())
    assert "on_episode_step" not in made
    assert made.count("on_episode_start") >= 24 and "on_episode_end" in made


def test_a_callback_that_defines_it_gets_every_call_rllib_makes(monkeypatch):
    CountingSteps.calls = 0
    sample(config(callbacks_class=CountingSteps))
    ours = CountingSteps.calls
    # the same sampling with RLlib's own method in place of ours
    monkeypatch.setattr(
        SlotEnvRunner, "_make_on_episode_callback", SingleAgentEnvRunner._make_on_episode_callback
    )
    CountingSteps.calls = 0
    sample(config(callbacks_class=CountingSteps))
    assert ours == CountingSteps.calls > 24


def test_a_callback_function_for_it_is_called():
    steps = []
    sample(config(on_episode_step=lambda **kwargs: steps.append(kwargs["env_index"])))
    assert sorted(set(steps)) == list(range(24))


def test_our_metrics_callback_leaves_it_undefined():
    # if it defined one, the skip above would never happen
    assert NeighbourPPOMetricsCallback.on_episode_step is RLlibCallback.on_episode_step
