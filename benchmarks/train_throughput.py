"""Training throughput of the two sampling paths, side by side in one run.

    python benchmarks/train_throughput.py [--rounds 3] [--algorithms IPPO AltruismPPO]
        [--multi-agent-worlds 1] [--no-comparison-row] [--out FILE]
        [--code LABEL=TREE[@WORLDS] ... [--alternations 2] [--code-only]]

Each algorithm is built from its tuned example (``tuned_examples/<algorithm>/line_to_L.py``:
12 robots, line_to_L, 120-step episodes, 4000 env steps = 48,000 rows per iteration, 6 epochs
of 2000-row minibatches, a 128x128 model, one remote EnvRunner) twice: on the vector path (the
default: RLlib's SingleAgentEnvRunner over ``freeform_reconfig.vector_env``, the tuned
``num_envs_per_env_runner`` worlds) and on the multi-agent path (``vector_sampling=False``:
RLlib's MultiAgentEnvRunner over the MultiAgentEnv, ``--multi-agent-worlds`` worlds per
EnvRunner; 1 by default, that runner's best: its cost per call grows with the square of the
episodes a call finishes). All are warmed up by one iteration each, then trained in
interleaved rounds (IPPO vector, IPPO multi-agent, AltruismPPO vector, ...) so that the
machine's noise falls on all of them alike. Throughput = agent-steps (robot rows) sampled per
wall-clock second of ``train()``; per iteration, the seconds spent sampling (RLlib's
``synchronous_parallel_sample``, the EnvRunner's work and the transfer of its episodes) and
learning (``learner_group.update``: the learner connector, the epochs and the meta step).
Ray is given one logical CPU per algorithm so that every EnvRunner can exist at once; only
one algorithm runs at a time. Prints a table and writes JSON (default
``benchmarks/results/train_throughput.json``), with the machine's load average before and
after (other processes on the machine share its cores).

The comparison's row (task ``comparison``) is AltruismPPO as ``rllib-altruism compare
tuned_examples/comparison.yaml`` trains it: the file's ``config:`` block and AltruismPPO
entry (meta step, alpha in the observation) applied to the defaults as Tune applies a trial's
param space, on its seven training pairs with 200-step episodes; nothing else is set, so it
runs with the family's defaults (20 worlds per EnvRunner, one ``sample()`` call per
iteration). ``--code`` times that row with the code of other source trees (``git worktree add
/tmp/old COMMIT``): each variant runs in a process of its own (one warm-up and ``--rounds``
iterations), with the tree first on PYTHONPATH and as working directory (Ray's workers import
from there; the run checks that the driver and its EnvRunner did), the variants alternating
``--alternations`` times, so that old and new code share the machine's load alike.

Where an iteration of the comparison's row goes (one pyinstrument run of an iteration with
the EnvRunner in the driver, ``num_env_runners=0``, on the loaded 2-core machine; the profile
was not committed, so only its order is given here), with this code: learning
(``learner_group.update``) takes more of the CPU than sampling. With the remote EnvRunner,
the wall-clock split this script reports is about half and half (the episodes' transfer
counts as sampling; 7.8 s sampling and 8.5 s learning per iteration in the ``new_code`` row of
``benchmarks/results/train_throughput_comparison.json``). Learning, largest first: the six
epochs of 2000-row minibatches of the 128x128 actor and critic (forward, backward and Adam:
most of it, single-threaded torch matrix products and tanh), the learner connector (one
no-grad critic pass over the batch, the neighbour signals, RLlib's bootstrap-row piece) and
the meta step (three passes over the rows that act). Sampling (200 steps of 240 slots),
largest first: RLlib's per-slot episode bookkeeping in its SingleAgentEnvRunner
(``add_env_step``, the episode checks and the module-to-env pieces for every slot at every
step), the batched worlds' step, the env-to-module pieces (the alpha entry and the
observation batch) and the RLModule's forward pass. Against the code before (``b9166ae``):
RLlib's default of one world per EnvRunner, which the file left in place, made sampling take
most of an iteration (20 ``sample()`` calls of 200 single-world steps; 60.7 s sampling and
11.7 s learning per iteration in the ``old_code`` row); with 20 worlds the alpha piece's
per-episode episode-API calls, RLlib's per-slot ``unbatch`` and its per-row GAE loop were the
largest costs of our own making, now array operations (each tested against the code it
replaces).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ray
import ray.rllib.algorithms.ppo.ppo as rllib_ppo
import torch

import rllib_altruism  # noqa: F401 -- registers FreeformReconfig-v1 and the algorithms
from rllib_altruism.studies.launch import start_local_ray

REPO = Path(__file__).resolve().parent.parent
TUNED_EXAMPLES = {
    "IPPO": "ippo",
    "AltruismPPO": "altruism_ppo",
    "CoPO": "copo",
    "MFPPO": "mfppo",
}
VECTOR, MULTI_AGENT = "vector", "multi_agent"
# The comparison's row: AltruismPPO as `rllib-altruism compare tuned_examples/comparison.yaml`
# trains it (the file's `config:` block and AltruismPPO entry, its seven training pairs).
COMPARISON_FILE = REPO / "tuned_examples" / "comparison.yaml"
COMPARISON_ALGORITHM = "AltruismPPO"
COMPARISON = "comparison"
LINE_TO_L = "line_to_L"


def tuned_config(algorithm: str):
    path = REPO / "tuned_examples" / TUNED_EXAMPLES[algorithm] / "line_to_L.py"
    spec = importlib.util.spec_from_file_location(f"tuned_{algorithm}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # the script's main block does not run
    return module.config.copy(copy_frozen=False)


def comparison_config(worlds: int | None = None):
    """AltruismPPO's config as the comparison's trials get it: the trial's Tune param space
    applied to the algorithm's defaults (what Tune does), nothing else set; ``worlds``
    overrides ``num_envs_per_env_runner`` (None: the file's, else the family's default)."""
    from ray.tune.registry import get_trainable_cls

    from rllib_altruism.studies.comparison.spec import load_comparison_file

    comparison = load_comparison_file(COMPARISON_FILE)
    trial = next(t for t in comparison.trials if t.label == COMPARISON_ALGORITHM)
    config = get_trainable_cls(trial.experiment.run).get_default_config()
    config.update_from_dict(copy.deepcopy(trial.experiment.config))
    if worlds is not None:
        config.env_runners(num_envs_per_env_runner=worlds)
    return config


def build(algorithm: str, path: str, task: str, *, multi_agent_worlds: int, seed: int):
    if task == COMPARISON:
        return comparison_config().debugging(seed=seed).build_algo()
    config = tuned_config(algorithm).debugging(seed=seed)
    if path == MULTI_AGENT:
        config.env_runners(vector_sampling=False, num_envs_per_env_runner=multi_agent_worlds)
    return config.build_algo()


class Stopwatch:
    """Seconds spent in the sampling and the learning half of the running algorithm."""

    def __init__(self):
        self.sampling = self.learning = 0.0

    def wrap(self, function, attribute: str):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                setattr(self, attribute, getattr(self, attribute) + time.perf_counter() - start)

        return timed


def train_interleaved(algorithms: dict, rounds: int, stopwatch: Stopwatch) -> dict:
    """One warm-up iteration each (the first pays for tracing), then ``rounds`` interleaved
    rounds, so the machine's noise falls on all alike. Per key: seconds of ``train()``, its
    sampling and learning seconds, and the agent-steps (robot rows) sampled."""
    totals = {
        key: {"seconds": 0.0, "sampling": 0.0, "learning": 0.0, "agent_steps": 0, "cpu": 0.0}
        for key in algorithms
    }
    for algorithm in algorithms.values():
        algorithm.train()
    for _ in range(rounds):
        for key, algorithm in algorithms.items():
            stopwatch.sampling = stopwatch.learning = 0.0
            start, cpu_start = time.perf_counter(), time.process_time()
            result = algorithm.train()
            total = totals[key]
            total["seconds"] += time.perf_counter() - start
            total["cpu"] += time.process_time() - cpu_start
            total["sampling"] += stopwatch.sampling
            total["learning"] += stopwatch.learning
            total["agent_steps"] += sum(
                int(n) for n in result["env_runners"]["num_agent_steps_sampled"].values()
            )
    return totals


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="timed iterations per variant")
    parser.add_argument(
        "--algorithms", nargs="+", default=["IPPO", "AltruismPPO"], choices=list(TUNED_EXAMPLES)
    )
    parser.add_argument(
        "--multi-agent-worlds",
        type=int,
        default=1,
        help="num_envs_per_env_runner on the multi-agent path",
    )
    parser.add_argument(
        "--no-comparison-row",
        action="store_true",
        help="leave out the comparison's row (AltruismPPO, tuned_examples/comparison.yaml)",
    )
    parser.add_argument(
        "--code",
        nargs="+",
        default=[],
        metavar="LABEL=TREE[@WORLDS]",
        help="also time the comparison's row with the code of other source trees (e.g. a "
        "worktree of an older commit; '.' is this one), each run in its own process with "
        "TREE/envs:TREE first on PYTHONPATH, WORLDS overriding num_envs_per_env_runner; the "
        "variants alternate --alternations times",
    )
    parser.add_argument("--alternations", type=int, default=2)
    parser.add_argument(
        "--code-only",
        action="store_true",
        help="with --code: time only the comparison's row by code, not the paths' rows",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "train_throughput.json"
    )
    # internal: one --code variant's process
    parser.add_argument("--comparison-row-only", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--worlds", type=int, help=argparse.SUPPRESS)
    return parser


def config_settings(config) -> dict:
    """The sampling and batch settings a variant ran with, as the JSON records them."""
    return {
        "num_env_runners": config.num_env_runners,
        "num_envs_per_env_runner (worlds)": config.num_envs_per_env_runner,
        "train_batch_size (world steps)": config.world_steps_per_iteration,
        "rollout_fragment_length": config.get_rollout_fragment_length(),
        "minibatch_size": config.minibatch_size,
        "num_epochs": config.num_epochs,
        "done_row_keep_share": config.done_row_keep_share,
    }


def measure_variants(args) -> tuple[dict, dict]:
    """Every (algorithm, path, task) variant trained interleaved on one local Ray: their
    totals (agent steps, seconds, sampling and learning time) and settings."""
    variants = [
        (name, path, LINE_TO_L) for name in args.algorithms for path in (VECTOR, MULTI_AGENT)
    ]
    if not args.no_comparison_row:
        variants.append((COMPARISON_ALGORITHM, VECTOR, COMPARISON))
    start_local_ray(num_cpus=len(variants))
    stopwatch = Stopwatch()
    rllib_ppo.synchronous_parallel_sample = stopwatch.wrap(
        rllib_ppo.synchronous_parallel_sample, "sampling"
    )
    algorithms = {}
    for name, path, task in variants:
        algo = build(name, path, task, multi_agent_worlds=args.multi_agent_worlds, seed=args.seed)
        algo.learner_group.update = stopwatch.wrap(algo.learner_group.update, "learning")
        algorithms[(name, path, task)] = algo
    try:
        totals = train_interleaved(algorithms, args.rounds, stopwatch)
        settings = {
            "/".join(key): config_settings(algorithm.config)
            for key, algorithm in algorithms.items()
        }
    finally:
        for algorithm in algorithms.values():
            algorithm.stop()
        ray.shutdown()
    return totals, settings


def comparison_row_only(args) -> None:
    """One `--code` variant's process: the comparison's row alone, its totals and settings
    written as JSON to ``args.comparison_row_only``."""
    start_local_ray(num_cpus=2)  # the driver (and its learner) and the one remote EnvRunner
    stopwatch = Stopwatch()
    rllib_ppo.synchronous_parallel_sample = stopwatch.wrap(
        rllib_ppo.synchronous_parallel_sample, "sampling"
    )
    algo = comparison_config(args.worlds).debugging(seed=args.seed).build_algo()
    algo.learner_group.update = stopwatch.wrap(algo.learner_group.update, "learning")
    try:
        (total,) = train_interleaved({COMPARISON: algo}, args.rounds, stopwatch).values()
        settings = config_settings(algo.config)
        # where the driver and the remote EnvRunners imported the package from
        code = {_package_tree()} | set(
            algo.env_runner_group.foreach_env_runner(
                lambda runner: _package_tree(), local_env_runner=False
            )
        )
    finally:
        algo.stop()
        ray.shutdown()
    args.comparison_row_only.write_text(
        json.dumps({"total": total, "settings": settings, "code": sorted(code)})
    )


def _package_tree() -> str:
    import rllib_altruism as package

    return str(Path(package.__file__).resolve().parent.parent)


def measure_code_variants(args) -> tuple[dict, dict]:
    """The comparison's row for each `--code` variant, in a process of its own per run, the
    variants alternating: totals per label (summed over the alternations) and settings."""
    variants = []
    for spec in args.code:
        label, _, where = spec.partition("=")
        tree, _, worlds = where.partition("@")
        variants.append((label, Path(tree).resolve(), int(worlds) if worlds else None))
    totals, settings = {}, {}
    with tempfile.TemporaryDirectory() as folder:
        for alternation in range(args.alternations):
            for label, tree, worlds in variants:
                out = Path(folder) / f"{label}_{alternation}.json"
                command = [
                    sys.executable,
                    str(Path(__file__).resolve()),
                    f"--comparison-row-only={out}",
                    f"--rounds={args.rounds}",
                    f"--seed={args.seed}",
                ]
                if worlds is not None:
                    command.append(f"--worlds={worlds}")
                path = os.pathsep.join([str(tree / "envs"), str(tree)])
                env = os.environ | {"PYTHONPATH": path}
                print(f"== {label} ({tree}, run {alternation + 1}/{args.alternations})")
                # Ray's workers put the driver's working directory on their path: the tree's
                subprocess.run(command, check=True, env=env, cwd=tree)
                run = json.loads(out.read_text())
                if run["code"] != [str(tree)]:
                    raise RuntimeError(f"{label} ran the code in {run['code']}, not {tree}")
                total = totals.setdefault(
                    label, dict.fromkeys(("seconds", "sampling", "learning", "cpu"), 0.0)
                )
                for key, value in run["total"].items():
                    total[key] = total.get(key, 0) + value
                total["runs"] = total.get("runs", 0) + 1
                settings[label] = run["settings"] | {"code": str(tree)}
    return totals, settings


def throughput_rows(totals: dict, rounds: int) -> list[dict]:
    rows = [
        {
            "algorithm": name,
            "path": path,
            "task": task,
            "agent_steps": total["agent_steps"],
            "seconds": total["seconds"],
            "agent_steps_per_s": total["agent_steps"] / total["seconds"],
            "sampling_s_per_iteration": total["sampling"] / rounds,
            "learning_s_per_iteration": total["learning"] / rounds,
            "driver_cpu_s_per_iteration": total["cpu"] / rounds,
        }
        for (name, path, task), total in totals.items()
    ]
    by_key = {(r["algorithm"], r["path"], r["task"]): r for r in rows}
    for row in rows:
        multi_agent = by_key.get((row["algorithm"], MULTI_AGENT, row["task"]))
        row["ratio_to_multi_agent"] = (
            row["agent_steps_per_s"] / multi_agent["agent_steps_per_s"] if multi_agent else None
        )
    return rows


def code_rows(totals: dict, rounds: int) -> list[dict]:
    """The `--code` variants' rows, each with its speed relative to the first variant."""
    rows = []
    for label, total in totals.items():
        iterations = rounds * total["runs"]
        rows.append(
            {
                "code": label,
                "runs": total["runs"],
                "agent_steps": total["agent_steps"],
                "seconds": total["seconds"],
                "agent_steps_per_s": total["agent_steps"] / total["seconds"],
                "sampling_s_per_iteration": total["sampling"] / iterations,
                "learning_s_per_iteration": total["learning"] / iterations,
                "driver_cpu_s_per_iteration": total["cpu"] / iterations,
            }
        )
    for row in rows:
        row["ratio_to_first"] = row["agent_steps_per_s"] / rows[0]["agent_steps_per_s"]
    return rows


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    # this process holds the learners: one torch thread, as the learner sets it anyway
    torch.set_num_threads(1)
    if args.comparison_row_only:
        comparison_row_only(args)
        return {}
    if args.code_only and not args.code:
        raise SystemExit("--code-only needs --code LABEL=TREE ...")
    load_before = os.getloadavg()
    totals, settings = ({}, {}) if args.code_only else measure_variants(args)
    rows = throughput_rows(totals, args.rounds)
    code_totals, code_settings = measure_code_variants(args) if args.code else ({}, {})
    by_code = code_rows(code_totals, args.rounds)
    print(
        f"{'algorithm':>12} {'path':>12} {'task':>11} {'agent-steps/s':>14} "
        f"{'x multi-agent':>14} {'sampling s/it':>14} {'learning s/it':>14}"
    )
    for row in rows:
        ratio = row["ratio_to_multi_agent"]
        print(
            f"{row['algorithm']:>12} {row['path']:>12} {row['task']:>11} "
            f"{row['agent_steps_per_s']:>14.0f} {'' if ratio is None else f'{ratio:.2f}':>14} "
            f"{row['sampling_s_per_iteration']:>14.2f} {row['learning_s_per_iteration']:>14.2f}"
        )
    if by_code:
        print(f"\nthe comparison's row by code ({args.alternations} alternating runs each)")
        print(
            f"{'code':>16} {'agent-steps/s':>14} {'x first':>8} {'sampling s/it':>14} "
            f"{'learning s/it':>14}"
        )
        for row in by_code:
            print(
                f"{row['code']:>16} {row['agent_steps_per_s']:>14.0f} "
                f"{row['ratio_to_first']:>8.2f} {row['sampling_s_per_iteration']:>14.2f} "
                f"{row['learning_s_per_iteration']:>14.2f}"
            )
    result = {
        "benchmark": "train_throughput",
        "python": platform.python_version(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if argv is None else argv,
        "rounds": args.rounds,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "settings": settings,
        "rows": rows,
    }
    if by_code:
        result |= {
            "alternations": args.alternations,
            "code_settings": code_settings,
            "comparison_row_by_code": by_code,
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
