"""`rllib-altruism evaluate` and `render` on a tiny checkpoint of `train file`, and Tune's
progress table of `train file`: the JSON's congruence recomputes from its final configuration,
the movie has a frame per step, every bad input is one line and exit code 2."""

import contextlib
import io
import json
import os
import pickle
import re
import shutil
import textwrap
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from ray import cloudpickle

import freeform_reconfig
from freeform_reconfig import Configuration
from freeform_reconfig.configuration import is_connected
from rllib_altruism.callbacks import NUM_WORLD_STEPS_SAMPLED_LIFETIME
from rllib_altruism.studies.cli import main
from rllib_altruism.studies.evaluation import (
    EvaluationError,
    Task,
    evaluate,
    evaluation_tasks,
    load_policy,
    locate_checkpoint,
    mean_and_ci,
)
from rllib_altruism.studies.faults import EXIT_OK, EXIT_USAGE
from rllib_altruism.studies.progress import progress_columns

TINY_IPPO = """\
tiny_ippo:
  run: IPPO
  env: FreeformReconfig-v1
  stop: {training_iteration: 1}
  config:
    env_config: {num_modules: 12, pair: line_to_L, max_steps: 15}
    num_env_runners: 0
    num_envs_per_env_runner: 1  # one world: its 30 steps finish two 15-step episodes
    train_batch_size_per_learner: 30
    minibatch_size: 30
    num_epochs: 1
    model_config: {fcnet_hiddens: [8]}
"""


@pytest.fixture(scope="session")
def tiny_trial(ray_session, tmp_path_factory):
    """A trial folder of one tiny `train file` iteration, and what the command printed."""
    folder = tmp_path_factory.mktemp("tiny_train")
    experiment_file = folder / "tiny.yaml"
    experiment_file.write_text(TINY_IPPO)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exit_code = main(
            ["train", "file", str(experiment_file), "--storage-path", str(folder / "results")]
        )
    assert exit_code == EXIT_OK, printed.getvalue()
    (trial,) = (folder / "results" / "tiny_ippo").glob("IPPO_*")
    return trial, printed.getvalue()


def run(capsys, *argv):
    exit_code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return exit_code, captured.out, captured.err


# ---- evaluate -----------------------------------------------------------------------------


def test_evaluate_json_congruence_recomputes_from_the_final_configuration(
    tiny_trial, tmp_path, capsys
):
    trial, _ = tiny_trial
    out = tmp_path / "results.json"
    exit_code, printed, _ = run(
        capsys, "evaluate", trial, "--pair", "line_to_L", "line_to_U", "--episodes", 2,
        "--seed", 5, "--out", out,
    )  # fmt: skip
    assert exit_code == EXIT_OK
    assert re.search(r"^\s*line_to_L@12\s+2\s+0\.\d{3}±", printed, re.M), printed
    assert re.search(r"^\s*all\s+4\s", printed, re.M), printed
    document = json.loads(out.read_text())
    episodes = document["episodes"]
    assert [(e["pair"], e["seed"], e["num_modules"]) for e in episodes] == [
        ("line_to_L", 5, 12), ("line_to_L", 6, 12), ("line_to_U", 5, 12), ("line_to_U", 6, 12)
    ]  # fmt: skip
    for episode in episodes:
        for key in ("conflict_rate", "collision_count", "loop_count", "break_count", "success"):
            assert key in episode
        # the final configuration in the pairs-file schema: the target a valid configuration,
        # the end state one a break may have left in parts (a legal state since env v1)
        ends = episode["final_configuration"]
        final = Configuration.from_positions(ends["start"], require_connected=False)
        target = Configuration.from_positions(ends["target"])
        if is_connected(final.adjacency()):  # then the whole pair loads as a pairs file
            pairs_file = tmp_path / "final.yaml"
            pairs_file.write_text(json.dumps({"pairs": {"final": ends}}))
            freeform_reconfig.load_pairs_file(pairs_file)
        score = freeform_reconfig.congruence(final, target)
        assert score.congruence == pytest.approx(episode["congruence"])
        assert score.topological_congruence == pytest.approx(episode["topological_congruence"])
    summary = document["summary"]["line_to_U@12"]
    assert summary["episodes"] == 2
    mean, _ = mean_and_ci([e["congruence"] for e in episodes[2:]])
    assert summary["congruence"]["mean"] == pytest.approx(mean)
    # both modes, always: the deployed (deterministic) one first, the sampled one beside it
    assert document["mode"] == "deterministic"
    assert "deterministic actions" in printed and "sampled actions" in printed
    sampled = document["sampled"]["episodes"]
    assert [(e["pair"], e["seed"]) for e in sampled] == [(e["pair"], e["seed"]) for e in episodes]
    assert set(document["sampled"]["summary"]) == set(document["summary"])


