"""The learner connector maths against plain-loop references, on hand-made episodes.

The pipeline under test is the learner's own order of pieces (see `rllib_altruism.learner`):
RLlib's defaults, our infos-to-columns piece, then our advantage piece in place of RLlib's GAE. The
value "network" is a stub that reads its three values from the observation, so every number in
the reference loops below is known.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.connectors.common import AgentToModuleMapping
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.connectors.learner import (
    AddColumnsFromEpisodesToTrainBatch,
    AddObservationsFromEpisodesToBatch,
    AddOneTsToEpisodesAndTruncate,
    BatchIndividualItems,
    LearnerConnectorPipeline,
    NumpyToTensor,
)
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.postprocessing.value_predictions import compute_value_targets

from rllib_altruism.connectors import (
    AddNeighbourSignalsToBatch,
    NeighbourAdvantages,
    robot_index,
)
from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    GLOBAL_VALUE_TARGETS,
    LCF_RADIANS,
    MEAN_FIELD_ADVANTAGES,
    MEAN_FIELD_REWARDS,
    MEAN_FIELD_VALUE_TARGETS,
    NEIGHBOUR_MEAN_OBS_ACTIONS,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.connectors.neighbour_advantages import value_targets
from rllib_altruism.connectors.neighbour_signals import neighbour_mean_obs_actions
from rllib_altruism.mixing import (
    MIX_ALTRUISM,
    MIX_COORDINATED,
    MIX_OWN,
    mix_advantages,
    standardise,
)
from rllib_altruism.rl_module import (
    MODEL_INITIAL_ALPHA,
    MODEL_INITIAL_LCF_MEAN,
    MODEL_INITIAL_LCF_STD,
    MODEL_NEIGHBOUR_VALUE_HEADS,
    MODEL_NUM_ROBOTS,
    VALUE_GLOBAL,
    VALUE_MEAN_FIELD,
    VALUE_OWN,
    NeighbourPPOTorchRLModule,
)

POLICY = "shared_policy"
AGENTS = ("module_0", "module_1", "module_2")
# module_0 and module_1 are bonded; module_2 has no neighbour at all (R^MF = 0).
NEIGHBOURS = {"module_0": (1,), "module_1": (0,), "module_2": ()}
GAMMA, LAMBDA = 0.9, 0.8
ALPHA = np.array([0.5, -0.3, 0.8], dtype=np.float32)


def stub_value_module(mix_lcf=(0.3, 0.1)):
    """The real module, its value heads replaced by a lookup: obs = [V_own, V_MF, V_G, noise].

    Returns the MultiRLModule (what the pipeline gets) holding it.
    """
    multi_module = MultiRLModuleSpec(
        rl_module_specs={
            POLICY: RLModuleSpec(
                module_class=NeighbourPPOTorchRLModule,
                observation_space=gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
                action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
                model_config={
                    MODEL_NUM_ROBOTS: len(AGENTS),
                    MODEL_INITIAL_ALPHA: ALPHA.tolist(),
                    MODEL_NEIGHBOUR_VALUE_HEADS: True,
                    MODEL_INITIAL_LCF_MEAN: mix_lcf[0],
                    MODEL_INITIAL_LCF_STD: mix_lcf[1],
                },
            )
        }
    ).build()
    module = multi_module[POLICY]

    def value_streams(batch, embeddings=None):
        obs = batch[Columns.OBS]
        return {VALUE_OWN: obs[:, 0], VALUE_MEAN_FIELD: obs[:, 1], VALUE_GLOBAL: obs[:, 2]}

    module.compute_values = lambda batch, embeddings=None: batch[Columns.OBS][:, 0]
    module.compute_value_streams = value_streams
    return multi_module


# Where the stub observation carries the "done before this step" flag (the env's is at
# `columns.OBS_DONE_INDEX`; the stub's first three entries are its values).
STUB_DONE_INDEX = 3


def make_episode(
    rng,
    length: int,
    terminated: bool,
    own_scale=5.0,
    mf_scale=0.2,
    done_agents=(),
    done_reward_scale=1.0,
):
    """One MultiAgentEpisode chunk with random values, rewards and the env's info keys.

    The reset info holds only the neighbours, as rllib_altruism's MultiAgentEnv's does. The
    robots in `done_agents` are done throughout (their observations carry the done flag at
    `STUB_DONE_INDEX`, the others 0); their rewards are scaled by `done_reward_scale`.
    """
    observations = [
        {a: rng.normal(size=4).astype(np.float32) for a in AGENTS} for _ in range(length + 1)
    ]
    for step in observations:
        for agent, obs in step.items():
            obs[STUB_DONE_INDEX] = 1.0 if agent in done_agents else 0.0
    actions = [
        {a: rng.uniform(-1, 1, size=2).astype(np.float32) for a in AGENTS} for _ in range(length)
    ]
    rewards, infos = [], [{a: {"neighbours": NEIGHBOURS[a]} for a in AGENTS}]
    for _ in range(length):
        step_rewards = {a: float(rng.normal() * own_scale) for a in AGENTS}
        for agent in done_agents:
            step_rewards[agent] *= done_reward_scale
        global_reward = float(rng.normal())
        rewards.append(step_rewards)
        infos.append(
            {
                a: {
                    "mean_field_reward": (float(rng.normal() * mf_scale) if NEIGHBOURS[a] else 0.0),
                    "global_reward": global_reward,
                    "neighbours": NEIGHBOURS[a],
                }
                for a in AGENTS
            }
        )
    done = {a: terminated for a in AGENTS} | {"__all__": terminated}
    return MultiAgentEpisode(
        observations=observations,
        actions=actions,
        rewards=rewards,
        infos=infos,
        terminateds=done,
        agent_module_ids={a: POLICY for a in AGENTS},
        len_lookback_buffer=0,
    )


def reference_gae(rewards, values, bootstrap_value, gamma=GAMMA, lambda_=LAMBDA):
    """Plain backward loop over one chunk: returns (advantages, value targets)."""
    advantages = np.zeros(len(rewards))
    running = 0.0
    for t in reversed(range(len(rewards))):
        next_value = values[t + 1] if t + 1 < len(rewards) else bootstrap_value
        delta = rewards[t] + gamma * next_value - values[t]
        running = delta + gamma * lambda_ * running
        advantages[t] = running
    return advantages, advantages + np.asarray(values)


def reference_streams(episodes):
    """Per agent (in batch order) and chunk: the raw advantages and targets of all streams."""
    rows = []  # one dict per real row, in the batch's row order (RLlib's episode iterator)
    for sa in ConnectorV2.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
        agent = sa.agent_id
        obs = np.asarray(sa.get_observations(slice(0, len(sa) + 1)))
        infos = sa.get_infos(slice(1, len(sa) + 1))
        streams = {
            "own": (np.asarray(sa.get_rewards()), 0),
            "mf": (np.array([i["mean_field_reward"] for i in infos]), 1),
            "global": (np.array([i["global_reward"] for i in infos]), 2),
        }
        per_stream = {}
        for name, (rewards, column) in streams.items():
            bootstrap = 0.0 if sa.is_terminated else obs[-1, column]
            per_stream[name] = reference_gae(rewards, obs[:-1, column], bootstrap)
        for t in range(len(sa)):
            rows.append(
                {
                    "index": robot_index(agent),
                    **{f"{n}_adv": per_stream[n][0][t] for n in per_stream},
                    **{f"{n}_target": per_stream[n][1][t] for n in per_stream},
                }
            )
    return rows


def run_learner_pipeline(episodes, mix=MIX_ALTRUISM, neighbour_features=False, **advantage_kwargs):
    """The learner's piece order on (copies of) the episodes with the stub value module."""
    episodes = copy.deepcopy(episodes)  # AddOneTsToEpisodesAndTruncate elongates in place
    pipeline = LearnerConnectorPipeline(
        connectors=[
            AddOneTsToEpisodesAndTruncate(),
            AddObservationsFromEpisodesToBatch(as_learner_connector=True),
            AddNeighbourSignalsToBatch(add_neighbour_mean_obs_actions=neighbour_features),
            AddColumnsFromEpisodesToTrainBatch(),
            AgentToModuleMapping(
                rl_module_specs={POLICY},
                agent_to_module_mapping_fn=lambda agent_id, episode: POLICY,
                as_learner_connector=True,
            ),
            BatchIndividualItems(multi_agent=True),
            NumpyToTensor(as_learner_connector=True),
            NeighbourAdvantages(gamma=GAMMA, lambda_=LAMBDA, mix=mix, seed=0, **advantage_kwargs),
        ]
    )
    batch = pipeline(
        rl_module=stub_value_module(),
        batch={},
        episodes=episodes,
        shared_data={},
    )
    return {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in batch[POLICY].items()}


