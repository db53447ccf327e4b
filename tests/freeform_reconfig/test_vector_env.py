"""The batched worlds and the vector env against their references, world by world."""

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import freeform_reconfig
from freeform_reconfig import library
from freeform_reconfig.batched import BatchedWorld
from freeform_reconfig.world import World

OUTCOME_FIELDS = ("moving", "pivots", "collisions", "loops", "breaks", "contacts")


@pytest.mark.parametrize("first_pair", [3, 8])
def test_batched_world_steps_exactly_like_single_worlds(first_pair):
    names = list(library.PAIRS)
    rng = np.random.default_rng(first_pair)
    num_worlds = 6
    pairs = [library.pair(names[(first_pair + b) % len(names)]) for b in range(num_worlds)]
    singles, batch = [], BatchedWorld(num_worlds, 12)
    for b, (start, target) in enumerate(pairs):
        # odd worlds want no bonds at all, so that every cycle closed is a loop conflict
        wanted = target.adjacency() if b % 2 == 0 else np.zeros((12, 12), dtype=bool)
        singles.append(World(start.positions, wanted))
        batch.set_world(b, start.positions, wanted)
    conflicts = np.zeros(3, dtype=np.int64)
    for step in range(100):
        velocities = rng.uniform(-1, 1, (num_worlds, 12, 2))
        wants = rng.uniform(size=(num_worlds, 12)) < 0.5
        outcome = batch.step(velocities, wants)
        for b, world in enumerate(singles):
            expected = world.step(velocities[b], wants[b])
            where = f"world {b} ({names[(first_pair + b) % len(names)]}) step {step}"
            for field in OUTCOME_FIELDS:
                assert np.array_equal(getattr(outcome, field)[b], getattr(expected, field)), (
                    f"{field} differs at {where}"
                )
            assert np.allclose(batch.positions[b], world.positions, rtol=0, atol=1e-12), where
            assert np.array_equal(batch.adjacency[b], world.adjacency), where
            conflicts += [expected.collisions.sum(), expected.loops.sum(), expected.breaks.sum()]
    assert (conflicts > 0).all(), f"the rollouts must exercise every conflict rule: {conflicts}"


def _unpadded(neighbours) -> list[tuple[int, ...]]:
    """The vector env's -1 padded neighbour rows as the parallel env's tuples."""
    return [tuple(int(j) for j in row if j >= 0) for row in neighbours]


def _state_neighbours(env) -> list[tuple[int, ...]]:
    """A parallel env's neighbours in its current state (its next step's infos would say)."""
    world = env.world
    neighbours = world.adjacency | (world.distances <= env.neighbour_radius)
    return [tuple(np.flatnonzero(row).tolist()) for row in neighbours]


