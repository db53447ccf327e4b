"""A Tune search of PPO's settings on IPPO (issue 18), to be used for all four algorithms.

    python benchmarks/ppo_search.py [--label IPPO.gated_turns] [--samples 16]
        [--env-steps 200000] [--seed 0] [--out-dir benchmarks/results/ppo_search]

The trial to tune is one arm of the learning ablation (``benchmarks/learning_ablation.yaml``:
its PPO settings, env, pairs and network), on IPPO only: the search must not favour the
algorithm the project is about. Tune samples `SEARCH_SPACE` at random (a seeded search) and
ASHA stops the trials that trail at each rung (the rungs are in world steps; the metric is
the training episodes' mean congruence). Trials run one at a time (each takes both cores).

Resumable: Tune's own state lives in ``OUT_DIR/tune``; a rerun continues it (finished trials
kept, an interrupted one from its last checkpoint). Writes ``ppo_search.json`` and
``ppo_search.md`` (every trial's settings and its level: the mean of its last iterations'
congruence and success, sorted best first; an ASHA-stopped trial is marked with where it
stopped) from Tune's results after every run. One seed per sampled setting: a search ranks
settings; the ablation and the comparison then measure the chosen one over seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rllib_altruism.callbacks import CONGRUENCE, NUM_WORLD_STEPS_SAMPLED_LIFETIME, SUCCESS
from rllib_altruism.studies.comparison.spec import load_comparison_file
from rllib_altruism.studies.launch import (
    fit,
    ray_session,
    restored_tuner,
    run_config,
)
from rllib_altruism.studies.progress import progress_reporter

HERE = Path(__file__).resolve().parent
ABLATION_FILE = HERE / "learning_ablation.yaml"
METRIC = f"env_runners/{CONGRUENCE}"
FINAL_ITERATIONS = 5  # a trial's level: the mean of its last iterations (episodes are few)
SEARCHED = (
    "lr",
    "entropy_coeff",
    "num_epochs",
    "minibatch_size",
    "clip_param",
    "lambda",
    "gamma",
    "vf_loss_coeff",
)


def search_space():
    """PPO's settings that plausibly limit learning here, around RLlib's and the tuned
    examples' values (minibatch_size in rows: a 4000-world-step batch holds up to 48k)."""
    from ray import tune

    return {
        "lr": tune.loguniform(1e-4, 1e-3),
        "entropy_coeff": tune.choice([0.0, 0.001, 0.003, 0.01]),
        "num_epochs": tune.choice([3, 6, 10]),
        "minibatch_size": tune.choice([1000, 2000, 4000]),
        "clip_param": tune.choice([0.1, 0.2, 0.3]),
        "lambda": tune.choice([0.9, 0.95, 0.99]),
        "gamma": tune.choice([0.98, 0.99, 0.995]),
        "vf_loss_coeff": tune.choice([0.5, 1.0]),
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--label", default="IPPO.gated_turns", help="an IPPO arm of the ablation")
    parser.add_argument("--samples", type=int, default=16, help="settings sampled")
    parser.add_argument("--env-steps", type=int, default=200_000, help="world steps per trial")
    parser.add_argument("--seed", type=int, default=0, help="the search's and trials' seed")
    parser.add_argument("--out-dir", type=Path, default=HERE / "results" / "ppo_search")
    parser.add_argument("--report", action="store_true", help="only rewrite the report")
    return parser


def base_experiment(label: str):
    """The ablation arm's experiment (its first seed's), to be searched around."""
    comparison = load_comparison_file(ABLATION_FILE)
    trials = [t for t in comparison.trials if t.label == label]
    if not trials:
        labels = sorted({t.label for t in comparison.trials})
        raise SystemExit(f"ppo_search: --label {label!r} is not an arm of the ablation: {labels}")
    if trials[0].experiment.run != "IPPO":
        raise SystemExit(f"ppo_search: --label {label!r} is not IPPO; the search tunes IPPO only")
    return trials[0].experiment


def search(args, experiment) -> None:
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search import BasicVariantGenerator

    config = dict(experiment.config) | {"seed": args.seed} | search_space()
    path = args.out_dir / "tune" / "ppo_search"
    if tune.Tuner.can_restore(str(path)):
        tuner = restored_tuner(str(path), experiment.run, config)
    else:
        tuner = tune.Tuner(
            experiment.run,
            param_space=config,
            tune_config=tune.TuneConfig(
                num_samples=args.samples,
                search_alg=BasicVariantGenerator(random_state=args.seed),
                scheduler=ASHAScheduler(
                    time_attr=NUM_WORLD_STEPS_SAMPLED_LIFETIME,
                    metric=METRIC,
                    mode="max",
                    max_t=args.env_steps,
                    grace_period=max(1, args.env_steps // 4),
                    reduction_factor=2,
                ),
            ),
            run_config=run_config(
                name="ppo_search",
                reporter=progress_reporter(experiment.run),
                storage_path=str(args.out_dir / "tune"),
                stop={NUM_WORLD_STEPS_SAMPLED_LIFETIME: args.env_steps},
                checkpoint_config={"checkpoint_frequency": 5, "num_to_keep": 1},
            ),
        )
    with ray_session() as cluster:
        if cluster is None:
            raise SystemExit("ppo_search: no Ray cluster")
        fit(tuner)


def level(frame, column: str) -> float:
    if frame is None or column not in frame:
        return float("nan")
    values = frame[column].dropna().to_numpy()[-FINAL_ITERATIONS:]
    return float(np.mean(values)) if len(values) else float("nan")


def report(args, experiment) -> dict:
    from ray import tune

    path = args.out_dir / "tune" / "ppo_search"
    grid = tune.Tuner.restore(str(path), trainable=experiment.run).get_results()
    rows = []
    for result in grid:
        frame = result.metrics_dataframe
        trained = float(frame[NUM_WORLD_STEPS_SAMPLED_LIFETIME].max()) if frame is not None else 0
        rows.append(
            {
                "settings": {key: result.config.get(key) for key in SEARCHED},
                "world_steps": trained,
                "stopped_early": trained < args.env_steps,
                CONGRUENCE: level(frame, METRIC),
                SUCCESS: level(frame, f"env_runners/{SUCCESS}"),
                "error": None if result.error is None else str(result.error).splitlines()[0],
            }
        )
    rows.sort(key=lambda r: -r[CONGRUENCE] if r[CONGRUENCE] == r[CONGRUENCE] else np.inf)
    summary = {
        "command": " ".join(["python", "benchmarks/ppo_search.py", *sys.argv[1:]]),
        "label": args.label,
        "samples": args.samples,
        "env_steps": args.env_steps,
        "seed": args.seed,
        "metric": METRIC,
        "trials": rows,
        "best": rows[0]["settings"] if rows else None,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "ppo_search.json").write_text(json.dumps(summary, indent=1))
    (args.out_dir / "ppo_search.md").write_text(markdown(summary))
    print((args.out_dir / "ppo_search.md").read_text())
    return summary


def markdown(summary: dict) -> str:
    lines = [
        "# PPO settings search (IPPO)",
        "",
        f"Arm `{summary['label']}` of `benchmarks/learning_ablation.yaml`; {summary['samples']} "
        f"settings sampled (seed {summary['seed']}), ASHA on `{summary['metric']}` with rungs "
        f"in world steps up to {summary['env_steps']}. Level: the mean of a trial's last "
        f"{FINAL_ITERATIONS} iterations. One seed per setting.",
        "",
        f"Command: `{summary['command']}`",
        "",
        "| congruence | success | world steps | " + " | ".join(SEARCHED) + " |",
        "|---" * (3 + len(SEARCHED)) + "|",
    ]
    for row in summary["trials"]:
        settings = [_value(row["settings"][key]) for key in SEARCHED]
        stopped = " (stopped)" if row["stopped_early"] else ""
        lines.append(
            f"| {row[CONGRUENCE]:.3f} | {row[SUCCESS]:.3f} | {row['world_steps']:.0f}{stopped} | "
            + " | ".join(settings)
            + " |"
        )
    return "\n".join(lines) + "\n"


def _value(value) -> str:
    return f"{value:.2e}" if isinstance(value, float) and 0 < abs(value) < 1e-2 else str(value)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    experiment = base_experiment(args.label)  # checked before Ray starts (and after it stops)
    if not args.report:
        search(args, experiment)
    report(args, experiment)
    return 0


if __name__ == "__main__":
    sys.exit(main())