@pytest.fixture
def episodes():
    rng = np.random.default_rng(3)
    # A finished episode, then one cut mid-way by the rollout (must bootstrap).
    return [make_episode(rng, 3, terminated=True), make_episode(rng, 2, terminated=False)]


def real_rows(batch):
    return batch[Columns.LOSS_MASK].astype(bool)


def test_streams_match_the_plain_loop_reference(episodes):
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes)
    valid = real_rows(batch)
    assert valid.sum() == len(expected) == len(AGENTS) * (3 + 2)

    def column(key):
        return batch[key][valid]

    np.testing.assert_allclose(column(ROBOT_INDEX), [r["index"] for r in expected])
    np.testing.assert_allclose(column(OWN_ADVANTAGES), [r["own_adv"] for r in expected], atol=1e-5)
    np.testing.assert_allclose(
        column(Postprocessing.VALUE_TARGETS), [r["own_target"] for r in expected], atol=1e-5
    )
    np.testing.assert_allclose(
        column(MEAN_FIELD_ADVANTAGES), [r["mf_adv"] for r in expected], atol=1e-5
    )
    np.testing.assert_allclose(
        column(MEAN_FIELD_VALUE_TARGETS), [r["mf_target"] for r in expected], atol=1e-5
    )
    np.testing.assert_allclose(
        column(GLOBAL_VALUE_TARGETS), [r["global_target"] for r in expected], atol=1e-5
    )
    global_adv = np.array([r["global_adv"] for r in expected])
    np.testing.assert_allclose(
        column(GLOBAL_ADVANTAGES),
        (global_adv - global_adv.mean()) / global_adv.std(),
        atol=1e-4,
    )


