"""Floors: what holding still, random actions, the scripted rules and coin flips reach on each pair.

    python benchmarks/floors.py [--pairs line_to_L ...] [--episodes 20] [--seed 0]
        [--max-steps N] [--out benchmarks/results/floors.json] [--readme README.md]
        [--readme-only]

A learned policy has learned the task only where it beats all of them: ``hold_still``
shows how much of a pair is done before anyone moves, ``random`` what blind motion does,
``scripted`` (leaves first) and ``greedy`` (everyone rolls to its slot) what simple local
rules reach, ``coin_flip`` (greedy, but each module goes with probability p = 0.5, else holds)
what turn-taking by chance reaches, and ``coin_flip_best`` the best p of ``COIN_FLIP_GRID`` on
that pair (named in the JSON and the table). For each pair and policy: mean congruence,
topological congruence, success, conflict rate and reconfiguration time, one value per
distinct episode, with 95% confidence intervals (t distribution): ``--episodes`` seeded
episodes for the policies that draw random numbers, one for the deterministic ones on a
built-in pair (every seed would replay the same episode; its CI is undefined, null in the
JSON). Prints a table and writes JSON; ``--readme README.md`` also rewrites the README's pair
ladder (the block between its markers) from the results, ``--readme-only`` from the JSON
already written. Other benchmarks import :func:`floor_levels` so that every result is drawn
beside the same floors.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import freeform_reconfig
from freeform_reconfig.policies import (
    COIN_FLIP_GRID,
    COIN_FLIP_P,
    DETERMINISTIC_FLOORS,
    best_coin_flip_p,
    floor_policy,
)
from rllib_altruism.studies.evaluation import (  # the project's one 95% CI and episode loop
    mean_and_ci,
    run_episode,
)
from rllib_altruism.studies.marked_blocks import MarkedBlockError, rewrite_marked_block

POLICIES = ("hold_still", "random", "scripted", "greedy", "coin_flip", "coin_flip_best")
METRICS = (
    "congruence",
    "topological_congruence",
    "success",
    "conflict_rate",
    "conflicts_per_attempt",
    "moved_conflict_rate",
    "reconfiguration_time",
)
# The README's pair ladder: the block between these markers is written by --readme.
README_BEGIN = "<!-- floors table: written by benchmarks/floors.py --readme -->"
README_END = "<!-- end of floors table -->"
LADDER_COLUMNS = (
    ("hold_still", "hold still"),
    ("random", "random"),
    ("scripted", "scripted"),
    ("greedy", "greedy"),
    ("coin_flip", "coin flip 0.5"),
    ("coin_flip_best", "best coin flip"),
)
# Episodes long enough for the farthest module of the pair to arrive, and not much longer
# (shared with the learning benchmarks, so floors and curves see the same episodes).
MAX_STEPS = {"line_to_hook": 30, "line_to_arch": 40, "line_to_L": 120, "line_to_T": 120}
DEFAULT_MAX_STEPS = 200


def max_steps_of(pair: str) -> int:
    return MAX_STEPS.get(pair, DEFAULT_MAX_STEPS)


def distinct_episodes(pair: str, policy_name: str, episodes: int) -> int:
    """How many of ``episodes`` seeded episodes differ: one for a deterministic floor on a
    built-in pair (random pairs differ by seed)."""
    if policy_name in DETERMINISTIC_FLOORS and pair != freeform_reconfig.RANDOM_PAIR:
        return 1
    return episodes


def episode_metrics(
    pair: str, policy_name: str, episodes: int, seed: int, max_steps: int, p: float = COIN_FLIP_P
):
    """The episode metrics of one floor policy (``p``: the coin flip's), one per distinct
    episode of ``episodes``, seeds seed, seed+1..."""
    env = freeform_reconfig.parallel_env(pair=pair, max_steps=max_steps)
    policy = floor_policy(policy_name, seed, p=p)
    count = distinct_episodes(pair, policy_name, episodes)
    return [run_episode(env, policy, seed + episode) for episode in range(count)]


def _level(runs: list[dict]) -> dict:
    """Each metric's mean and 95% CI half-width (None for one episode), and the episodes."""
    level = {"episodes": len(runs)}
    for key in METRICS:
        mean, half_width = mean_and_ci([run[key] for run in runs])
        level[key] = mean
        level[f"{key}_ci95"] = None if math.isnan(half_width) else half_width
    return level


def floor_levels(pair: str, max_steps: int, seed: int, episodes: int = 20) -> dict:
    """Per floor policy: each metric's mean and 95% CI half-width over its distinct episodes,
    and their number; the coin flips also name their ``p``, the best one the congruence of
    every p of the grid."""
    levels = {
        name: _level(episode_metrics(pair, name, episodes, seed, max_steps))
        for name in POLICIES
        if not name.startswith("coin_flip")
    }
    coin_flips = {
        p: _level(episode_metrics(pair, "coin_flip", episodes, seed, max_steps, p))
        for p in sorted({*COIN_FLIP_GRID, COIN_FLIP_P})
    }
    levels["coin_flip"] = {"p": COIN_FLIP_P, **coin_flips[COIN_FLIP_P]}
    best = best_coin_flip_p(
        {p: (coin_flips[p]["congruence"], coin_flips[p]["success"]) for p in COIN_FLIP_GRID}
    )
    levels["coin_flip_best"] = {
        "p": best,
        **coin_flips[best],
        "congruence_by_p": {str(p): coin_flips[p]["congruence"] for p in COIN_FLIP_GRID},
    }
    return levels


def _plus_minus(level: dict, key: str) -> str:
    half_width = level[f"{key}_ci95"]
    return f"{level[key]:>7.3f}±" + ("-" if half_width is None else f"{half_width:.3f}").ljust(6)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs="+", default=list(freeform_reconfig.PAIRS))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=None, help="default: per pair")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "floors.json"
    )
    parser.add_argument(
        "--readme",
        type=Path,
        default=None,
        help="also rewrite this file's floors table (between its markers) from the results",
    )
    parser.add_argument(
        "--readme-only",
        action="store_true",
        help="rewrite --readme from the existing --out file, measuring nothing",
    )
    args = parser.parse_args(argv)
    if args.readme_only:
        if args.readme is None:
            parser.error("--readme-only needs --readme FILE")
        write_readme_table(args.readme, json.loads(args.out.read_text()))
        print(f"rewrote the floors table of {args.readme} from {args.out}")
        return json.loads(args.out.read_text())
    start = time.perf_counter()
    result = {
        "benchmark": "floors",
        "python": platform.python_version(),
        "settings": {
            "episodes": args.episodes,
            "seed": args.seed,
            "coin_flip_p": COIN_FLIP_P,
            "coin_flip_grid": list(COIN_FLIP_GRID),
        },
        "pairs": {},
    }
    header = f"{'pair':>15} {'policy':>20} {'n':>3} {'congruence':>14} {'success':>8}"
    print(header + f" {'conflicts':>14} {'time':>6}")
    for pair in args.pairs:
        max_steps = args.max_steps or max_steps_of(pair)
        levels = floor_levels(pair, max_steps, args.seed, args.episodes)
        result["pairs"][pair] = {"max_steps": max_steps, "floors": levels}
        for name, level in levels.items():
            label = f"{name} p={level['p']:g}" if "p" in level else name
            print(
                f"{pair:>15} {label:>20} {level['episodes']:>3} "
                f"{_plus_minus(level, 'congruence')} "
                f"{level['success']:>8.2f} "
                f"{_plus_minus(level, 'conflict_rate')} "
                f"{level['reconfiguration_time']:>6.0f}"
            )
    result["seconds"] = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out} ({result['seconds']:.0f} s)")
    if args.readme is not None:
        write_readme_table(args.readme, result)
        print(f"rewrote the floors table of {args.readme}")
    return result


