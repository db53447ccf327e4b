"""The NeighbourPPO loss: done rows (the env ignored their action) leave the policy terms only.

A real `NeighbourPPOTorchLearner` (built without Ray) on hand-made batches of the env's spaces.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_altruism import AltruismPPOConfig
from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    GLOBAL_VALUE_TARGETS,
    MEAN_FIELD_VALUE_TARGETS,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.torch.learner import _standardised, _valid_rows

OBS = gym.spaces.Box(-1, 1, (43,), np.float32)
ACTIONS = gym.spaces.Box(-1, 1, (3,), np.float32)
NUM_ROBOTS = 4


@pytest.fixture(scope="module")
def learner():
    config = (
        AltruismPPOConfig()
        .environment(
            observation_space=OBS, action_space=ACTIONS, env_config={"num_modules": NUM_ROBOTS}
        )
        .rl_module(model_config={"fcnet_hiddens": [16]})
    )
    learner = config.build_learner(env=None, spaces={config.module_id: (OBS, ACTIONS)})
    return learner


def module_of(learner):
    return learner.module[learner.config.module_id].unwrapped()


def batch_of(module, rows: int, acted: bool, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)

    def noise(*shape):
        return torch.randn(*shape, generator=generator)

    batch = {
        Columns.OBS: torch.rand(rows, 43, generator=generator) * 2 - 1,
        Columns.ACTIONS: torch.rand(rows, 3, generator=generator) * 2 - 1,
    }
    with torch.no_grad():  # a behaviour policy a little off the current one
        logits = module.forward_train(batch)[Columns.ACTION_DIST_INPUTS]
        behaviour_logits = logits + 0.1 * noise(*logits.shape)
        dist = module.get_train_action_dist_cls().from_logits(behaviour_logits)
        batch[Columns.ACTION_LOGP] = dist.logp(batch[Columns.ACTIONS])
    batch.update(
        {
            Columns.ACTION_DIST_INPUTS: behaviour_logits,
            Columns.LOSS_MASK: torch.ones(rows, dtype=torch.bool),
            ACTED: torch.full((rows,), acted),
            Postprocessing.ADVANTAGES: noise(rows),
            Postprocessing.VALUE_TARGETS: noise(rows),
            MEAN_FIELD_VALUE_TARGETS: noise(rows),
            GLOBAL_VALUE_TARGETS: noise(rows),
        }
    )
    return batch


def concatenated(first: dict, second: dict) -> dict:
    return {key: torch.cat([first[key], second[key]]) for key in first}


def gradients(learner, batch: dict) -> dict[str, torch.Tensor]:
    module, module_id = module_of(learner), learner.config.module_id
    module.zero_grad()
    loss = learner.compute_loss_for_module(
        module_id=module_id,
        config=learner.config.get_config_for_module(module_id),
        batch=batch,
        fwd_out=module.forward_train(batch),
    )
    loss.backward()
    return {name: p.grad.clone() for name, p in module.named_parameters() if p.grad is not None}


def actor(grads: dict) -> dict:
    return {k: v for k, v in grads.items() if k.startswith(("pi.", "encoder.actor_encoder"))}


def critic(grads: dict) -> dict:
    return {k: v for k, v in grads.items() if k.startswith(("vf", "encoder.critic_encoder"))}


def test_done_rows_do_not_change_the_policy_gradient(learner):
    module = module_of(learner)
    acting = batch_of(module, 12, acted=True, seed=0)
    done = batch_of(module, 30, acted=False, seed=1)  # advantages of any size: ignored
    done[Postprocessing.ADVANTAGES] *= 100.0
    without, with_done = gradients(learner, acting), gradients(learner, concatenated(acting, done))
    assert actor(without)
    for name, grad in actor(without).items():
        torch.testing.assert_close(with_done[name], grad, msg=f"policy gradient of {name}")
    # the same rows marked as acting do move it: the test can tell the two apart
    done[ACTED] = torch.ones_like(done[ACTED])
    moved = actor(gradients(learner, concatenated(acting, done)))
    assert any(not torch.allclose(moved[k], v) for k, v in actor(without).items())


def test_done_rows_still_train_the_value_heads(learner):
    module = module_of(learner)
    acting = batch_of(module, 12, acted=True, seed=0)
    done = batch_of(module, 30, acted=False, seed=1)
    without, with_done = gradients(learner, acting), gradients(learner, concatenated(acting, done))
    assert {"vf_mean_field.net.mlp.0.weight", "vf_global.net.mlp.0.weight"} <= set(critic(without))
    for name, grad in critic(without).items():
        assert not torch.allclose(with_done[name], grad), f"{name} ignores the done rows"


def test_meta_step_reads_the_acting_rows_only():
    rows = 6
    generator = torch.Generator().manual_seed(2)
    batch = {
        Columns.LOSS_MASK: torch.tensor([True] * 5 + [False]),
        ACTED: torch.tensor([True, True, False, True, False, True]),
        Postprocessing.ADVANTAGES: torch.zeros(rows),
        OWN_ADVANTAGES: torch.randn(rows, generator=generator),
        NEIGHBOUR_ADVANTAGES: torch.randn(rows, generator=generator),
        GLOBAL_ADVANTAGES: torch.randn(rows, generator=generator),
        ROBOT_INDEX: torch.tensor([0, 1, 1, 2, 3, 3]),
    }
    valid = _valid_rows(batch)
    assert valid.tolist() == [True, True, False, True, False, False]
    # a done row's advantage does not move the standardisation the meta objective sees
    moved = dict(batch, **{OWN_ADVANTAGES: batch[OWN_ADVANTAGES].clone()})
    moved[OWN_ADVANTAGES][2] += 50.0
    torch.testing.assert_close(
        _standardised(moved[OWN_ADVANTAGES], valid)[valid],
        _standardised(batch[OWN_ADVANTAGES], valid)[valid],
    )
