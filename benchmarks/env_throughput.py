"""Env throughput: parallel-env steps/s and agent-steps/s with random actions, and beside it the
time of the bare pymunk ``Space.step`` calls for the same worlds, so our overhead is a ratio;
the batched worlds of ``freeform_reconfig.vector_env`` measured right after the parallel env
at each size (B worlds of N modules, ``--slots`` slots in all, so the ratio is side by side).
A third table times :func:`freeform_reconfig.congruence`, which the env computes once per
episode, at its end.

    python benchmarks/env_throughput.py [--seconds 3] [--sizes 12 24 48 96] [--slots 384]
        [--out FILE] [--congruence-sizes 12 48 96] [--congruence-calls 3] [--exact-up-to 24]
        [--baseline DIR] [--rounds 3]

Runs on one core (affinity pinned where the OS allows). Prints a table and writes JSON
(default ``benchmarks/results/env_throughput.json``). The vector env is timed by the wall clock
and by the process's CPU time (on a loaded machine the CPU time is the fairer figure: it leaves
out the time other jobs held the core); so is the parallel env, and the vector env's ratio to it
is given both ways.

``--baseline DIR`` times the vector env of another source tree as well, for a before/after
ratio measured side by side: DIR is a checkout of the repository (for an older commit,
``git worktree add /tmp/env_old <commit>``), whose ``envs/`` package a subprocess imports; its
runs alternate with this tree's (also in subprocesses, so both pay the same) for ``--rounds``
rounds, and the table reports the medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig import library
from freeform_reconfig.env import EPISODE_CONGRUENCE_REFINEMENTS
from freeform_reconfig.policies import RandomPolicy
from freeform_reconfig.world import SUBSTEP_SECONDS, SUBSTEPS

ACTION_BANK = 256  # pre-drawn random action dicts, cycled, so sampling is not timed
# Congruence is timed on two kinds of state. "displaced": a random target with this many
# modules moved off their slots, then rigidly moved and relabelled (half in place at N = 12,
# most at N = 48 and 96, as at the end of a good episode). "end state": the last step of a
# random-policy episode on pair="random" (few in place: the search's costly case, since its
# bounds prune little).
CONGRUENCE_DISPLACED = 6


def measure_env(num_modules: int, seconds: float, seed: int = 0) -> dict:
    env = freeform_reconfig.parallel_env(num_modules=num_modules, pair="random")
    env.reset(seed=seed)
    env.action_space("module_0").seed(seed)
    actions = [
        {agent: env.action_space(agent).sample() for agent in env.possible_agents}
        for _ in range(ACTION_BANK)
    ]
    steps = resets = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            if not env.agents:
                env.reset()
                resets += 1
            env.step(actions[steps % ACTION_BANK])
            steps += 1
    elapsed = time.perf_counter() - start
    return {
        "steps": steps,
        "resets": resets,
        "seconds": elapsed,
        "cpu_seconds": time.process_time() - cpu_start,
    }


def measure_vector_env(num_modules: int, num_worlds: int, seconds: float, seed: int = 0) -> dict:
    """World steps of ``vector_env(num_worlds)`` with random actions (autoreset included)."""
    env = freeform_reconfig.vector_env(
        num_worlds=num_worlds, num_modules=num_modules, pair="random"
    )
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(ACTION_BANK // 8)]
    # one whole episode untimed, its end and the autoreset included: every path has run once
    # (numba loads its compiled kernels from the cache on first use), on both trees alike
    for k in range(env.reference.max_steps + 1):
        env.step(actions[k % len(actions)])
    calls = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for _ in range(10):
            env.step(actions[calls % len(actions)])
            calls += 1
    return {
        "world_steps": calls * num_worlds,
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu_start,
    }


def measure_vector_env_of(tree: Path, num_modules: int, num_worlds: int, seconds: float) -> dict:
    """:func:`measure_vector_env` in a subprocess that imports ``freeform_reconfig`` from the
    source tree ``tree`` (its ``envs/`` folder), on the core this process is pinned to."""
    environment = {**os.environ, "PYTHONPATH": str(Path(tree).resolve() / "envs")}
    command = [sys.executable, str(Path(__file__).resolve()), "--_vector-only"]
    command += [str(num_modules), str(num_worlds), str(seconds)]
    # run outside the repository, so that only PYTHONPATH decides which package is imported
    done = subprocess.run(
        command, env=environment, cwd="/", capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def _commit_of(tree: Path) -> str | None:
    """The checked-out commit of a source tree (``git rev-parse HEAD``), None without git."""
    try:
        done = subprocess.run(
            ["git", "-C", str(tree), "rev-parse", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    return done.stdout.strip() or None


def compare_with_baseline(baseline: Path, sizes, slots: int, seconds: float, rounds: int):
    """Rows of this tree's vs the baseline tree's vector env, alternating per round."""
    here = Path(__file__).resolve().parent.parent
    rows = []
    for n in sizes:
        worlds = max(1, slots // n)
        runs = {"new": [], "old": []}
        for _ in range(rounds):
            for name, tree in (("old", baseline), ("new", here)):
                runs[name].append(measure_vector_env_of(tree, n, worlds, seconds))
        row = {"num_modules": n, "num_worlds": worlds, "rounds": rounds}
        for name, measured in runs.items():
            for clock, key in (("wall", "seconds"), ("cpu", "cpu_seconds")):
                rates = [m["world_steps"] / m[key] for m in measured]
                row[f"{name}_world_steps_per_s_{clock}"] = statistics.median(rates)
                row[f"{name}_world_steps_per_s_{clock}_runs"] = rates
        for clock in ("wall", "cpu"):
            row[f"speedup_{clock}"] = (
                row[f"new_world_steps_per_s_{clock}"] / row[f"old_world_steps_per_s_{clock}"]
            )
        rows.append(row)
    return rows


def measure_bare_pymunk(num_modules: int, seconds: float, seed: int = 0) -> dict:
    """The same world's pymunk space, stepped SUBSTEPS times per env step, nothing else."""
    env = freeform_reconfig.parallel_env(num_modules=num_modules, pair="random")
    env.reset(seed=seed)
    space = env.world.space
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            for _ in range(SUBSTEPS):
                space.step(SUBSTEP_SECONDS)
            steps += 1
    return {"steps": steps, "seconds": time.perf_counter() - start}