PLANNER_RESULTS = Path(__file__).parent / "results" / "planner.json"


def ladder_table(result: dict, planner: dict | None = None) -> str:
    """The pair ladder in Markdown: per pair, each floor's mean congruence (success share in
    brackets where any episode succeeded), from a floors result alone; with a planner result
    (``benchmarks/planner.py``'s JSON) also the planner, a reference that sees the whole
    state, and the rolling-path lower bound on time."""
    names = [label for _, label in LADDER_COLUMNS]
    references = ["planner (time)", "time bound"] if planner else []
    sources = "`benchmarks/results/floors.json`" + (
        ", `benchmarks/results/planner.json`" if planner else ""
    )
    lines = [
        f"Mean congruence of each floor (success share in brackets where not 0; "
        f"{result['settings']['episodes']} episodes for the floors that draw random numbers, "
        f"one for the deterministic ones; {sources}):",
        "",
        "| pair | steps | " + " | ".join(names + references) + " |",
        "|---|---:|" + "---:|" * len(names + references),
    ]
    for pair, entry in result["pairs"].items():
        cells = []
        for name, _ in LADDER_COLUMNS:
            level = entry["floors"][name]
            cell = f"{level['congruence']:.2f}"
            if level["success"] > 0:
                cell += f" ({level['success']:.0%})"
            if name == "coin_flip_best":
                cell += f" p={level['p']:g}"
            cells.append(cell)
        if planner:
            run = planner["pairs"].get(pair)
            if run is None:
                cells += ["-", "-"]
            else:
                time_cell = f"{run['time']}" if run["success"] else "stalls"
                # a slot no rolling path reaches has no finite bound (None): "none"
                bound = "none" if run["bound"] is None else f"{run['bound']}"
                cells += [f"{run['congruence']:.2f} ({time_cell})", bound]
        lines.append(f"| `{pair}` | {entry['max_steps']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def planner_results() -> dict | None:
    """The committed planner run, if there is one (the ladder's reference columns)."""
    return json.loads(PLANNER_RESULTS.read_text()) if PLANNER_RESULTS.exists() else None


def write_readme_table(path: Path, result: dict) -> None:
    """Replace the block between README_BEGIN and README_END of ``path`` by the ladder."""
    try:
        rewrite_marked_block(
            path, README_BEGIN, README_END, ladder_table(result, planner_results())
        )
    except MarkedBlockError as error:
        raise SystemExit(str(error)) from None


if __name__ == "__main__":
    main()
