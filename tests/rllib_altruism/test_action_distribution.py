"""The action distributions: GatedGaussian's maths against plain references, and the catalog
that gives the RLModule its distribution and starting log-std."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

from rllib_altruism import IPPOConfig
from rllib_altruism.action_distribution import (
    GATED,
    GAUSSIAN,
    MODEL_ACTION_DISTRIBUTION,
    MODEL_INITIAL_LOG_STD,
    MODEL_LOG_STD_SCHEDULE,
    GatedGaussian,
    NeighbourPPOCatalog,
    log_std_at,
)
from rllib_altruism.rl_module import NeighbourPPOTorchRLModule

ACTION_SPACE = gym.spaces.Box(-1, 1, (3,), np.float32)


def inputs(rows=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(rows, 5, generator=generator)


def normal_logpdf(x, mean, std):
    return -0.5 * ((x - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)


def test_logp_is_the_mixed_density_written_out():
    logits = inputs()
    dist = GatedGaussian.from_logits(logits)
    actions = torch.tensor(
        [[0.3, -0.2, 1.0], [0.0, 0.0, -1.0], [0.9, 0.1, 0.5], [5.0, 5.0, -0.2], [0.1, 0.1, 1]] * 2,
        dtype=torch.float32,
    )[: len(logits)]
    got = dist.logp(actions).numpy()
    for row, (logit, action) in enumerate(zip(logits.numpy(), actions.numpy(), strict=True)):
        q = 1 / (1 + math.exp(-logit[4]))
        if action[2] > 0:  # went: log q + the velocity's Gaussian log-density
            expected = math.log(q) + sum(
                normal_logpdf(action[k], logit[k], math.exp(logit[2 + k])) for k in range(2)
            )
        else:  # held: log(1 - q), whatever velocity the row carries
            expected = math.log(1 - q)
        assert got[row] == pytest.approx(expected, rel=1e-5, abs=1e-5)


def test_samples_hold_with_no_velocity_and_go_with_the_logit_s_probability():
    torch.manual_seed(0)
    logits = torch.tensor([[0.5, -0.5, -1.0, -1.0, 1.0]]).repeat(20000, 1)
    actions = GatedGaussian.from_logits(logits).sample()
    going = actions[:, 2] > 0
    assert set(actions[:, 2].unique().tolist()) == {-1.0, 1.0}
    assert going.float().mean().item() == pytest.approx(1 / (1 + math.exp(-1.0)), abs=0.01)
    assert torch.all(actions[~going, :2] == 0)
    assert actions[going, 0].mean().item() == pytest.approx(0.5, abs=0.02)
    assert actions[going, 1].std().item() == pytest.approx(math.exp(-1.0), abs=0.02)


def test_entropy_is_minus_the_mean_logp_of_its_samples():
    torch.manual_seed(1)
    logits = inputs(rows=3, seed=3)
    dist = GatedGaussian.from_logits(logits.repeat_interleave(40000, dim=0))
    samples = dist.sample()
    monte_carlo = -dist.logp(samples).reshape(3, -1).mean(dim=1)
    exact = GatedGaussian.from_logits(logits).entropy()
    np.testing.assert_allclose(monte_carlo.numpy(), exact.numpy(), atol=0.03)


def test_kl_is_the_expected_log_ratio_over_its_samples():
    torch.manual_seed(2)
    p_logits, q_logits = inputs(rows=3, seed=4), inputs(rows=3, seed=5) * 0.5
    p = GatedGaussian.from_logits(p_logits.repeat_interleave(40000, dim=0))
    q = GatedGaussian.from_logits(q_logits.repeat_interleave(40000, dim=0))
    samples = p.sample()
    monte_carlo = (p.logp(samples) - q.logp(samples)).reshape(3, -1).mean(dim=1)
    exact = GatedGaussian.from_logits(p_logits).kl(GatedGaussian.from_logits(q_logits))
    np.testing.assert_allclose(monte_carlo.numpy(), exact.numpy(), rtol=0.02, atol=0.03)
    assert torch.all(exact >= 0)


def test_the_mode_goes_iff_going_is_likelier_with_the_mean_velocity():
    logits = torch.tensor([[0.4, -0.3, 0.0, 0.0, 2.0], [0.4, -0.3, 0.0, 0.0, -0.1]])
    mode = GatedGaussian.from_logits(logits).to_deterministic().sample()
    np.testing.assert_allclose(mode.numpy(), [[0.4, -0.3, 1.0], [0.0, 0.0, -1.0]])


def test_gated_refuses_another_action_space():
    with pytest.raises(ValueError, match=r"\(vx, vy, go\) Box action of shape \(3,\)"):
        GatedGaussian.required_input_dim(gym.spaces.Box(-1, 1, (2,), np.float32))


def build_module(**model_config):
    return RLModuleSpec(
        module_class=NeighbourPPOTorchRLModule,
        catalog_class=NeighbourPPOCatalog,
        observation_space=gym.spaces.Box(-1, 1, (8,), np.float32),
        action_space=ACTION_SPACE,
        model_config={"fcnet_hiddens": [16], "head_fcnet_hiddens": [], **model_config},
    ).build()


def last_bias(module):
    return [layer for layer in module.pi.modules() if isinstance(layer, torch.nn.Linear)][-1].bias


@pytest.mark.parametrize(
    "name, width, log_stds", [(GAUSSIAN, 6, slice(3, 6)), (GATED, 5, slice(2, 4))]
)
def test_the_catalog_sizes_the_head_and_starts_its_log_std(name, width, log_stds):
    torch.manual_seed(0)
    started = build_module(**{MODEL_ACTION_DISTRIBUTION: name, MODEL_INITIAL_LOG_STD: -1.5})
    torch.manual_seed(0)
    plain = build_module(**{MODEL_ACTION_DISTRIBUTION: name})
    expected_class = GatedGaussian if name == GATED else plain.get_train_action_dist_cls()
    assert started.get_train_action_dist_cls() is expected_class
    assert name == GATED or expected_class.__name__ == "TorchDiagGaussian"
    obs = torch.rand(4, 8) * 2 - 1
    with torch.no_grad():
        ours = started.forward_inference({"obs": obs})["action_dist_inputs"]
        theirs = plain.forward_inference({"obs": obs})["action_dist_inputs"]
        shift = -1.5 - last_bias(plain)[log_stds]
    assert ours.shape == (4, width)
    # only the log-std outputs' bias moved, to -1.5: the rest of the network is the same
    means = [i for i in range(width) if i not in range(width)[log_stds]]
    torch.testing.assert_close(ours[:, means], theirs[:, means])
    torch.testing.assert_close(ours[:, log_stds] - theirs[:, log_stds], shift.expand(4, -1))
    torch.testing.assert_close(last_bias(started)[log_stds], torch.full_like(shift, -1.5))


def test_without_initial_log_std_the_head_is_rllib_s():
    torch.manual_seed(0)
    ours = build_module()
    torch.manual_seed(0)
    plain = build_module(**{MODEL_INITIAL_LOG_STD: None})
    for a, b in zip(ours.state_dict().values(), plain.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize(
    "model_config, fault",
    [
        ({MODEL_ACTION_DISTRIBUTION: "beta"}, "action_distribution'] is 'beta'"),
        ({MODEL_INITIAL_LOG_STD: "small"}, "initial_log_std'] must be a number"),
        ({MODEL_INITIAL_LOG_STD: 25.0}, "initial_log_std'] must be a number"),
        ({MODEL_LOG_STD_SCHEDULE: [[0, -1.0]]}, "needs model_config\\['free_log_std'\\]"),
        (
            {"free_log_std": True, MODEL_LOG_STD_SCHEDULE: [[0, -1.0], [10, 30.0]]},
            "log-std 30.0 is not a number",
        ),
        (
            {"free_log_std": True, MODEL_LOG_STD_SCHEDULE: [[100, -1.0], [10, -2.0]]},
            "must start at 0 or later and not decrease",
        ),
        ({"free_log_std": True, MODEL_LOG_STD_SCHEDULE: "down"}, "list of \\[world_steps"),
        (
            {
                "free_log_std": True,
                MODEL_LOG_STD_SCHEDULE: [[0, -1.0]],
                MODEL_ACTION_DISTRIBUTION: GATED,
            },
            "gaussian action distribution only",
        ),
    ],
)
def test_the_config_names_a_bad_setting(model_config, fault):
    config = IPPOConfig().environment("FreeformReconfig-v1").rl_module(model_config=model_config)
    with pytest.raises(ValueError, match=fault):
        config.validate()


def test_the_log_std_schedule_is_linear_between_its_points_and_flat_beyond():
    schedule = [[0, 0.0], [100, -2.0], [300, -3.0]]
    assert log_std_at(schedule, 0) == 0.0
    assert log_std_at(schedule, 50) == pytest.approx(-1.0)
    assert log_std_at(schedule, 200) == pytest.approx(-2.5)
    assert log_std_at(schedule, 10_000) == -3.0
    assert log_std_at([[0, -1.5]], 123) == -1.5


def test_a_scheduled_log_std_starts_at_the_schedule_and_gets_no_gradient():
    module = build_module(free_log_std=True, **{MODEL_LOG_STD_SCHEDULE: [[0, -0.5], [1000, -3.0]]})
    torch.testing.assert_close(module.pi.log_std.detach(), torch.full((3,), -0.5))
    output = module.forward_train({"obs": torch.rand(5, 8)})["action_dist_inputs"]
    dist = module.get_train_action_dist_cls().from_logits(output)
    (-dist.logp(torch.zeros(5, 3)).mean()).backward()
    assert torch.count_nonzero(module.pi.log_std.grad) == 0
    assert any(
        torch.count_nonzero(p.grad) for n, p in module.named_parameters() if n != "pi.log_std"
    )
    optimizer = torch.optim.Adam(module.parameters(), lr=0.1)
    optimizer.step()
    torch.testing.assert_close(module.pi.log_std.detach(), torch.full((3,), -0.5))
