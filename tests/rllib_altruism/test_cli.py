"""`rllib-altruism train file` end to end: a tiny PPO run writes its results and checkpoint where
it says, a failing trial exits 1 naming the trial, a local Ray listens on loopback only, and an
unreachable `--address` fails in seconds."""

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time

import ray

from rllib_altruism.studies.cli import main
from rllib_altruism.studies.faults import EXIT_OK, EXIT_RUN_FAILED, EXIT_USAGE
from rllib_altruism.studies.launch import unreachable_address_fault

# Three iterations in the file: the --stop override must cut it to one.
TINY_CARTPOLE = """\
tiny_cartpole:
  run: PPO
  env: CartPole-v1
  stop: {training_iteration: 3}
  config:
    train_batch_size_per_learner: 64
    minibatch_size: 32
    num_epochs: 1
    num_env_runners: 0
    model_config: {fcnet_hiddens: [8]}
"""


def write(tmp_path, text):
    path = tmp_path / "experiment.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def test_train_file_writes_results_and_checkpoint_where_it_says(tmp_path, capsys, ray_session):
    storage = tmp_path / "results"
    exit_code = main(
        [
            "train",
            "file",
            str(write(tmp_path, TINY_CARTPOLE)),
            "--storage-path",
            str(storage),
            "--stop",
            '{"training_iteration": 1}',
        ]
    )
    out = capsys.readouterr().out
    assert exit_code == EXIT_OK

    experiment_path = re.search(r"^tiny_cartpole: 1 trial\(s\), results in (\S+)$", out, re.M)
    assert experiment_path, out
    assert experiment_path.group(1) == str(storage / "tiny_cartpole")

    trial_path = re.search(r"^  (\S+): finished, results in (\S+)$", out, re.M).group(2)
    assert os.path.dirname(trial_path) == str(storage / "tiny_cartpole")
    with open(os.path.join(trial_path, "result.json")) as results:
        iterations = [json.loads(line)["training_iteration"] for line in results]
    assert iterations == [1], "the --stop override must replace the file's 3 iterations"
    with open(os.path.join(trial_path, "params.json")) as params:
        assert json.load(params)["_model_config"] == {"fcnet_hiddens": [8]}

    checkpoint = re.search(r"^    last checkpoint: (\S+)$", out, re.M).group(1)
    assert os.path.dirname(checkpoint) == trial_path
    assert os.listdir(checkpoint), "the checkpoint folder is empty"
    # The Ray of the test session was used, and is left running for the next test.
    assert ray.is_initialized()


def test_a_failing_trial_exits_1_and_names_the_trial(tmp_path, capsys, ray_session):
    # CartPole refuses unknown keyword arguments: validation (which builds no env) passes,
    # the trial fails when its EnvRunner builds the env.
    text = TINY_CARTPOLE + "    env_config: {no_such_argument: 1}\n"
    exit_code = main(
        [
            "train",
            "file",
            str(write(tmp_path, text)),
            "--storage-path",
            str(tmp_path / "results"),
            "--stop",
            '{"training_iteration": 1}',
        ]
    )
    captured = capsys.readouterr()
    assert exit_code == EXIT_RUN_FAILED
    assert re.search(r"^  PPO_CartPole-v1_\S+: FAILED, see \S+error\.txt$", captured.out, re.M)
    last_error_line = captured.err.strip().splitlines()[-1]
    assert re.match(
        r"rllib-altruism: error: tiny_cartpole: trial PPO_CartPole-v1_\S+ failed: ", last_error_line
    ), last_error_line


