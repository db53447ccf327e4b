"""What meta step size makes alpha move without destabilising PPO? A sweep of ``meta_lr``.

    python benchmarks/meta_lr_sweep.py [--pair line_to_U] [--seeds 0 1 2]
        [--meta-lrs 0 0.01 0.03 0.1 0.3] [--no-obs] [--env-steps 100000]
        [--num-worlds 8] [--out-dir benchmarks/results/meta_lr_sweep]

The alpha ablation (`benchmarks/meta_alpha.py`) found that the gradient meta step at its
default ``meta_lr`` of 0.01 barely moves alpha within 100k world steps (the spread across
robots ends at 0.02-0.05 in ``benchmarks/results/meta_alpha/runs/``). This sweep trains the
ablation's ``gradient+obs`` regime (the comparison's AltruismPPO: alpha starts at 0.5, one
Adam meta step per iteration, alpha in the observation; ``--no-obs`` for the plain
``gradient`` regime) at each ``--meta-lrs`` value, with the ablation's PPO settings and
budget. ``meta_lr`` 0 means no meta step: alpha stays at 0.5 and is not observed (the
ablation's ``fixed_0.5``), the reference a step size must not fall behind.

Per run:
- how far alpha moved: the spread across robots at the end (std), the mean distance of a
  robot's final alpha from its start, the mean path length (the sum over iterations of
  |alpha change|, per robot) and the share of robots pinned at ``alpha_bounds``;
- whether PPO stayed healthy: the run's level (mean of its last `FINAL_ITERATIONS`
  iterations) of global return (eq. (4)), congruence, conflict rate and success, and the
  learner's KL to the sampling policy (mean and max over iterations) and final entropy.

Tables give means with 95% confidence intervals over seeds. Resumable: each finished run is
written at once to ``OUT_DIR/runs/<pair>__lr<meta_lr>__seed<k>.json`` and a rerun skips those
found there; ``meta_lr_sweep.json``, ``meta_lr_sweep.md`` and ``meta_lr_sweep.png`` (every
robot's alpha over training per step size, first seed; congruence over training per step
size, mean over seeds) are rewritten from the run files after every run.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import ray
import torch
from meta_alpha import (  # benchmarks/meta_alpha.py, beside this script
    DEFAULT_META_LR,
    FINAL_ITERATIONS,
    INITIAL_ALPHA,
    OBS_SUFFIX,
    base_config,
    level,
    record_of,
)

from rllib_altruism.altruism_ppo import DEFAULT_ALPHA_BOUNDS
from rllib_altruism.callbacks import CONFLICT_RATE, CONGRUENCE, GLOBAL_RETURN, SUCCESS
from rllib_altruism.studies.evaluation import mean_and_ci
from rllib_altruism.studies.launch import start_local_ray

DEFAULT_META_LRS = (0.0, 0.01, 0.03, 0.1, 0.3)
# The PPO settings of the alpha ablation's first version, which this sweep extends (its
# committed runs trained with them; the ablation now takes the comparison's).
ABLATION_V1_PPO = {
    "train_batch_size_per_learner": 4000,
    "minibatch_size": 2000,
    "num_epochs": 6,
    "lr": 3e-4,
    "model_config": {"fcnet_hiddens": [128, 128]},
}
LEARNER_KEY = "learners/default_policy"
KL, ENTROPY = "mean_kl_loss", "entropy"
# Summary columns: (key, heading). Alpha's movement first, then PPO's health.
COLUMNS = (
    ("alpha_spread", "alpha spread"),
    ("alpha_distance", "alpha moved"),
    ("alpha_path", "alpha path"),
    ("at_bounds", "at bounds"),
    (GLOBAL_RETURN, "global return"),
    (CONGRUENCE, "congruence"),
    (CONFLICT_RATE, "conflicts"),
    (SUCCESS, "success"),
    ("kl_mean", "KL mean"),
    ("kl_max", "KL max"),
    ("entropy_end", "entropy end"),
)


def learner_record(result: dict) -> dict:
    """The learner's KL and entropy of one iteration (NaN where absent)."""
    stats = result
    for part in LEARNER_KEY.split("/"):
        stats = stats.get(part, {}) if isinstance(stats, dict) else {}
    return {KL: float(stats.get(KL, np.nan)), ENTROPY: float(stats.get(ENTROPY, np.nan))}


def run_one(args, pair: str, meta_lr: float, seed: int) -> list[dict]:
    """One AltruismPPO run until ``--env-steps``; its curve (env and learner metrics)."""
    # at 0 the meta step is off and its lr unused; the config still wants a valid one
    run_args = argparse.Namespace(**{**vars(args), "meta_lr": meta_lr or DEFAULT_META_LR})
    regime = "gradient" if meta_lr > 0 else "fixed_0.5"
    if meta_lr > 0 and not args.no_obs:
        regime += OBS_SUFFIX
    config = base_config(run_args, pair, regime, seed, ppo=ABLATION_V1_PPO, env_runners=0)
    algorithm = config.build_algo()
    curve = []
    try:
        while not curve or curve[-1]["env_steps"] < args.env_steps:
            result = algorithm.train()
            curve.append({**record_of(result), **learner_record(result)})
    finally:
        algorithm.stop()
    return curve