def _compare_with_parallel_envs(num_worlds, steps, seed, **kwargs):
    """Step the vector env and one parallel env per world with the same actions; compare all."""
    vector = freeform_reconfig.vector_env(num_worlds=num_worlds, **kwargs)
    singles = [freeform_reconfig.parallel_env(**kwargs) for _ in range(num_worlds)]
    n = vector.num_modules
    observations, infos = vector.reset(seed=seed)
    single_observations = [env.reset(seed=seed + b)[0] for b, env in enumerate(singles)]
    rng = np.random.default_rng(seed)
    ended, episodes = [False] * num_worlds, 0
    for step in range(steps):
        for b, env in enumerate(singles):
            where = f"world {b} step {step}"
            expected = np.stack([single_observations[b][a] for a in env.possible_agents])
            assert np.array_equal(observations[b * n : (b + 1) * n], expected), where
            assert vector.observation_space.contains(observations)
            # the neighbours come with every observation, a (auto)reset's included
            neighbours = _unpadded(infos["neighbours"][b * n : (b + 1) * n])
            assert neighbours == _state_neighbours(env), where
        actions = rng.uniform(-1, 1, (num_worlds * n, 3)).astype(np.float32)
        observations, rewards, terminations, truncations, infos = vector.step(actions)
        for b, env in enumerate(singles):
            rows, where = slice(b * n, (b + 1) * n), f"world {b} step {step}"
            if ended[b]:  # next-step autoreset: this step only started a new episode
                single_observations[b], _ = env.reset()
                ended[b] = False
                assert not (terminations[rows].any() or truncations[rows].any()), where
                assert not rewards[rows].any(), where
                continue
            agents = env.possible_agents
            step_actions = {a: actions[b * n + i] for i, a in enumerate(agents)}
            single_observations[b], reward, terminated, truncated, info = env.step(step_actions)
            assert np.allclose(rewards[rows], [reward[a] for a in agents], atol=1e-12), where
            assert terminations[rows].tolist() == [terminated[a] for a in agents], where
            assert truncations[rows].tolist() == [truncated[a] for a in agents], where
            for key in ("mean_field_reward", "global_reward"):
                assert np.allclose(infos[key][rows], [info[a][key] for a in agents]), where
            assert infos["done"][rows].tolist() == [info[a]["done"] for a in agents], where
            kinds = [list(info[a]["conflicts"].values()) for a in agents]
            assert infos["conflicts"][rows].tolist() == kinds, where
            assert infos["module_index"][rows].tolist() == list(range(n))
            assert _unpadded(infos["neighbours"][rows]) == [info[a]["neighbours"] for a in agents]
            if terminated[agents[0]] or truncated[agents[0]]:
                ended[b], episodes = True, episodes + 1
                assert infos["_episode_metrics"][rows].all(), where
                for key, value in info[agents[0]]["episode_metrics"].items():
                    assert np.allclose(infos["episode_metrics"][key][rows], value), (key, where)
            else:
                assert "_episode_metrics" not in infos or not infos["_episode_metrics"][rows].any()
    return episodes


@pytest.mark.parametrize(
    ("num_worlds", "steps", "kwargs"),
    [
        (5, 200, {"pair": ["line_to_hook", "line_to_arch", "zigzag_to_line"], "max_steps": 40}),
        (3, 120, {"num_modules": 9, "max_steps": 50, "conflict_penalty": {"break": 0.5}}),
        (
            3,
            120,
            {
                "pair": "line_to_L",
                "termination": "congruence",
                "congruence_threshold": 0.8,
                "max_steps": 60,
                "reassign_slots": False,
                "neighbour_radius": 1.5,
                "conflict_penalty": 0.1,
            },
        ),
        (
            3,
            120,
            {"pair": ["line_to_L", "random"], "max_steps": 50, "turn_taking_observations": True},
        ),
        (
            3,
            120,
            {"pair": ["zigzag_to_line", "random"], "max_steps": 50, "observation_frame": "slot"},
        ),
        (
            3,
            120,
            {
                "pair": ["line_to_L", "random"],
                "max_steps": 50,
                "turn_taking_observations": True,
                "schedule_observation": True,
            },
        ),
    ],
    ids=[
        "library-mix",
        "random-pairs",
        "congruence-termination",
        "turn-taking",
        "slot-frame",
        "schedule",
    ],
)
def test_vector_env_world_b_is_parallel_env_seeded_s_plus_b(num_worlds, steps, kwargs):
    episodes = _compare_with_parallel_envs(num_worlds, steps, seed=3, **kwargs)
    assert episodes >= num_worlds, "the comparison must run through autoresets"


def test_vector_env_follows_gymnasium_conventions():
    vector = freeform_reconfig.vector_env(num_worlds=3, pair="line_to_L")
    single = freeform_reconfig.parallel_env(pair="line_to_L")
    assert vector.num_envs == 36
    assert vector.single_observation_space == single.observation_space("module_0")
    assert vector.single_action_space == single.action_space("module_0")
    assert vector.observation_space.shape == (36, 43)
    assert vector.action_space.shape == (36, 3)
    assert vector.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    observations, infos = vector.reset(seed=0)
    assert observations.shape == (36, 43) and observations.dtype == np.float32
    assert infos["module_index"].tolist() == list(range(12)) * 3
    observations, rewards, terminations, truncations, _ = vector.step(vector.action_space.sample())
    assert rewards.shape == terminations.shape == truncations.shape == (36,)