# Where Ray's dashboard would serve its web page.
RAY_DASHBOARD_PORT = 8265
LISTENING_SOCKETS_OF_A_LOCAL_RAY = """
import json
import ray
import psutil  # Ray's vendored copy: importable once ray is imported
from rllib_altruism.studies.launch import start_local_ray

context = start_local_ray(num_cpus=1)
me = psutil.Process()
ray_processes = {me.pid} | {child.pid for child in me.children(recursive=True)}
listening = sorted({
    connection.laddr.ip
    for connection in psutil.net_connections("inet")
    if connection.status == psutil.CONN_LISTEN and connection.pid in ray_processes
})
ports = sorted({
    connection.laddr.port
    for connection in psutil.net_connections("inet")
    if connection.status == psutil.CONN_LISTEN and connection.pid in ray_processes
})
print(json.dumps({
    "node": context.address_info["node_ip_address"],
    "listening": listening,
    "ports": ports,
    "dashboard": context.dashboard_url,
}))
ray.shutdown()
"""


def test_local_ray_listens_on_loopback_only():
    """A fresh interpreter starts a local Ray the way `train file` does; every socket its
    processes listen on is bound to loopback (Ray's own default binds all interfaces)."""
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    done = subprocess.run(
        [sys.executable, "-c", LISTENING_SOCKETS_OF_A_LOCAL_RAY],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    outcome = json.loads(done.stdout.strip().splitlines()[-1])
    assert outcome["node"] == "127.0.0.1"
    assert outcome["listening"], "found no listening socket of the Ray processes"
    loopback = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}
    assert set(outcome["listening"]) <= loopback, outcome["listening"]
    assert not outcome["dashboard"], outcome["dashboard"]  # the dashboard is off
    assert RAY_DASHBOARD_PORT not in outcome["ports"]


def test_a_trial_the_cluster_cannot_hold_is_refused_instead_of_pending(
    tmp_path, capsys, ray_session
):
    # PPO needs 1 CPU plus 1 per env runner: 3 on the session's 2-CPU Ray. Tune would keep
    # such a trial PENDING forever.
    text = TINY_CARTPOLE.replace("num_env_runners: 0", "num_env_runners: 2")
    path = write(tmp_path, text)
    exit_code = main(["train", "file", str(path), "--storage-path", str(tmp_path / "results")])
    err = capsys.readouterr().err
    assert exit_code == EXIT_USAGE
    assert err.count("\n") == 1, err
    assert f"{path}: tiny_cartpole.config: a trial needs 3 CPU" in err
    assert "the Ray cluster has 2" in err
    assert not (tmp_path / "results").exists(), "nothing may be written for a refused run"


def test_an_unreachable_address_fails_fast_in_one_line(tmp_path):
    """`--address` where nothing listens: one line naming the address, exit 1, in seconds
    (Ray's own attempt takes about two minutes). A fresh interpreter, so no Ray runs in it.
    The bound leaves room for a loaded machine (about 10 s idle, over 20 s with the tests on
    two workers beside a training run) and still tells the check from Ray's own attempt."""
    path = write(tmp_path, TINY_CARTPOLE)
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    started = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "rllib_altruism.studies.cli", "train", "file", str(path)]
        + ["--address", "127.0.0.1:1", "--storage-path", str(tmp_path / "results")],
        capture_output=True,
        text=True,
        timeout=110,
        env=env,
    )
    elapsed = time.monotonic() - started
    assert done.returncode == EXIT_RUN_FAILED, done.stderr
    assert elapsed < 60.0, f"took {elapsed:.1f} s"
    assert done.stderr.count("\n") == 1, done.stderr
    assert "could not reach Ray at '127.0.0.1:1'" in done.stderr
    assert not (tmp_path / "results").exists()


def test_the_address_check_passes_a_listening_port_and_names_a_dead_one():
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        assert unreachable_address_fault(f"127.0.0.1:{port}") is None
        assert unreachable_address_fault(f"ray://127.0.0.1:{port}") is None
    fault = unreachable_address_fault(f"ray://127.0.0.1:{port}")
    assert fault is not None and f"'ray://127.0.0.1:{port}'" in fault
    assert unreachable_address_fault("auto") is None  # left to Ray
