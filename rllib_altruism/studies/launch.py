"""The launch layer under every long-running command: Ray start-up, Tune fit and report, the
resume and scheduling checks, and the command-line options the commands share.

``train file``, ``meta file``, the tuned-example scripts and ``compare`` run on it; the
parser (`rllib_altruism.studies.cli`) only routes to them. A run is a list of `Job` s, one per
experiment: `run_command` checks them (bad input: one line, exit code 2, before Ray starts),
`run_jobs` brings Ray up, refuses a trial no node can hold, fits each job and reports its
trials.

Ray: without ``--address`` a new local Ray starts, reachable from this machine only and with
the dashboard off (see `start_local_ray`); it never attaches to a running cluster by itself
(not through ``RAY_ADDRESS`` either). ``--address`` is the only way to reach one; an address
where nothing accepts a TCP connection within a few seconds fails at once (exit 1). When Ray
already runs in this process (a notebook, a test session), that Ray is used.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rllib_altruism.studies.experiment import Experiment, ExperimentFileError, trial_resources
from rllib_altruism.studies.faults import (
    EXIT_OK,
    EXIT_RUN_FAILED,
    EXIT_USAGE,
    first_line,
    print_error,
    print_warning,
)
from rllib_altruism.studies.progress import (
    TUNE_VERBOSITY,
    progress_reporter,
    tune_reporter_output,
)

# Ray chooses a loopback node address, and so binds its servers to loopback only, when it
# believes clusters are unsupported on this platform; this is the switch for that belief.
RAY_CLUSTER_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK_ADDRESSES = frozenset({"127.0.0.1", "::1", "localhost"})
# How long `--address HOST:PORT` may take to accept a TCP connection before the run is given
# up: a live Ray head on a reachable network answers in milliseconds, and Ray's own attempt at
# an address where nothing answers takes about two minutes to fail.
ADDRESS_CONNECT_TIMEOUT_S = 5.0

# Tune's experiment state files (TuneController.CKPT_FILE_TMPL); the newest name is the one
# a restore reads.
TUNE_EXPERIMENT_STATE_GLOB = "experiment_state-*.json"
# The other state a restore reads, each pickled, the newest of each kind: the search
# algorithm's (BasicVariantGenerator, SearchGenerator, Searcher) and the callbacks'. Tune
# pickles them atomically in its driver's staging folder but copies them into the experiment
# folder in place, so a kill mid-copy truncates them there too, and a truncated search state
# makes Tune's restore log the error and start the experiment over.
TUNE_PICKLED_STATE_GLOBS = (
    "basic-variant-state-*.json",
    "search_gen_state-*.json",
    "searcher-state-*.pkl",
    "callback-states-*.pkl",
)
# Options that would change a run: Tuner.restore continues it with the ones it started with.
RUN_CHANGING_OPTIONS = ("stop", "config", "num_samples", "population_size")


# ---------------------------------------------------------------------------------------------
# Command-line options
# ---------------------------------------------------------------------------------------------


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr and exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def json_object(option: str):
    """An argparse type: a JSON object, refused with the option's name otherwise."""

    def parse(text: str) -> dict[str, Any]:
        try:
            value = json.loads(text)
        except json.JSONDecodeError as error:
            raise argparse.ArgumentTypeError(f"not valid JSON ({error.msg}): {text!r}") from None
        if not isinstance(value, dict):
            raise argparse.ArgumentTypeError(f"must be a JSON object {{...}}, got {text!r}")
        return value

    parse.__name__ = option  # argparse names the type in its message
    return parse


def positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_run_options(parser: argparse.ArgumentParser, *, population: bool = False) -> None:
    """The options of `train file`, `meta file` and the tuned-example scripts.

    Args:
        parser: The (sub)command's parser.
        population: A population run (``meta file``): ``--population-size`` replaces the meta
            block's, and there is no ``--num-samples`` (the population is the block's).
    """
    parser.add_argument(
        "--stop",
        type=json_object("--stop"),
        metavar="JSON",
        help="stop criteria replacing the file's, e.g. '{\"training_iteration\": 5}'",
    )
    parser.add_argument(
        "--config",
        type=json_object("--config"),
        metavar="JSON",
        help="settings deep-merged into each experiment's config, e.g. '{\"lr\": 0.001}'",
    )
    if population:
        parser.add_argument(
            "--population-size",
            type=positive_int,
            metavar="N",
            help="replaces meta.population_size",
        )
    else:
        parser.add_argument(
            "--num-samples", type=positive_int, metavar="N", help="replaces num_samples"
        )
    parser.add_argument(
        "--storage-path",
        metavar="DIR",
        help="where results and checkpoints go (default: the file's storage_path, else Tune's)",
    )
    parser.add_argument(
        "--address",
        metavar="ADDR",
        help="an existing Ray cluster to run on ('auto', 'HOST:PORT' or 'ray://HOST:PORT'); "
        "without it a private local Ray starts",
    )
    add_num_cpus_option(parser)
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="check the file and print the resolved experiments, without starting Ray",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run: each experiment's trials go on from their last "
        "checkpoints (Tune's Tuner.restore; finished trials are kept, failed ones retried) "
        "with the stop criteria and config it started with",
    )


def add_num_cpus_option(parser: argparse.ArgumentParser) -> None:
    """``--num-cpus``: the CPUs of the local Ray a command starts."""
    parser.add_argument(
        "--num-cpus", type=positive_int, metavar="N", help="CPUs of the local Ray (default: all)"
    )


# ---------------------------------------------------------------------------------------------
# Jobs: what a command runs
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One experiment to fit on Ray and report.

    Args:
        experiment: The checked experiment (its name, source, storage and resources).
        fit: Runs it through Tune (``fit(resume)``) and returns Tune's ResultGrid.
        noun: What its trials are called in the report ("trial", "member").
        describe: Words about a finished trial's result shown in the report, or None.
        entry: The job as a file entry (what ``--dry-run`` prints); default: the
            experiment's.
    """

    experiment: Experiment
    fit: Callable[[bool], Any]
    noun: str = "trial"
    describe: Callable[[Any], str] | None = None
    entry: Callable[[], dict[str, Any]] | None = None

    @property
    def name(self) -> str:
        return self.experiment.name

    def file_entry(self) -> dict[str, Any]:
        return self.entry() if self.entry else self.experiment.to_file_entry()


def experiment_job(experiment: Experiment) -> Job:
    """A `train file` entry as a job: its trials through `fit_experiment`."""
    return Job(experiment, lambda resume: fit_experiment(experiment, resume=resume))


def run_command(
    args: argparse.Namespace,
    load: Callable[[], Sequence[Job]],
    dry_run_text: Callable[[Sequence[Job]], str],
) -> int:
    """The flow of every command that runs experiments: check them (``load``; a fault is one
    line and exit code 2), print them resolved with ``--dry-run``, refuse an impossible
    ``--resume``, then `run_jobs` with the command's ``--address``, ``--num-cpus`` and
    ``--resume``.

    Returns:
        The exit code.
    """
    try:
        jobs = load()
    except ExperimentFileError as error:
        print_error(str(error))
        return EXIT_USAGE
    if args.dry_run:
        print(dry_run_text(jobs), end="")
        return EXIT_OK
    fault = resume_fault(args, [job.experiment for job in jobs])
    if fault:
        print_error(fault)
        return EXIT_USAGE
    return run_jobs(jobs, address=args.address, num_cpus=args.num_cpus, resume=args.resume)


def run_jobs(
    jobs: Sequence[Job],
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    resume: bool = False,
) -> int:
    """Runs the jobs one after the other on a Ray (`ray_session`), each reported as it ends.

    Returns:
        The exit code: 0 if every trial finished, 1 if one failed (or Ray could not be
        reached), 2 if a job's trial can never be scheduled.
    """
    with ray_session(address=address, num_cpus=num_cpus) as cluster:
        if cluster is None:
            return EXIT_RUN_FAILED
        # A trial asking for more than the cluster has would wait forever in PENDING.
        for job in jobs:
            fault = unschedulable_fault(job.experiment, cluster)
            if fault:
                print_error(fault)
                return EXIT_USAGE
        return max((fit_and_report(job, resume=resume) for job in jobs), default=EXIT_OK)


def fit_and_report(job: Job, *, resume: bool = False) -> int:
    """Fits one job and prints where each trial's results and last checkpoint are; a failed
    trial (or Tune itself) is one line on stderr. Returns the job's exit code."""
    experiment = job.experiment
    try:
        results = job.fit(resume)
    except Exception as error:  # noqa: BLE001 -- Tune's own failure, in one line
        print_error(
            f"{experiment.source}: {job.name}: Tune failed: "
            f"{type(error).__name__}: {first_line(error)}"
        )
        return EXIT_RUN_FAILED
    trials = sorted(results, key=lambda result: os.path.basename(result.path))
    print(f"\n{job.name}: {len(trials)} {job.noun}(s), results in {results.experiment_path}")
    exit_code = EXIT_OK
    for result in trials:
        trial = os.path.basename(result.path)
        if result.error is not None:
            exit_code = EXIT_RUN_FAILED
            print(f"  {trial}: FAILED, see {os.path.join(result.path, 'error.txt')}")
            print_error(
                f"{job.name}: {job.noun} {trial} failed: {type(result.error).__name__}: "
                f"{first_line(result.error)}"
            )
            continue
        words = f", {job.describe(result)}" if job.describe else ""
        print(f"  {trial}: finished{words}, results in {result.path}")
        if result.checkpoint is not None:
            print(f"    last checkpoint: {result.checkpoint.path}")
    return exit_code