def summarise(curve: list[dict]) -> dict:
    """A run's alpha movement and PPO health (see the module docstring)."""
    alphas = np.array([INITIAL_ALPHA] * len(curve[0]["alpha"]), ndmin=2)
    alphas = np.concatenate([alphas, np.array([p["alpha"] for p in curve])])
    low, high = DEFAULT_ALPHA_BOUNDS
    final = alphas[-1]
    out = level(curve)
    out.update(
        alpha_mean=float(final.mean()),
        alpha_spread=float(final.std()),
        alpha_distance=float(np.abs(final - INITIAL_ALPHA).mean()),
        alpha_path=float(np.abs(np.diff(alphas, axis=0)).sum(axis=0).mean()),
        at_bounds=float(np.mean((final <= low + 1e-6) | (final >= high - 1e-6))),
        kl_mean=float(np.nanmean([p[KL] for p in curve])),
        kl_max=float(np.nanmax([p[KL] for p in curve])),
        entropy_end=float(np.nanmean([p[ENTROPY] for p in curve[-FINAL_ITERATIONS:]])),
    )
    return out


def table(runs: list[dict]) -> list[dict]:
    rows = []
    for pair, meta_lr in sorted({(r["pair"], r["meta_lr"]) for r in runs}):
        summaries = [r["summary"] for r in runs if (r["pair"], r["meta_lr"]) == (pair, meta_lr)]
        row = {"pair": pair, "meta_lr": meta_lr, "seeds": len(summaries)}
        for key, _ in COLUMNS:
            row[key] = mean_and_ci([s[key] for s in summaries])
        row["env_steps"] = float(np.mean([s["env_steps"] for s in summaries]))
        rows.append(row)
    return rows


def _cell(mean: float, half: float) -> str:
    return f"{mean:.3f} ± " + ("n/a" if half != half else f"{half:.3f}")


