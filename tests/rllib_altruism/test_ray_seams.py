"""The places where this package relies on Ray's private API, checked against the installed
Ray: if Ray changes underneath, these fail and say which seam needs a new way in."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import ray
import torch
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

from rllib_altruism.learner import RAY_TRAIN_BATCH_METHOD, report_train_batch
from rllib_altruism.studies import launch

OBS = gym.spaces.Box(-1, 1, (5,), np.float32)
ACTIONS = gym.spaces.Box(-1, 1, (2,), np.float32)
ROWS = 16


@report_train_batch
class RecordingLearner(PPOTorchLearner):
    """PPO's learner that writes down the order in which `update()` calls it."""

    events: list

    def before_gradient_based_update(self, *, timesteps):
        self.events.append("before")
        super().before_gradient_based_update(timesteps=timesteps)

    def on_train_batch(self, batch):
        self.events.append(("train batch", batch))

    def compute_loss_for_module(self, *, module_id, config, batch, fwd_out):
        self.events.append(("loss", len(batch[Columns.OBS])))
        return super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )

    def after_gradient_based_update(self, *, timesteps):
        self.events.append("after")
        super().after_gradient_based_update(timesteps=timesteps)


def ppo_rows(learner) -> dict:
    rng = np.random.default_rng(0)
    module = learner.module[DEFAULT_MODULE_ID]
    observations = rng.uniform(-1, 1, (ROWS, 5)).astype(np.float32)
    actions = rng.uniform(-1, 1, (ROWS, 2)).astype(np.float32)
    with torch.no_grad():
        logits = module.forward_train({Columns.OBS: torch.from_numpy(observations)})[
            Columns.ACTION_DIST_INPUTS
        ]
        logp = (
            module.get_train_action_dist_cls().from_logits(logits).logp(torch.from_numpy(actions))
        )
    return {
        Columns.OBS: observations,
        Columns.ACTIONS: actions,
        Columns.ACTION_DIST_INPUTS: logits.numpy(),
        Columns.ACTION_LOGP: logp.numpy(),
        Postprocessing.ADVANTAGES: rng.normal(size=ROWS).astype(np.float32),
        Postprocessing.VALUE_TARGETS: rng.normal(size=ROWS).astype(np.float32),
    }


def test_learner_update_hands_report_train_batch_the_whole_batch_before_the_first_step():
    config = (
        PPOConfig()
        .environment(observation_space=OBS, action_space=ACTIONS)
        .training(learner_class=RecordingLearner, train_batch_size_per_learner=ROWS)
        .rl_module(model_config={"fcnet_hiddens": [8]})
    )
    learner = config.build_learner(env=None, spaces={DEFAULT_MODULE_ID: (OBS, ACTIONS)})
    learner.build()
    learner.events = []
    batch = MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(ppo_rows(learner))}, env_steps=ROWS)
    learner.update(
        batch=batch,
        timesteps={NUM_ENV_STEPS_SAMPLED_LIFETIME: ROWS},
        minibatch_size=ROWS // 2,
        num_epochs=1,
    )

    events = learner.events
    kinds = [event if isinstance(event, str) else event[0] for event in events]
    broken = (
        f"Ray {ray.__version__}'s Learner.update() no longer builds its train batch with "
        f"{RAY_TRAIN_BATCH_METHOD}() once, after before_gradient_based_update and before the "
        f"first loss (calls: {kinds}); the meta step's seam, "
        "rllib_altruism.learner.report_train_batch, needs another way in"
    )
    assert kinds[:2] == ["before", "train batch"] and kinds[-1] == "after", broken
    assert kinds.count("train batch") == 1 and set(kinds[2:-1]) == {"loss"}, broken
    train_batch = events[1][1]
    assert isinstance(train_batch, MultiAgentBatch), broken
    assert len(train_batch.policy_batches[DEFAULT_MODULE_ID]) == ROWS, broken
    assert sum(event[1] for event in events[2:-1]) == ROWS, broken  # its rows are the steps'


def test_report_train_batch_refuses_a_learner_without_the_hook():
    with pytest.raises(RuntimeError, match=f"no {RAY_TRAIN_BATCH_METHOD}"):
        report_train_batch(type("NotALearner", (), {}))


LOOPBACK_SEAM = """
import json, os
from ray._private import ray_constants, services
from rllib_altruism.studies.launch import ray_takes_clusters_for_unsupported

switch = ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR
state = lambda: (os.environ.get(switch), ray_constants.ENABLE_RAY_CLUSTER)
before = state()
with ray_takes_clusters_for_unsupported():
    inside = services.get_node_ip_address()
print(json.dumps({"switch": switch, "inside": inside, "restored": before == state()}))
"""