def test_evaluate_at_another_module_count_draws_random_pairs(tiny_trial, tmp_path, capsys):
    trial, _ = tiny_trial
    out = tmp_path / "results.json"
    exit_code, _, _ = run(
        capsys, "evaluate", trial, "--num-modules", 16, "--episodes", 1, "--out", out
    )
    assert exit_code == EXIT_OK
    (episode,) = json.loads(out.read_text())["episodes"]
    assert (episode["pair"], episode["num_modules"]) == ("random", 16)
    assert len(episode["final_configuration"]["start"]) == 16


def test_the_policy_acts_on_each_robots_own_observation_deterministic_by_default(tiny_trial):
    trial, _ = tiny_trial
    env = freeform_reconfig.parallel_env(pair="line_to_U")
    observations, _ = env.reset(seed=0)
    policy = load_policy(trial)
    first, again = policy(observations), policy(observations)
    assert set(first) == set(env.agents)
    assert all(np.array_equal(first[a], again[a]) for a in first)
    # a robot's action depends on its own observation only
    alone = policy({"module_3": observations["module_3"]})
    np.testing.assert_allclose(alone["module_3"], first["module_3"], rtol=1e-5, atol=1e-6)
    sampled = load_policy(trial, stochastic=True)
    draws = [sampled(observations)["module_3"] for _ in range(3)]
    assert not np.allclose(draws[0], draws[1]) or not np.allclose(draws[1], draws[2])
    assert all(np.all(np.abs(d) <= 1) for d in draws)


def test_a_trial_folder_means_its_latest_checkpoint(tiny_trial, tmp_path):
    trial, _ = tiny_trial
    (checkpoint,) = trial.glob("checkpoint_*")
    assert locate_checkpoint(trial) == locate_checkpoint(checkpoint)
    assert locate_checkpoint(trial).module_id == "default_policy"
    for number in (9, 10):  # by number, not by name: checkpoint_10 is later than checkpoint_9
        fake = tmp_path / "trial" / f"checkpoint_{number}"
        (fake / "learner_group" / "learner" / "rl_module" / "shared_policy").mkdir(parents=True)
        (fake / "rllib_checkpoint.json").write_text("{}")
    layout = locate_checkpoint(tmp_path / "trial")
    assert (layout.algorithm_dir.name, layout.module_id) == ("checkpoint_10", "shared_policy")


def _checkpoint_copy_with_env_config(trial: Path, tmp_path: Path, **env_config) -> Path:
    (checkpoint,) = trial.glob("checkpoint_*")
    copy = tmp_path / "copied_checkpoint"
    shutil.copytree(checkpoint, copy)
    with open(copy / "class_and_ctor_args.pkl", "rb") as stream:
        ctor = pickle.load(stream)
    ctor["ctor_args_and_kwargs"][0][0]["env_config"].update(env_config)
    with open(copy / "class_and_ctor_args.pkl", "wb") as stream:
        cloudpickle.dump(ctor, stream)  # as RLlib wrote it: the class is Tune's wrapper
    return copy