def test_altruism_advantage_is_the_standardised_mix_per_module_alpha(episodes):
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes)
    valid = real_rows(batch)
    own = np.array([r["own_adv"] for r in expected])
    mean_field = np.array([r["mf_adv"] for r in expected])
    alpha = ALPHA[[r["index"] for r in expected]]
    mixed = own + alpha * mean_field
    reference = (mixed - mixed.mean()) / mixed.std()
    np.testing.assert_allclose(batch[Postprocessing.ADVANTAGES][valid], reference, atol=1e-4)


def test_module_without_neighbours_has_zero_mean_field_reward(episodes):
    batch = run_learner_pipeline(episodes)
    valid = real_rows(batch)
    lonely = valid & (batch[ROBOT_INDEX] == 2)
    # No neighbours: the env's R^MF is 0 every step and must reach the batch as exactly 0 (its
    # A_MF is then only the mean-field head's own error, which the head learns away).
    np.testing.assert_array_equal(batch[MEAN_FIELD_REWARDS][lonely], 0.0)
    assert lonely.sum() == 5


def test_chunk_cut_mid_episode_bootstraps_from_the_appended_value(episodes):
    batch = run_learner_pipeline(episodes)
    cut = episodes[1].agent_episodes["module_0"]
    final_obs = np.asarray(cut.get_observations(-1))
    valid = real_rows(batch)
    # module_0's cut chunk: the last real row of its rows (module_0 rows come first).
    last_row = np.flatnonzero(valid & (batch[ROBOT_INDEX] == 0))[-1]
    reward = cut.get_rewards(-1)
    mf_reward = cut.get_infos(-1)["mean_field_reward"]
    obs = np.asarray(cut.get_observations(-2))
    # One-step GAE at a chunk end: r + gamma * V(final obs), not r alone.
    own_target = batch[Postprocessing.VALUE_TARGETS][last_row]
    mf_target = batch[MEAN_FIELD_VALUE_TARGETS][last_row]
    np.testing.assert_allclose(own_target, reward + GAMMA * final_obs[0], atol=1e-5)
    np.testing.assert_allclose(mf_target, mf_reward + GAMMA * final_obs[1], atol=1e-5)
    # The test tells the appended value from the wrong bootstraps: none (as if terminated),
    # or the value of the chunk's last real observation.
    for wrong in (reward, reward + GAMMA * obs[0]):
        assert abs(own_target - wrong) > 1e-3
    for wrong in (mf_reward, mf_reward + GAMMA * obs[1]):
        assert abs(mf_target - wrong) > 1e-3


