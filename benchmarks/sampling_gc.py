"""What Python's garbage collector costs a vector-path sample(), with and without
`rllib_altruism.garbage_collection.fewer_collections`, side by side in one process.

    python benchmarks/sampling_gc.py [--algorithms IPPO AltruismPPO] [--rounds 4] [--out FILE]

Per algorithm: its tuned example (``tuned_examples/<algorithm>/line_to_L.py``: 4000 world
steps of 12 robots per sample, 20 worlds) on one local `SlotEnvRunner`, warmed up by one
``sample()``. Then ``--rounds`` interleaved rounds of one ``sample()`` with CPython's default
collector thresholds (RLlib's ``SingleAgentEnvRunner.sample`` called directly) and one with
ours (``SlotEnvRunner.sample``, which runs under ``fewer_collections``), and per round the
unpickling of the sampled episodes (what the learner's process does with a remote runner's
episodes) both ways. Times are the process's CPU time (fairer than the wall clock on a
shared machine); the collector's share comes from ``gc.callbacks``. Prints a table and writes
JSON (default ``benchmarks/results/sampling_gc.json``).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import pickle
import platform
import statistics
import time
from pathlib import Path

import torch
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from train_throughput import TUNED_EXAMPLES, tuned_config  # beside this script

from rllib_altruism.env import SlotEnvRunner
from rllib_altruism.garbage_collection import fewer_collections

DEFAULT_THRESHOLDS = (700, 10, 10)  # CPython's


class CollectorClock:
    """CPU seconds the collector spends, from ``gc.callbacks``."""

    def __init__(self):
        self.seconds, self._start = 0.0, 0.0

    def __call__(self, phase, info):
        if phase == "start":
            self._start = time.process_time()
        else:
            self.seconds += time.process_time() - self._start


def timed(function, clock: CollectorClock):
    clock.seconds = 0.0
    start = time.process_time()
    result = function()
    return result, time.process_time() - start, clock.seconds


def measure(algorithm: str, rounds: int, clock: CollectorClock) -> dict:
    runner = SlotEnvRunner(config=tuned_config(algorithm).env_runners(num_env_runners=0))
    try:
        runner.sample()  # warm-up
        figures = {key: [] for key in ("default", "fewer")}
        unpickle = {key: [] for key in ("default", "fewer")}
        for _ in range(rounds):
            for key, sample in (
                ("default", lambda: SingleAgentEnvRunner.sample(runner)),
                ("fewer", runner.sample),
            ):
                episodes, cpu, collector = timed(sample, clock)
                figures[key].append((cpu, collector))
                blob = pickle.dumps(episodes)
                del episodes
                if key == "fewer":
                    with fewer_collections():
                        _, cpu, _ = timed(lambda blob=blob: pickle.loads(blob), clock)
                else:
                    _, cpu, _ = timed(lambda blob=blob: pickle.loads(blob), clock)
                unpickle[key].append(cpu)
        row = {"algorithm": algorithm, "tracked_objects": len(gc.get_objects())}
        for key in ("default", "fewer"):
            row[f"sample_cpu_s_{key}"] = statistics.median(c for c, _ in figures[key])
            row[f"collector_s_{key}"] = statistics.median(g for _, g in figures[key])
            row[f"unpickle_cpu_s_{key}"] = statistics.median(unpickle[key])
        row["sample_ratio"] = row["sample_cpu_s_fewer"] / row["sample_cpu_s_default"]
        row["unpickle_ratio"] = row["unpickle_cpu_s_fewer"] / row["unpickle_cpu_s_default"]
        return row
    finally:
        runner.stop()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--algorithms", nargs="+", default=["IPPO", "AltruismPPO"], choices=list(TUNED_EXAMPLES)
    )
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "sampling_gc.json"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    gc.set_threshold(*DEFAULT_THRESHOLDS)
    clock = CollectorClock()
    gc.callbacks.append(clock)
    load_before = os.getloadavg()
    rows = [measure(algorithm, args.rounds, clock) for algorithm in args.algorithms]
    result = {
        "benchmark": "sampling_gc",
        "python": platform.python_version(),
        "rounds": args.rounds,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(
        f"{'algorithm':>12} {'sample s':>9} {'of it gc':>9} {'fewer: s':>9} {'of it gc':>9} "
        f"{'x':>5} {'unpickle s':>10} {'fewer: s':>9} {'x':>5}"
    )
    for row in rows:
        print(
            f"{row['algorithm']:>12} {row['sample_cpu_s_default']:>9.3f} "
            f"{row['collector_s_default']:>9.3f} {row['sample_cpu_s_fewer']:>9.3f} "
            f"{row['collector_s_fewer']:>9.3f} {row['sample_ratio']:>5.2f} "
            f"{row['unpickle_cpu_s_default']:>10.3f} {row['unpickle_cpu_s_fewer']:>9.3f} "
            f"{row['unpickle_ratio']:>5.2f}"
        )
    print(f"(CPU seconds, medians of {args.rounds} interleaved rounds; wrote {args.out})")
    return result


if __name__ == "__main__":
    main()