def test_an_observation_layout_the_policy_was_not_trained_on_is_one_line(
    tiny_trial, tmp_path, capsys
):
    trial, _ = tiny_trial
    # The env this checkpoint's config builds gives 7 + 6 * 4 = 31 entries; the policy reads 43.
    copy = _checkpoint_copy_with_env_config(trial, tmp_path, max_neighbours=4)
    for command in (["evaluate", copy, "--episodes", 1], ["render", copy, "--pair",
                    "line_to_L", "--out", tmp_path / "m.gif"]):  # fmt: skip
        exit_code, _, error = run(capsys, *command)
        assert exit_code == EXIT_USAGE
        assert error.count("\n") == 1, error
        assert "expects observations of 43 entries but the env gives 31 (max_neighbours=4)" in error
    assert not (tmp_path / "m.gif").exists()


def _not_our_checkpoint(tmp_path: Path) -> Path:
    folder = tmp_path / "other_checkpoint"
    (folder / "learner_group" / "learner" / "rl_module" / "cartpole_policy").mkdir(parents=True)
    (folder / "rllib_checkpoint.json").write_text("{}")
    return folder


def _overlapping_pairs_file(tmp_path: Path) -> Path:
    path = tmp_path / "bad_pairs.yaml"
    path.write_text(
        textwrap.dedent(
            """\
            pairs:
              squashed:
                start: [[0, 0], [0.2, 0]]
                target: [[0, 0], [1, 0]]
            """
        )
    )
    return path


