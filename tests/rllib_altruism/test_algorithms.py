"""The four algorithms on FreeformReconfig-v1: build, train, validate, checkpoint, sync alpha.

One Ray session for the file (conftest's `ray_session`); every run is tiny (4 robots, 20-step
episodes, 200 env steps per iteration, one epoch). Each algorithm trains on each sampling path
it supports (the vector env through RLlib's SingleAgentEnvRunner, the MultiAgentEnv through
its MultiAgentEnvRunner).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core.columns import Columns
from ray.tune.registry import get_trainable_cls
from test_rl_module import module_spec, random_batch

import rllib_altruism  # noqa: F401  (registers the env and the algorithms)
from rllib_altruism import (
    IPPO,
    MFPPO,
    AltruismPPO,
    AltruismPPOConfig,
    CoPO,
    CoPOConfig,
    IPPOConfig,
    MFPPOConfig,
    NeighbourPPO,
    NeighbourPPOConfig,
)
from rllib_altruism.action_distribution import log_std_at
from rllib_altruism.callbacks import (
    ALPHA_METRICS_KEY,
    CONFLICT_RATE,
    CONGRUENCE,
    LCF_METRICS_KEY,
    NUM_WORLD_STEPS_SAMPLED_LIFETIME,
    POLICY_LOG_STD,
)
from rllib_altruism.connectors.columns import (
    GLOBAL_ADVANTAGES,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.env import SlotEnvRunner
from rllib_altruism.learner import (
    GLOBAL_VF_LOSS_KEY,
    MEAN_FIELD_VF_LOSS_KEY,
    META_GRADIENT_NORM_KEY,
)
from rllib_altruism.mixing import MIX_ALTRUISM
from rllib_altruism.neighbour_ppo import SHARED_POLICY_ID, shared_module
from rllib_altruism.torch.learner import NeighbourPPOTorchLearner

NUM_ROBOTS = 4
ENV_CONFIG = {"num_modules": NUM_ROBOTS, "max_steps": 20}


def tiny(config, num_env_runners=0, vector_sampling=None, **training):
    if vector_sampling is not None:
        config.env_runners(vector_sampling=vector_sampling)
    return (
        config.environment("FreeformReconfig-v1", env_config=ENV_CONFIG)
        .env_runners(num_env_runners=num_env_runners)
        .training(train_batch_size=200, minibatch_size=100, num_epochs=1, **training)
        .debugging(seed=0)
    )


def on_learners(algo, func) -> list:
    """`func(learner)` on every Learner of the algorithm, the results as a list."""
    return [result.get() for result in algo.learner_group.foreach_learner(func)]


def learner_alpha(algo) -> np.ndarray:
    module_id = algo.config.module_id
    return on_learners(algo, lambda learner: learner.module[module_id].unwrapped().get_alpha())[0]


def remote_alpha_of(algo) -> np.ndarray:
    """alpha as the (single) remote EnvRunner's RLModule holds it."""
    (alpha,) = algo.env_runner_group.foreach_env_runner(
        lambda runner: shared_module(runner).get_alpha(), local_env_runner=False
    )
    return alpha


def train(algo, iterations=2):
    result = None
    for _ in range(iterations):
        result = algo.train()
    return result


@pytest.mark.parametrize(
    "config_class, has_neighbour_heads, vector_sampling",
    [
        (AltruismPPOConfig, True, True),
        (AltruismPPOConfig, True, False),
        (IPPOConfig, False, True),
        (IPPOConfig, False, False),
        (MFPPOConfig, False, True),
        (MFPPOConfig, False, False),
        (CoPOConfig, True, True),
        (CoPOConfig, True, False),
    ],
)
def test_each_algorithm_trains_two_iterations(
    ray_session, config_class, has_neighbour_heads, vector_sampling
):
    algo = tiny(config_class(), vector_sampling=vector_sampling).build_algo()
    try:
        result = train(algo)
        learner = result["learners"][algo.config.module_id]
        assert np.isfinite(learner["total_loss"])
        assert (MEAN_FIELD_VF_LOSS_KEY in learner) == has_neighbour_heads
        assert (GLOBAL_VF_LOSS_KEY in learner) == has_neighbour_heads
        env_runners = result["env_runners"]
        assert 0.0 <= env_runners[CONGRUENCE] <= 1.0
        assert 0.0 <= env_runners[CONFLICT_RATE] <= 1.0
        assert (ALPHA_METRICS_KEY in env_runners) == (config_class is AltruismPPOConfig)
        assert (LCF_METRICS_KEY in env_runners) == (config_class is CoPOConfig)
        # an env step is a world step on both paths: 200 per iteration, 4 robot rows each
        assert env_runners["num_env_steps_sampled"] == 200 * (NUM_ROBOTS if vector_sampling else 1)
        assert sum(env_runners["num_agent_steps_sampled"].values()) == 200 * NUM_ROBOTS
    finally:
        algo.stop()


