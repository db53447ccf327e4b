"""`train file --resume`: an experiment whose process was killed after its second checkpoint
continues from its last checkpoint (Tune's `Tuner.restore`) instead of starting over; and a
restored algorithm continues exactly: iteration, weights, alpha / LCF, env-step counters; and
a trial whose actor dies restarts from its last checkpoint (the file's `max_failures`)."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rllib_altruism import AltruismPPOConfig, CoPOConfig
from rllib_altruism.callbacks import NUM_WORLD_STEPS_SAMPLED_LIFETIME
from rllib_altruism.rl_module import ALPHA_BUFFER, LCF_BUFFER
from rllib_altruism.studies.cli import main
from rllib_altruism.studies.faults import EXIT_OK, EXIT_USAGE
from rllib_altruism.studies.launch import TUNE_PICKLED_STATE_GLOBS, unreadable_tune_state

# Many: a tiny iteration takes a fraction of a second, and the kill must land mid-run.
NUM_ITERATIONS = 40
TINY_ALTRUISM_PPO = f"""\
tiny_resume:
  run: AltruismPPO
  env: FreeformReconfig-v1
  stop: {{training_iteration: {NUM_ITERATIONS}}}
  checkpoint_config: {{checkpoint_frequency: 1}}
  config:
    env_config: {{num_modules: 4, max_steps: 15}}
    num_env_runners: 0
    train_batch_size_per_learner: 30
    minibatch_size: 30
    num_epochs: 1
    model_config: {{fcnet_hiddens: [8]}}
