"""``observation_frame="slot"``: observations and actions in each module's slot frame, against
the world-frame env rotated by hand."""

from __future__ import annotations

import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig.observations import (
    NEIGHBOUR_FEATURES,
    OWN_FEATURES,
    into_frames,
    out_of_frames,
    slot_frames,
)
from freeform_reconfig.policies import floor_policy

K = 6


def rows(env, observations):
    return np.stack([observations[a] for a in env.possible_agents])


def frames_by_angle(env):
    """Each module's frame by trigonometry: the angle of its slot offset (0 on its slot)."""
    offsets = env.unwrapped._slot_offsets
    angle = np.arctan2(offsets[:, 1], offsets[:, 0])
    on_slot = np.linalg.norm(offsets, axis=1) == 0
    angle[on_slot] = 0.0
    return np.cos(angle), np.sin(angle)


def test_the_rotations_are_inverse_and_slot_frames_point_at_the_slot():
    rng = np.random.default_rng(0)
    offsets = rng.normal(size=(5, 2))
    offsets[2] = 0.0  # a module on its slot keeps the world frame
    cos, sin = slot_frames(offsets)
    assert (cos[2], sin[2]) == (1.0, 0.0)
    in_frame = into_frames(offsets, cos, sin)
    lengths = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(in_frame, np.stack([lengths, np.zeros(5)], axis=1), atol=1e-12)
    vectors = rng.normal(size=(5, 2))
    np.testing.assert_allclose(out_of_frames(into_frames(vectors, cos, sin), cos, sin), vectors)


@pytest.mark.parametrize("pair", ["zigzag_to_line", "square_to_blob", "random"])
def test_slot_frame_env_is_the_world_frame_env_rotated_per_module(pair):
    world = freeform_reconfig.parallel_env(pair=pair, turn_taking_observations=True)
    local = freeform_reconfig.parallel_env(
        pair=pair, turn_taking_observations=True, observation_frame="slot"
    )
    in_world, in_local = world.reset(seed=2)[0], local.reset(seed=2)[0]
    rng = np.random.default_rng(1)
    for step in range(80):
        cos, sin = frames_by_angle(world)
        expected = rows(world, in_world).copy()
        vectors = [slice(0, 2)] + [
            slice(OWN_FEATURES + NEIGHBOUR_FEATURES * k, OWN_FEATURES + NEIGHBOUR_FEATURES * k + 2)
            for k in range(K)
        ]
        for where in vectors:  # slot direction and neighbour offsets turn; the rest stays
            expected[:, where] = into_frames(expected[:, where], cos, sin)
        np.testing.assert_allclose(rows(local, in_local), expected, atol=1e-6, err_msg=str(step))
        actions = rng.uniform(-1, 1, (world.num_modules, 3))
        actions[:, :2] /= np.maximum(1, np.linalg.norm(actions[:, :2], axis=1))[:, None]
        turned = actions.copy()
        turned[:, :2] = out_of_frames(actions[:, :2], cos, sin)
        in_world, *_ = world.step(dict(zip(world.possible_agents, turned, strict=True)))
        in_local, *_ = local.step(dict(zip(local.possible_agents, actions, strict=True)))
        np.testing.assert_allclose(
            local.unwrapped.world.positions, world.unwrapped.world.positions, atol=1e-9
        )
        if not world.agents:
            break


def greedy_episode_end(**kwargs) -> np.ndarray:
    env = freeform_reconfig.parallel_env(pair="line_to_L", **kwargs)
    observations, _ = env.reset(seed=0)
    policy = floor_policy("greedy")
    for _ in range(60):
        observations, *_ = env.step(policy(observations))
        if not env.agents:
            break
    return env.unwrapped.world.positions.copy()


def test_the_floors_behave_the_same_in_either_frame():
    # a floor rolls along its observed slot direction: in the slot frame (1, 0), turned back
    np.testing.assert_allclose(
        greedy_episode_end(observation_frame="slot"), greedy_episode_end(), atol=1e-9
    )


def test_the_frame_must_be_known():
    with pytest.raises(ValueError, match="observation_frame must be one of"):
        freeform_reconfig.parallel_env(observation_frame="pivot")