def plot(runs: list[dict], path: Path) -> None:
    """Top row: every robot's alpha per step size (first seed). Bottom: congruence curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    thousands = FuncFormatter(lambda x, _: f"{x / 1000:g}k")

    learning_rates = sorted({r["meta_lr"] for r in runs})
    first_seed = min(r["seed"] for r in runs)
    figure, axes = plt.subplots(
        2, len(learning_rates), figsize=(3.6 * len(learning_rates), 6.4), squeeze=False
    )
    for column, meta_lr in enumerate(learning_rates):
        ax = axes[0, column]
        for run in (r for r in runs if r["meta_lr"] == meta_lr and r["seed"] == first_seed):
            steps = [0] + [p["env_steps"] for p in run["curve"]]
            alphas = np.array(
                [[INITIAL_ALPHA] * len(run["curve"][0]["alpha"])]
                + [p["alpha"] for p in run["curve"]]
            )
            for robot in range(alphas.shape[1]):
                ax.plot(steps, alphas[:, robot], color=plt.cm.tab20(robot % 20), linewidth=0.9)
        ax.set_ylim(*DEFAULT_ALPHA_BOUNDS)
        ax.xaxis.set_major_formatter(thousands)
        ax.set_title(
            f"meta_lr {meta_lr:g}" + (" (no meta step)" if meta_lr == 0 else ""), fontsize=9
        )
        ax.set_xlabel("world steps")
        ax.set_ylabel(f"alpha per robot (seed {first_seed})")
        ax = axes[1, column]
        for run in (r for r in runs if r["meta_lr"] == meta_lr):
            ax.plot(
                [p["env_steps"] for p in run["curve"]],
                [p[CONGRUENCE] for p in run["curve"]],
                linewidth=1,
                label=f"seed {run['seed']}",
            )
        ax.set_ylim(0.4, 1.0)
        ax.xaxis.set_major_formatter(thousands)
        ax.set_xlabel("world steps")
        ax.set_ylabel("congruence")
        ax.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def write_summary(out_dir: Path, runs_dir: Path) -> dict:
    runs = [json.loads(p.read_text()) for p in sorted(runs_dir.glob("*.json"))]
    for run in runs:
        run["summary"] = summarise(run["curve"])
    result = {
        "benchmark": "meta_lr_sweep",
        "python": platform.python_version(),
        "runs": runs,
        "table": table(runs),
    }
    (out_dir / "meta_lr_sweep.json").write_text(json.dumps(result, indent=1))
    (out_dir / "meta_lr_sweep.md").write_text(markdown(runs, result["table"]))
    if runs:
        plot(runs, out_dir / "meta_lr_sweep.png")
    return result


def markdown(runs: list[dict], rows: list[dict]) -> str:
    settings = runs[0]["settings"] if runs else {}
    lines = [
        "# The meta step's size (benchmarks/meta_lr_sweep.py)",
        "",
        f"Command: `{settings.get('command', '')}`",
        "",
        f"Runs finished: {len(runs)} (seeds {sorted({r['seed'] for r in runs})}), "
        f"{sum(r['seconds'] for r in runs) / 3600:.2f} h of wall-clock time in all. "
        f"Regime: {settings.get('regime', '')}; meta_lr 0 = no meta step (alpha fixed at "
        f"{INITIAL_ALPHA}). Means ± 95% confidence half-widths over seeds (n = seeds). "
        "Alpha spread: std across robots at the end; moved: mean |final - start| per robot; "
        "path: mean sum of |change| per robot; at bounds: share of robots pinned at "
        f"{DEFAULT_ALPHA_BOUNDS}. The other columns: the mean of the last "
        f"{FINAL_ITERATIONS} iterations (KL: over all iterations).",
        "",
        "![alpha and congruence per step size](meta_lr_sweep.png)",
        "",
    ]
    header = ["pair", "meta_lr", "n", "world steps"] + [name for _, name in COLUMNS]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row["pair"], f"{row['meta_lr']:g}", str(row["seeds"]), f"{row['env_steps']:.0f}"]
        cells += [_cell(*row[key]) for key, _ in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", default="line_to_U")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--meta-lrs", nargs="+", type=float, default=list(DEFAULT_META_LRS))
    parser.add_argument("--no-obs", action="store_true", help="alpha not in the observation")
    parser.add_argument("--env-steps", type=int, default=100_000, help="world steps per run")
    parser.add_argument("--num-worlds", type=int, default=8, help="worlds per EnvRunner")
    parser.add_argument(
        "--out-dir", type=Path, default=Path(__file__).parent / "results" / "meta_lr_sweep"
    )
    args = parser.parse_args(argv)
    if any(lr < 0 for lr in args.meta_lrs):
        parser.error(f"--meta-lrs must be >= 0, got {args.meta_lrs}")
    args.max_steps = None  # base_config's remaining setting: the pair's own step limit
    torch.set_num_threads(1)  # the learner and the local EnvRunner share this process
    runs_dir = args.out_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    settings = {
        "command": "python benchmarks/meta_lr_sweep.py " + " ".join(argv or sys.argv[1:]),
        "regime": "gradient" if args.no_obs else "gradient+obs",
        "env_steps_per_run": args.env_steps,
        "train_batch_size": ABLATION_V1_PPO["train_batch_size_per_learner"],
        "minibatch_size": ABLATION_V1_PPO["minibatch_size"],
        "num_epochs": ABLATION_V1_PPO["num_epochs"],
        "lr": ABLATION_V1_PPO["lr"],
        "initial_alpha": INITIAL_ALPHA,
        "fcnet_hiddens": ABLATION_V1_PPO["model_config"]["fcnet_hiddens"],
        "num_worlds_per_env_runner": args.num_worlds,
    }
    start = time.perf_counter()
    start_local_ray(num_cpus=2)
    try:
        for seed in args.seeds:  # seeds outermost: a partial sweep has whole seeds
            for meta_lr in args.meta_lrs:
                path = runs_dir / f"{args.pair}__lr{meta_lr:g}__seed{seed}.json"
                if path.exists():
                    print(f"meta_lr {meta_lr:g} seed {seed}: finished in an earlier run, skipped")
                    continue
                began = time.perf_counter()
                curve = run_one(args, args.pair, meta_lr, seed)
                run = {
                    "pair": args.pair,
                    "meta_lr": meta_lr,
                    "seed": seed,
                    "seconds": time.perf_counter() - began,
                    "settings": settings,
                    "curve": curve,
                }
                path.write_text(json.dumps(run, indent=1))  # at once: a rerun skips it
                print(f"meta_lr {meta_lr:g} seed {seed}: {run['seconds']:.0f} s, wrote {path}")
                write_summary(args.out_dir, runs_dir)
    finally:
        ray.shutdown()
    result = write_summary(args.out_dir, runs_dir)
    print(f"\n{'pair':>12} {'meta_lr':>8} {'n':>2}" + "".join(f" {n:>15}" for _, n in COLUMNS))
    for row in result["table"]:
        line = f"{row['pair']:>12} {row['meta_lr']:>8g} {row['seeds']:>2}"
        line += "".join(f" {_cell(*row[key]):>15}" for key, _ in COLUMNS)
        print(line)
    print(f"\nthis invocation: {time.perf_counter() - start:.0f} s")
    return result


if __name__ == "__main__":
    main()