def _displaced_state(num_modules: int, rng: np.random.Generator):
    target = library.random_configuration(num_modules, rng).positions
    points = target.copy()
    low, high = target.min(axis=0) - 3.0, target.max(axis=0) + 3.0
    for module in rng.choice(num_modules, size=CONGRUENCE_DISPLACED, replace=False):
        while True:  # off its own slot, clear of every other module
            candidate = rng.uniform(low, high)
            others = np.delete(points, module, axis=0)
            if np.linalg.norm(others - candidate, axis=1).min() >= 1.0:
                if np.linalg.norm(candidate - target[module]) > 0.5:
                    points[module] = candidate
                    break
    angle = rng.uniform(0, 2 * np.pi)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return (points @ rotation.T + rng.uniform(-5, 5, 2))[rng.permutation(num_modules)], target


def _end_state(num_modules: int, seed: int):
    """Positions and placed target slots one step before a random-policy episode ends (the
    last step would compute congruence itself)."""
    env = freeform_reconfig.parallel_env(num_modules=num_modules, pair="random")
    observations, _ = env.reset(seed=seed)
    policy = RandomPolicy(seed)
    while env.steps < env.max_steps - 1:
        observations, *_ = env.step(policy(observations))
    return env.configuration().positions, env.target_configuration().positions