BAD_INPUTS = {
    "missing path": (
        lambda t, p: ["evaluate", p / "nowhere"],
        "nowhere: no such file or directory",
    ),
    "a file": (lambda t, p: ["evaluate", _overlapping_pairs_file(p)], "not a folder"),
    "not a checkpoint": (
        lambda t, p: ["evaluate", p],
        "not a checkpoint of rllib-altruism train file",
    ),
    "not our algorithm's": (
        lambda t, p: ["evaluate", _not_our_checkpoint(p)],
        "no RLModule default_policy or shared_policy under learner_group/learner/rl_module "
        "(found ['cartpole_policy'])",
    ),
    "unknown pair": (
        lambda t, p: ["evaluate", t, "--pair", "line_to_nowhere"],
        "unknown pair name 'line_to_nowhere'",
    ),
    "invalid pairs file": (
        lambda t, p: ["evaluate", t, "--pairs-file", _overlapping_pairs_file(p)],
        "pair 'squashed', start",
    ),
    "module count the pair cannot be built at": (
        lambda t, p: ["evaluate", t, "--pair", "square_to_blob", "--num-modules", 15],
        "pair 'square_to_blob' at 15 modules: shape 'square' needs an even number of modules",
    ),
    "module count below two": (
        lambda t, p: ["evaluate", t, "--num-modules", 1],
        "num_modules must be an integer >= 2, got 1",
    ),
    "out in a missing folder": (
        lambda t, p: ["evaluate", t, "--out", p / "no" / "r.json"],
        "r.json: no folder",
    ),
    "render: not a movie": (
        lambda t, p: ["render", t, "--pair", "line_to_L", "--out", p / "m.avi"],
        "a movie is .gif or .mp4, got '.avi'",
    ),
    "render: unknown pair": (
        lambda t, p: ["render", t, "--pair", "nope", "--out", p / "m.gif"],
        "unknown pair name 'nope'",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_and_exit_2(case, tiny_trial, tmp_path, capsys):
    trial, _ = tiny_trial
    argv, message = BAD_INPUTS[case]
    exit_code, printed, error = run(capsys, *argv(trial, tmp_path))
    assert exit_code == EXIT_USAGE
    assert error.startswith("rllib-altruism: error: ") and error.count("\n") == 1, error
    assert message in error
    assert "Traceback" not in error + printed


def test_check_env_names_the_sizes(tiny_trial):
    trial, _ = tiny_trial
    policy = load_policy(trial)
    policy.check_env(freeform_reconfig.parallel_env(), "ok")  # the trained layout passes
    with pytest.raises(EvaluationError, match="expects observations of 43 entries"):
        policy.check_env(freeform_reconfig.parallel_env(max_neighbours=5), "here")


def test_mean_and_ci():
    mean, half_width = mean_and_ci([0.5])
    assert mean == 0.5 and np.isnan(half_width)  # one value: no interval, not a zero one
    assert mean_and_ci([1.0, 1.0, 1.0]) == (1.0, 0.0)
    mean, half_width = mean_and_ci([0.0, 1.0])
    # t(0.975, 1) = 12.706, standard error 0.5
    assert mean == 0.5 and half_width == pytest.approx(12.706 * 0.5, rel=1e-3)


# ---- render -------------------------------------------------------------------------------


def test_render_writes_a_gif_with_a_frame_per_step(tiny_trial, tmp_path, capsys):
    trial, _ = tiny_trial
    movie = tmp_path / "movie.gif"
    exit_code, printed, _ = run(
        capsys, "render", trial, "--pair", "line_to_hook", "--out", movie, "--max-steps", 6
    )
    assert exit_code == EXIT_OK
    steps = int(re.search(r"line_to_hook, (\d+) steps", printed).group(1))
    assert 1 <= steps <= 6
    frames = iio.imread(movie, index=None)
    assert len(frames) == steps + 1  # the start and every step
    assert frames.shape[1:] == (480, 480, 3)


# ---- train file's progress table ----------------------------------------------------------


def test_train_file_progress_table_shows_the_task_metrics(tiny_trial):
    trial, printed = tiny_trial
    # the last table, of the finished trial (the first, of the pending one, has no metrics)
    header = [line for line in printed.splitlines() if "Trial name" in line][-1]
    for column in ("iter", "env steps", "congruence", "conflict rate", "success"):
        assert f" {column} " in header, header
    cells = [cell.strip() for cell in header.split("|")]
    assert "alpha mean" not in cells and "ts" not in cells and "reward" not in cells
    result = json.loads((trial / "result.json").read_text().splitlines()[-1])
    # one world step is 12 slot steps of the vector path
    world_steps = result[NUM_WORLD_STEPS_SAMPLED_LIFETIME]
    assert world_steps * 12 == result["num_env_steps_sampled_lifetime"]
    assert world_steps >= 30


def test_progress_columns_show_alpha_for_altruism_ppo_only():
    assert "altruism_alpha" not in " ".join(progress_columns("IPPO"))
    columns = progress_columns("AltruismPPO")
    assert columns["env_runners/altruism_alpha/mean"] == "alpha mean"


def test_a_pairs_file_sets_the_module_count(tiny_trial, tmp_path, capsys):
    trial, _ = tiny_trial
    pairs = {"r16": freeform_reconfig.library.random_pair(16, np.random.default_rng(0))}
    freeform_reconfig.write_pairs_file(tmp_path / "pairs16.yaml", pairs)
    out = tmp_path / "results.json"
    exit_code, printed, _ = run(
        capsys, "evaluate", trial, "--pairs-file", tmp_path / "pairs16.yaml", "--episodes", 1,
        "--max-steps", 3, "--out", out,
    )  # fmt: skip
    assert exit_code == EXIT_OK and "r16@16" in printed
    (episode,) = json.loads(out.read_text())["episodes"]
    assert (episode["pair"], episode["num_modules"], episode["reconfiguration_time"]) == (
        "r16", 16, 3.0
    )  # fmt: skip


def _alpha_observing_policy(num_robots: int = 12):
    """A policy like one of AltruismPPO with alpha_in_observation: 43 + 1 observation entries."""
    import gymnasium as gym
    from ray.rllib.algorithms.ppo.ppo_catalog import PPOCatalog

    from rllib_altruism.connectors.alpha_observation import AppendAlphaToObservation
    from rllib_altruism.rl_module import MODEL_NUM_ROBOTS, NeighbourPPOTorchRLModule
    from rllib_altruism.studies.evaluation import TrainedPolicy

    module = NeighbourPPOTorchRLModule(
        observation_space=gym.spaces.Box(-1.0, 1.0, (44,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
        model_config={"fcnet_hiddens": [8], MODEL_NUM_ROBOTS: num_robots},
        catalog_class=PPOCatalog,
    )
    # The checkpoint's alpha piece, as `load_policy` restores it from the env-to-module pipeline.
    pieces = [AppendAlphaToObservation()]
    return TrainedPolicy(module, "AltruismPPO", {}, None, observation_pieces=pieces)


def test_a_policy_that_observes_alpha_gets_each_robots_alpha():
    policy = _alpha_observing_policy()
    env = freeform_reconfig.parallel_env(pair="line_to_U")
    policy.check_env(env, "line_to_U")  # 43 entries plus alpha
    observations, _ = env.reset(seed=0)
    policy.module.set_alpha(np.zeros(12))
    before = policy(observations)
    alpha = np.zeros(12)
    alpha[7] = 0.9
    policy.module.set_alpha(alpha)
    after = policy(observations)
    assert not np.allclose(after["module_7"], before["module_7"])
    np.testing.assert_allclose(after["module_3"], before["module_3"], rtol=1e-5, atol=1e-6)


def test_robots_beyond_the_trained_ones_observe_the_mean_alpha():
    # A 12-robot policy on a 16-robot swarm (the comparison's generalisation sets): robots
    # 12-15 have no alpha of their own and observe the mean of the 12.
    policy = _alpha_observing_policy(num_robots=12)
    env = freeform_reconfig.parallel_env(num_modules=16)
    policy.check_env(env, "random pairs with 16 modules")
    alpha = np.linspace(-0.5, 0.6, 12)
    policy.module.set_alpha(alpha)
    observed = policy.observed_alphas(list(range(16)))
    np.testing.assert_allclose(observed[:12], alpha, rtol=1e-6)
    np.testing.assert_allclose(observed[12:], alpha.mean(), rtol=1e-6)
    observations, _ = env.reset(seed=0)
    assert set(policy(observations)) == set(observations)
    with pytest.raises(EvaluationError, match="expects observations of 44 entries but the env "
                       "gives 31 plus alpha"):  # fmt: skip
        policy.check_env(freeform_reconfig.parallel_env(max_neighbours=4), "here")


# ---- damaged checkpoints ------------------------------------------------------------------


def _damaged_checkpoint(trial: Path, tmp_path: Path, damage: str) -> Path:
    """A copy of the trial's checkpoint with one part broken, as an interrupted save or a
    stray copy leaves it."""
    (checkpoint,) = trial.glob("checkpoint_*")
    copy = tmp_path / "damaged" / checkpoint.name
    shutil.copytree(checkpoint, copy)
    module = copy / "learner_group" / "learner" / "rl_module" / "default_policy"
    if damage == "module folder deleted":
        shutil.rmtree(module)
    elif damage == "module state truncated":
        state = module / "module_state.pkl"
        state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    elif damage == "algorithm pickle truncated":
        ctor = copy / "class_and_ctor_args.pkl"
        ctor.write_bytes(ctor.read_bytes()[: ctor.stat().st_size // 2])
    elif damage == "a random file only":
        shutil.rmtree(copy)
        copy.mkdir()
        (copy / "notes.txt").write_bytes(os.urandom(64))
    elif damage == "empty":
        shutil.rmtree(copy)
        copy.mkdir()
    return copy


DAMAGES = {
    "empty": "not a checkpoint of rllib-altruism train file",
    "a random file only": "not a checkpoint of rllib-altruism train file",
    "module folder deleted": "no RLModule default_policy or shared_policy",
    "module state truncated": "default_policy: RLlib cannot load the RLModule: UnpicklingError",
    "algorithm pickle truncated": "class_and_ctor_args.pkl: cannot read the algorithm",
}


@pytest.mark.parametrize("command", ["evaluate", "render"])
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_checkpoint_is_one_line_and_exit_2(damage, command, tiny_trial, tmp_path, capsys):
    trial, _ = tiny_trial
    copy = _damaged_checkpoint(trial, tmp_path, damage)
    argv = [command, copy, "--pair", "line_to_L"]
    if command == "render":
        argv += ["--out", tmp_path / "m.gif"]
    exit_code, printed, error = run(capsys, *argv)
    assert exit_code == EXIT_USAGE, error
    assert error.startswith("rllib-altruism: error: ") and error.count("\n") == 1, error
    assert DAMAGES[damage] in error
    assert "Traceback" not in error + printed
    assert not (tmp_path / "m.gif").exists()


def test_a_relative_checkpoint_path_loads(tiny_trial, tmp_path, monkeypatch):
    trial, _ = tiny_trial
    (checkpoint,) = trial.glob("checkpoint_*")
    monkeypatch.chdir(checkpoint.parent)
    policy = load_policy(checkpoint.name)
    assert policy.algorithm == "IPPO"


def test_a_sampled_evaluation_is_the_same_whenever_it_runs(tiny_trial):
    """Sampled actions are seeded per episode: a rerun of an evaluation (a comparison's trial
    evaluated again) gives the same episodes, whatever ran in between."""
    trial, _ = tiny_trial
    sampled = load_policy(trial, stochastic=True)
    tasks = evaluation_tasks(sampled.env_config, pairs=["line_to_U"], max_steps=15)
    first = evaluate(sampled, tasks, episodes=2, seed=7, progress=False)
    sampled(freeform_reconfig.parallel_env(pair="line_to_U").reset(seed=0)[0])  # draws between
    again = evaluate(sampled, tasks, episodes=2, seed=7, progress=False)
    assert [r.final_configuration for r in first] == [r.final_configuration for r in again]
    other = evaluate(sampled, tasks, episodes=1, seed=8, progress=False)
    assert other[0].final_configuration != first[0].final_configuration


# ---- the batched path ---------------------------------------------------------------------


@pytest.mark.parametrize("stochastic", [False, True], ids=["deterministic", "sampled"])
def test_batched_evaluation_runs_the_episodes_of_the_one_at_a_time_path(stochastic):
    """Each episode of `evaluate`'s batched path (a task's episodes as the worlds of one vector
    env, one forward pass over all robots) is the episode the one-at-a-time path runs on the
    parallel env with the same seed: metrics and final configuration, exactly. On pairs whose
    episodes end at different steps (the congruence termination at a low threshold), so
    worlds that ended run on beside the others; with an observation piece (alpha)."""
    import torch

    torch.manual_seed(0)
    policy = _alpha_observing_policy()
    policy.stochastic = stochastic
    policy.module.set_alpha(np.linspace(-0.5, 0.6, 12))
    tasks = [
        Task("line_to_U", {"pair": "line_to_U", "max_steps": 30}),
        Task(
            "random",
            {"pair": "random", "max_steps": 60, "termination": "congruence",
             "congruence_threshold": 0.3},
        ),
    ]  # fmt: skip
    one_at_a_time = evaluate(policy, tasks, episodes=6, seed=11, progress=False, batched=False)
    batched = evaluate(policy, tasks, episodes=6, seed=11, progress=False, batched=True)
    assert [r.to_json() for r in batched] == [r.to_json() for r in one_at_a_time]
    assert [r.metrics for r in batched] == [r.metrics for r in one_at_a_time]
    lengths = {r.metrics["reconfiguration_time"] for r in batched if r.pair == "random"}
    assert len(lengths) > 1  # the worlds did end at different steps
    assert [r.seed for r in batched] == [11, 12, 13, 14, 15, 16] * 2


def test_a_batched_sampled_evaluation_does_not_depend_on_its_batch():
    """Sampled: episode k draws from its own seed, so it is the same whether it runs among 5
    episodes or alone, and the global generator is left as it was."""
    import torch

    torch.manual_seed(0)
    policy = _alpha_observing_policy()
    policy.stochastic = True
    tasks = [Task("line_to_L", {"pair": "line_to_L", "max_steps": 20})]
    together = evaluate(policy, tasks, episodes=5, seed=3, progress=False, batched=True)
    before = torch.get_rng_state()
    alone = evaluate(policy, tasks, episodes=1, seed=6, progress=False, batched=True)
    assert torch.equal(torch.get_rng_state(), before)
    assert alone[0].to_json() == together[3].to_json()
    assert together[0].final_configuration != together[1].final_configuration


def test_floor_policies_cannot_be_batched():
    from freeform_reconfig.policies import floor_policy

    tasks = [Task("line_to_L", {"pair": "line_to_L", "max_steps": 5})]
    with pytest.raises(EvaluationError, match="batched evaluation needs a TrainedPolicy"):
        evaluate(floor_policy("greedy"), tasks, episodes=1, batched=True)
