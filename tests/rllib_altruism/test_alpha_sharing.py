"""AltruismPPO's ``alpha_sharing``: the shared meta step against the per-robot one.

Real `NeighbourPPOTorchLearner`s built without Ray, on hand-made batches: the shared step's
gradient is the mean of the per-robot gradients (a plain loop over robots), its alphas stay
equal step after step and inside ``alpha_bounds``; the settings are validated. One tiny Ray
run checks the option end to end (one iteration).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns

import rllib_altruism
from rllib_altruism import AltruismPPOConfig
from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.mixing import ALPHA_PERSONAL, ALPHA_SHARED
from rllib_altruism.studies.meta import MetaSettings, population_param_space

OBS = gym.spaces.Box(-1, 1, (43,), np.float32)
ACTIONS = gym.spaces.Box(-1, 1, (3,), np.float32)
NUM_ROBOTS = 5
ROWS = 40


def learner_with(alpha_sharing: str, **training):
    config = (
        AltruismPPOConfig()
        .environment(
            observation_space=OBS, action_space=ACTIONS, env_config={"num_modules": NUM_ROBOTS}
        )
        .training(meta_step=True, initial_alpha=0.2, alpha_sharing=alpha_sharing, **training)
        .rl_module(model_config={"fcnet_hiddens": [16]})
    )
    return config.build_learner(env=None, spaces={config.module_id: (OBS, ACTIONS)})


def module_of(learner):
    return learner.module[learner.config.module_id].unwrapped()


def meta_batch(module, seed: int) -> dict:
    """A batch of every robot but the last (it has no rows, as a robot done at reset), with a
    behaviour policy a little off the module's and a few rows that did not act."""
    generator = torch.Generator().manual_seed(seed)
    batch = {
        Columns.OBS: torch.rand(ROWS, 43, generator=generator) * 2 - 1,
        Columns.ACTIONS: torch.rand(ROWS, 3, generator=generator) * 2 - 1,
    }
    with torch.no_grad():
        batch[Columns.ACTION_LOGP] = module.action_log_probs(batch) + 0.1 * torch.randn(
            ROWS, generator=generator
        )
    batch.update(
        {
            Columns.LOSS_MASK: torch.ones(ROWS, dtype=torch.bool),
            ACTED: torch.rand(ROWS, generator=generator) > 0.2,
            GLOBAL_ADVANTAGES: torch.randn(ROWS, generator=generator),
            OWN_ADVANTAGES: torch.randn(ROWS, generator=generator),
            NEIGHBOUR_ADVANTAGES: torch.randn(ROWS, generator=generator),
            ROBOT_INDEX: torch.randint(0, NUM_ROBOTS - 1, (ROWS,), generator=generator),
        }
    )
    return batch


def meta_step(learner, batch: dict, seed: int) -> np.ndarray:
    """One meta step after a made-up "PPO update" (every weight nudged); its gradient."""
    module, module_id = module_of(learner), learner.config.module_id
    learner._parameters_before_update = {
        module_id: [p.detach().clone() for p in module.parameters()]
    }
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    learner._meta_step_for_module(module_id, module, batch)
    parameter, _ = learner._meta_optimisers[module_id]
    return parameter.grad.detach().numpy().copy()


def test_the_shared_gradient_is_the_mean_of_the_per_robot_gradients():
    personal, shared = learner_with(ALPHA_PERSONAL), learner_with(ALPHA_SHARED)
    module_of(shared).load_state_dict(module_of(personal).state_dict())
    batch = meta_batch(module_of(personal), seed=0)

    per_robot = meta_step(personal, batch, seed=1)
    common = meta_step(shared, batch, seed=1)

    assert per_robot[-1] == 0  # the robot without rows gets no gradient of its own ...
    assert np.ptp(per_robot[:-1]) > 1e-6, "the robots' gradients agree: no test"
    # ... but the mean over all N robots, as every other robot
    expected = np.full(NUM_ROBOTS, sum(per_robot[i] for i in range(NUM_ROBOTS)) / NUM_ROBOTS)
    np.testing.assert_allclose(common, expected, rtol=1e-5, atol=1e-8)


def test_shared_alphas_stay_equal_and_move_step_after_step():
    shared, personal = learner_with(ALPHA_SHARED), learner_with(ALPHA_PERSONAL)
    module_of(personal).load_state_dict(module_of(shared).state_dict())
    for step in range(4):
        meta_step(shared, meta_batch(module_of(shared), seed=10 + step), seed=20 + step)
        meta_step(personal, meta_batch(module_of(personal), seed=10 + step), seed=20 + step)
    alpha = module_of(shared).get_alpha()
    assert np.ptp(alpha) == 0, alpha
    assert abs(alpha[0] - 0.2) > 1e-4, "the shared alpha did not move"
    assert np.ptp(module_of(personal).get_alpha()) > 1e-4, "the per-robot control stayed equal"


def test_the_shared_alpha_stops_at_the_bounds():
    shared = learner_with(ALPHA_SHARED, meta_lr=5.0, alpha_bounds=(-0.3, 0.3))
    for step in range(3):
        meta_step(shared, meta_batch(module_of(shared), seed=30 + step), seed=40 + step)
    alpha = module_of(shared).get_alpha()
    assert np.ptp(alpha) == 0
    assert abs(alpha[0]) == pytest.approx(0.3), alpha


def validated(config):
    config.environment(rllib_altruism.ENV_NAME, env_config={"num_modules": 4}).validate()


def test_alpha_sharing_is_personal_by_default_and_validated():
    assert AltruismPPOConfig().alpha_sharing == ALPHA_PERSONAL
    with pytest.raises(ValueError, match="alpha_sharing must be one of .* got 'common'"):
        validated(AltruismPPOConfig().training(alpha_sharing="common"))


def test_a_shared_alpha_refuses_different_initial_alphas():
    with pytest.raises(ValueError, match=r"initial_alpha \{1: 0.1\} gives them different"):
        validated(AltruismPPOConfig().training(alpha_sharing=ALPHA_SHARED, initial_alpha={1: 0.1}))
    validated(AltruismPPOConfig().training(alpha_sharing=ALPHA_SHARED, initial_alpha=0.1))


def test_the_population_loop_refuses_a_shared_alpha():
    config = AltruismPPOConfig().training(alpha_sharing=ALPHA_SHARED).to_dict()
    with pytest.raises(ValueError, match="alpha_sharing 'shared': the population loop"):
        population_param_space(config, MetaSettings(population_size=2))


def test_a_shared_run_keeps_one_alpha_and_refuses_to_split_it(ray_session):
    algo = (
        AltruismPPOConfig()
        .environment(rllib_altruism.ENV_NAME, env_config={"num_modules": 4, "max_steps": 20})
        .env_runners(num_env_runners=0)
        .training(
            train_batch_size=100,
            minibatch_size=100,
            num_epochs=1,
            meta_step=True,
            meta_lr=0.05,
            alpha_sharing=ALPHA_SHARED,
            learn_from_done_rows=True,
        )
        .debugging(seed=0)
        .build_algo()
    )
    try:
        algo.train()
        alpha = algo.get_alpha()
        assert np.ptp(alpha) == 0 and alpha[0] != pytest.approx(0.5), alpha
        with pytest.raises(ValueError, match="differs between robots"):
            algo.set_alpha({0: 0.1})
        algo.set_alpha(0.1)
        np.testing.assert_allclose(algo.get_alpha(), 0.1)
    finally:
        algo.stop()
