"""Proofs that a pair cannot succeed (freeform_reconfig.bounds.infeasibility).

Hand-built pockets of done modules: a slot walled in, a module walled in, a pocket with more
modules than slots; gaps just too narrow to pass are walls, gaps a module can roll through are
not; and a proof is never given for a reset the planner goes on to complete.
"""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig.bounds import (
    POCKET_COUNT,
    PROOF_CLEARANCE,
    SHUT_MODULE,
    SHUT_SLOT,
    infeasibility,
    pocket_infeasibility,
    pocket_reach,
    steps_for,
    time_lower_bound,
)
from freeform_reconfig.planner import PlannerPolicy

REACH = 0.5  # two slot tolerances: the env's shape check accepts modules that far off


def ring(radius, count, centre=(0.0, 0.0)):
    angles = 2 * np.pi * np.arange(count) / count
    return np.asarray(centre) + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def test_a_slot_inside_a_ring_of_done_modules_cannot_be_reached_from_outside():
    walls = ring(1.0, 6)  # a hexagon round the slot, each wall module touching the next
    proof = pocket_infeasibility([[3.0, 0.0]], [[0.0, 0.0]], walls, reach=REACH)
    assert proof is not None and proof.reason == SHUT_SLOT
    assert proof.slots.tolist() == [0]


def test_a_module_inside_a_ring_with_no_slot_inside_cannot_get_out():
    walls = ring(2.0, 12)  # 1.04 apart: bonded, a closed wall
    # (a second module outside reaches both slots: the slots are not what is shut in)
    modules, slots = [[0.0, 0.0], [5.0, 0.0]], [[4.0, 0.0], [6.0, 0.0]]
    proof = pocket_infeasibility(modules, slots, walls, reach=REACH)
    assert proof is not None and proof.reason == SHUT_MODULE
    assert proof.modules.tolist() == [0]


def test_a_pocket_with_two_modules_and_one_slot_is_infeasible_though_each_reaches_a_slot():
    walls = ring(2.0, 12)
    modules = [[-0.5, 0.0], [0.5, 0.0], [4.0, 0.0]]
    slots = [[0.0, 0.9], [5.0, 0.0], [6.0, 0.0]]
    reach = pocket_reach(modules, slots, walls, REACH)
    assert reach.any(axis=1).all() and reach.any(axis=0).all()
    proof = pocket_infeasibility(modules, slots, walls, reach=REACH)
    assert proof is not None and proof.reason == POCKET_COUNT


def test_a_pocket_with_as_many_modules_as_slots_proves_nothing():
    walls = ring(2.0, 12)
    modules = [[-0.5, 0.0], [0.5, 0.0], [4.0, 0.0]]
    slots = [[0.0, 0.9], [0.0, -0.9], [6.0, 0.0]]
    assert pocket_infeasibility(modules, slots, walls, reach=REACH) is None


@pytest.mark.parametrize(
    ("gap", "walled"),
    [
        (2 * PROOF_CLEARANCE - 0.06, True),  # narrower than any centre can pass: a wall
        (2 * PROOF_CLEARANCE + 0.04, False),  # wider than the clearance leaves: open
        (1.97, False),  # a real module passes it, 0.985 from each side: never a wall
        (2.0, False),  # a module rolls through touching both sides
    ],
)
def test_a_gap_in_the_ring_is_a_wall_only_when_no_centre_can_pass(gap, walled):
    # a ring of 12 bonded done modules with one of them replaced by two, `gap` apart
    walls = ring(2.0, 12)[1:]
    opening = np.array([2.0, 0.0])
    tangent = np.array([0.0, 1.0])
    # the ring's two modules either side of the opening are 1.04 from it: widen the gap by
    # putting the opening's own two wall modules gap apart along the tangent
    walls = np.vstack([walls[1:-1], opening + tangent * gap / 2, opening - tangent * gap / 2])
    walls = walls[np.linalg.norm(walls - opening, axis=1) > 0.3]
    proof = pocket_infeasibility([[0.0, 0.0]], [[5.0, 0.0]], walls, reach=REACH)
    assert (proof is not None) == walled


def test_a_slot_within_reach_of_the_pocket_counts_as_reachable_from_it():
    # the slot sits outside the pocket's wall, but a module may end 0.5 off its slot: a
    # pocket point within 0.5 of it is enough (the proof only ever errs toward "possible")
    walls = ring(2.0, 12)
    inside_edge = np.array([2.0 - PROOF_CLEARANCE - 0.3, 0.0])
    assert pocket_reach([[0.0, 0.0]], [inside_edge + [0.45, 0.0]], walls, REACH)[0, 0]
    assert not pocket_reach([[0.0, 0.0]], [[3.5, 0.0]], walls, REACH)[0, 0]