"""
ENV_STEPS = "num_env_steps_sampled_lifetime"
WORLD_STEPS = NUM_WORLD_STEPS_SAMPLED_LIFETIME
# Generous: the interpreter, Ray and the first iterations on a busy two-core machine.
START_TIMEOUT_S = 150


def recorded_after_iteration(state_text: str, iteration: int) -> str | None:
    """Tune's experiment state, if it reads whole and its trial's last result is at least
    ``iteration`` (so it names that iteration's checkpoint); else None."""
    try:
        (trial,) = json.loads(state_text)["trial_data"]
        last_result = json.loads(trial[1])["last_result"]
    except (ValueError, KeyError, TypeError):
        return None
    return state_text if last_result.get("training_iteration", 0) >= iteration else None


def whole_pickled_states(experiment_folder: Path) -> dict[Path, bytes] | None:
    """The newest of each kind of Tune's pickled state files, by path, if all read whole."""
    import ray.cloudpickle as cloudpickle

    newest = {}
    for pattern in TUNE_PICKLED_STATE_GLOBS:
        files = sorted(experiment_folder.glob(pattern))
        if files:
            newest[files[-1]] = files[-1].read_bytes()
    try:
        for content in newest.values():
            cloudpickle.loads(content)
    except Exception:  # noqa: BLE001 - caught mid-write; the next poll reads it whole
        return None
    return newest


def iterations(trial: Path) -> list[int]:
    lines = (trial / "result.json").read_text().splitlines()
    return [json.loads(line)["training_iteration"] for line in lines if line.strip()]


def test_resume_continues_a_killed_experiment_from_its_last_checkpoint(
    ray_session, tmp_path, capsys
):
    experiment_file = tmp_path / "tiny.yaml"
    experiment_file.write_text(TINY_ALTRUISM_PPO)
    results = tmp_path / "results"
    argv = ["train", "file", str(experiment_file), "--storage-path", str(results)]
    # Tune saves its experiment state on every loop step, so the state names the latest
    # checkpoint when the process dies.
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    env["TUNE_GLOBAL_CHECKPOINT_S"] = "0"
    run = subprocess.Popen(
        [sys.executable, "-m", "rllib_altruism.studies.cli", *argv, "--num-cpus", "1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        second = None
        last_whole_state = None
        last_whole_pickles = None
        while last_whole_state is None or last_whole_pickles is None:
            assert run.poll() is None, "the run ended before its second checkpoint"
            assert time.monotonic() < deadline, "no second checkpoint in time"
            time.sleep(0.2)
            second = next(results.glob("tiny_resume/AltruismPPO_*/checkpoint_000001"), None)
            states = sorted(results.glob("tiny_resume/experiment_state-*.json"))
            if second is not None and second.is_dir() and states:
                last_whole_state = recorded_after_iteration(states[-1].read_text(), 2)
                last_whole_pickles = whole_pickled_states(results / "tiny_resume")
        os.kill(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
    finally:
        if run.poll() is None:
            os.kill(run.pid, signal.SIGKILL)
        # The Ray processes the killed driver started, in the session it led.
        with_pgid = subprocess.run(["pgrep", "-g", str(run.pid)], capture_output=True, text=True)
        for pid in with_pgid.stdout.split():
            os.kill(int(pid), signal.SIGKILL)
    # Tune writes its state files in place; a kill that lands mid-write truncates one (the
    # cases `test_resume_refuses_a_state_file_tune_left_truncated` covers). Here the kill is
    # only the test's way to stop the run: such a kill counts as one a moment earlier, when
    # the state last read whole.
    state_file = max(results.glob("tiny_resume/experiment_state-*.json"))
    try:
        json.loads(state_file.read_text())
    except ValueError:
        state_file.write_text(last_whole_state)
    for pickled, content in last_whole_pickles.items():
        if unreadable_tune_state(results / "tiny_resume") == pickled:
            pickled.write_bytes(content)
    assert unreadable_tune_state(results / "tiny_resume") is None
    trial = second.parent
    before = iterations(trial)
    assert before[-1] < NUM_ITERATIONS, "killed too late to test a resume"
    checkpointed = sorted(int(p.name.rsplit("_", 1)[1]) + 1 for p in trial.glob("checkpoint_*"))
    assert checkpointed[-1] >= 2

    exit_code = main([*argv, "--resume"])
    assert exit_code == EXIT_OK, capsys.readouterr().err

    after = iterations(trial)[len(before) :]
    assert after, "the resumed run reported nothing"
    # Continues right after a checkpoint of the killed run, not from iteration 1.
    assert after[0] - 1 in checkpointed and after[0] >= 2, (before, after)
    assert after == list(range(after[0], NUM_ITERATIONS + 1))


def test_resume_with_nothing_to_resume_is_one_line_and_exit_2(tmp_path, capsys):
    experiment_file = tmp_path / "tiny.yaml"
    experiment_file.write_text(TINY_ALTRUISM_PPO)
    results = tmp_path / "results"
    exit_code = main(
        ["train", "file", str(experiment_file), "--storage-path", str(results), "--resume"]
    )
    error = capsys.readouterr().err
    assert exit_code == EXIT_USAGE
    assert error.count("\n") == 1, error
    assert f"tiny_resume: nothing to resume at {results / 'tiny_resume'}" in error


@pytest.mark.parametrize(
    "truncated",
    ["experiment_state-2026-12-14_00-00-00.json", "basic-variant-state-2026-12-14_00-00-00.json"],
)
def test_resume_refuses_a_state_file_tune_left_truncated(tmp_path, capsys, truncated):
    # Tune writes its state files in place; killed mid-write, one is left short, and Tune's
    # restore would log the error and silently start the experiment over.
    import ray.cloudpickle as cloudpickle

    experiment_file = tmp_path / "tiny.yaml"
    experiment_file.write_text(TINY_ALTRUISM_PPO)
    results = tmp_path / "results"
    saved = results / "tiny_resume"
    saved.mkdir(parents=True)
    (saved / "tuner.pkl").write_bytes(b"")  # what Tuner.can_restore looks for
    (saved / "experiment_state-2026-12-14_00-00-00.json").write_text('{"trial_data": []}')
    whole_search_state = cloudpickle.dumps({"_counter": 1})
    (saved / "basic-variant-state-2026-12-14_00-00-00.json").write_bytes(whole_search_state)
    (saved / truncated).write_bytes((saved / truncated).read_bytes()[:5])
    exit_code = main(
        ["train", "file", str(experiment_file), "--storage-path", str(results), "--resume"]
    )
    error = capsys.readouterr().err
    assert exit_code == EXIT_USAGE
    assert error.count("\n") == 1, error
    assert f"{truncated} is unreadable" in error
    assert "a resume would start the experiment over" in error


def test_only_the_newest_state_file_of_a_kind_must_read_whole(tmp_path):
    # A restore reads the newest of each kind; an older session's truncated file is ignored.
    import ray.cloudpickle as cloudpickle

    (tmp_path / "experiment_state-2026-12-14_00-00-00.json").write_text("{")
    (tmp_path / "experiment_state-2026-12-15_00-00-00.json").write_text("{}")
    (tmp_path / "basic-variant-state-2026-12-14_00-00-00.json").write_bytes(b"\x80")
    (tmp_path / "basic-variant-state-2026-12-15_00-00-00.json").write_bytes(cloudpickle.dumps(1))
    assert unreadable_tune_state(tmp_path) is None
    (tmp_path / "callback-states-2026-12-15_00-00-00.pkl").write_bytes(b"\x80")
    assert unreadable_tune_state(tmp_path) == tmp_path / "callback-states-2026-12-15_00-00-00.pkl"


# ---- what a restore brings back (Tune's path: Trainable.save, then Trainable.restore) ------


def learner_weights(algo) -> dict:
    module_id = algo.config.module_id

    def weights(learner):
        state = learner.module[module_id].unwrapped().state_dict()
        return {name: tensor.detach().cpu().numpy().copy() for name, tensor in state.items()}

    (result,) = [result.get() for result in algo.learner_group.foreach_learner(weights)]
    return result


@pytest.mark.parametrize(
    "config_class, training, mix_state",
    [
        (AltruismPPOConfig, {"meta_step": True, "meta_lr": 0.05}, ALPHA_BUFFER),
        (CoPOConfig, {"meta_lr": 0.05}, LCF_BUFFER),
    ],
    ids=["AltruismPPO", "CoPO"],
)
def test_a_restored_algorithm_continues_where_its_checkpoint_left(
    config_class, training, mix_state, ray_session, tmp_path
):
    config = (
        config_class()
        .environment("FreeformReconfig-v1", env_config={"num_modules": 4, "max_steps": 20})
        .env_runners(num_env_runners=0)
        .training(train_batch_size=100, minibatch_size=100, num_epochs=1, **training)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        algo.train()
        saved_result = algo.train()
        checkpoint = algo.save(str(tmp_path / "checkpoint"))
        saved_weights = learner_weights(algo)
    finally:
        algo.stop()
    fresh = config.build_algo()
    fresh_mix = learner_weights(fresh)[mix_state]
    fresh.stop()
    # The meta step moved alpha / the LCF, so an equal value after restore is the saved one.
    assert not np.allclose(saved_weights[mix_state], fresh_mix), f"{mix_state} did not move"

    restored = config.build_algo()
    try:
        restored.restore(checkpoint)
        assert restored.iteration == 2
        weights = learner_weights(restored)
        assert weights.keys() == saved_weights.keys()
        for name, value in saved_weights.items():  # the mix state among them
            np.testing.assert_array_equal(weights[name], value, err_msg=name)

        result = restored.train()
        assert result["training_iteration"] == 3
        for counter in (ENV_STEPS, WORLD_STEPS):  # go on from the checkpoint's counts
            per_iteration = saved_result[counter] / 2
            assert result[counter] == saved_result[counter] + per_iteration, counter
    finally:
        restored.stop()


# ---- max_failures: a trial whose actor dies restarts from its last checkpoint ------------


def trial_actors() -> list:
    """The trial actors of the session's Ray: its worker processes titled after our class."""
    import psutil  # Ray's vendored copy: importable once ray is imported

    return [
        process
        for process in psutil.Process().children(recursive=True)
        if process.cmdline()[:1] and process.cmdline()[0].startswith("ray::AltruismPPO")
    ]


def test_a_trial_whose_actor_dies_restarts_from_its_last_checkpoint(ray_session, tmp_path, capsys):
    experiment_file = tmp_path / "tiny.yaml"
    experiment_file.write_text(
        TINY_ALTRUISM_PPO.replace("  checkpoint_config:", "  max_failures: 1\n  checkpoint_config:")
    )
    results = tmp_path / "results"
    killed: list[int] = []

    def kill_the_trial_actor_after_its_second_checkpoint():
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            trial = next(results.glob("tiny_resume/AltruismPPO_*"), None)
            if trial is not None and (trial / "checkpoint_000001").is_dir():
                (actor,) = trial_actors()
                actor.kill()  # SIGKILL
                killed.append(actor.pid)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_the_trial_actor_after_its_second_checkpoint)
    killer.start()
    try:
        exit_code = main(["train", "file", str(experiment_file), "--storage-path", str(results)])
    finally:
        killer.join()
    assert killed, "the trial ended before its second checkpoint"
    assert exit_code == EXIT_OK, capsys.readouterr().err

    (trial,) = results.glob("tiny_resume/AltruismPPO_*")
    rows = [json.loads(line) for line in (trial / "result.json").read_text().splitlines()]
    restarted = [row["training_iteration"] for row in rows if row["pid"] != killed[0]]
    checkpointed = {int(p.name.rsplit("_", 1)[1]) + 1 for p in trial.glob("checkpoint_*")}
    # The new actor starts right after a checkpoint of the dead one, not from iteration 1.
    assert restarted[0] >= 2 and restarted[0] - 1 in checkpointed, restarted
    assert restarted == list(range(restarted[0], NUM_ITERATIONS + 1))


@pytest.mark.parametrize(
    "option, value", [("--stop", '{"training_iteration": 9}'), ("--config", '{"lr": 0.1}')]
)
def test_resume_refuses_options_a_restore_would_not_apply(tmp_path, capsys, option, value):
    # Tuner.restore continues with the run's own stop criteria and config: an override
    # would be silently ignored, so it is one line and exit 2.
    experiment_file = tmp_path / "tiny.yaml"
    experiment_file.write_text(TINY_ALTRUISM_PPO)
    exit_code = main(["train", "file", str(experiment_file), "--resume", option, value])
    error = capsys.readouterr().err
    assert exit_code == EXIT_USAGE
    assert error.count("\n") == 1, error
    assert f"{option} cannot change a resumed run" in error


def test_a_tuned_example_script_resumes_like_train_file(tmp_path, capsys):
    from rllib_altruism import ENV_NAME, IPPOConfig
    from rllib_altruism.studies.commands import run_script

    config = IPPOConfig().environment(ENV_NAME)
    argv = ["--storage-path", str(tmp_path), "--resume"]
    exit_code = run_script(config, {"training_iteration": 1}, name="tiny_script", argv=argv)
    error = capsys.readouterr().err
    assert exit_code == EXIT_USAGE
    assert f"tiny_script: nothing to resume at {tmp_path / 'tiny_script'}" in error
