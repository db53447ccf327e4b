"""Soak: long random-action runs checking every simulator invariant on every step, and memory.

    python benchmarks/soak.py [--steps 100000] [--iterations 60] [--quick] [--out FILE]

Env part. ``--steps`` world-steps (one world advanced by one step; with N modules that is N
agent-steps), half on ``freeform_reconfig.parallel_env`` and half on
``freeform_reconfig.vector_env``, with uniform random actions in the action box, over random
pairs (``pair="random"``) with N drawn uniformly from 6 to 48 for every parallel episode and
every vector env (whose worlds share their N; each world draws its own pairs). After every
step, :func:`freeform_reconfig.invariants.check_world_step` checks every world for the
invariants the tests check (``freeform_reconfig.invariants.INVARIANTS``, each explained in
that module: overlaps, stale bonds, splits that no break explains, lone modules that move, ...).

A vector-env world that resets (next-step autoreset) is checked for its new start only: the
step-to-step checks compare one episode's consecutive steps. Episodes are counted when they
end (terminated or truncated).

Training part. A ``--iterations``-iteration AltruismPPO run on ``line_to_L`` (max_steps 40)
with tiny batches and one remote EnvRunner; the resident set size (RSS, psutil) of the learner
(this process: the learner is local) and of the EnvRunner's process is recorded after every
iteration, and the figure at the last iteration must lie within ``MEMORY_GROWTH_LIMIT`` of the
figure at iteration ``MEMORY_BASE_ITERATION`` (by then the first iterations' one-off
allocations are made and RLlib's metrics windows have filled).

Prints a table and writes JSON (default ``benchmarks/results/soak.json``); exits 1 if any
invariant was violated or memory grew beyond the limit. ``--quick``: 10,000 steps and 12
iterations. The test suite runs the env part with 10,000 steps
(``tests/freeform_reconfig/test_soak.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig.invariants import INVARIANTS, checked_parallel_step, checked_vector_step

MIN_MODULES, MAX_MODULES = 6, 48
# Worlds per vector env: enough that the batched path is what runs, few enough that every
# vector env draws a new N often (each lives for VECTOR_STEPS_PER_ENV steps).
VECTOR_WORLDS = 8
VECTOR_STEPS_PER_ENV = 250
MAX_EPISODE_STEPS = 200  # the env's default
# Training part: RSS at the last iteration within 10% of the RSS at iteration 10.
MEMORY_BASE_ITERATION = 10
MEMORY_GROWTH_LIMIT = 0.10
TRAIN_PAIR, TRAIN_MAX_STEPS = "line_to_L", 40
TRAIN_BATCH, MINIBATCH = 400, 200  # env steps per iteration: tiny, so 60 iterations are quick


def soak_parallel(world_steps: int, rng: np.random.Generator, sizes=(MIN_MODULES, MAX_MODULES)):
    """``world_steps`` random-action steps of parallel envs, a new random pair per episode."""
    counts = {"world_steps": 0, "agent_steps": 0, "episodes": 0, "violations": Counter()}
    first_violation = None
    while counts["world_steps"] < world_steps:
        num_modules = int(rng.integers(sizes[0], sizes[1] + 1))
        env = freeform_reconfig.parallel_env(
            num_modules=num_modules, pair="random", max_steps=MAX_EPISODE_STEPS
        )
        env.reset(seed=int(rng.integers(2**31)))
        while env.agents and counts["world_steps"] < world_steps:
            actions = rng.uniform(-1, 1, (num_modules, 3)).astype(np.float32)
            violations, _ = checked_parallel_step(env, dict(zip(env.agents, actions, strict=True)))
            counts["world_steps"] += 1
            counts["agent_steps"] += num_modules
            counts["violations"].update(violations)
            if violations and first_violation is None:
                first_violation = f"parallel N={num_modules} step {env.steps}: {violations}"
            if not env.agents:
                counts["episodes"] += 1
    counts["first_violation"] = first_violation
    return counts


def soak_vector(world_steps: int, rng: np.random.Generator, sizes=(MIN_MODULES, MAX_MODULES)):
    """``world_steps`` world-steps of vector envs of ``VECTOR_WORLDS`` worlds, a new N per env."""
    counts = {"world_steps": 0, "agent_steps": 0, "episodes": 0, "violations": Counter()}
    first_violation = None
    while counts["world_steps"] < world_steps:
        num_modules = int(rng.integers(sizes[0], sizes[1] + 1))
        env = freeform_reconfig.vector_env(
            num_worlds=VECTOR_WORLDS,
            num_modules=num_modules,
            pair="random",
            max_steps=MAX_EPISODE_STEPS,
        )
        env.reset(seed=int(rng.integers(2**31)))
        restarting = np.zeros(VECTOR_WORLDS, dtype=bool)
        for step in range(VECTOR_STEPS_PER_ENV):
            if counts["world_steps"] >= world_steps:
                break
            actions = rng.uniform(-1, 1, (env.num_envs, 3)).astype(np.float32)
            per_world, result = checked_vector_step(env, actions, restarting)
            for b, violations in enumerate(per_world):
                counts["violations"].update(violations)
                if violations and first_violation is None:
                    where = f"vector N={num_modules} world {b} step {step}"
                    first_violation = f"{where}: {violations}"
            stepped = int((~restarting).sum())  # a world's reset step moves nothing
            counts["world_steps"] += stepped
            counts["agent_steps"] += stepped * num_modules
            _, _, terminations, truncations, _ = result
            restarting = (terminations | truncations).reshape(VECTOR_WORLDS, num_modules)[:, 0]
            counts["episodes"] += int(restarting.sum())
        env.close()
    counts["first_violation"] = first_violation
    return counts


def run_env_soak(world_steps: int, seed: int = 0, *, sizes=(MIN_MODULES, MAX_MODULES)) -> dict:
    """The env part: half the world-steps on each face, N drawn from ``sizes`` (inclusive).

    Returns the counts per face and in all.
    """
    rng = np.random.default_rng(seed)
    faces = {}
    for face, soak in (("parallel_env", soak_parallel), ("vector_env", soak_vector)):
        start = time.perf_counter()
        share = world_steps // 2 if face == "parallel_env" else world_steps - world_steps // 2
        counts = soak(share, rng, sizes)
        counts["seconds"] = time.perf_counter() - start
        counts["violations"] = {name: counts["violations"].get(name, 0) for name in INVARIANTS}
        faces[face] = counts
    total = {
        key: sum(faces[face][key] for face in faces)
        for key in ("world_steps", "agent_steps", "episodes")
    }
    total["violations"] = sum(sum(f["violations"].values()) for f in faces.values())
    return {"faces": faces, "total": total}


# --- training: memory over iterations ----------------------------------------------------------


def _rss(pid: int) -> int:
    import psutil

    return psutil.Process(pid).memory_info().rss


def run_training_soak(iterations: int, seed: int = 0) -> dict:
    """RSS of the learner (this process) and of the one EnvRunner after every iteration."""
    import ray
    import torch

    import rllib_altruism
    from rllib_altruism import AltruismPPOConfig
    from rllib_altruism.studies.launch import start_local_ray

    torch.set_num_threads(1)  # as the other benchmarks: tiny matrices, shared cores
    start_local_ray(num_cpus=2)
    config = (
        AltruismPPOConfig()
        .environment(
            rllib_altruism.ENV_NAME,
            env_config={"pair": TRAIN_PAIR, "max_steps": TRAIN_MAX_STEPS},
        )
        # one world, as the committed soak.json was measured (the family's default is now 20)
        .env_runners(num_env_runners=1, num_envs_per_env_runner=1)
        .training(train_batch_size=TRAIN_BATCH, minibatch_size=MINIBATCH, num_epochs=1)
        .debugging(seed=seed)
    )
    algorithm = config.build_algo()
    rows = []
    start = time.perf_counter()
    try:
        (runner_pid,) = algorithm.env_runner_group.foreach_env_runner(
            lambda runner: os.getpid(), local_env_runner=False
        )
        for iteration in range(1, iterations + 1):
            result = algorithm.train()
            rows.append(
                {
                    "iteration": iteration,
                    "learner_rss": _rss(os.getpid()),
                    "env_runner_rss": _rss(runner_pid),
                    "env_steps_lifetime": int(
                        result["env_runners"]["num_env_steps_sampled_lifetime"]
                    ),
                    "episodes": int(result["env_runners"].get("num_episodes", 0)),
                }
            )
    finally:
        algorithm.stop()
        ray.shutdown()
    base_iteration = min(MEMORY_BASE_ITERATION, len(rows))
    base, last = rows[base_iteration - 1], rows[-1]
    growth = {
        process: last[f"{process}_rss"] / base[f"{process}_rss"] - 1.0
        for process in ("learner", "env_runner")
    }
    return {
        "iterations": len(rows),
        "seconds": time.perf_counter() - start,
        "base_iteration": base_iteration,
        "growth": growth,
        "within_limit": all(g <= MEMORY_GROWTH_LIMIT for g in growth.values()),
        "rows": rows,
    }


def _print_env(env: dict) -> None:
    print(
        f"{'face':>13} {'world-steps':>12} {'agent-steps':>12} {'episodes':>9} "
        f"{'violations':>11} {'seconds':>8}"
    )
    for face, counts in env["faces"].items():
        print(
            f"{face:>13} {counts['world_steps']:>12} {counts['agent_steps']:>12} "
            f"{counts['episodes']:>9} {sum(counts['violations'].values()):>11} "
            f"{counts['seconds']:>8.0f}"
        )
        if counts["first_violation"]:
            print(f"  first violation: {counts['first_violation']}")
    total = env["total"]
    print(
        f"{'total':>13} {total['world_steps']:>12} {total['agent_steps']:>12} "
        f"{total['episodes']:>9} {total['violations']:>11}"
    )


def _print_training(training: dict) -> None:
    mib = 2**20
    base = training["rows"][training["base_iteration"] - 1]
    last = training["rows"][-1]
    print(
        f"{'process':>11} {'RSS it ' + str(base['iteration']):>12} "
        f"{'RSS it ' + str(last['iteration']):>12} {'growth':>8}"
    )
    for process in ("learner", "env_runner"):
        print(
            f"{process:>11} {base[process + '_rss'] / mib:>8.0f} MiB "
            f"{last[process + '_rss'] / mib:>8.0f} MiB {training['growth'][process]:>+8.1%}"
        )
    verdict = "within" if training["within_limit"] else "BEYOND"
    print(f"memory growth {verdict} the {MEMORY_GROWTH_LIMIT:.0%} limit")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="world-steps (100000)")
    parser.add_argument("--iterations", type=int, default=None, help="training iterations (60)")
    parser.add_argument("--quick", action="store_true", help="10000 steps, 12 iterations")
    parser.add_argument("--no-training", action="store_true", help="the env part only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "soak.json")
    args = parser.parse_args(argv)
    steps = args.steps if args.steps is not None else (10_000 if args.quick else 100_000)
    iterations = args.iterations if args.iterations is not None else (12 if args.quick else 60)
    if steps < 2 or iterations < 1:
        parser.error("--steps must be >= 2 and --iterations >= 1")

    result = {
        "benchmark": "soak",
        "python": platform.python_version(),
        "settings": {
            "world_steps": steps,
            "step_unit": "world-step: one world advanced one step (N agent-steps)",
            "num_modules": [MIN_MODULES, MAX_MODULES],
            "pair": "random",
            "max_steps": MAX_EPISODE_STEPS,
            "vector_worlds": VECTOR_WORLDS,
            "vector_steps_per_env": VECTOR_STEPS_PER_ENV,
            "invariants": list(INVARIANTS),
            "seed": args.seed,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result["env"] = run_env_soak(steps, args.seed)
    _print_env(result["env"])
    args.out.write_text(json.dumps(result, indent=1))  # the env part survives a failed training
    failed = result["env"]["total"]["violations"] > 0
    if not args.no_training:
        result["settings"]["training"] = {
            "algorithm": "AltruismPPO",
            "env_config": {"pair": TRAIN_PAIR, "max_steps": TRAIN_MAX_STEPS},
            "train_batch_size": TRAIN_BATCH,
            "minibatch_size": MINIBATCH,
            "num_epochs": 1,
            "num_env_runners": 1,
            "iterations": iterations,
            "memory_base_iteration": MEMORY_BASE_ITERATION,
            "memory_growth_limit": MEMORY_GROWTH_LIMIT,
        }
        result["training"] = run_training_soak(iterations, args.seed)
        _print_training(result["training"])
        failed |= not result["training"]["within_limit"]
        args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    if failed:
        sys.exit(1)
    return result


if __name__ == "__main__":
    main()
