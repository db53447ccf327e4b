"""The handlers of ``rllib-altruism``'s subcommands (the parser is
`rllib_altruism.studies.cli`), and the ``__main__`` of the tuned-example scripts.

``train file``, ``meta file``, the scripts and ``compare`` run on the launch layer
(`rllib_altruism.studies.launch`); ``evaluate`` and ``render`` run the policy in this
process, without Ray (`rllib_altruism.studies.evaluation`). Each handler returns the exit
code; bad input is one line on stderr and exit code 2, before any episode or training runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from rllib_altruism.altruism_ppo import AltruismPPOConfig
from rllib_altruism.studies import evaluation
from rllib_altruism.studies.comparison import runner
from rllib_altruism.studies.comparison.report import README_BEGIN, README_END
from rllib_altruism.studies.comparison.spec import ComparisonFileError, load_comparison_file
from rllib_altruism.studies.evaluation import EvaluationError
from rllib_altruism.studies.experiment import (
    Overrides,
    experiment_from_config,
    load_experiment_file,
    settings_off_default,
)
from rllib_altruism.studies.faults import EXIT_OK, EXIT_USAGE, print_error
from rllib_altruism.studies.launch import (
    OneLineParser,
    add_run_options,
    experiment_job,
    run_command,
)
from rllib_altruism.studies.marked_blocks import MarkedBlockError, check_marked_block
from rllib_altruism.studies.meta import MetaSettings
from rllib_altruism.studies.meta_file import load_meta_file, meta_experiment_from_config

# ---------------------------------------------------------------------------------------------
# train file, meta file and the tuned-example scripts
# ---------------------------------------------------------------------------------------------


def train_file(args: argparse.Namespace) -> int:
    """``rllib-altruism train file``: each experiment of the file through Tune, one after
    the other (the format and its checks: `rllib_altruism.studies.experiment`)."""

    def load():
        return [
            experiment_job(e) for e in load_experiment_file(args.experiment_file, _overrides(args))
        ]

    return run_command(args, load, _dry_run_text)


def meta_file(args: argparse.Namespace) -> int:
    """``rllib-altruism meta file``: each entry's population through Tune's PBT
    (`rllib_altruism.studies.meta_file`)."""

    def load():
        entries = load_meta_file(
            args.experiment_file, _overrides(args), population_size=args.population_size
        )
        return [entry.job() for entry in entries]

    return run_command(args, load, _dry_run_text)


def run_script(
    algorithm_config,
    stop: dict[str, float],
    *,
    name: str,
    checkpoint_config: dict[str, Any] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """The ``__main__`` of a tuned-example script: runs ``algorithm_config`` until ``stop``
    through Tune, as ``train file`` runs a file entry, with the same options (``--stop``,
    ``--config``, ``--num-samples``, ``--storage-path``, ``--address``, ``--num-cpus``,
    ``--dry-run``, ``--resume``). Its ``--dry-run`` prints the settings that differ from
    the algorithm's defaults.

    Returns:
        The exit code, as the ``rllib-altruism`` command's.
    """
    script = _script_name(name, argv)
    parser = OneLineParser(prog=os.path.basename(script), description=f"Train {name}.")
    add_run_options(parser)
    args = parser.parse_args(argv)

    def load():
        experiment = experiment_from_config(
            algorithm_config,
            stop,
            name=name,
            source=script,
            checkpoint_config=checkpoint_config,
            overrides=_overrides(args),
        )
        return [experiment_job(experiment)]

    def dry_run_text(jobs) -> str:
        (experiment,) = [job.experiment for job in jobs]
        entry = experiment.to_file_entry()
        settings = settings_off_default(experiment.config, experiment.run)
        entry["config"] = {key: value for key, value in settings.items() if key != "env"}
        return (
            f"# {name}: settings that differ from {experiment.run}'s defaults\n"
            + yaml.safe_dump({name: entry}, sort_keys=False)
        )

    return run_command(args, load, dry_run_text)


def run_meta_script(
    algorithm_config: AltruismPPOConfig,
    stop: Mapping[str, float],
    settings: MetaSettings,
    *,
    name: str,
    checkpoint_config: Mapping[str, Any] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """The ``__main__`` of a meta tuned-example script: the population of
    ``algorithm_config`` with ``settings``, as ``meta file`` runs a file entry (same options).

    Returns:
        The exit code, as the ``rllib-altruism`` command's.
    """
    script = _script_name(name, argv)
    parser = OneLineParser(prog=os.path.basename(script), description=f"Run {name}.")
    add_run_options(parser, population=True)
    args = parser.parse_args(argv)
    if args.population_size is not None:
        settings = settings.model_copy(update={"population_size": args.population_size})

    def load():
        entry = meta_experiment_from_config(
            algorithm_config,
            stop,
            settings,
            name=name,
            source=script,
            checkpoint_config=checkpoint_config,
            overrides=_overrides(args),
        )
        return [entry.job()]

    return run_command(args, load, _dry_run_text)


def _dry_run_text(jobs) -> str:
    """What ``--dry-run`` prints: the jobs' entries resolved, as a file would hold them."""
    resolved = {job.name: job.file_entry() for job in jobs}
    return yaml.safe_dump(resolved, sort_keys=False, default_flow_style=False)


def _overrides(args: argparse.Namespace) -> Overrides:
    return Overrides(
        stop=args.stop,
        config=args.config,
        num_samples=getattr(args, "num_samples", None),
        storage_path=args.storage_path,
    )