def test_mix_then_standardise_not_standardise_then_mix(episodes):
    """The streams have spreads ~5 (own) and ~0.2 (mean-field): the orders disagree."""
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes)
    valid = real_rows(batch)
    own = np.array([r["own_adv"] for r in expected])
    mean_field = np.array([r["mf_adv"] for r in expected])
    alpha = ALPHA[[r["index"] for r in expected]]
    right = standardise(own + alpha * mean_field)
    wrong = standardise(standardise(own) + alpha * standardise(mean_field))
    got = batch[Postprocessing.ADVANTAGES][valid]
    assert np.abs(right - wrong).max() > 0.1  # the test can tell them apart
    np.testing.assert_allclose(got, right, atol=1e-4)
    assert np.abs(got - wrong).max() > 0.1


def test_own_mix_is_ppo_standardised_own_advantage(episodes):
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes, mix=MIX_OWN)
    own = np.array([r["own_adv"] for r in expected])
    np.testing.assert_allclose(
        batch[Postprocessing.ADVANTAGES][real_rows(batch)], standardise(own), atol=1e-4
    )


def test_coordinated_mix_uses_the_lcf_each_row_observed(episodes):
    # CoPO's env-to-module piece appends each robot's LCF (drawn once per episode) as the
    # observation's last entry; the stub's last entry (its done flag, unread here) carries it.
    rng = np.random.default_rng(7)
    for episode in episodes:
        for sa in episode.agent_episodes.values():
            phi = np.float32(rng.uniform(-1, 1))
            for t in range(len(sa) + 1):
                observation = np.array(sa.get_observations(t))
                observation[-1] = phi
                sa.set_observations(at_indices=t, new_data=observation)
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes, mix=MIX_COORDINATED)
    valid = real_rows(batch)
    lcf = batch[LCF_RADIANS]
    np.testing.assert_allclose(lcf, batch[Columns.OBS][:, -1] * np.pi / 2, rtol=1e-6)
    # Rows of one (agent, episode) share its draw: 3 agents x 2 episodes = 6 distinct values.
    assert len(np.unique(lcf)) == len(AGENTS) * len(episodes)
    own = np.array([r["own_adv"] for r in expected])
    neighbour = np.array([r["mf_adv"] for r in expected])
    phi = lcf[valid]
    reference = standardise(np.cos(phi) * own + np.sin(phi) * neighbour)
    np.testing.assert_allclose(batch[Postprocessing.ADVANTAGES][valid], reference, atol=1e-4)


def test_coordinated_mix_refuses_an_observation_without_the_lcf(episodes):
    for episode in episodes:
        for sa in episode.agent_episodes.values():
            observation = np.array(sa.get_observations(0))
            observation[-1] = 3.0
            sa.set_observations(at_indices=0, new_data=observation)
    with pytest.raises(ValueError, match="AppendLCFToObservation"):
        run_learner_pipeline(episodes, mix=MIX_COORDINATED)