def test_vector_env_reports_neighbours_and_world_episodes_with_every_observation():
    vector = freeform_reconfig.vector_env(num_worlds=3, pair="line_to_L", max_steps=3)
    _, infos = vector.reset(seed=0)
    # a line: module i touches i - 1 and i + 1, ascending, padded with -1 to the widest row
    assert infos["neighbours"].shape == (36, 2) and infos["_neighbours"].all()
    assert _unpadded(infos["neighbours"][:12]) == [
        (1,),
        *((i - 1, i + 1) for i in range(1, 11)),
        (10,),
    ]
    ids = infos["world_episode_id"].reshape(3, 12)
    assert (ids == ids[:, :1]).all() and len(set(ids[:, 0].tolist())) == 3
    first = ids[:, 0].copy()
    for _ in range(3):  # max_steps: every world ends on the third step ...
        _, _, _, truncations, infos = vector.step(np.zeros((36, 3)))
        assert (infos["world_episode_id"].reshape(3, 12)[:, 0] == first).all()
    assert truncations.all()
    _, _, _, _, infos = vector.step(np.zeros((36, 3)))  # ... and starts anew on the fourth
    renewed = infos["world_episode_id"].reshape(3, 12)
    assert (renewed == renewed[:, :1]).all() and not set(renewed[:, 0]) & set(first)
    # ids do not come from the seeded generators: the same seed, other ids, the same worlds
    again = freeform_reconfig.vector_env(num_worlds=3, pair="line_to_L", max_steps=3)
    _, infos_again = again.reset(seed=0)
    assert not set(infos_again["world_episode_id"]) & set(first)


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        (lambda a: a.__setitem__((14, 1), np.nan), r"slot 14 \(world 1, module_2\) is not finite"),
        (lambda a: a.__setitem__((0, 2), np.inf), r"slot 0 \(world 0, module_0\) is not finite"),
    ],
)
def test_bad_actions_name_the_slot_and_leave_the_worlds_unchanged(fault, message):
    vector = freeform_reconfig.vector_env(num_worlds=2, pair="line_to_L")
    vector.reset(seed=0)
    vector.step(np.ones((24, 3)))
    before = vector.world.positions.copy()
    actions = np.ones((24, 3))
    fault(actions)
    with pytest.raises(ValueError, match=message):
        vector.step(actions)
    assert np.array_equal(vector.world.positions, before)
    vector.step(np.ones((24, 3)))  # and it steps on


def test_bad_action_shapes_and_arguments_are_value_errors():
    vector = freeform_reconfig.vector_env(num_worlds=2, pair="line_to_L")
    with pytest.raises(RuntimeError, match="reset"):
        vector.step(np.zeros((24, 3)))
    vector.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(24, 3\).*got \(12, 3\)"):
        vector.step(np.zeros((12, 3)))
    with pytest.raises(ValueError, match="numeric array"):
        vector.step([["a", "b", "c"]] * 24)
    for bad in (0, -1, 2.5, True, "4"):
        with pytest.raises(ValueError, match="num_worlds"):
            freeform_reconfig.vector_env(num_worlds=bad)
    with pytest.raises(ValueError, match="max_steps"):
        freeform_reconfig.vector_env(num_worlds=2, max_steps=0)
    with pytest.raises(ValueError, match="one per world"):
        vector.reset(seed=[1, 2, 3])


def test_a_world_whose_shape_formed_off_its_slots_ends_alone_as_a_success():
    vector = freeform_reconfig.vector_env(num_worlds=2, pair="line_to_L")
    vector.reset(seed=0)
    slots = vector.target_configuration(1).positions
    column = np.flatnonzero(~vector.done_mask[1])
    vector.world.positions[1, column] = slots[column] + [0.28, 0.0]  # see test_metrics_...
    vector.world._update_geometry(np.array([False, True]))
    vector._refresh_geometry()
    hold = np.tile([0.0, 0.0, -1.0], (vector.num_envs, 1))
    _, _, terminations, truncations, infos = vector.step(hold)
    n = vector.num_modules
    assert terminations[n:].all() and not terminations[:n].any() and not truncations.any()
    assert infos["episode_metrics"]["success"][n] == 1.0
    assert infos["episode_metrics"]["reconfiguration_time"][n] == 1
