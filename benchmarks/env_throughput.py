"""Env throughput: parallel-env steps/s and agent-steps/s with random actions, and beside it the
time of the bare pymunk ``Space.step`` calls for the same worlds, so our overhead is a ratio.

    python benchmarks/env_throughput.py [--seconds 3] [--sizes 12 24 48 96] [--out FILE]

Runs on one core (affinity pinned where the OS allows). Prints a table and writes JSON
(default ``benchmarks/results/env_throughput.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import freeform_reconfig
from freeform_reconfig.world import SUBSTEP_SECONDS, SUBSTEPS

ACTION_BANK = 256  # pre-drawn random action dicts, cycled, so sampling is not timed


def measure_env(num_modules: int, seconds: float, seed: int = 0) -> dict:
    env = freeform_reconfig.parallel_env(num_modules=num_modules, pair="random")
    env.reset(seed=seed)
    env.action_space("module_0").seed(seed)
    actions = [
        {agent: env.action_space(agent).sample() for agent in env.possible_agents}
        for _ in range(ACTION_BANK)
    ]
    steps = resets = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            if not env.agents:
                env.reset()
                resets += 1
            env.step(actions[steps % ACTION_BANK])
            steps += 1
    elapsed = time.perf_counter() - start
    return {"steps": steps, "resets": resets, "seconds": elapsed}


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


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="timing budget per size")
    parser.add_argument("--sizes", type=int, nargs="+", default=[12, 24, 48, 96])
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "env_throughput.json"
    )
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    rows = []
    for n in args.sizes:
        env = measure_env(n, args.seconds)
        bare = measure_bare_pymunk(n, args.seconds / 2)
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
    base = rows[0]["us_per_agent_step"]
    for row in rows:
        row["agent_step_cost_vs_first"] = row["us_per_agent_step"] / base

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
    result = {
        "benchmark": "env_throughput",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "seconds_per_size": args.seconds,
        "substeps_per_env_step": SUBSTEPS,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