def test_the_vector_path_is_the_default():
    for config_class in (AltruismPPOConfig, IPPOConfig, MFPPOConfig, CoPOConfig):
        config = config_class()
        assert config.vector_sampling and not config.is_multi_agent
        assert config.env_runner_cls is SlotEnvRunner
        assert config.gym_env_vectorize_mode == "vector_entry_point"
        config.env_runners(vector_sampling=False)
        assert config.is_multi_agent and config.env_runner_cls is None
        assert config.module_id == SHARED_POLICY_ID
    # MFPPO's critic reads a world's other slots, which Learner shards could split
    with pytest.raises(ValueError, match="vector_sampling=False"):
        validated(MFPPOConfig().learners(num_learners=2))


def test_worlds_per_env_runner_default_to_the_sampling_paths_and_one_sample_call():
    for config_class in (AltruismPPOConfig, IPPOConfig, MFPPOConfig, CoPOConfig):
        config = config_class().training(train_batch_size_per_learner=8000)
        config.env_runners(num_env_runners=1)
        assert config.num_envs_per_env_runner == 20
        # the vector path fills an iteration in one sample() call per EnvRunner, uncapped
        assert config.get_rollout_fragment_length() == 8000 // 20
        config.env_runners(vector_sampling=False)
        assert config.num_envs_per_env_runner == 1  # RLlib's, that runner's fastest
        assert config.get_rollout_fragment_length() == 200  # capped (see the config)
        config.env_runners(vector_sampling=True, num_envs_per_env_runner=1)
        assert config.num_envs_per_env_runner == 1  # a file's setting wins
        # the config dict carries the setting by its public name, unset as unset
        assert config.to_dict()["num_envs_per_env_runner"] == 1
        assert config_class().to_dict()["num_envs_per_env_runner"] is None
        restored = config_class().update_from_dict(config_class().to_dict())
        restored.env_runners(vector_sampling=False)
        assert restored.num_envs_per_env_runner == 1


