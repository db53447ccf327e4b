"""How much does altruism's mix change what PPO learns from? Measured on the comparison's
trained AltruismPPO policies.

    python benchmarks/advantage_mixing.py [--comparison tuned_examples/comparison.yaml]
        [--rows AltruismPPO AltruismPPO.alpha_observed AltruismPPO.fixed_alpha]
        [--batches 2] [--out benchmarks/results/advantage_mixing.json] [--replot]

AltruismPPO's policy update differs from IPPO's in one place: the advantage, ``A_i +
alpha_i * A_MF`` (paper eq. (3); `rllib_altruism.mixing`) where IPPO has ``A_i``. If the mix
barely changes the direction in which the update moves the policy, altruism has no leverage
on what is learned, whatever alpha is. Each finished trial of the given rows (the comparison's
``trials/<row>/seed_<k>.json``) is restored from its checkpoint (Tune's folders are not
committed: the run needs the machine that trained it), plays ``--batches`` iterations of the
comparison's sampling, and on each train batch, before the update (the trained weights), over
the rows whose robot acted:

* ``corr_own_neighbour``: the Pearson correlation of the raw own advantage ``A_i`` with the
  raw mean-field advantage ``A_MF``;
* ``neighbour_share``: std(alpha_i * A_MF) / std(A_i), the size of the altruistic term beside
  the own one;
* ``corr_own_mixed``: the correlation of ``A_i`` with the mix the update uses;
* ``sign_agreement``: the share of rows where the mix has the sign of ``A_i`` (where it does
  not, the update pushes the row's action the other way);
* ``cos_own_mixed``, ``cos_own_global``, ``cos_mixed_global``: cosines between the policy
  gradients ``grad mean(A * log pi(a|s))`` over the policy's parameters with, as ``A``, the
  standardised own advantage, the standardised mix (PPO's advantage) and the standardised
  global advantage ``A_G`` (eq. (4), the team's objective the meta step optimises alpha for).
  ``cos_mixed_global - cos_own_global`` is how much closer to the team's direction altruism
  turns the update.

Prints a table (mean and 95% t interval over seeds per row; a seed is one unit) and writes
JSON with every batch's figures, the trial and its checkpoint, and a PNG beside it (the three
gradient cosines per row); ``--replot`` redraws the PNG from the JSON alone.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing

import rllib_altruism  # noqa: F401  (registers the env and the algorithms)
from rllib_altruism.connectors.columns import (
    ACTED,
    GLOBAL_ADVANTAGES,
    NEIGHBOUR_ADVANTAGES,
    OWN_ADVANTAGES,
    ROBOT_INDEX,
)
from rllib_altruism.mixing import standardise
from rllib_altruism.studies.comparison.runner import results_folder, trial_path
from rllib_altruism.studies.comparison.spec import load_comparison_file
from rllib_altruism.studies.evaluation import mean_and_ci
from rllib_altruism.studies.launch import start_local_ray

REPO = Path(__file__).resolve().parent.parent
DEFAULT_COMPARISON = REPO / "tuned_examples" / "comparison.yaml"
DEFAULT_ROWS = ("AltruismPPO", "AltruismPPO.alpha_observed", "AltruismPPO.fixed_alpha")
FIGURES = (
    "corr_own_neighbour",
    "neighbour_share",
    "corr_own_mixed",
    "sign_agreement",
    "cos_own_mixed",
    "cos_own_global",
    "cos_mixed_global",
    "cos_gain_toward_global",
)


def cosine(a: list, b: list) -> float:
    """Cosine between two gradients given as lists of per-parameter tensors (None: zero)."""
    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    dot = sum(float((x * y).sum()) for x, y in pairs)
    norm_a = np.sqrt(sum(float((x * x).sum()) for x in a if x is not None))
    norm_b = np.sqrt(sum(float((y * y).sum()) for y in b if y is not None))
    return dot / (norm_a * norm_b) if norm_a > 0 and norm_b > 0 else float("nan")


def mixing_figures(module, batch: dict) -> dict:
    """The module docstring's figures for one RLModule's train batch (tensors)."""
    acted = batch[ACTED].bool() & batch[Columns.LOSS_MASK].bool()
    own = batch[OWN_ADVANTAGES][acted].double().numpy()
    neighbour = batch[NEIGHBOUR_ADVANTAGES][acted].double().numpy()
    alpha = np.asarray(module.get_alpha(), dtype=np.float64)
    robots = batch[ROBOT_INDEX][acted].long().numpy()
    mixed = own + alpha[robots] * neighbour  # the mix before PPO's standardisation

    parameters = [p for p in module.parameters() if p.requires_grad]
    log_probs = module.action_log_probs(batch)[acted]

    def gradient(advantages) -> list:
        weights = torch.as_tensor(advantages, dtype=log_probs.dtype)
        objective = (weights * log_probs).mean()
        return list(
            torch.autograd.grad(objective, parameters, retain_graph=True, allow_unused=True)
        )

    own_gradient = gradient(standardise(own))
    mixed_gradient = gradient(batch[Postprocessing.ADVANTAGES][acted].detach().numpy())
    global_gradient = gradient(batch[GLOBAL_ADVANTAGES][acted].detach().numpy())
    figures = {
        "acted_rows": int(acted.sum()),
        "alpha_mean": float(alpha.mean()),
        "alpha_std": float(alpha.std()),
        "corr_own_neighbour": float(np.corrcoef(own, neighbour)[0, 1]),
        "neighbour_share": float(np.std(alpha[robots] * neighbour) / np.std(own)),
        "corr_own_mixed": float(np.corrcoef(own, mixed)[0, 1]),
        "sign_agreement": float(np.mean(np.sign(own) == np.sign(mixed))),
        "cos_own_mixed": cosine(own_gradient, mixed_gradient),
        "cos_own_global": cosine(own_gradient, global_gradient),
        "cos_mixed_global": cosine(mixed_gradient, global_gradient),
    }
    figures["cos_gain_toward_global"] = figures["cos_mixed_global"] - figures["cos_own_global"]
    return figures


def measure_trial(checkpoint: str, batches: int) -> list[dict]:
    """Restore the trial, play ``batches`` iterations; the figures of each train batch,
    taken before its update."""
    algorithm = Algorithm.from_checkpoint(checkpoint)
    seen: list[dict] = []

    def install(learner):
        reported = learner.on_train_batch

        def on_train_batch(self, batch):
            for module_id, module_batch in batch.policy_batches.items():
                module = self.module[module_id].unwrapped()
                if hasattr(module, "get_alpha"):
                    seen.append(mixing_figures(module, module_batch))
            return reported(batch)

        learner.on_train_batch = types.MethodType(on_train_batch, learner)

    try:
        if algorithm.config.num_learners:
            raise SystemExit(f"{checkpoint}: a remote learner; this script reads a local one")
        algorithm.learner_group.foreach_learner(install)
        for _ in range(batches):
            algorithm.train()
    finally:
        algorithm.stop()
    return seen


def trials_of(comparison_file: Path, rows: list[str]) -> list[tuple[str, int, str]]:
    """(row, seed, checkpoint) of every finished trial of ``rows``, in the file's order."""
    comparison = load_comparison_file(comparison_file)
    unknown = sorted(set(rows) - {trial.label for trial in comparison.trials})
    if unknown:
        labels = sorted({trial.label for trial in comparison.trials})
        raise SystemExit(f"{comparison_file}: no row {unknown}; its rows are {labels}")
    folder = results_folder(comparison)
    found = []
    for trial in comparison.trials:
        path = trial_path(folder, trial)
        if trial.label in rows and path.is_file():
            found.append((trial.label, trial.seed, json.loads(path.read_text())["checkpoint"]))
    return found