def test_mix_formulas():
    own, neighbour = np.array([1.0, -2.0]), np.array([4.0, 0.5])
    np.testing.assert_allclose(mix_advantages(MIX_OWN, own, neighbour), own)
    np.testing.assert_allclose(
        mix_advantages(MIX_ALTRUISM, own, neighbour, alpha=np.array([0.5, -1.0])), [3.0, -2.5]
    )
    np.testing.assert_allclose(
        mix_advantages(MIX_COORDINATED, own, neighbour, lcf_rad=np.pi / 2), neighbour, atol=1e-12
    )
    torch_mix = mix_advantages(
        MIX_ALTRUISM, torch.tensor(own), torch.tensor(neighbour), alpha=torch.tensor(0.5)
    )
    assert isinstance(torch_mix, torch.Tensor)
    with pytest.raises(ValueError, match="'selfless'"):
        mix_advantages("selfless", own, neighbour)


def test_standardise_ignores_masked_bootstrap_rows():
    advantages = np.array([1.0, 3.0, 100.0])
    result = standardise(advantages, np.array([True, True, False]))
    np.testing.assert_allclose(result[:2], [-1.0, 1.0])


def test_neighbour_mean_obs_actions(episodes):
    episode = episodes[0]
    features = neighbour_mean_obs_actions(episode)
    sa0, sa1 = episode.agent_episodes["module_0"], episode.agent_episodes["module_1"]
    for t in range(len(sa0)):
        neighbour_row = np.concatenate([sa1.get_observations(t), sa1.get_actions(t)])
        np.testing.assert_allclose(features["module_0"][t], neighbour_row)
    np.testing.assert_array_equal(features["module_2"], 0.0)


def test_neighbour_features_reach_the_batch(episodes):
    batch = run_learner_pipeline(episodes, neighbour_features=True)
    features = batch[NEIGHBOUR_MEAN_OBS_ACTIONS]
    assert features.shape == (len(batch[Columns.OBS]), 4 + 2)
    # Row by row in the batch's order: the mean [obs, action] of the row's neighbours at its
    # step, read straight from the episodes (module_0 and module_1 see each other).
    expected = []
    for sa in ConnectorV2.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
        (episode,) = [e for e in episodes if e.id_ == sa.multi_agent_episode_id]
        for t in range(len(sa)):
            neighbours = [episode.agent_episodes[f"module_{j}"] for j in NEIGHBOURS[sa.agent_id]]
            rows = [np.concatenate([n.get_observations(t), n.get_actions(t)]) for n in neighbours]
            expected.append(np.mean(rows, axis=0) if rows else np.zeros(4 + 2))
    valid = real_rows(batch)
    np.testing.assert_allclose(features[valid], np.asarray(expected), atol=1e-6)
    lonely = batch[ROBOT_INDEX] == 2
    np.testing.assert_array_equal(features[lonely], 0.0)
    assert np.all(np.abs(features[valid & ~lonely]).sum(axis=1) > 0), "robots 0 and 1 see none"


def test_missing_info_key_names_the_agent_and_key():
    rng = np.random.default_rng(0)
    episode = make_episode(rng, 2, terminated=True)
    del episode.agent_episodes["module_1"].infos[1]["mean_field_reward"]
    with pytest.raises(KeyError, match="module_1.*mean_field_reward"):
        run_learner_pipeline([episode])


# ---- rows whose action the env ignored (the robot was done before the step) ----


def done_row_episodes(done_reward_scale=1.0):
    """Two chunks in which module_2 is done throughout (so its rows never acted)."""
    rng = np.random.default_rng(5)
    done = {"done_agents": ("module_2",), "done_reward_scale": done_reward_scale}
    return [
        make_episode(rng, 3, terminated=True, **done),
        make_episode(rng, 2, terminated=False, **done),
    ]


def test_done_rows_are_marked_and_left_out_of_the_statistics():
    episodes = done_row_episodes()
    expected = reference_streams(episodes)
    batch = run_learner_pipeline(episodes, done_flag_index=STUB_DONE_INDEX, done_row_keep_share=1.0)
    acted = batch[ACTED]
    np.testing.assert_array_equal(acted, batch[ROBOT_INDEX] != 2)
    own = np.array([r["own_adv"] for r in expected])
    mean_field = np.array([r["mf_adv"] for r in expected])
    mixed = own + ALPHA[[r["index"] for r in expected]] * mean_field
    reference = standardise(mixed, acted)
    np.testing.assert_allclose(batch[Postprocessing.ADVANTAGES][acted], reference[acted], atol=1e-4)
    # the statistics over all rows (plain PPO's) differ, so the test tells the two apart
    assert np.abs(standardise(mixed)[acted] - reference[acted]).max() > 0.05