def measure_congruence(num_modules: int, calls: int, exact: bool, seed: int = 0) -> dict:
    """Milliseconds per congruence() call, and the congruence found, on both kinds of state:
    with the env's per-episode budget (``EPISODE_CONGRUENCE_REFINEMENTS``) and, if ``exact``,
    without one (the optimum: seconds to minutes for end states from N = 48 on)."""
    rng = np.random.default_rng(seed)
    states = {
        "displaced": [_displaced_state(num_modules, rng) for _ in range(calls)],
        "end_state": [_end_state(num_modules, seed + k) for k in range(calls)],
    }
    budgets = {"budget": EPISODE_CONGRUENCE_REFINEMENTS, **({"exact": None} if exact else {})}
    row = {"num_modules": num_modules, "calls": calls}
    for kind, pairs in states.items():
        for name, budget in budgets.items():
            times, values, flags = [], [], []
            for points, target in pairs:
                start = time.perf_counter()
                result = freeform_reconfig.congruence(points, target, max_refinements=budget)
                times.append(time.perf_counter() - start)
                values.append(result.congruence)
                flags.append(result.exact)
            row[f"{kind}_{name}_ms_per_call"] = 1e3 * float(np.mean(times))
            row[f"{kind}_{name}_max_ms"] = 1e3 * float(np.max(times))
            row[f"{kind}_{name}_congruence"] = float(np.mean(values))
            row[f"{kind}_{name}_exact_share"] = float(np.mean(flags))
    return row


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="timing budget per size")
    parser.add_argument("--sizes", type=int, nargs="+", default=[12, 24, 48, 96])
    parser.add_argument(
        "--slots", type=int, default=384, help="vector env: worlds x modules (32 x 12)"
    )
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "env_throughput.json"
    )
    parser.add_argument("--congruence-sizes", type=int, nargs="*", default=[12, 48, 96])
    parser.add_argument(
        "--congruence-calls", type=int, default=3, help="states of each kind per size"
    )
    parser.add_argument(
        "--exact-up-to", type=int, default=24, help="also time the unbudgeted optimum up to N"
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="a source tree (e.g. a git worktree of an older commit) to time side by side",
    )
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per tree")
    return parser