def test_no_done_modules_prove_nothing():
    assert pocket_infeasibility([[0.0, 0.0]], [[9.0, 0.0]], np.zeros((0, 2)), reach=REACH) is None


def test_an_env_whose_done_modules_wall_in_its_free_slot_at_reset_is_proven_infeasible(tmp_path):
    # start: a hexagon with a tail; target: the same hexagon round its centre. The placement
    # keeps the hexagon on its slots (done at reset, never to move), walling the centre in.
    env = _walled_env(tmp_path)
    env.reset(seed=0)
    assert env.done_mask.sum() == 6
    proof = infeasibility(env)
    assert proof is not None and proof.reason == SHUT_SLOT
    # and indeed nothing the planner does completes it
    policy = PlannerPolicy(env)
    observations, _ = env.reset(seed=0)
    while env.agents:
        observations, *_ = env.step(policy(observations))
    assert not env.episode_metrics()["success"]


@pytest.mark.parametrize("pair", ["line_to_L", "line_to_ring", "blob_to_line"])
def test_library_pairs_are_not_proven_infeasible(pair):
    env = freeform_reconfig.parallel_env(pair=pair)
    env.reset(seed=0)
    assert infeasibility(env) is None


# random pairs of 12 the planner completes (benchmarks/results/planner.json)
COMPLETED_SEEDS = [0, 1, 2]


@pytest.mark.parametrize("seed", COMPLETED_SEEDS)
def test_no_state_on_the_way_to_a_success_is_proven_infeasible(seed):
    # a proof given anywhere on a path that then succeeds would be a wrong proof
    env = freeform_reconfig.parallel_env(num_modules=12, pair="random", max_steps=600)
    policy = PlannerPolicy(env)
    observations, _ = env.reset(seed=seed)
    proofs = [infeasibility(env)]
    while env.agents:
        observations, *_ = env.step(policy(observations))
        if env.agents and env.steps % 10 == 0:
            proofs.append(infeasibility(env))
    assert env.episode_metrics()["success"], "the planner completed this pair when written"
    assert all(proof is None for proof in proofs)


def _walled_env(tmp_path):
    hexagon = ring(1.0, 6).round(6).tolist()
    pairs = {"pairs": {"walled": {"start": hexagon + [[2.0, 0.0]], "target": hexagon + [[0, 0]]}}}
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps(pairs))
    return freeform_reconfig.parallel_env(num_modules=7, pairs_file=str(path), max_steps=100)


def _benchmark():
    spec = importlib.util.spec_from_file_location(
        "benchmarks_planner", Path(__file__).parents[2] / "benchmarks" / "planner.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_benchmark_keeps_a_proven_infeasible_pair_in_its_table_and_out_of_the_target(tmp_path):
    benchmark = _benchmark()
    walled = benchmark.run_episode(_walled_env(tmp_path), seed=0)
    assert not walled["success"]
    assert walled["infeasible_at_reset"] == SHUT_SLOT
    assert walled["infeasible_at_end"] == SHUT_SLOT
    completed = benchmark.run_episode(freeform_reconfig.parallel_env(pair="line_to_L"), seed=0)
    assert completed["success"] and completed["infeasible_at_reset"] is None
    summary = benchmark.summarise([walled, completed])
    assert summary["success"] == 0.5  # over every pair
    assert summary["proven_infeasible"] == 1
    # the target's share: over the pairs not proven infeasible
    assert summary["success_not_proven_infeasible"] == 1.0
    assert summary["failures_ending_proven_infeasible"] == 0  # the one failure was so at reset


def test_a_walled_in_slot_has_no_finite_time_bound(tmp_path):
    # no path round the done modules reaches the slot: the bound says no time suffices
    # (it once cast the infinite length to a negative number of steps)
    env = _walled_env(tmp_path)
    env.reset(seed=0)
    bound = time_lower_bound(env)
    assert bound.steps is None
    assert bound.euclidean_steps >= 0  # the straight line goes through the wall
    assert steps_for(np.array([np.inf, 0.5]))[1] == 3


def test_the_benchmark_tables_a_pair_with_no_finite_bound(tmp_path):
    benchmark = _benchmark()
    run = benchmark.run_episode(_walled_env(tmp_path), seed=0)
    assert run["bound"] is None and run["ratio"] is None
    assert "none" in benchmark._row("walled", run)
    result = {
        "partial": True,
        "seconds": 0.0,
        "settings": {"max_steps": 100},
        "pairs": {"walled": run},
        "random": {},
    }
    assert "| walled | 0 |" in benchmark.report(result)
