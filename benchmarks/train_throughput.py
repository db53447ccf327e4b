"""Training throughput of the four algorithms, side by side in one run, as ratios to IPPO.

    python benchmarks/train_throughput.py [--rounds 4] [--batch 2000] [--out FILE]

All four algorithms are built in one process on the same env and settings (sampling on the
local EnvRunner, so nothing else competes), warmed up by one iteration each, then trained in
interleaved rounds (IPPO, AltruismPPO, MFPPO, CoPO, IPPO, ...) so that the machine's noise
falls on all of them alike. Throughput = agent-steps sampled and learned per wall-clock second
of ``train()``. Prints a table and writes JSON (default
``benchmarks/results/train_throughput.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import ray
import torch

import rllib_altruism
from rllib_altruism import AltruismPPOConfig, CoPOConfig, IPPOConfig, MFPPOConfig
from rllib_altruism.cli import start_local_ray

ALGORITHMS = {
    "IPPO": IPPOConfig,
    "AltruismPPO": AltruismPPOConfig,
    "MFPPO": MFPPOConfig,
    "CoPO": CoPOConfig,
}
BASELINE = "IPPO"


def build(config_class, *, batch: int, num_modules: int, max_steps: int, seed: int):
    config = (
        config_class()
        .environment(
            rllib_altruism.ENV_NAME,
            env_config={"num_modules": num_modules, "max_steps": max_steps},
        )
        .env_runners(num_env_runners=0)
        .training(train_batch_size=batch, minibatch_size=batch // 4, num_epochs=2)
        .debugging(seed=seed)
    )
    return config.build_algo()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4, help="timed iterations per algorithm")
    parser.add_argument("--batch", type=int, default=2000, help="train_batch_size (env steps)")
    parser.add_argument("--max-steps", type=int, default=100, help="episode length cap")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "train_throughput.json"
    )
    args = parser.parse_args(argv)
    # Ray gives its workers OMP_NUM_THREADS=1, but this process (learner, local EnvRunner)
    # would use every core for tiny matrices and spin against the other processes: one
    # thread is many times faster here.
    torch.set_num_threads(1)
    num_modules = 12

    start_local_ray(num_cpus=2)
    algorithms = {
        name: build(
            cls, batch=args.batch, num_modules=num_modules, max_steps=args.max_steps, seed=args.seed
        )
        for name, cls in ALGORITHMS.items()
    }
    seconds = dict.fromkeys(algorithms, 0.0)
    env_steps = dict.fromkeys(algorithms, 0)
    try:
        for algorithm in algorithms.values():  # warm-up: first iteration pays for tracing
            algorithm.train()
        for _ in range(args.rounds):
            for name, algorithm in algorithms.items():
                start = time.perf_counter()
                result = algorithm.train()
                seconds[name] += time.perf_counter() - start
                env_steps[name] += int(result["env_runners"]["num_env_steps_sampled"])
    finally:
        for algorithm in algorithms.values():
            algorithm.stop()
        ray.shutdown()

    rows = []
    for name in algorithms:
        agent_steps = env_steps[name] * num_modules
        rows.append(
            {
                "algorithm": name,
                "agent_steps": agent_steps,
                "seconds": seconds[name],
                "agent_steps_per_s": agent_steps / seconds[name],
            }
        )
    baseline = next(r for r in rows if r["algorithm"] == BASELINE)["agent_steps_per_s"]
    for row in rows:
        row["ratio_to_ippo"] = row["agent_steps_per_s"] / baseline

    print(f"{'algorithm':>12} {'agent-steps/s':>14} {'ratio to IPPO':>14}")
    for row in rows:
        print(
            f"{row['algorithm']:>12} {row['agent_steps_per_s']:>14.0f} "
            f"{row['ratio_to_ippo']:>14.3f}"
        )
    result = {
        "benchmark": "train_throughput",
        "python": platform.python_version(),
        "settings": {
            "num_modules": num_modules,
            "train_batch_size": args.batch,
            "minibatch_size": args.batch // 4,
            "num_epochs": 2,
            "max_steps": args.max_steps,
            "rounds": args.rounds,
            "num_env_runners": 0,
        },
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
