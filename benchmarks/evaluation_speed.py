"""Evaluation speed: a task's episodes one at a time on the parallel env against side by side as
the worlds of one vector env (`rllib_altruism.studies.evaluation.evaluate`'s two paths), on
the comparison's evaluation sets, with the same episodes.

    python benchmarks/evaluation_speed.py [--file tuned_examples/comparison.yaml]
        [--sets training "random N=24"] [--rounds 2] [--out FILE]

The policy is the comparison's network (its ``model_config``) with RLlib's initial weights
(seeded): an evaluation's cost is its episodes' steps and forward passes, which an untrained
policy takes as many of as a trained one that does not finish early (the comparison's
policies seldom do). Both action modes. The paths alternate for ``--rounds`` rounds in this
one process (the machine is shared: the ratio is what is measured side by side); the table
gives each path's median seconds per set and mode, and their ratio. Every round also checks
that both paths ran the same episodes (metrics and final configurations equal), and fails
loudly if not. Writes JSON (default ``benchmarks/results/evaluation_speed.json``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import freeform_reconfig
from rllib_altruism.studies.comparison.spec import load_comparison_file
from rllib_altruism.studies.evaluation import EVALUATION_MODES, TrainedPolicy, evaluate

HERE = Path(__file__).resolve().parent
PATHS = {"one at a time": False, "batched": True}
POLICIES = {"no observed entry": False, "alpha observed": True}


def untrained_policy(config: dict, *, stochastic: bool, observes_alpha: bool, seed: int = 0):
    """The comparison's shared policy network, as PPO builds it, with seeded initial weights;
    ``observes_alpha``: AltruismPPO's, with alpha appended to each observation by its
    env-to-module piece (as the comparison's alpha_observed row; CoPO's LCF piece alike)."""
    import torch
    from ray.rllib.algorithms.ppo.ppo_catalog import PPOCatalog

    from rllib_altruism.connectors.alpha_observation import AppendAlphaToObservation
    from rllib_altruism.rl_module import MODEL_NUM_ROBOTS, NeighbourPPOTorchRLModule

    env = freeform_reconfig.parallel_env(**(config.get("env_config") or {}))
    agent = env.possible_agents[0]
    space = env.observation_space(agent)
    pieces = [AppendAlphaToObservation()] if observes_alpha else []
    if observes_alpha:
        space = gym.spaces.Box(-np.inf, np.inf, (space.shape[0] + 1,), space.dtype)
    torch.manual_seed(seed)
    module = NeighbourPPOTorchRLModule(
        observation_space=space,
        action_space=env.action_space(agent),
        model_config=dict(config.get("model_config") or {}) | {MODEL_NUM_ROBOTS: env.num_modules},
        catalog_class=PPOCatalog,
    )
    module.eval()
    return TrainedPolicy(module, "AltruismPPO", {}, None, stochastic, pieces)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--file", type=Path, default=HERE.parent / "tuned_examples/comparison.yaml")
    parser.add_argument("--sets", nargs="+", default=["training", "random N=24"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "evaluation_speed.json")
    args = parser.parse_args()

    comparison = load_comparison_file(args.file)
    spec = comparison.spec
    all_sets = comparison.evaluation_sets()
    unknown = [name for name in args.sets if name not in all_sets]
    if unknown:
        raise SystemExit(f"evaluation_speed: --sets {unknown}: the file has {list(all_sets)}")
    config = comparison.trials[0].experiment.config
    cases = list(itertools.product(args.sets, POLICIES, EVALUATION_MODES))
    seconds: dict[tuple[str, str, str, str], list[float]] = {}
    for _ in range(args.rounds):
        for set_name, policy_name, mode in cases:
            policy = untrained_policy(
                config,
                stochastic=EVALUATION_MODES[mode],
                observes_alpha=POLICIES[policy_name],
            )
            episodes = {}
            for path, batched in PATHS.items():
                started = time.perf_counter()
                episodes[path] = [
                    record.to_json()
                    for record in evaluate(
                        policy,
                        all_sets[set_name],
                        episodes=spec.evaluation_episodes,
                        seed=spec.evaluation_seed,
                        progress=False,
                        batched=batched,
                    )
                ]
                elapsed = time.perf_counter() - started
                seconds.setdefault((set_name, policy_name, mode, path), []).append(elapsed)
            if episodes["one at a time"] != episodes["batched"]:
                raise SystemExit(
                    f"evaluation_speed: the two paths ran different episodes on {set_name} "
                    f"({policy_name}, {mode})"
                )

    rows = []
    for set_name, policy_name, mode in cases:
        medians = {p: statistics.median(seconds[(set_name, policy_name, mode, p)]) for p in PATHS}
        rows.append(
            {
                "set": set_name,
                "policy": policy_name,
                "mode": mode,
                "episodes": spec.evaluation_episodes * len(all_sets[set_name]),
                **{f"{p} s": medians[p] for p in PATHS},
                "ratio": medians["one at a time"] / medians["batched"],
            }
        )
    header = " | ".join(f"{p} s" for p in PATHS)
    print(f"| set | policy | mode | episodes | {header} | one at a time / batched |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['set']} | {row['policy']} | {row['mode']} | {row['episodes']} | "
            + " | ".join(f"{row[f'{p} s']:.1f}" for p in PATHS)
            + f" | {row['ratio']:.1f}x |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "command": "python benchmarks/evaluation_speed.py "
                + " ".join(f'"{a}"' if " " in a else a for a in sys.argv[1:]),
                "file": str(args.file.resolve().relative_to(HERE.parent)),
                "rounds": args.rounds,
                "same_episodes": True,
                "machine": {
                    "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(),
                    "load_average": list(os.getloadavg()),
                },
                "rows": rows,
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
