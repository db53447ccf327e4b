"""The simulator's invariants under long random rollouts, and hand-built conflict scenes."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist

import freeform_reconfig
from freeform_reconfig.configuration import MIN_CENTRE_DISTANCE, bond_matrix, is_connected
from freeform_reconfig.policies import RandomPolicy, greedy_policy, scripted_policy
from freeform_reconfig.world import MAX_STEP_DISTANCE, MIN_ROLLING_SPEED, World

ROLLOUTS = [
    ({"pair": "zigzag_to_line"}, "random"),
    ({"pair": "zigzag_to_line"}, "greedy"),
    ({"pair": "blob_to_line"}, "random"),
    ({"pair": "blob_to_line"}, "greedy"),
    ({"pair": "line_to_ring"}, "scripted"),
    ({"pair": "line_to_blob"}, "scripted"),
    ({"pair": "line_to_U"}, "random"),
    ({"num_modules": 6}, "random"),
    ({"num_modules": 30, "max_steps": 100}, "random"),
    ({"num_modules": 30, "max_steps": 100}, "greedy"),
]


@pytest.mark.parametrize(("kwargs", "policy_name"), ROLLOUTS)
def test_invariants_hold_on_every_step(kwargs, policy_name):
    policy = {"random": RandomPolicy(7), "greedy": greedy_policy, "scripted": scripted_policy}[
        policy_name
    ]
    env = freeform_reconfig.parallel_env(**kwargs)
    observations, _ = env.reset(seed=11)
    moves = 0
    while env.agents:
        before, done_before = env.world.positions.copy(), env.done_mask.copy()
        observations, _, _, _, infos = env.step(policy(observations))
        positions = env.world.positions
        where = f"{kwargs} {policy_name} step {env.steps}"
        assert np.all(np.isfinite(positions)), where
        assert pdist(positions).min() >= MIN_CENTRE_DISTANCE, f"overlap at {where}"
        assert np.array_equal(env.world.adjacency, bond_matrix(positions)), f"stale bonds, {where}"
        assert is_connected(env.world.adjacency), f"structure split at {where}"
        travelled = np.linalg.norm(positions - before, axis=1)
        # a module that arrives settles onto its slot: a roll plus at most a slot tolerance
        settled = env.done_mask & ~done_before
        limit = np.where(settled, MAX_STEP_DISTANCE + env.slot_tolerance, MAX_STEP_DISTANCE)
        assert np.all(travelled <= limit + 1e-9), f"too fast at {where}"
        slots = env.target_configuration().positions
        assert np.allclose(positions[env.done_mask], slots[env.done_mask]), f"unsettled, {where}"
        moved = travelled > 0
        assert np.array_equal(moved & ~settled, env.last_moved & ~settled), where
        assert not (moved & done_before).any(), f"a done module moved at {where}"
        assert np.all(env.done_mask >= done_before), f"a module stopped being done at {where}"
        moves += int(moved.sum())
        for agent, info in infos.items():
            assert set(info["neighbours"]) >= set(
                np.flatnonzero(env.world.adjacency[int(agent[7:])])
            )
    assert moves > 0, "nothing ever moved: the rollout tests nothing"


def _world(positions, target_bonds=()):
    positions = np.array(positions, dtype=float)
    target = np.zeros((len(positions),) * 2, dtype=bool)
    for i, j in target_bonds:
        target[i, j] = target[j, i] = True
    return World(positions, target)


def _run(world, velocities, may_move, steps):
    outcomes = [
        world.step(np.array(velocities, dtype=float), np.array(may_move)) for _ in range(steps)
    ]
    return outcomes


def test_a_module_rolls_around_its_still_pivot_keeping_contact():
    world = _world([[0, 0], [1, 0]])
    outcome = world.step(np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([False, True]))
    assert outcome.moving.tolist() == [False, True] and outcome.pivots[1] == 0
    assert np.linalg.norm(world.positions[1] - world.positions[0]) == pytest.approx(1.0)
    # rolled counter-clockwise by one full step of arc
    assert np.arctan2(*world.positions[1][::-1]) == pytest.approx(MAX_STEP_DISTANCE)


def test_two_neighbours_that_both_want_to_move_have_no_pivot():
    world = _world([[0, 0], [1, 0]])
    outcome = world.step(np.array([[0.0, 1.0], [0.0, 1.0]]), np.array([True, True]))
    assert not outcome.moving.any()
    assert np.array_equal(world.positions, [[0, 0], [1, 0]])


def test_collision_stops_the_mover_and_is_blamed_on_it():
    # module 1 rolls counter-clockwise around 0 straight into module 2, which sits above 0
    world = _world([[0, 0], [1, 0], [0, 1]])
    outcomes = _run(world, [[0, 0], [0, 1], [0, 0]], [False, True, False], steps=10)
    collisions = np.sum([o.collisions for o in outcomes], axis=0)
    assert collisions[1] >= 1 and collisions[0] == collisions[2] == 0
    assert pdist(world.positions).min() >= MIN_CENTRE_DISTANCE
    assert np.array_equal(world.positions[[0, 2]], [[0, 0], [0, 1]]), "still modules moved"
    first = next(k for k, o in enumerate(outcomes) if o.collisions[1])
    # freeform: once it touches module 2 it is bonded to it and rolls on around it instead
    assert any(o.pivots[1] == 2 for o in outcomes[first + 1 :]), [o.pivots[1] for o in outcomes]


def test_no_collision_without_contact():
    world = _world([[0, 0], [1, 0], [-1, 0]])
    outcomes = _run(world, [[0, 0], [0, 1], [0, 0]], [False, True, False], steps=5)
    assert sum(o.collisions.sum() for o in outcomes) == 0
    assert sum(o.breaks.sum() + o.loops.sum() for o in outcomes) == 0


def test_break_is_undone_and_blamed_on_the_mover():
    # in the line 0-1-2, module 1 rolling around 0 would leave 2 behind
    world = _world([[0, 0], [1, 0], [2, 0]])
    outcomes = _run(world, [[0, 0], [0, 1.0], [0, 0]], [False, True, False], steps=4)
    assert outcomes[0].moving.tolist() == [False, True, False], "a small roll keeps the bond"
    breaks = np.sum([o.breaks for o in outcomes], axis=0)
    assert breaks[0] == breaks[2] == 0 and breaks[1] >= 1
    broken = next(o for o in outcomes if o.breaks[1])
    assert not broken.moving.any(), "the splitting move must be undone"
    assert world.adjacency[1, 2] and world.adjacency[0, 1]


def test_leaf_leaving_is_no_break():
    world = _world([[0, 0], [1, 0], [2, 0]])
    outcome = world.step(np.array([[0, 0], [0, 0], [0, 1.0]]), np.array([False, False, True]))
    assert outcome.breaks.sum() == 0 and outcome.moving.tolist() == [False, False, True]


def _roll_mover_onto_module_2(target_bonds):
    # module 1 rolls counter-clockwise around 0 until it touches 2, closing the cycle 0-1-2
    world = _world([[0, 0], [1, 0], [-1, 0]], target_bonds)
    return _run(world, [[0, 0], [-1, 1], [0, 0]], [False, True, False], steps=14), world


def test_a_new_bond_closing_a_cycle_the_target_lacks_is_a_loop_conflict():
    outcomes, world = _roll_mover_onto_module_2(target_bonds=[(0, 1), (0, 2)])
    loops = np.sum([o.loops for o in outcomes], axis=0)
    assert loops.tolist() == [0, 1, 0]
    assert world.adjacency[1, 2]


def test_a_loop_the_target_has_is_no_conflict():
    outcomes, world = _roll_mover_onto_module_2(target_bonds=[(0, 1), (0, 2), (1, 2)])
    assert world.adjacency[1, 2]
    assert sum(o.loops.sum() for o in outcomes) == 0


def test_modules_that_do_not_ask_to_move_hold_still_whatever_their_velocity():
    world = _world([[0, 0], [1, 0]])
    outcome = world.step(np.array([[0, 1.0], [0, 1.0]]), np.array([False, False]))
    assert not outcome.moving.any()


def test_the_go_gate_decides_who_moves():
    env = freeform_reconfig.parallel_env(pair="line_to_hook")
    env.reset(seed=0)
    env.step({"module_11": np.array([-1.0, 1.0, -0.5])})  # a velocity, but go <= 0: hold
    assert not env.last_moved.any()
    env.step({"module_11": np.array([-1.0, 1.0, 0.01])})
    assert env.last_moved.tolist() == [False] * 11 + [True]


def test_only_the_mover_that_splits_the_structure_is_blamed_and_undone():
    # module 2 rolls off the chain 1-2-3-4 (splitting 3-4 away); at the same time module 5
    # rolls around 0 away from 1, losing a bond but staying attached: its move stands
    c, s = np.cos(0.2), np.sin(0.2)
    world = _world(
        [[0, 0], [1, 0], [1 + c, s], [1 + c + 1.04, s], [2 + c + 1.04, s], [0.5, np.sqrt(3) / 2]]
    )
    velocities = np.zeros((6, 2))
    velocities[2] = [-s, c]
    velocities[5] = [-np.sqrt(3) / 2, 0.5]
    outcome = world.step(velocities, np.array([False, False, True, False, False, True]))
    assert outcome.breaks.tolist() == [0, 0, 1, 0, 0, 0]
    assert outcome.moving.tolist() == [False] * 5 + [True]
    assert is_connected(world.adjacency)


@pytest.mark.parametrize("gap", [0.96, 0.975, 0.979])
def test_a_module_slightly_inside_the_margin_still_rolls_without_collisions(gap):
    # valid configurations allow centres down to MIN_CENTRE_DISTANCE, inside the collision
    # shapes' margin: rolling along such a pivot keeps the distance and is no collision
    world = _world([[0, 0], [gap, 0]])
    outcomes = _run(world, [[0, 0], [0, 1.0]], [False, True], steps=5)
    assert all(o.moving[1] for o in outcomes)
    assert sum(o.collisions.sum() for o in outcomes) == 0
    assert np.linalg.norm(world.positions[1]) == pytest.approx(gap)


def _square_scene(velocity_3, module_3_asks_to_move, steps=4):
    # module 2 rolls +x around module 0 into module 3, its neighbour on the top row
    world = _world([[0, 0], [1, 0], [0, 1], [1, 1]])
    velocities = np.zeros((4, 2))
    velocities[2] = [1.0, 0.0]
    velocities[3] = velocity_3
    outcomes = _run(world, velocities, [False, False, True, module_3_asks_to_move], steps)
    return world, outcomes


@pytest.mark.parametrize(
    ("velocity_3", "asks"),
    [([0.0, 0.0], False), ([0.0, 0.0], True), ([0.3, 0.0], True)],
    ids=["standing", "asking-at-zero-speed", "rolling-away"],
)
def test_a_collision_is_blamed_on_the_module_whose_own_motion_closed_the_gap(velocity_3, asks):
    world, outcomes = _square_scene(velocity_3, asks)
    collisions = np.sum([o.collisions for o in outcomes], axis=0)
    assert collisions[2] >= 1, "the module that rolled into its neighbour is to blame"
    assert collisions[[0, 1, 3]].tolist() == [0, 0, 0], collisions
    assert pdist(world.positions).min() >= MIN_CENTRE_DISTANCE


def test_the_victim_rolling_away_is_not_stopped():
    world, outcomes = _square_scene([0.3, 0.0], True)
    assert all(o.moving[3] for o in outcomes), "module 3's own move must go on"
    # it rolled clockwise around module 1, each step at the request's projection on the tangent
    assert np.linalg.norm(world.positions[3] - world.positions[1]) == pytest.approx(1.0)
    expected = np.pi / 2
    for _ in outcomes:
        expected -= 0.3 * np.sin(expected) * MAX_STEP_DISTANCE
    assert np.arctan2(*(world.positions[3] - world.positions[1])[::-1]) == pytest.approx(expected)


def test_a_head_on_collision_blames_both_movers():
    # on the line 0-1-2-3, module 4 (on 0 and 1) rolls clockwise over 1 while module 5 (on 2
    # and 3) rolls counter-clockwise over 2: they meet above the gap between 1 and 2
    top = np.sqrt(3) / 2
    world = _world([[0, 0], [1, 0], [2, 0], [3, 0], [0.5, top], [2.5, top]])
    velocities = np.zeros((6, 2))
    velocities[4], velocities[5] = [top, 0.5], [-top, 0.5]
    outcomes = _run(world, velocities, [False] * 4 + [True, True], steps=12)
    assert [o.pivots[4] for o in outcomes[:2]] == [1, 1] and outcomes[0].pivots[5] == 2
    collisions = np.sum([o.collisions for o in outcomes], axis=0)
    assert collisions[4] >= 1 and collisions[5] >= 1, collisions
    assert collisions[:4].sum() == 0, collisions
    assert pdist(world.positions).min() >= MIN_CENTRE_DISTANCE


def test_a_request_below_the_minimum_speed_is_no_move_and_leaves_a_pivot():
    # module 1 asks to move radially away from its only neighbour: a zero tangential speed
    world = _world([[0, 0], [1, 0]])
    outcome = world.step(np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([True, True]))
    assert outcome.moving.tolist() == [True, False], "module 1 holds still and so pivots 0"
    assert outcome.pivots.tolist() == [1, -1]
    assert np.array_equal(world.positions[1], [1.0, 0.0])
    only_1 = np.array([False, True])
    slow = world.step(np.array([[0.0, 0.0], [0.0, 0.9 * MIN_ROLLING_SPEED]]), only_1)
    assert not slow.moving.any()
    fast = world.step(np.array([[0.0, 0.0], [0.0, 1.1 * MIN_ROLLING_SPEED]]), only_1)
    assert fast.moving.tolist() == [False, True]