# ---------------------------------------------------------------------------------------------
# Tune
# ---------------------------------------------------------------------------------------------


def experiment_path(experiment: Experiment) -> str:
    """The folder Tune writes ``experiment`` to (its state, one folder per trial)."""
    from ray.train.constants import DEFAULT_STORAGE_PATH

    return os.path.join(experiment.storage_path or DEFAULT_STORAGE_PATH, experiment.name)


def fit(tuner):
    """``tuner.fit()`` with Tune's reporter-driven output, so our progress table shows."""
    with tune_reporter_output():
        return tuner.fit()


def restored_tuner(path: str, trainable, param_space):
    """``Tuner.restore`` of the run saved at ``path``: unfinished trials from their last
    checkpoints, failed ones retried from theirs, finished ones kept; Tune keeps the run
    settings (stop, checkpoints, failures) and the scheduler's state it saved."""
    from ray import tune

    return tune.Tuner.restore(
        path,
        trainable=trainable,
        param_space=param_space,
        resume_unfinished=True,
        resume_errored=True,
    )


def run_config(
    *,
    name: str,
    reporter,
    storage_path: str | None = None,
    stop: dict[str, float] | None = None,
    checkpoint_config: dict[str, Any] | None = None,
    max_failures: int = 0,
):
    """Tune's ``RunConfig`` of a run: where it goes, when its trials stop, how they checkpoint
    and retry, and ``reporter`` as its progress table."""
    from ray import tune

    return tune.RunConfig(
        name=name,
        storage_path=storage_path,
        stop=dict(stop or {}) or None,
        checkpoint_config=tune.CheckpointConfig(**dict(checkpoint_config or {})),
        failure_config=tune.FailureConfig(max_failures=max_failures),
        progress_reporter=reporter,
        verbose=TUNE_VERBOSITY,
    )


def fit_experiment(experiment: Experiment, *, resume: bool = False):
    """Runs one validated experiment through ``ray.tune.Tuner``; returns Tune's ResultGrid.
    The progress table shows the task's metrics (`rllib_altruism.studies.progress`). With
    ``resume``, `restored_tuner` continues the run saved in `experiment_path`."""
    from ray import tune

    if resume:
        path = experiment_path(experiment)
        return fit(restored_tuner(path, experiment.run, experiment.config))
    tuner = tune.Tuner(
        experiment.run,
        param_space=experiment.config,
        tune_config=tune.TuneConfig(
            num_samples=experiment.num_samples, time_budget_s=experiment.time_budget_s
        ),
        run_config=run_config(
            name=experiment.name,
            reporter=progress_reporter(experiment.run),
            storage_path=experiment.storage_path,
            stop=experiment.stop,
            checkpoint_config=experiment.checkpoint_config,
            max_failures=experiment.max_failures,
        ),
    )
    return fit(tuner)


