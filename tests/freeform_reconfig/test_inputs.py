"""Every bad input fails with a ValueError naming the thing at fault; good files round-trip."""

import json

import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig import Configuration, load_pairs_file, write_pairs_file
from freeform_reconfig.configuration import bond_matrix, is_connected
from freeform_reconfig.library import PAIRS, SHAPES, random_configuration, shape

LINE3 = [[0, 0], [1, 0], [2, 0]]
BENT3 = [[0, 0], [1, 0], [1.5, 0.866]]


def _write(tmp_path, data, name="pairs.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data) if name.endswith(".json") else data)
    return path


@pytest.fixture
def env_with_actions():
    env = freeform_reconfig.parallel_env(pair="line_to_L")
    env.reset(seed=0)
    actions = {agent: np.zeros(3, dtype=np.float32) for agent in env.agents}
    return env, actions


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.array([np.nan, 0.0, 1.0]), r"action of 'module_3' is not finite: \[nan, 0.0, 1.0\]"),
        (np.array([np.inf, 0.0, 1.0]), r"action of 'module_3' is not finite"),
        (np.zeros(2), r"action of 'module_3' must have shape \(3,\), got shape \(2,\)"),
        ("left", r"action of 'module_3' is not numeric: 'left'"),
    ],
)
def test_bad_actions_name_the_agent_and_leave_the_world_unchanged(env_with_actions, bad, message):
    env, actions = env_with_actions
    actions["module_11"] = np.array([0.0, 1.0, 1.0])  # a valid move that must not happen
    actions["module_3"] = bad
    before, steps = env.world.positions.copy(), env.steps
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    assert np.array_equal(env.world.positions, before) and env.steps == steps


def test_unknown_agent_is_named(env_with_actions):
    env, actions = env_with_actions
    actions["module_99"] = np.zeros(3)
    with pytest.raises(ValueError, match="unknown agent 'module_99'"):
        env.step(actions)


def test_out_of_range_actions_are_clipped_like_a_box(env_with_actions):
    env, actions = env_with_actions
    clipped = freeform_reconfig.parallel_env(pair="line_to_L")
    clipped.reset(seed=0)
    actions["module_11"] = np.array([-50.0, 80.0, 3.0])
    env.step(actions)
    clipped.step({**actions, "module_11": np.array([-1.0, 1.0, 1.0])})
    assert env.last_moved[11]
    assert np.array_equal(env.world.positions, clipped.world.positions)


def test_step_before_reset_and_after_the_end_are_clear():
    env = freeform_reconfig.parallel_env(max_steps=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    env.step({})
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step({})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"pair": "line_to_moon"}, "unknown pair name 'line_to_moon'"),
        ({"pair": []}, "empty list of pair names"),
        (
            {"num_modules": 24, "pair": "line_to_L"},
            "pair 'line_to_L' has 12 modules but num_modules is 24",
        ),
        ({"num_modules": 1}, "num_modules must be an integer >= 2, got 1"),
        ({"num_modules": 12.5}, "num_modules must be an integer >= 2, got 12.5"),
        ({"max_steps": 0}, "max_steps must be an integer >= 1, got 0"),
        ({"sensing_radius": -1.0}, "sensing_radius must be a finite number > 0, got -1.0"),
        ({"neighbour_radius": float("nan")}, "neighbour_radius must be a finite number >= 0"),
        ({"time_penalty": -0.1}, "reward coefficient 'time' must be finite and >= 0, got -0.1"),
        ({"termination": "never"}, "termination must be one of"),
        ({"congruence_threshold": 1.5}, r"congruence_threshold must lie in \(0, 1\], got 1.5"),
        ({"render_mode": "ascii"}, "render_mode must be one of"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, message):
    with pytest.raises(ValueError, match=message):
        freeform_reconfig.parallel_env(**kwargs)


@pytest.mark.parametrize(
    ("pairs", "message"),
    [
        (
            {"p": {"start": [[0, 0], [0.5, 0]], "target": [[0, 0], [1, 0]]}},
            r"pair 'p', start: modules 0 and 1 overlap",
        ),
        (
            {"p": {"start": LINE3, "target": [[0, 0], [1, 0], [5, 0]]}},
            r"pair 'p', target: the configuration is disconnected \(2 parts\); modules \[2\]",
        ),
        (
            {"p": {"start": LINE3, "target": [[0, 0], [1, 0]]}},
            "pair 'p': start has 3 modules but target has 2",
        ),
        (
            {"p": {"start": [[0, 0], [1, "x"]], "target": [[0, 0], [1, 0]]}},
            "pair 'p', start: positions are not numbers",
        ),
        (
            {"p": {"start": [[0, 0, 0], [1, 0, 0]], "target": [[0, 0], [1, 0]]}},
            r"pair 'p', start: positions must be a non-empty list of \[x, y\] pairs",
        ),
        ({"p": {"start": LINE3, "goal": BENT3}}, "needs exactly the keys 'start' and 'target'"),
    ],
)
def test_bad_pair_files_name_the_file_pair_and_fault(tmp_path, pairs, message):
    path = _write(tmp_path, {"pairs": pairs})
    with pytest.raises(ValueError, match=message) as error:
        load_pairs_file(path)
    assert str(path) in str(error.value)


def test_non_finite_positions_in_yaml_are_named(tmp_path):
    path = _write(
        tmp_path,
        "pairs:\n  p:\n    start: [[0, 0], [.nan, 0]]\n    target: [[0, 0], [1, 0]]\n",
        "p.yaml",
    )
    with pytest.raises(ValueError, match=r"pair 'p', start: module 1 has a non-finite position"):
        load_pairs_file(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [("{not json", "is not valid JSON/YAML"), ("[1, 2]", "non-empty mapping under 'pairs'")],
)
def test_malformed_pair_files(tmp_path, text, message):
    path = tmp_path / "pairs.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_pairs_file(path)


def test_missing_pair_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="pairs_file .*nope.yaml' does not exist"):
        freeform_reconfig.parallel_env(pairs_file=tmp_path / "nope.yaml")


def test_pair_file_round_trips_and_drives_the_env(tmp_path):
    pairs = {"bend": (Configuration.from_positions(LINE3), Configuration.from_positions(BENT3))}
    for name in ("pairs.yaml", "pairs.json"):
        path = tmp_path / name
        write_pairs_file(path, pairs)
        loaded = load_pairs_file(path)
        assert loaded["bend"][0] == pairs["bend"][0] and loaded["bend"][1] == pairs["bend"][1]
    env = freeform_reconfig.parallel_env(num_modules=3, pairs_file=str(path))
    env.reset(seed=0)
    assert env.pair_name == "bend" and env.configuration().bonds == {(0, 1), (1, 2)}
    with pytest.raises(ValueError, match=r"unknown pair name 'line_to_L' in pairs_file"):
        freeform_reconfig.parallel_env(num_modules=3, pairs_file=str(path), pair="line_to_L")


def test_library_shapes_are_valid_twelve_module_configurations():
    assert len(PAIRS) >= 8
    for name in SHAPES:
        configuration = shape(name)
        assert configuration.num_modules == 12, name
        assert is_connected(bond_matrix(configuration.positions)), name


@pytest.mark.parametrize("num_modules", [2, 12, 40])
def test_random_configurations_are_valid_and_seeded(num_modules):
    first = random_configuration(num_modules, np.random.default_rng(5))
    again = random_configuration(num_modules, np.random.default_rng(5))
    other = random_configuration(num_modules, np.random.default_rng(6))
    assert first == again and first != other
    Configuration.from_positions(first.positions)  # raises if invalid