def measure_sizes(sizes, slots: int, seconds: float) -> tuple[list[dict], list[dict]]:
    """Per size: the parallel env's row (beside bare pymunk) and the vector env's, measured
    right after each other."""
    rows, vector_rows = [], []
    for n in sizes:
        env = measure_env(n, seconds)
        worlds = max(1, slots // n)
        vector = measure_vector_env(n, worlds, seconds)
        bare = measure_bare_pymunk(n, seconds / 2)
        world_steps_per_s = vector["world_steps"] / vector["seconds"]
        vector_rows.append(
            {
                "num_modules": n,
                "num_worlds": worlds,
                "world_steps_per_s": world_steps_per_s,
                "world_steps_per_s_cpu": vector["world_steps"] / vector["cpu_seconds"],
                "agent_steps_per_s": n * world_steps_per_s,
                "us_per_agent_step": 1e6 / (n * world_steps_per_s),
                "vs_parallel_env": world_steps_per_s / (env["steps"] / env["seconds"]),
                # the same ratio per CPU second of each: on a loaded machine the wall-clock
                # ratio swings with the load of the two moments, this one much less
                "vs_parallel_env_cpu": (vector["world_steps"] / vector["cpu_seconds"])
                / (env["steps"] / env["cpu_seconds"]),
            }
        )
        us_per_step = 1e6 * env["seconds"] / env["steps"]
        bare_us = 1e6 * bare["seconds"] / bare["steps"]
        rows.append(
            {
                "num_modules": n,
                "env_steps_per_s": env["steps"] / env["seconds"],
                "agent_steps_per_s": n * env["steps"] / env["seconds"],
                "us_per_env_step": us_per_step,
                "us_per_agent_step": us_per_step / n,
                "bare_pymunk_us_per_env_step": bare_us,
                "overhead_ratio": us_per_step / bare_us,
                "episodes": env["resets"],
            }
        )
    for table in (rows, vector_rows):
        for row in table:
            row["agent_step_cost_vs_first"] = (
                row["us_per_agent_step"] / table[0]["us_per_agent_step"]
            )
    return rows, vector_rows


def print_size_tables(rows: list[dict], vector_rows: list[dict]) -> None:
    header = (
        f"{'N':>4} {'env steps/s':>12} {'agent-steps/s':>14} {'us/step':>9} "
        f"{'us/agent-step':>14} {'bare pymunk us':>15} {'ours/pymunk':>12} {'cost vs N0':>11}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['num_modules']:>4} {r['env_steps_per_s']:>12.0f} {r['agent_steps_per_s']:>14.0f} "
            f"{r['us_per_env_step']:>9.1f} {r['us_per_agent_step']:>14.2f} "
            f"{r['bare_pymunk_us_per_env_step']:>15.1f} {r['overhead_ratio']:>12.1f} "
            f"{r['agent_step_cost_vs_first']:>11.2f}"
        )
    print(
        f"\n{'N':>4} {'worlds':>7} {'vector world-steps/s':>21} {'agent-steps/s':>14} "
        f"{'us/agent-step':>14} {'x parallel env':>15} {'cpu world-steps/s':>18} "
        f"{'x parallel (cpu)':>17} {'cost vs N0':>11}"
    )
    for r in vector_rows:
        print(
            f"{r['num_modules']:>4} {r['num_worlds']:>7} {r['world_steps_per_s']:>21.0f} "
            f"{r['agent_steps_per_s']:>14.0f} {r['us_per_agent_step']:>14.2f} "
            f"{r['vs_parallel_env']:>15.1f} {r['world_steps_per_s_cpu']:>18.0f} "
            f"{r['vs_parallel_env_cpu']:>17.1f} {r['agent_step_cost_vs_first']:>11.2f}"
        )


def print_baseline_table(baseline: Path, rounds: int, baseline_rows: list[dict]) -> None:
    print(
        f"\nvector env world-steps/s, this tree vs --baseline {baseline} "
        f"(medians of {rounds} alternating runs)"
    )
    print(
        f"{'N':>4} {'worlds':>7} {'old wall':>10} {'new wall':>10} {'x':>6} "
        f"{'old cpu':>10} {'new cpu':>10} {'x':>6}"
    )
    for r in baseline_rows:
        figures = " ".join(
            f"{r[f'old_world_steps_per_s_{clock}']:>10.0f} "
            f"{r[f'new_world_steps_per_s_{clock}']:>10.0f} {r[f'speedup_{clock}']:>6.2f}"
            for clock in ("wall", "cpu")
        )
        print(f"{r['num_modules']:>4} {r['num_worlds']:>7} {figures}")


def print_congruence_table(congruence_rows: list[dict]) -> None:
    print(
        f"\n{'N':>4} {'congruence ms/call':>19} {'(max)':>8} {'share':>6} {'exact':>6}   "
        f"(budget of {EPISODE_CONGRUENCE_REFINEMENTS} refinements / no budget)"
    )
    for r in congruence_rows:
        for kind in ("displaced", "end_state"):
            for name in ("budget", "exact"):
                if f"{kind}_{name}_ms_per_call" not in r:
                    continue
                key = f"{kind}_{name}"
                print(
                    f"{r['num_modules']:>4} {kind + ' ' + name:>19} "
                    f"{r[f'{key}_ms_per_call']:>8.1f} {r[f'{key}_max_ms']:>8.1f} "
                    f"{r[f'{key}_congruence']:>6.3f} {r[f'{key}_exact_share']:>6.2f}"
                )


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--_vector-only"]:  # the subprocess of measure_vector_env_of
        n, worlds, seconds = int(argv[1]), int(argv[2]), float(argv[3])
        print(json.dumps(measure_vector_env(n, worlds, seconds)))
        return {}
    args = _parser().parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rows, vector_rows = measure_sizes(args.sizes, args.slots, args.seconds)
    print_size_tables(rows, vector_rows)
    baseline_rows = []
    if args.baseline is not None:
        baseline_rows = compare_with_baseline(
            args.baseline, args.sizes, args.slots, args.seconds, args.rounds
        )
        print_baseline_table(args.baseline, args.rounds, baseline_rows)
    congruence_rows = [
        measure_congruence(n, args.congruence_calls, exact=n <= args.exact_up_to)
        for n in args.congruence_sizes
    ]
    print_congruence_table(congruence_rows)
    result = {
        "benchmark": "env_throughput",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "seconds_per_size": args.seconds,
        "substeps_per_env_step": SUBSTEPS,
        "rows": rows,
        "vector_slots": args.slots,
        "vector_rows": vector_rows,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "baseline": None if args.baseline is None else str(args.baseline),
        "baseline_commit": None if args.baseline is None else _commit_of(args.baseline),
        "commit": _commit_of(Path(__file__).resolve().parent.parent),
        "baseline_rows": baseline_rows,
        "congruence_displaced_modules": CONGRUENCE_DISPLACED,
        "congruence_rows": congruence_rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