def resume_fault(args: argparse.Namespace, experiments: Sequence[Experiment]) -> str | None:
    """Why ``--resume`` cannot run (None if it can, or is not asked for): an option that
    would change the run, which a restore does not apply, or no saved run to continue."""
    if not args.resume:
        return None
    for option in RUN_CHANGING_OPTIONS:
        if getattr(args, option, None) is not None:
            flag = "--" + option.replace("_", "-")
            return (
                f"{flag} cannot change a resumed run: --resume continues with the settings "
                "it started with (drop the option, or start a new run without --resume)"
            )
    for experiment in experiments:
        fault = not_resumable_fault(experiment)
        if fault:
            return fault
    return None


def not_resumable_fault(experiment: Experiment) -> str | None:
    """Why Tune cannot continue ``experiment`` from `experiment_path`, or None if it can."""
    from ray.tune import Tuner

    path = experiment_path(experiment)
    if not Tuner.can_restore(path):
        return (
            f"{experiment.source}: {experiment.name}: nothing to resume at {path} (no Tune "
            "experiment state there); run without --resume, or give its --storage-path"
        )
    unreadable = unreadable_tune_state(Path(path)) if os.path.isdir(path) else None
    if unreadable is not None:
        return (
            f"{experiment.source}: {experiment.name}: {unreadable} is unreadable (the run "
            "was killed while Tune wrote it), so a resume would start the experiment over; "
            f"its checkpoints stay under {path}; run without --resume to start over"
        )
    return None


def unreadable_tune_state(experiment_folder: Path) -> Path | None:
    """The first of the state files Tune's restore reads (the newest of each kind) that does
    not read whole, or None. Tune writes them in place: a run killed mid-write leaves one
    truncated, and Tune's restore would then silently start the experiment over."""
    import ray.cloudpickle as cloudpickle

    states = sorted(experiment_folder.glob(TUNE_EXPERIMENT_STATE_GLOB))
    if states:
        try:
            json.loads(states[-1].read_text())
        except (OSError, ValueError):
            return states[-1]
    for pattern in TUNE_PICKLED_STATE_GLOBS:
        pickled = sorted(experiment_folder.glob(pattern))
        if pickled:
            try:
                cloudpickle.loads(pickled[-1].read_bytes())
            except Exception:  # noqa: BLE001 - any failure to unpickle is a failed restore
                return pickled[-1]
    return None


def unschedulable_fault(experiment: Experiment, cluster: dict[str, float]) -> str | None:
    """Why no trial of ``experiment`` can ever start on ``cluster``, or None if one can."""
    needed = trial_resources(experiment)
    for resource, amount in sorted(needed.items()):
        available = cluster.get(resource, 0.0)
        if amount > available:
            return (
                f"{experiment.source}: {experiment.name}.config: a trial needs {amount:g} "
                f"{resource} (the algorithm plus its env runners and learners), the Ray cluster "
                f"has {available:g}; lower num_env_runners (or num_learners), or give Ray more"
            )
    return None


# ---------------------------------------------------------------------------------------------
# Ray
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def ray_session(
    *, address: str | None = None, num_cpus: int | None = None
) -> Iterator[dict[str, float] | None]:
    """While inside, a Ray runs: the one already running in this process, else the cluster at
    ``address``, else a new local one (`start_local_ray`); one started here is shut down on
    exit. Yields the cluster's resources, or None when Ray could not be started or reached
    (the reason already printed as one line)."""
    import ray

    started_here = not ray.is_initialized()
    if not started_here:
        if address:
            print_warning(f"Ray already runs in this process; --address {address} is not used")
        yield ray.cluster_resources()
        return
    fault = unreachable_address_fault(address) if address else None
    if fault:
        print_error(fault)
        yield None
        return
    try:
        if address:
            ray.init(address=address)
        else:
            start_local_ray(num_cpus=num_cpus)
    except Exception as error:  # noqa: BLE001 -- report Ray's refusal in one line
        where = f"the Ray cluster at {address!r}" if address else "a local Ray"
        print_error(f"could not start or reach {where}: {first_line(error)}")
        yield None
        return
    try:
        yield ray.cluster_resources()
    finally:
        ray.shutdown()


