"""Where a deterministic policy stalls: the fixed points its episodes freeze in.

    python benchmarks/freeze_diagnosis.py [--ablation-dir benchmarks/results/learning_ablation]
        [--arms IPPO.gaussian AltruismPPO.gaussian ...] [--seed 0] [--episodes 3]
        [--out FILE]

For each arm's trial of ``--seed`` in the learning ablation's Tune folder (its last
checkpoint), with the mode of the policy's actions (and, beside it, sampled), on the
comparison's training pairs: each episode's step of the last roll (after which nothing
moves again), its frozen tail, and what holds the world in the frozen steps, step by step:

* **no pivot**: every module not done asks to go, and none of them touches one that holds
  (a mover needs a still, bonded pivot), so nobody can roll;
* **collision loop**: a module that asks to go does have a still pivot, and its roll runs
  into another module and is stopped there, every step;
* **all hold**: no module not done asks to go;
* **other**: anything else (a request projecting too little on every pivot's tangent).

A frozen step is counted under the first class that applies. Deterministic world and
deterministic policy: once a step changes nothing, every later step is the same step, unless
the observation carries something that changes while the world stands still (the turn-taking
observations' waits). Writes JSON (default ``benchmarks/results/learning_ablation/
freeze_diagnosis.json``) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import freeform_reconfig
from rllib_altruism.studies.comparison.spec import load_comparison_file
from rllib_altruism.studies.evaluation import load_policy, one_torch_thread

HERE = Path(__file__).resolve().parent
ABLATION_FILE = HERE / "learning_ablation.yaml"
CLASSES = ("no pivot", "collision loop", "all hold", "other")


def frozen_step_class(go: np.ndarray, bonded: np.ndarray, collided: np.ndarray) -> str:
    """The class of one step in which nothing rolled (see the module docstring).

    Args:
        go: (N,) asked to go, among the modules not done.
        bonded: (N, N) the bonds at the step's start.
        collided: (N,) caused a collision this step.
    """
    if not go.any():
        return "all hold"
    has_still_pivot = (bonded & ~go[None, :]).any(axis=1)
    if not (go & has_still_pivot).any():
        return "no pivot"
    if (collided & go).any():
        return "collision loop"
    return "other"


def run_episode(env, policy, seed: int) -> dict:
    policy.reseed(seed)
    observations, _ = env.reset(seed=seed)
    last_roll, classes = 0, []
    while env.agents:
        actions = policy(observations)
        go = np.array([actions[a][2] > 0 for a in env.possible_agents]) & ~env.done_mask
        bonded = env.world.adjacency.copy()
        observations, _, _, _, infos = env.step(actions)
        if env.last_moved.any():
            last_roll, classes = env.steps, []
        else:
            collided = env.last_conflicts[:, 0] > 0
            classes.append(frozen_step_class(go, bonded, collided))
    metrics = next(iter(infos.values()))["episode_metrics"]
    counts = {name: classes.count(name) for name in CLASSES}
    return {
        "seed": seed,
        "congruence": metrics["congruence"],
        "steps": env.steps,
        "last_roll_step": last_roll,
        "frozen_tail": metrics["frozen_tail"],
        "frozen_steps_by_class": counts,
    }


def trial_folder(ablation_dir: Path, label: str, seed: int) -> Path:
    folder = ablation_dir / "tune" / f"{label}_seed{seed}"
    trials = sorted(p for p in folder.glob("*") if p.is_dir())
    if not trials:
        raise SystemExit(f"freeze_diagnosis: no trained trial in {folder}")
    return trials[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ablation-dir", type=Path, default=HERE / "results" / "learning_ablation")
    parser.add_argument(
        "--arms",
        nargs="+",
        default=[
            "IPPO.gaussian",
            "AltruismPPO.gaussian",
            "IPPO.gated_turns",
            "AltruismPPO.gated_turns",
        ],
    )
    parser.add_argument("--seed", type=int, default=0, help="the trials' training seed")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per pair and mode")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or args.ablation_dir / "freeze_diagnosis.json"

    spec = load_comparison_file(ABLATION_FILE).spec
    rows = []
    with one_torch_thread():
        for label in args.arms:
            folder = trial_folder(args.ablation_dir, label, args.seed)
            for mode, stochastic in (("deterministic", False), ("sampled", True)):
                policy = load_policy(folder, stochastic=stochastic)
                episodes = []
                for pair in spec.training_pairs:
                    env = freeform_reconfig.parallel_env(**{**policy.env_config, "pair": pair})
                    for k in range(args.episodes):
                        record = run_episode(env, policy, spec.evaluation_seed + k)
                        episodes.append({"pair": pair, **record})
                frozen = {
                    name: sum(e["frozen_steps_by_class"][name] for e in episodes)
                    for name in CLASSES
                }
                total_frozen = sum(frozen.values())
                rows.append(
                    {
                        "arm": label,
                        "seed": args.seed,
                        "mode": mode,
                        "congruence": float(np.mean([e["congruence"] for e in episodes])),
                        "last_roll_step": float(np.mean([e["last_roll_step"] for e in episodes])),
                        "frozen_tail": float(np.mean([e["frozen_tail"] for e in episodes])),
                        "frozen_share_by_class": {
                            name: (count / total_frozen if total_frozen else 0.0)
                            for name, count in frozen.items()
                        },
                        "episodes": episodes,
                    }
                )
    print(
        "| arm | mode | congruence | last roll (mean step) | frozen tail | "
        + " | ".join(CLASSES)
        + " |"
    )
    print("|---" * (5 + len(CLASSES)) + "|")
    for row in rows:
        shares = " | ".join(f"{row['frozen_share_by_class'][c]:.2f}" for c in CLASSES)
        print(
            f"| {row['arm']} | {row['mode']} | {row['congruence']:.3f} | "
            f"{row['last_roll_step']:.0f} | {row['frozen_tail']:.2f} | {shares} |"
        )
    out.write_text(
        json.dumps(
            {
                "command": " ".join(["python", "benchmarks/freeze_diagnosis.py", *sys.argv[1:]]),
                "pairs": list(spec.training_pairs),
                "episodes_per_pair": args.episodes,
                "first_episode_seed": spec.evaluation_seed,
                "classes": list(CLASSES),
                "rows": rows,
            },
            indent=1,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