def _script_name(name: str, argv: Sequence[str] | None) -> str:
    return os.path.relpath(sys.argv[0]) if argv is None and sys.argv[0] else name


# ---------------------------------------------------------------------------------------------
# evaluate and render
# ---------------------------------------------------------------------------------------------


def evaluate(args: argparse.Namespace) -> int:
    """``rllib-altruism evaluate``: the policy's table per pair with deterministic and with
    sampled actions (the same episode seeds), and the episodes as JSON."""
    runs = {}
    try:
        _check_out_path(args.out, "--out")
        for mode, stochastic in evaluation.EVALUATION_MODES.items():
            policy, tasks = _policy_and_tasks(args, args.pair, stochastic=stochastic)
            records = evaluation.evaluate(
                policy, tasks, episodes=args.episodes, seed=args.seed, check=policy.check_env
            )
            runs[mode] = (records, evaluation.summarise(records))
    except EvaluationError as error:
        print_error(str(error))
        return EXIT_USAGE
    for mode, (_, summary) in runs.items():
        print(
            f"{policy.algorithm} from {policy.layout.algorithm_dir}, {mode} actions, "
            f"{args.episodes} episode(s) per pair from seed {args.seed} "
            "(mean ± 95% CI half-width)"
        )
        print(evaluation.format_table(summary))
    if args.out:
        (records, summary), *others = runs.values()
        document = {
            "command": "evaluate",
            "checkpoint": str(policy.layout.algorithm_dir),
            "algorithm": policy.algorithm,
            "module_id": policy.layout.module_id,
            # the deployed policy's (the mode's) episodes first; the sampled ones beside them
            "mode": next(iter(runs)),
            "episodes_per_pair": args.episodes,
            "seed": args.seed,
            "env_config": policy.env_config,
            "summary": summary,
            "episodes": [record.to_json() for record in records],
            **{
                mode: {"summary": other, "episodes": [r.to_json() for r in other_records]}
                for mode, (other_records, other) in list(runs.items())[1:]
            },
        }
        Path(args.out).write_text(json.dumps(document, indent=1))
        print(f"wrote {args.out}")
    return EXIT_OK


def _policy_and_tasks(args: argparse.Namespace, pairs, *, stochastic: bool):
    """The checkpoint's policy (sampling its actions if ``stochastic``) and the tasks the
    options name; `EvaluationError` on a fault."""
    import torch

    torch.set_num_threads(1)  # a small network: more threads only contend on a shared CPU
    policy = evaluation.load_policy(args.checkpoint, stochastic=stochastic)
    tasks = evaluation.evaluation_tasks(
        policy.env_config,
        pairs=pairs,
        pairs_file=args.pairs_file,
        num_modules=args.num_modules,
        max_steps=args.max_steps,
    )
    if stochastic:
        torch.manual_seed(args.seed)
    return policy, tasks


MOVIE_SUFFIXES = (".gif", ".mp4")


def render(args: argparse.Namespace) -> int:
    """``rllib-altruism render``: one episode of the policy as a movie."""
    try:
        _check_movie_path(args.out)
        policy, (task,) = _policy_and_tasks(args, [args.pair], stochastic=args.stochastic)
        env = evaluation.make_env(task, render_mode="rgb_array")
        policy.check_env(env, f"pair {task.pair!r} with {env.num_modules} modules")
    except EvaluationError as error:
        print_error(str(error))
        return EXIT_USAGE
    metrics = evaluation.record_policy_episode(env, policy, args.out, seed=args.seed, fps=args.fps)
    print(
        f"wrote {args.out}: {task.pair}, {int(metrics['reconfiguration_time'])} steps, "
        f"congruence {metrics['congruence']:.3f}, success {metrics['success']:.0f}, "
        f"conflict rate {metrics['conflict_rate']:.3f}"
    )
    return EXIT_OK


def _check_movie_path(path: str) -> None:
    suffix = Path(path).suffix.lower()
    if suffix not in MOVIE_SUFFIXES:
        raise EvaluationError(f"--out {path}: a movie is .gif or .mp4, got {suffix or 'none'!r}")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401 -- imageio's ffmpeg writer
        except ImportError:
            raise EvaluationError(
                f"--out {path}: .mp4 needs imageio's ffmpeg plugin (pip install "
                "imageio-ffmpeg); .gif needs nothing more"
            ) from None
    _check_out_path(path, "--out")


def _check_out_path(path: str | None, option: str) -> None:
    if path is None:
        return
    parent = Path(path).parent
    if not parent.is_dir():
        raise EvaluationError(f"{option} {path}: no folder {parent}")
    if Path(path).is_dir():
        raise EvaluationError(f"{option} {path}: is a folder, not a file")


# ---------------------------------------------------------------------------------------------
# compare
# ---------------------------------------------------------------------------------------------


def compare(args: argparse.Namespace) -> int:
    """``rllib-altruism compare``: plan the trials, run the missing ones, write the report."""
    readme = getattr(args, "readme", None)
    try:
        spec = load_comparison_file(args.comparison_file)
        plan = runner.plan(
            spec, out_dir=args.out_dir, resume=args.resume or args.report, restart=args.restart
        )
        if readme is not None:
            check_marked_block(readme, README_BEGIN, README_END)  # before hours of training
    except (ComparisonFileError, EvaluationError, MarkedBlockError) as error:
        print_error(str(error))
        return EXIT_USAGE
    print(plan.describe())
    if args.dry_run:
        return EXIT_OK
    if args.report:
        plan = dataclasses.replace(plan, to_run=[])
    return runner.run(plan, num_cpus=args.num_cpus, readme=readme)