@pytest.mark.parametrize("worlds", [1, 3])
def test_num_envs_per_env_runner_counts_worlds(worlds):
    config = tiny(IPPOConfig()).env_runners(num_envs_per_env_runner=worlds)
    # 200 world steps per iteration = 800 slot steps, shared out over the worlds
    assert config.total_train_batch_size == 200 * NUM_ROBOTS
    assert config.get_rollout_fragment_length() == -(-200 // worlds)
    multi_agent = tiny(IPPOConfig(), vector_sampling=False).env_runners(
        num_envs_per_env_runner=worlds
    )
    assert multi_agent.total_train_batch_size == 200
    assert multi_agent.get_rollout_fragment_length() == config.get_rollout_fragment_length()


def test_alpha_fixed_stays_put_and_meta_step_moves_it_within_bounds(ray_session):
    fixed = tiny(AltruismPPOConfig(), initial_alpha={1: 0.2}, meta_step=False).build_algo()
    try:
        train(fixed)
        np.testing.assert_allclose(learner_alpha(fixed), [0.5, 0.2, 0.5, 0.5])
    finally:
        fixed.stop()

    bounds = (-0.5, 0.51)
    learning = tiny(
        AltruismPPOConfig(), meta_step=True, meta_lr=0.05, alpha_bounds=bounds
    ).build_algo()
    try:
        result = train(learning)
        alpha = learner_alpha(learning)
        assert not np.allclose(alpha, 0.5)
        assert np.all((alpha >= bounds[0] - 1e-6) & (alpha <= bounds[1] + 1e-6))
        assert np.isfinite(result["learners"][learning.config.module_id][META_GRADIENT_NORM_KEY])
        # What the EnvRunner holds is what the learner learned (synced with the weights).
        env_runner_alpha = shared_module(learning.env_runner).get_alpha()
        np.testing.assert_allclose(env_runner_alpha, alpha)
    finally:
        learning.stop()


def test_copo_meta_step_moves_the_lcf(ray_session):
    algo = tiny(CoPOConfig(), initial_lcf_mean=0.2, meta_lr=0.05).build_algo()
    try:
        train(algo)
        mean, std = (float(x) for x in shared_module(algo.env_runner).lcf_mean_std())
        assert mean != pytest.approx(0.2, abs=1e-4)
        assert std > 0
    finally:
        algo.stop()


def test_a_restored_algorithm_samples_with_the_restored_weights(ray_session, tmp_path):
    """`Algorithm.from_checkpoint` builds, then restores at once. RLlib syncs the restored
    weights to the EnvRunners with an async set_state that it drops while the build's own is
    still running, which it is while a remote EnvRunner of many worlds constructs: the first
    sample() then drew with the built weights."""
    config = (
        AltruismPPOConfig()
        .environment("FreeformReconfig-v1", env_config={"num_modules": 12, "max_steps": 20})
        .env_runners(num_env_runners=1, num_envs_per_env_runner=20)
        .training(train_batch_size=200, minibatch_size=600, num_epochs=1)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        algo.train()
        algo.save_to_path(tmp_path / "checkpoint")
    finally:
        algo.stop()
    restored = Algorithm.from_checkpoint(tmp_path / "checkpoint")
    try:
        module_id = restored.config.module_id
        learner = restored.learner_group.get_weights()[module_id]
        (remote,) = restored.env_runner_group.foreach_env_runner(
            lambda runner: shared_module(runner).get_state(inference_only=True),
            local_env_runner=False,
        )
        for key in remote:
            np.testing.assert_array_equal(np.asarray(remote[key]), np.asarray(learner[key]))
    finally:
        restored.stop()


def test_alpha_reaches_remote_env_runners_and_survives_a_checkpoint(ray_session, tmp_path):
    algo = tiny(AltruismPPOConfig(), num_env_runners=1).build_algo()
    restored = None
    module_id = algo.config.module_id
    try:
        chosen = np.array([0.9, -0.9, 0.0, 0.3], dtype=np.float32)
        on_learners(algo, lambda learner: learner.module[module_id].unwrapped().set_alpha(chosen))
        algo.train()  # ends with PPO's weight sync to the EnvRunners
        np.testing.assert_allclose(remote_alpha_of(algo), chosen)

        # The public setter: learners and remote EnvRunners at once, no training step.
        algo.set_alpha({"module_2": -0.4})
        chosen[2] = -0.4
        np.testing.assert_allclose(algo.get_alpha(), chosen)
        np.testing.assert_allclose(remote_alpha_of(algo), chosen)
        with pytest.raises(ValueError, match="outside alpha_bounds"):
            algo.set_alpha(0.99)

        algo.save_to_path(tmp_path / "checkpoint")
        algo.stop()
        restored = Algorithm.from_checkpoint(tmp_path / "checkpoint")
        assert isinstance(restored, AltruismPPO)
        np.testing.assert_allclose(learner_alpha(restored), chosen)
        np.testing.assert_allclose(remote_alpha_of(restored), chosen)
    finally:
        algo.stop()
        if restored is not None:
            restored.stop()


@pytest.mark.parametrize("trained_on_vector", [True, False])
def test_a_checkpoint_of_one_path_evaluates_on_the_other(ray_session, tmp_path, trained_on_vector):
    chosen = np.array([0.9, -0.9, 0.0, 0.3], dtype=np.float32)
    trained = tiny(AltruismPPOConfig(), vector_sampling=trained_on_vector).build_algo()
    evaluating = None
    try:
        trained.train()
        trained.set_alpha(chosen)
        weights = trained.get_module(trained.config.module_id).get_state()
        trained.save_to_path(tmp_path / "checkpoint")
        evaluation = {"evaluation_interval": 1, "evaluation_duration": 1}
        evaluating = (
            tiny(AltruismPPOConfig(), vector_sampling=not trained_on_vector)
            .evaluation(evaluation_duration_unit="episodes", **evaluation)
            .build_algo()
        )
        assert evaluating.config.module_id != trained.config.module_id
        evaluating.restore_from_path(tmp_path / "checkpoint")
        np.testing.assert_allclose(learner_alpha(evaluating), chosen)
        np.testing.assert_allclose(shared_module(evaluating.env_runner).get_alpha(), chosen)
        restored = evaluating.get_module(evaluating.config.module_id).get_state()
        for key, value in weights.items():
            np.testing.assert_allclose(restored[key], value, err_msg=key)
        result = evaluating.evaluate()
        assert 0.0 <= result["env_runners"][CONGRUENCE] <= 1.0
    finally:
        trained.stop()
        if evaluating is not None:
            evaluating.stop()


@pytest.mark.parametrize(
    "name, algorithm",
    [("AltruismPPO", AltruismPPO), ("IPPO", IPPO), ("MFPPO", MFPPO), ("CoPO", CoPO)],
)
def test_algorithms_are_in_tunes_registry(name, algorithm):
    assert get_trainable_cls(name) is algorithm
    assert type(algorithm.get_default_config()).__name__ == f"{name}Config"


CONFIGS = (AltruismPPOConfig, IPPOConfig, MFPPOConfig, CoPOConfig)


@pytest.mark.parametrize("config_class", CONFIGS)
def test_the_four_configs_are_siblings_on_the_neighbour_ppo_base(config_class):
    assert config_class.__bases__ == (NeighbourPPOConfig,)
    assert issubclass(config_class().algo_class, NeighbourPPO)
    others = [other for other in CONFIGS if other is not config_class]
    assert not any(isinstance(config_class(), other) for other in others)


def test_the_base_config_sets_no_mix_and_says_which_to_use():
    with pytest.raises(ValueError, match="NeighbourPPOConfig sets advantage_mix None.*IPPOConfig"):
        validated(NeighbourPPOConfig())


@pytest.mark.parametrize("config_class", [IPPOConfig, MFPPOConfig, CoPOConfig])
def test_alpha_settings_belong_to_altruism_ppo_only(config_class):
    with pytest.raises(TypeError, match="initial_alpha"):
        config_class().training(initial_alpha=0.5)
    assert not hasattr(config_class(), "alpha_bounds")


def validated(config):
    config.environment("FreeformReconfig-v1", env_config=ENV_CONFIG).validate()


@pytest.mark.parametrize("bad_alpha", [1.0, -1.5, 1.2])
def test_alpha_outside_the_open_interval_is_refused(bad_alpha):
    with pytest.raises(ValueError, match=f"initial_alpha {bad_alpha!r}"):
        validated(AltruismPPOConfig().training(initial_alpha=bad_alpha))


def test_per_robot_alpha_outside_the_interval_names_the_robot():
    with pytest.raises(ValueError, match="initial_alpha -1.0 of robot 2"):
        validated(AltruismPPOConfig().training(initial_alpha={"module_2": -1.0}))


@pytest.mark.parametrize("unknown", [NUM_ROBOTS, "module_9", -1])
def test_alpha_for_an_unknown_robot_id_is_refused(unknown):
    with pytest.raises(ValueError, match=f"robot id {unknown!r}"):
        validated(AltruismPPOConfig().training(initial_alpha={unknown: 0.1}))


@pytest.mark.parametrize("name", ["mean_field_vf_loss_coeff", "global_vf_loss_coeff"])
def test_negative_value_loss_weight_is_refused(name):
    with pytest.raises(ValueError, match=f"{name} must be a number >= 0, got -0.5"):
        validated(AltruismPPOConfig().training(**{name: -0.5}))


@pytest.mark.parametrize("bounds", [(-1.0, 0.5), (0.6, 0.4), (0.0, 1.0)])
def test_alpha_bounds_must_lie_inside_the_open_interval(bounds):
    with pytest.raises(ValueError, match=rf"alpha_bounds \{bounds!r}".replace(")", r"\)")):
        validated(AltruismPPOConfig().training(alpha_bounds=bounds, initial_alpha=0.5))


def test_initial_alpha_outside_the_bounds_is_refused():
    with pytest.raises(ValueError, match="outside alpha_bounds"):
        validated(AltruismPPOConfig().training(alpha_bounds=(-0.2, 0.2), initial_alpha=0.5))


def test_unknown_neighbour_signal_and_bad_meta_lr_are_refused():
    with pytest.raises(ValueError, match="'neighbors'"):
        validated(AltruismPPOConfig().training(neighbour_signal="neighbors"))
    with pytest.raises(ValueError, match="meta_lr must be a number > 0, got 0"):
        validated(AltruismPPOConfig().training(meta_lr=0))


def test_meta_step_with_several_learners_is_refused():
    with pytest.raises(ValueError, match="num_learners=2"):
        validated(AltruismPPOConfig().training(meta_step=True).learners(num_learners=2))


def test_meta_step_without_a_global_head_is_refused():
    with pytest.raises(ValueError, match="IPPOConfig"):
        validated(IPPOConfig().training(meta_step=True))


def test_copo_lcf_settings_are_validated():
    with pytest.raises(ValueError, match="initial_lcf_mean 1.5"):
        validated(CoPOConfig().training(initial_lcf_mean=1.5))
    with pytest.raises(ValueError, match="initial_lcf_std must be > 0, got 0.0"):
        validated(CoPOConfig().training(initial_lcf_std=0.0))


def test_valid_per_robot_alpha_reaches_the_model_config():
    config = AltruismPPOConfig().environment(env_config=ENV_CONFIG)
    config.training(initial_alpha={0: -0.25, "module_3": 0.75})
    config.validate()
    assert config.initial_alpha_vector() == [-0.25, 0.5, 0.5, 0.75]


# ---- the meta step's maths, against plain per-row loops (no Ray) ----


def small_module():
    return module_spec().build()


def meta_batch(module, rows=6, seed=1):
    generator = torch.Generator().manual_seed(seed)
    batch = random_batch(rows, seed)
    with torch.no_grad():  # a behaviour policy a little off the current one
        behaviour_logp = module.action_log_probs(batch) + 0.1 * torch.randn(
            rows, generator=generator
        )
    batch.update(
        {
            Columns.ACTION_LOGP: behaviour_logp,
            GLOBAL_ADVANTAGES: torch.randn(rows, generator=generator),
            OWN_ADVANTAGES: torch.randn(rows, generator=generator),
            NEIGHBOUR_ADVANTAGES: torch.randn(rows, generator=generator),
            ROBOT_INDEX: torch.tensor([0, 1, 1, 2, 4, 4][:rows]),
            Columns.LOSS_MASK: torch.tensor([True, True, True, True, True, False][:rows]),
        }
    )
    return batch


def test_policy_sensitivity_matches_a_per_row_gradient_loop():
    module = small_module()
    batch = meta_batch(module)
    before = [p.detach().clone() for p in module.parameters()]
    with torch.no_grad():  # "the PPO update": move every parameter a little
        for parameter in module.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    clip = 0.2
    sensitivity = NeighbourPPOTorchLearner.policy_sensitivity_to_global_objective(
        module, batch, before, clip
    )
    # the module is left with its new parameters
    assert not torch.allclose(next(module.parameters()), before[0])

    # reference: gradient of the clipped global surrogate at the new parameters ...
    params = list(module.parameters())
    ratio = torch.exp(module.action_log_probs(batch) - batch[Columns.ACTION_LOGP])
    adv = batch[GLOBAL_ADVANTAGES]
    surrogate = torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv)
    valid = batch[Columns.LOSS_MASK]
    new_grad = torch.autograd.grad(surrogate[valid].mean(), params, allow_unused=True)
    # ... dotted, row by row, with the gradient of log pi at the old parameters.
    old_module = small_module()
    with torch.no_grad():
        for parameter, value in zip(old_module.parameters(), before, strict=True):
            parameter.copy_(value)
    old_params = list(old_module.parameters())
    for row in range(len(adv)):
        row_batch = {k: v[row : row + 1] for k, v in batch.items()}
        row_grad = torch.autograd.grad(
            old_module.action_log_probs(row_batch).sum(), old_params, allow_unused=True
        )
        expected = sum(
            (g * v).sum()
            for g, v in zip(row_grad, new_grad, strict=True)
            if g is not None and v is not None
        )
        torch.testing.assert_close(sensitivity[row], expected, atol=1e-5, rtol=1e-4)


def test_the_meta_step_on_the_acting_rows_is_the_whole_batchs_on_them():
    """The meta step computes the sensitivity on the rows that train the policy only: a row's
    value is the one the whole batch gives it, and the step moves alpha alike."""
    module = small_module()
    batch = meta_batch(module)
    before = [p.detach().clone() for p in module.parameters()]
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    valid = batch[Columns.LOSS_MASK]
    assert not valid.all()
    whole = NeighbourPPOTorchLearner.policy_sensitivity_to_global_objective(
        module, batch, before, 0.2
    )
    acting = NeighbourPPOTorchLearner.policy_sensitivity_to_global_objective(
        module, {k: v[valid] for k, v in batch.items()}, before, 0.2
    )
    torch.testing.assert_close(acting, whole[valid], atol=1e-6, rtol=1e-5)


def test_alpha_meta_gradient_is_each_robots_share():
    module = small_module()
    batch = meta_batch(module)
    sensitivity = torch.randn(6)
    alpha = torch.tensor(module.get_alpha(), requires_grad=True)
    mixed = NeighbourPPOTorchLearner._mixed_advantage(MIX_ALTRUISM, alpha, batch)
    valid = batch[Columns.LOSS_MASK]
    (sensitivity * mixed)[valid].mean().backward()
    expected = torch.zeros(5)
    for row in range(6):
        if valid[row]:
            index = int(batch[ROBOT_INDEX][row])
            share = sensitivity[row] * batch[NEIGHBOUR_ADVANTAGES][row]
            expected[index] += share / int(valid.sum())
    torch.testing.assert_close(alpha.grad, expected)
    assert alpha.grad[3] == 0  # robot 3 has no rows: its alpha gets no gradient


def test_meta_objective_sees_through_the_standardisation():
    # one robot whose neighbour advantage is a rescaled copy of its own: any alpha
    # gives the same standardised advantage, so the PPO update, and the meta gradient, must
    # not depend on alpha; the raw mix would push alpha up whenever sensitivity ~ A
    from rllib_altruism.torch.learner import _standardised

    own = torch.randn(8, generator=torch.Generator().manual_seed(3))
    batch = {
        OWN_ADVANTAGES: own,
        NEIGHBOUR_ADVANTAGES: 2.0 * own,
        ROBOT_INDEX: torch.zeros(8, dtype=torch.long),
    }
    valid = torch.ones(8, dtype=torch.bool)
    sensitivity = own.clone()
    alpha = torch.tensor([0.3], requires_grad=True)
    mixed = NeighbourPPOTorchLearner._mixed_advantage(MIX_ALTRUISM, alpha, batch)
    (sensitivity * _standardised(mixed, valid))[valid].mean().backward()
    assert abs(float(alpha.grad[0])) < 1e-5
    raw = torch.tensor([0.3], requires_grad=True)
    (
        sensitivity * NeighbourPPOTorchLearner._mixed_advantage(MIX_ALTRUISM, raw, batch)
    ).mean().backward()
    assert float(raw.grad[0]) > 0.1, "the raw mix would have moved alpha"


def test_recurrent_models_are_refused_before_building():
    config = AltruismPPOConfig().rl_module(model_config={"use_lstm": True})
    with pytest.raises(ValueError, match="model_config use_lstm=True"):
        validated(config)


@pytest.mark.parametrize("vector_sampling", [True, False])
def test_minibatch_size_counts_rows_against_a_batch_in_world_steps(vector_sampling):
    # 48 robots x 1000 world steps = 48,000 rows: a 2000-row minibatch fits (PPO's own check,
    # comparing rows with world steps, refused it); one beyond the rows does not.
    def config(minibatch_size):
        return (
            AltruismPPOConfig()
            .environment(rllib_altruism.ENV_NAME, env_config={"num_modules": 48})
            .env_runners(vector_sampling=vector_sampling)
            .training(train_batch_size_per_learner=1000, minibatch_size=minibatch_size)
        )

    accepted = config(2000)
    accepted.validate()
    assert accepted.minibatch_size == 2000
    with pytest.raises(ValueError, match=r"minibatch_size \(48001 rows\).*x 48 robots = 48000"):
        config(48001).validate()


def test_a_log_std_schedule_reaches_the_env_runners_after_each_iteration(ray_session):
    """model_config's log_std_schedule: after every iteration the policy's log-std on the
    Learner and on the remote EnvRunner is the schedule at the world steps sampled so far
    (PPO's update moved it nowhere: its gradient is zero), and the result reports it."""
    schedule = [[0, 0.0], [1000, -2.0]]
    config = tiny(IPPOConfig(), num_env_runners=1).rl_module(
        model_config={"free_log_std": True, "log_std_schedule": schedule}
    )
    algo = config.build_algo()
    module_id = algo.config.module_id
    try:
        for _ in range(2):
            result = algo.train()
            steps = result[NUM_WORLD_STEPS_SAMPLED_LIFETIME]
            expected = log_std_at(schedule, steps)
            assert result[POLICY_LOG_STD] == pytest.approx(expected)
            assert 0 < steps < 1000 and expected < 0.0
            learner_log_std = on_learners(
                algo, lambda learner: learner.module[module_id].unwrapped().pi.log_std.tolist()
            )[0]
            (runner_log_std,) = algo.env_runner_group.foreach_env_runner(
                lambda runner: shared_module(runner).pi.log_std.tolist(), local_env_runner=False
            )
            np.testing.assert_allclose(learner_log_std, [expected] * 3, rtol=1e-6)
            np.testing.assert_allclose(runner_log_std, [expected] * 3, rtol=1e-6)
    finally:
        algo.stop()