def summary(runs: list[dict], rows: list[str]) -> list[dict]:
    """Per row: each figure's mean and 95% t interval over seeds (a seed's value is the mean
    over its batches)."""
    table = []
    for row in rows:
        seeds = [run for run in runs if run["row"] == row]
        if not seeds:
            continue
        entry = {"row": row, "seeds": len(seeds)}
        for figure in FIGURES:
            per_seed = [np.mean([b[figure] for b in run["batches"]]) for run in seeds]
            entry[figure] = mean_and_ci(per_seed)
        table.append(entry)
    return table


PLOTTED = (
    ("cos_own_mixed", "own vs mix"),
    ("cos_own_global", "own vs global"),
    ("cos_mixed_global", "mix vs global"),
)


def plot(result: dict, path: Path) -> None:
    """Bars: each row's gradient cosines, mean and 95% interval over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = result["table"]
    width = 0.8 / len(PLOTTED)
    figure, axes = plt.subplots(figsize=(7, 3.6))
    for k, (figure_key, label) in enumerate(PLOTTED):
        means = [row[figure_key][0] for row in table]
        halves = [row[figure_key][1] for row in table]
        positions = [i + (k - (len(PLOTTED) - 1) / 2) * width for i in range(len(table))]
        axes.bar(positions, means, width, yerr=halves, capsize=3, label=label)
    axes.set_xticks(range(len(table)))
    axes.set_xticklabels([f"{row['row']}\n({row['seeds']} seeds)" for row in table], fontsize=8)
    axes.set_ylim(0, 1.05)
    axes.set_ylabel("cosine of the policy gradients")
    axes.set_title("the update with the own advantage, the mix, the global advantage", fontsize=9)
    axes.legend(fontsize=8, loc="upper right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--comparison", type=Path, default=DEFAULT_COMPARISON)
    parser.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS))
    parser.add_argument("--batches", type=int, default=2, help="train batches per trial")
    parser.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "results" / "advantage_mixing.json"
    )
    parser.add_argument("--replot", action="store_true", help="redraw the PNG from --out")
    args = parser.parse_args(argv)
    if args.replot:
        result = json.loads(args.out.read_text())
        plot(result, args.out.with_suffix(".png"))
        print(f"wrote {args.out.with_suffix('.png')}")
        return result
    if args.batches < 1:
        parser.error(f"--batches must be >= 1, got {args.batches}")
    trials = trials_of(args.comparison, args.rows)
    if not trials:
        raise SystemExit(f"no finished trial of {args.rows} in {args.comparison}'s results")
    torch.set_num_threads(1)
    start = time.perf_counter()
    start_local_ray(num_cpus=2)
    runs = []
    for row, seed, checkpoint in trials:
        if not Path(checkpoint).is_dir():
            print(f"{row} seed {seed}: no checkpoint at {checkpoint} (another machine?), skipped")
            continue
        batches = measure_trial(checkpoint, args.batches)
        runs.append({"row": row, "seed": seed, "checkpoint": checkpoint, "batches": batches})
        print(f"{row} seed {seed}: {len(batches)} batches", flush=True)
    table = summary(runs, args.rows)
    print(f"\n{'row':>28} {'n':>2} " + " ".join(f"{f:>22}" for f in FIGURES))
    for entry in table:
        cells = " ".join(f"{m:+.3f} ± {h:.3f}".rjust(22) for m, h in (entry[f] for f in FIGURES))
        print(f"{entry['row']:>28} {entry['seeds']:>2} {cells}")
    result = {
        "benchmark": "advantage_mixing",
        "python": platform.python_version(),
        "command": "python benchmarks/advantage_mixing.py " + " ".join(argv or sys.argv[1:]),
        "comparison": str(args.comparison.resolve().relative_to(REPO)),
        "batches_per_trial": args.batches,
        "seconds": time.perf_counter() - start,
        "trials_missing_checkpoints": len(trials) - len(runs),
        "table": table,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    plot(result, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png').name}")
    return result


if __name__ == "__main__":
    main()