def test_a_done_rows_advantage_does_not_move_the_statistics():
    def acting_advantages(scale, **kwargs):
        batch = run_learner_pipeline(done_row_episodes(scale), **kwargs)
        return batch[Postprocessing.ADVANTAGES][batch[ROBOT_INDEX] != 2]

    masked = {"done_flag_index": STUB_DONE_INDEX}
    # the done robot's advantages x100: the acting rows' standardised advantages stay put ...
    np.testing.assert_allclose(acting_advantages(1.0, **masked), acting_advantages(100.0, **masked))
    # ... where statistics over every row (no done flag) would move them
    assert np.abs(acting_advantages(1.0) - acting_advantages(100.0)).max() > 0.1


@pytest.mark.parametrize("share, kept_done_rows", [(0.0, 0), (1.0, 5)])
def test_done_rows_leave_the_batch_but_for_the_kept_share(share, kept_done_rows):
    batch = run_learner_pipeline(
        done_row_episodes(), done_flag_index=STUB_DONE_INDEX, done_row_keep_share=share
    )
    # the bootstrap rows are gone in both cases (their values were used), acting rows all stay
    assert batch[Columns.LOSS_MASK].all()
    assert batch[ACTED].sum() == 2 * (3 + 2)
    assert (~batch[ACTED]).sum() == kept_done_rows
    assert len(batch[Columns.OBS]) == len(batch[Postprocessing.VALUE_TARGETS])


def test_robot_index():
    assert robot_index("module_11") == 11
    with pytest.raises(ValueError, match="'robot'"):
        robot_index("robot")


def _chunked_flags(rng, num_chunks: int, max_length: int):
    """Terminated / truncated flags as AddOneTsToEpisodesAndTruncate lays chunks out: each
    chunk's last real row terminated or truncated, then its bootstrap row."""
    terminateds, truncateds = [], []
    for _ in range(num_chunks):
        length = int(rng.integers(1, max_length + 1))
        terminated = bool(rng.integers(2))
        terminateds += [False] * (length - 1) + [terminated, False]
        truncateds += [False] * (length - 1) + [not terminated, True]
    return np.array(terminateds, np.float32), np.array(truncateds, np.float32)


@pytest.mark.parametrize("num_chunks, max_length", [(1, 1), (1, 40), (30, 25), (300, 201)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_value_targets_are_rllibs_bit_for_bit(num_chunks, max_length, dtype):
    rng = np.random.default_rng(num_chunks + max_length)
    terminateds, truncateds = _chunked_flags(rng, num_chunks, max_length)
    rows = len(terminateds)
    streams = [
        (rng.normal(size=rows).astype(dtype), rng.normal(size=rows).astype(dtype)) for _ in range(3)
    ]
    targets = value_targets(streams, terminateds, truncateds, gamma=0.99, lambda_=0.95)
    for (values, rewards), fast in zip(streams, targets, strict=True):
        plain = compute_value_targets(
            values=values,
            rewards=rewards,
            terminateds=terminateds,
            truncateds=truncateds,
            gamma=0.99,
            lambda_=0.95,
        )
        assert fast.dtype == plain.dtype
        np.testing.assert_array_equal(fast, plain)


def test_value_targets_of_no_rows_and_of_a_row_mid_recursion():
    empty = np.zeros(0, np.float32)
    (targets,) = value_targets([(empty, empty)], empty, empty, gamma=0.99, lambda_=0.95)
    assert targets.shape == (0,) and targets.dtype == np.float32
    # no flag anywhere: one segment that ends at the last row, as RLlib's loop starts there
    values, rewards = np.arange(5, dtype=np.float32), np.ones(5, np.float32)
    flags = np.zeros(5, np.float32)
    (fast,) = value_targets([(values, rewards)], flags, flags, gamma=0.9, lambda_=0.8)
    np.testing.assert_array_equal(
        fast, compute_value_targets(values, rewards, flags, flags, gamma=0.9, lambda_=0.8)
    )