def test_ray_takes_the_loopback_address_while_it_believes_clusters_unsupported():
    """In a fresh interpreter (no Ray node yet, so Ray must choose an address)."""
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    done = subprocess.run(
        [sys.executable, "-c", LOOPBACK_SEAM], capture_output=True, text=True, timeout=120, env=env
    )
    broken = (
        f"Ray {ray.__version__} no longer behaves as rllib_altruism.studies.launch."
        "ray_takes_clusters_for_unsupported relies on, so start_local_ray may bind a local Ray "
        "to every interface"
    )
    assert done.returncode == 0, f"{broken}: {done.stderr.strip().splitlines()[-1:]}"
    outcome = json.loads(done.stdout.strip().splitlines()[-1])
    assert outcome["switch"] == launch.RAY_CLUSTER_SWITCH, f"{broken}: the switch is now {outcome}"
    assert outcome["inside"] in launch.LOOPBACK_ADDRESSES, f"{broken}: the node took {outcome}"
    assert outcome["restored"], "the switch and the constant must be restored on exit"


def test_the_sampling_fast_paths_find_the_rllib_internals_they_read():
    """`SlotEnvRunner._make_on_episode_callback` overrides RLlib's per-episode callback
    method (and reads its ``_callbacks``); the connector fast paths read an episode's running
    observation list and the attributes RLlib's own pieces keep their settings in. The
    fast-path tests compare against RLlib's code end to end; this names the seam that moved."""
    import inspect

    from ray.rllib.connectors.common import BatchIndividualItems
    from ray.rllib.connectors.env_to_module import AddObservationsFromEpisodesToBatch
    from ray.rllib.connectors.module_to_env import NormalizeAndClipActions
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
    from ray.rllib.env.single_agent_episode import SingleAgentEpisode

    method = SingleAgentEnvRunner._make_on_episode_callback
    assert list(inspect.signature(method).parameters) == ["self", "which", "idx", "episodes"]
    assert "self._callbacks" in inspect.getsource(SingleAgentEnvRunner.__init__)
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=np.ones(3))
    assert isinstance(episode.observations.data, list) and episode.observations.data[-1][0] == 1
    assert hasattr(AddObservationsFromEpisodesToBatch(), "_as_learner_connector")
    assert hasattr(BatchIndividualItems(), "_multi_agent")
    clip = NormalizeAndClipActions(normalize_actions=True, clip_actions=False)
    clip.input_action_space = ACTIONS
    assert clip._action_space_struct == ACTIONS


def test_the_experiment_checker_and_the_population_find_the_ray_internals_they_read():
    """`registered_with_tune`, `is_deprecated_setting`, `translated_setting_name`,
    `model_config_auto_includes` and `checkpoint_wants` each stand for one private Ray/RLlib
    name: if one moved, its test says which."""
    from ray.tune.registry import ENV_CREATOR, TRAINABLE_CLASS

    import rllib_altruism
    from rllib_altruism.studies.experiment import (
        is_deprecated_setting,
        model_config_auto_includes,
        registered_with_tune,
        translated_setting_name,
    )
    from rllib_altruism.studies.meta import PopulationAltruismPPO, checkpoint_wants

    assert registered_with_tune(TRAINABLE_CLASS, "AltruismPPO")
    assert registered_with_tune(ENV_CREATOR, rllib_altruism.ENV_NAME)
    assert not registered_with_tune(TRAINABLE_CLASS, "NoSuchAlgorithm")
    # PPOConfig keeps its removed settings under RLlib's sentinel, e.g. `simple_optimizer`.
    assert is_deprecated_setting(PPOConfig().simple_optimizer)
    assert not is_deprecated_setting(PPOConfig().lr)
    assert translated_setting_name(PPOConfig(), "lambda") == "lambda_"
    assert translated_setting_name(PPOConfig(), "num_workers") == "num_env_runners"
    includes = model_config_auto_includes(rllib_altruism.AltruismPPOConfig)
    assert isinstance(includes, dict) and includes, "AltruismPPO adds its model_config keys"
    member = PopulationAltruismPPO.__new__(PopulationAltruismPPO)  # no Ray: no set-up runs
    assert checkpoint_wants(member, "applied", None, None)
    assert not checkpoint_wants(member, "applied", ["other"], None)
    assert not checkpoint_wants(member, "applied", None, ["applied"])


def test_the_env_runner_looks_its_unbatch_up_at_each_step():
    """`rllib_altruism.env.rows_unbatched_at_once` swaps the module-level ``unbatch`` of
    RLlib's SingleAgentEnvRunner module, which its sampling loop calls by that name."""
    import inspect

    from ray.rllib.env import single_agent_env_runner
    from ray.rllib.utils.spaces.space_utils import unbatch

    from rllib_altruism.env import rows_unbatched_at_once, unbatch_rows

    assert single_agent_env_runner.unbatch is unbatch
    source = inspect.getsource(single_agent_env_runner.SingleAgentEnvRunner._sample)
    assert "unbatch(observations), unbatch(actions)" in source
    with rows_unbatched_at_once():
        assert single_agent_env_runner.unbatch is unbatch_rows
    assert single_agent_env_runner.unbatch is unbatch