def start_local_ray(num_cpus: int | None = None):
    """Starts a new Ray on this machine, reachable from this machine only, dashboard off.

    Ray 2.60 has no public switch for a loopback-only node: ``ray.init(_node_ip_address=
    "127.0.0.1")`` is rewritten to the machine's routable address (``resolve_ip_for_localhost``),
    and its servers then listen on every interface. So the start happens inside
    :func:`ray_takes_clusters_for_unsupported`, and the node's address is checked afterwards.
    ``address="local"`` keeps Ray from attaching to a running cluster (or ``RAY_ADDRESS``).

    Returns:
        Ray's context of the started instance.
    """
    import ray

    with ray_takes_clusters_for_unsupported():
        context = ray.init(
            address="local",
            include_dashboard=False,
            num_cpus=num_cpus,
            _node_ip_address="127.0.0.1",
        )
    node_address = context.address_info.get("node_ip_address")
    if node_address not in LOOPBACK_ADDRESSES:
        print_warning(
            f"the local Ray node took address {node_address}, not loopback; "
            "other machines on this network may reach it"
        )
    return context


def unreachable_address_fault(
    address: str, timeout_s: float = ADDRESS_CONNECT_TIMEOUT_S
) -> str | None:
    """Why nothing can be reached at ``--address``, or None if a TCP connection to it opens
    within ``timeout_s`` (or the address is not ``HOST:PORT`` / ``ray://HOST:PORT``, such as
    ``auto``, which Ray resolves itself and refuses quickly when there is nothing to find).

    Ray 2.60's ``ray.init(address=...)`` has no timeout of its own: at a port where nothing
    listens it retries the GCS for about two minutes. One TCP connect answers in seconds.
    """
    target = address.removeprefix("ray://")
    host, separator, port_text = target.rpartition(":")
    if not separator or not host or not port_text.isdigit():
        return None
    host = host.strip("[]")  # [::1]:6379
    try:
        with socket.create_connection((host, int(port_text)), timeout=timeout_s):
            return None
    except TimeoutError:
        reason = f"no answer within {timeout_s:g} s"
    except OSError as error:
        reason = error.strerror or type(error).__name__
    return f"could not reach Ray at {address!r}: {reason} (is a Ray head running there?)"


@contextlib.contextmanager
def ray_takes_clusters_for_unsupported():
    """While inside, Ray believes clusters are unsupported on this platform, so a Ray started
    then takes the loopback address and binds its servers to it; restored on exit.

    A seam into Ray's private API (``tests/rllib_altruism/test_ray_seams.py`` checks it
    against the installed Ray). It relies on Ray 2.60: the switch is the env var
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER``, read once (at import) into
    ``ray._private.ray_constants.ENABLE_RAY_CLUSTER``, and while that is False
    ``ray._private.services.get_node_ip_address()`` answers the loopback address (it is meant
    to spare macOS and Windows users firewall pop-ups, ray-project/ray#18730). Both are set:
    the constant for this process, the variable for the processes Ray starts.
    """
    from ray._private import ray_constants

    previous_switch = os.environ.get(RAY_CLUSTER_SWITCH)
    previous_flag = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    os.environ[RAY_CLUSTER_SWITCH] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if previous_switch is None:
            os.environ.pop(RAY_CLUSTER_SWITCH, None)
        else:
            os.environ[RAY_CLUSTER_SWITCH] = previous_switch
        if previous_flag is not None:
            ray_constants.ENABLE_RAY_CLUSTER = previous_flag
