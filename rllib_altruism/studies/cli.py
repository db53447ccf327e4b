"""The ``rllib-altruism`` command: the parser, and nothing else.

Each subcommand's handler is in `rllib_altruism.studies.commands`; the long-running ones
(``train file``, ``meta file``, ``compare``) run on the launch layer
(`rllib_altruism.studies.launch`: Ray start-up, Tune fit and report, resume and scheduling
checks, the shared options). Exit codes (`rllib_altruism.studies.faults`): 0 when every trial
finished, 1 when a trial (or Tune) failed, 2 when the command line or an input file is at
fault -- found before Ray starts, and reported as one line on stderr.

    rllib-altruism train file EXPERIMENT.yaml [--stop JSON] [--config JSON] [--resume] ...
    rllib-altruism meta file META.yaml [--population-size N] [--resume] ...
    rllib-altruism evaluate CHECKPOINT [--pair NAME ... | --pairs-file FILE] [--num-modules N]
        [--episodes K] [--seed S] [--max-steps T] [--out results.json]
    rllib-altruism render CHECKPOINT --pair NAME --out movie.gif [--seed S] [--stochastic]
    rllib-altruism compare COMPARISON.yaml [--out-dir DIR] [--resume | --restart | --report]
        [--readme README.md]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rllib_altruism.studies import commands
from rllib_altruism.studies.comparison.spec import DEFAULT_RESULTS_DIR, FILE_DOC
from rllib_altruism.studies.faults import PROG
from rllib_altruism.studies.launch import (
    OneLineParser,
    add_num_cpus_option,
    add_run_options,
    positive_int,
)
from rllib_altruism.studies.meta import MetaSettings


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Train and study freeform modular robots with Altruism PPO on Ray RLlib.",
    )
    subcommands = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    _add_train(subcommands)
    _add_evaluate(subcommands)
    _add_render(subcommands)
    _add_compare(subcommands)
    _add_meta(subcommands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    return args.handler(args)


def _add_train(commands_action) -> None:
    train = commands_action.add_parser("train", help="train an algorithm")
    train_sources = train.add_subparsers(dest="source", required=True, parser_class=OneLineParser)
    train_file = train_sources.add_parser(
        "file",
        help="run the experiments of an experiment file (the format of RLlib's `rllib train file`)",
        description=(
            "Run every experiment of EXPERIMENT_FILE through Ray Tune. The file maps experiment "
            "names to {run, env, stop, config, checkpoint_config, num_samples, storage_path}."
        ),
        epilog=(
            "example: rllib-altruism train file tuned_examples/altruism_ppo/line_to_L.yaml "
            "--stop '{\"training_iteration\": 2}'"
        ),
    )
    train_file.add_argument("experiment_file", metavar="EXPERIMENT_FILE", help="a YAML file")
    add_run_options(train_file)
    train_file.set_defaults(handler=commands.train_file)


def _add_meta(commands_action) -> None:
    meta = commands_action.add_parser(
        "meta", help="meta-optimise AltruismPPO's alphas with Tune's PBT"
    )
    sources = meta.add_subparsers(dest="source", required=True, parser_class=OneLineParser)
    parser = sources.add_parser(
        "file",
        help="run the populations of a meta file (train file's format plus a meta: block)",
        description=(
            "Run every entry of META_FILE as a population of AltruismPPO trials under Tune's "
            "PopulationBasedTraining, ranked on eq. (4) (env_runners/global_return). An entry "
            "is train file's {run, env, stop, config, checkpoint_config, storage_path, ...} "
            "plus an optional meta: block (" + ", ".join(MetaSettings.model_fields) + ")."
        ),
        epilog=(
            "example: rllib-altruism meta file tuned_examples/altruism_ppo/line_to_L_meta.yaml "
            "--stop '{\"training_iteration\": 4}'"
        ),
    )
    parser.add_argument("experiment_file", metavar="META_FILE", help="a YAML file")
    add_run_options(parser, population=True)
    parser.set_defaults(handler=commands.meta_file)


def _add_policy_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint",
        metavar="CHECKPOINT",
        help="a trial folder of `train file` (its latest checkpoint) or a checkpoint folder",
    )
    parser.add_argument(
        "--pairs-file",
        metavar="FILE",
        help="pairs from this JSON/YAML pairs file (with --pair: those of its pairs)",
    )
    parser.add_argument(
        "--num-modules",
        type=positive_int,
        metavar="N",
        help="modules per episode (default: as trained; another count than the training "
        "pairs' means random pairs unless --pair or --pairs-file gives pairs of that size)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S", help="seed of the first episode (default 0)"
    )
    parser.add_argument(
        "--max-steps", type=positive_int, metavar="T", help="episode length (default: as trained)"
    )


def _add_evaluate(commands_action) -> None:
    parser = commands_action.add_parser(
        "evaluate",
        help="score a trained policy, decentralised, on pairs and module counts",
        description=(
            "Run the policy of CHECKPOINT decentralised (each module acts on its own "
            "observation only) on freeform_reconfig.parallel_env in this process, without "
            "Ray, with the mode of its actions (as a robot deploys it) and with sampled "
            "actions, on the same episode seeds. Prints per pair and mode the mean and 95%% "
            "confidence interval of congruence, "
            "topological congruence, success, conflict rate, conflicts per kind and "
            "reconfiguration time; --out writes every episode as JSON, with its final "
            "configuration as a pair of the pairs-file schema ({start: final positions, "
            "target: slots})."
        ),
        epilog="example: rllib-altruism evaluate ~/ray_results/ippo_line_to_L/IPPO_... "
        "--pair line_to_L line_to_T --episodes 20 --out results.json",
    )
    _add_policy_options(parser)
    parser.add_argument(
        "--pair",
        nargs="+",
        metavar="NAME",
        help="pairs to evaluate on (library names, 'random', or names in --pairs-file; "
        "default: the training pairs)",
    )
    parser.add_argument(
        "--episodes",
        type=positive_int,
        default=10,
        metavar="K",
        help="episodes per pair, seeds S, S+1, ... (default 10)",
    )
    parser.add_argument("--out", metavar="FILE", help="write the episodes and summary as JSON")
    parser.set_defaults(handler=commands.evaluate)


def _add_render(commands_action) -> None:
    parser = commands_action.add_parser(
        "render",
        help="draw one episode of a trained policy as a GIF or MP4",
        description=(
            "Run one episode of the policy of CHECKPOINT (as evaluate does) and write it as a "
            "movie with a fixed camera (the start and the target with a margin), one frame "
            "for the start and one per step, each showing the step, the congruence and the "
            "conflicts so far. .mp4 needs imageio's ffmpeg plugin (pip install imageio-ffmpeg)."
        ),
        epilog="example: rllib-altruism render CHECKPOINT --pair line_to_L "
        "--out docs/reconfiguration.gif",
    )
    _add_policy_options(parser)
    parser.add_argument(
        "--stochastic",
        action="store_true",
        help="sample actions from the policy (default: the distribution's mode)",
    )
    parser.add_argument("--pair", required=True, metavar="NAME", help="the pair to draw")
    parser.add_argument("--out", required=True, metavar="MOVIE", help="a .gif or .mp4 path")
    parser.add_argument("--fps", type=positive_int, metavar="F", help="frames per second")
    parser.set_defaults(handler=commands.render)


def _add_compare(commands_action) -> None:
    parser = commands_action.add_parser(
        "compare",
        help="train and evaluate several algorithms on the same budget and seeds",
        description=FILE_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: rllib-altruism compare tuned_examples/comparison.yaml --resume",
    )
    parser.add_argument("comparison_file", metavar="COMPARISON_FILE", help="a YAML file")
    parser.add_argument(
        "--out-dir",
        metavar="DIR",
        help=f"results folder (default: the file's out_dir, else {DEFAULT_RESULTS_DIR}/<name>)",
    )
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished (algorithm, seed) trials found in the results folder and run "
        "only the others (the default when the folder holds trials of the same file)",
    )
    resume.add_argument(
        "--restart",
        action="store_true",
        help="discard the trials in the results folder and run all of them again",
    )
    resume.add_argument(
        "--report",
        action="store_true",
        help="write the table and plots from the finished trials in the results folder and "
        "train nothing (the table names the trials still missing)",
    )
    parser.add_argument(
        "--readme",
        metavar="FILE",
        type=Path,
        default=None,
        help="also rewrite FILE's comparison table (the block between its markers "
        "'<!-- comparison table: ... -->' and '<!-- end of comparison table -->') from the "
        "results",
    )
    add_num_cpus_option(parser)
    parser.add_argument(
        "--dry-run", action="store_true", help="check the file and list the trials, run nothing"
    )
    parser.set_defaults(handler=commands.compare)


if __name__ == "__main__":
    sys.exit(main())
