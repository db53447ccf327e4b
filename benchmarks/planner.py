"""The planner beside the lower bound on time: what a centralised reference reaches per pair.

    python benchmarks/planner.py [--pairs line_to_L ...] [--sizes 12 24 48] [--seeds 20]
        [--only-seeds 3 5 ...] [--max-steps N] [--out benchmarks/results/planner.json]

For every library pair (one episode: the world and the planner are deterministic) and for
``--seeds`` random pairs of each size in ``--sizes``: success (the target shape with its
bonds), congruence, conflicts per kind, reconfiguration time, the step limit, the rolling-path
lower bound on time (:mod:`freeform_reconfig.bounds`) and the ratio of time to bound, and the
planner's own computing time per episode: its rehearsals (the episode played in copies of the
env with each of its settings until one completes the pair, env steps included) and the
replay, and apart from that the one pass of the settings it replayed. The step limit is 2000
up to 24 modules and grows with the swarm beyond (`step_limit`). An episode the planner cannot
finish stops as soon as nothing moves and nothing can start (the world then stands still to
the step limit), and
its row says why (``stall``) and the class of that failure (``failure``): an enclosed slot, an
unreachable part, a deadlock (every module still to move holds the structure together or
covers the slots the others need), a conflict, or the step limit; and how far it got (the
share of modules on their slots). Prints a table and writes JSON; ``--partial`` marks a run
cut short.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

import freeform_reconfig
from freeform_reconfig.bounds import infeasibility, time_lower_bound
from freeform_reconfig.planner import CONFLICT, REHEARSED_SETTINGS, STALL_CLASSES, PlannerPolicy

STEP_LIMIT = "step limit"

# Above most of the planner's successful times (library pairs under 170 steps, random pairs
# of 12 modules under 480, of 24 up to 1410): most episodes that fail have stalled (nothing
# moves and nothing can start) long before; the table says when the limit did stop one. It
# grows with the swarm beyond 24 modules: at 48, with 2000 steps, 3 of the 20 episodes were
# stopped by the limit and the successes took up to 1909 steps (the run of commit 23d03f1).
MAX_STEPS = 2000
STEP_LIMIT_SIZE = 24  # modules up to which MAX_STEPS is the limit; beyond, it grows with N


def step_limit(num_modules: int, override: int | None = None) -> int:
    """The episode's step limit: ``override`` if given, else MAX_STEPS times
    ceil(N / STEP_LIMIT_SIZE) (2000 up to 24 modules, 4000 at 48)."""
    if override is not None:
        return override
    return MAX_STEPS * max(1, -(-num_modules // STEP_LIMIT_SIZE))


SIZES = (12, 24, 48)
SEEDS = 20
# A planner worth its name finishes a library pair within 3x the bound: the table marks it
TARGET_RATIO = 3.0


def run_episode(env, seed: int) -> dict:
    """One planner episode; its metrics, the bound, the planner's time and stall reason."""
    policy = PlannerPolicy(env)
    observations, _ = env.reset(seed=seed)
    bound = time_lower_bound(env)
    # a proof that no plan at all succeeds from the reset (done modules wall something in)
    proof = infeasibility(env)
    # who started each new done piece: a mover the planner sent to that slot, or the env
    # settling a module the planner had not sent there (one that lay near a free slot)
    started = {"planner": 0, "settling": 0}
    pieces = done_pieces(env)
    done_at_reset, pieces_at_reset = int(env.done_mask.sum()), pieces
    in_flight = []  # movers per step: how much the planner moves at once
    while env.agents:
        before = env.done_mask.copy()
        sent = {m: move.goal_slot for m, move in policy.movers.items()}
        actions = policy(observations)
        in_flight.append(len(policy.movers))
        observations, *_ = env.step(actions)
        if (env.done_mask != before).any():
            now = done_pieces(env)
            if now > pieces:
                for module in np.flatnonzero(env.done_mask & ~before):
                    planned = sent.get(int(module)) == int(env._assignment[module])
                    started["planner" if planned else "settling"] += 1
            pieces = now
        if policy.stalled:
            break
    metrics = env.episode_metrics()
    success = bool(metrics["success"])
    # where it stopped, the same proof: a state the planner's own moves made hopeless
    end_proof = None if success else infeasibility(env)
    time_taken = int(env.steps)
    stall = None if success else (policy.stall_reason or STEP_LIMIT)
    if success:
        failure = None
    elif metrics["collision_count"] or metrics["break_count"]:
        failure = CONFLICT  # a conflict with consequences (a stopped or split structure)
    else:
        failure = STALL_CLASSES.get(stall, STEP_LIMIT)
    return {
        "seed": seed,
        "num_modules": env.num_modules,
        "success": success,
        "congruence": metrics["congruence"],
        "topological_congruence": metrics["topological_congruence"],
        "collisions": int(metrics["collision_count"]),
        "loops": int(metrics["loop_count"]),
        "breaks": int(metrics["break_count"]),
        "conflict_rate": metrics["conflict_rate"],
        "time": time_taken if success else None,
        "steps_run": time_taken,
        "max_steps": env.max_steps,
        "bound": bound.steps,
        "euclidean_bound": bound.euclidean_steps,
        "ratio": time_taken / bound.steps if success and bound.steps else None,
        "planning_seconds": policy.planning_seconds,
        # the planning of the replayed settings' one pass alone (no env steps, no other
        # rehearsal): what planning the episode would cost without rehearsals, had the
        # first settings been these
        "one_pass_seconds": policy.one_pass_seconds
        if policy.one_pass_seconds is not None
        else policy.planning_seconds,
        # settings the planner played the episode through in a copy of the env before
        # acting (it replays the first that completes the pair), and the one it played
        "rehearsals": len(policy.rehearsal_outcomes),
        "settings": REHEARSED_SETTINGS.index(policy.settings)
        if policy.settings in REHEARSED_SETTINGS
        else None,
        "mean_movers": float(np.mean(in_flight)) if in_flight else 0.0,
        "max_movers": int(max(in_flight, default=0)),
        "moves": policy.moves_started,
        "parking_moves": policy.parking_moves,
        "joint_moves": policy.joint_moves,
        "bridge_moves": policy.bridge_moves,
        "aborted": policy.aborted,
        # rolls the shield held back (the step played first in a copy of the world would
        # have had a collision or a break): what the schedules missed
        "shielded": policy.shielded,
        "stall": stall,
        # what stopped it, one of: enclosed slot, unreachable part, deadlock, conflict,
        # step limit (see freeform_reconfig.planner.STALL_CLASSES)
        "failure": failure,
        # share of the modules on their slots when it stopped (how far a failure got)
        "done_share": float(np.mean(env.done_mask)),
        # pieces the done modules form by their own bonds when it stopped: done modules never
        # move again, so pieces can only be joined by filling the slots between them, and a
        # deadlock with several pieces is the modules still to move left as their only link
        "done_pieces": done_pieces(env),
        # done at reset (placed on their slots by the target's placement) and their pieces
        "done_at_reset": done_at_reset,
        "done_pieces_at_reset": pieces_at_reset,
        # steps in which the done modules came to stand in more pieces, by whose arrival:
        # the planner's mover to the slot it was sent to, or the env settling another module
        "pieces_started_by_planner": started["planner"],
        "pieces_started_by_settling": started["settling"],
        # why no plan can succeed from the reset (None: no proof, which does not prove it
        # feasible); see freeform_reconfig.bounds.infeasibility
        "infeasible_at_reset": proof.reason if proof else None,
        # the same proof on the state a failure stopped in
        "infeasible_at_end": end_proof.reason if end_proof else None,
    }


def done_pieces(env) -> int:
    """Connected pieces of the done modules' own bond graph (0 when none is done)."""
    done = np.flatnonzero(env.done_mask)
    if not len(done):
        return 0
    count, _ = connected_components(env.world.adjacency[np.ix_(done, done)], directed=False)
    return int(count)


def summarise(runs: list[dict]) -> dict:
    successes = [r for r in runs if r["success"]]
    ratios = [r["ratio"] for r in successes if r["ratio"] is not None]
    stalls: dict[str, int] = {}
    failures: dict[str, int] = {}
    for r in runs:
        if r["stall"]:
            stalls[r["stall"]] = stalls.get(r["stall"], 0) + 1
        if r["failure"]:
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    feasible = [r for r in runs if not r["infeasible_at_reset"]]
    return {
        "episodes": len(runs),
        "success": float(np.mean([r["success"] for r in runs])),
        # the issue's target is judged on these: the pairs not proven infeasible at reset
        "proven_infeasible": len(runs) - len(feasible),
        "not_proven_infeasible": len(feasible),
        "successes_not_proven_infeasible": int(sum(r["success"] for r in feasible)),
        "success_not_proven_infeasible": (
            float(np.mean([r["success"] for r in feasible])) if feasible else None
        ),
        # failures of pairs feasible as far as we know that stopped in a state proven
        # hopeless: the planner's own moves (or the settling they caused) walled it in
        "failures_ending_proven_infeasible": int(
            sum(1 for r in feasible if not r["success"] and r["infeasible_at_end"])
        ),
        "congruence": float(np.mean([r["congruence"] for r in runs])),
        "collisions": int(sum(r["collisions"] for r in runs)),
        "loops": int(sum(r["loops"] for r in runs)),
        "breaks": int(sum(r["breaks"] for r in runs)),
        "shielded": int(sum(r["shielded"] for r in runs)),
        "mean_time": float(np.mean([r["time"] for r in successes])) if successes else None,
        "max_time": int(max(r["time"] for r in successes)) if successes else None,
        "mean_done_share": float(np.mean([r["done_share"] for r in runs])),
        "mean_done_at_reset": float(np.mean([r.get("done_at_reset", 0) for r in runs])),
        # episodes whose done modules stood in more than one piece at reset already
        "in_pieces_at_reset": int(sum(1 for r in runs if r.get("done_pieces_at_reset", 0) > 1)),
        # failures whose done modules stood in more than one piece
        "failures_in_pieces": int(
            sum(1 for r in runs if not r["success"] and r["done_pieces"] > 1)
        ),
        # new done pieces started in the failures (see run_episode), by whose arrival
        "failure_pieces_started_by_planner": int(
            sum(r.get("pieces_started_by_planner", 0) for r in runs if not r["success"])
        ),
        "failure_pieces_started_by_settling": int(
            sum(r.get("pieces_started_by_settling", 0) for r in runs if not r["success"])
        ),
        # (over the episodes with a finite bound: None where no path exists at all)
        "mean_bound": float(np.mean([r["bound"] for r in runs if r["bound"] is not None] or [0])),
        "mean_ratio": float(np.mean(ratios)) if ratios else None,
        "max_ratio": float(np.max(ratios)) if ratios else None,
        "mean_planning_seconds": float(np.mean([r["planning_seconds"] for r in runs])),
        "mean_rehearsals": float(np.mean([r.get("rehearsals", 0) for r in runs])),
        "mean_one_pass_seconds": float(
            np.mean([r.get("one_pass_seconds", r["planning_seconds"]) for r in runs])
        ),
        # episodes a setting other than the default completed (after the default failed in
        # its rehearsal)
        "completed_by_later_settings": int(
            sum(1 for r in runs if r["success"] and (r.get("settings") or 0) > 0)
        ),
        "max_planning_seconds": float(np.max([r["planning_seconds"] for r in runs])),
        "stalls": stalls,
        "failures": failures,
    }


def _row(name: str, r: dict) -> str:
    ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
    time_ = str(r["time"]) if r["time"] is not None else "-"
    return (
        f"{name:>16} {int(r['success']):>4} {r['congruence']:>6.3f} {r['collisions']:>5} "
        f"{r['loops']:>5} {r['breaks']:>5} {time_:>5} {r['max_steps']:>5} {_bound(r):>5} "
        f"{ratio:>5} {r['planning_seconds']:>6.2f}  {_why(r)}"
    )


def _bound(r: dict) -> str:
    """The time bound, or "none" where no path exists at all (a slot walled in)."""
    return "none" if r["bound"] is None else str(r["bound"])


def _proofs(r: dict) -> str:
    """The episode's proofs of infeasibility, at reset and where it stopped ("" if none)."""
    at_reset, at_end = r.get("infeasible_at_reset"), r.get("infeasible_at_end")
    if not at_reset and not at_end:
        return ""
    return f"{at_reset or 'no proof'} / {at_end or 'no proof'}"


def _why(r: dict) -> str:
    """The failure's class and, when the planner stalled, its reason."""
    if not r["failure"]:
        return ""
    if r["stall"] and r["stall"] != STEP_LIMIT and r["failure"] != CONFLICT:
        return f"{r['failure']}: {r['stall']}"
    return r["failure"]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs="*", default=list(freeform_reconfig.PAIRS))
    parser.add_argument("--sizes", nargs="*", type=int, default=list(SIZES))
    parser.add_argument("--seeds", type=int, default=SEEDS)
    parser.add_argument(
        "--only-seeds",
        nargs="*",
        type=int,
        help="run these random seeds only (to study failures one by one; marks the run partial)",
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help=f"one step limit for every episode (default: {MAX_STEPS}, growing with N beyond "
        f"{STEP_LIMIT_SIZE} modules)",
    )
    parser.add_argument("--partial", action="store_true", help="mark the result as partial")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "planner.json"
    )
    args = parser.parse_args(argv)
    began = time.perf_counter()
    # a run on fewer pairs, sizes or seeds than the benchmark's is partial, whatever it is told
    whole = (
        list(args.pairs) == list(freeform_reconfig.PAIRS)
        and list(args.sizes) == list(SIZES)
        and args.seeds == SEEDS
        and args.only_seeds is None
    )
    result = {
        "benchmark": "planner",
        "partial": args.partial or not whole,
        "python": platform.python_version(),
        "settings": {
            "max_steps": step_limit(12, args.max_steps),  # the library pairs' (12 modules)
            "max_steps_by_size": {str(n): step_limit(n, args.max_steps) for n in args.sizes},
            "seeds": args.seeds,
            "sizes": args.sizes,
        },
        "pairs": {},
        "random": {},
    }
    header = (
        f"{'pair':>16} {'succ':>4} {'congr':>6} {'coll':>5} {'loop':>5} {'break':>5} "
        f"{'time':>5} {'limit':>5} {'bound':>5} {'ratio':>5} {'plan s':>6}  why not"
    )
    print(header)
    for pair in args.pairs:
        env = freeform_reconfig.parallel_env(pair=pair, max_steps=result["settings"]["max_steps"])
        run = run_episode(env, seed=0)
        result["pairs"][pair] = run
        print(_row(pair, run))
    if args.pairs:
        library = list(result["pairs"].values())
        result["library_summary"] = summarise(library)
        within = [r for r in library if r["ratio"] is not None and r["ratio"] <= TARGET_RATIO]
        result["library_summary"]["within_3x_bound"] = len(within)
    for size in args.sizes:
        env = freeform_reconfig.parallel_env(
            num_modules=size, pair="random", max_steps=step_limit(size, args.max_steps)
        )
        seeds = range(args.seeds) if args.only_seeds is None else args.only_seeds
        runs = [run_episode(env, seed=seed) for seed in seeds]
        summary = summarise(runs)
        result["random"][str(size)] = {"summary": summary, "episodes": runs}
        ratio = summary["mean_ratio"]
        print(
            f"{'random@' + str(size):>16} {summary['success']:>4.2f} {summary['congruence']:>6.3f} "
            f"{summary['collisions']:>5} {summary['loops']:>5} {summary['breaks']:>5} "
            f"{summary['mean_time'] or 0:>5.0f} {env.max_steps:>5} {summary['mean_bound']:>5.0f} "
            f"{ratio if ratio is not None else 0:>5.2f} {summary['max_planning_seconds']:>6.2f}  "
            f"{summary['failures'] or ''}"
        )
    result["seconds"] = time.perf_counter() - began
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    markdown = args.out.with_suffix(".md")
    markdown.write_text(report(result))
    print(f"wrote {args.out} and {markdown} ({result['seconds']:.0f} s)")
    return result


def _step_limits(settings: dict) -> str:
    """The step limits, as the run used them (runs before the limit grew with N: one)."""
    by_size = settings.get("max_steps_by_size")
    if not by_size or len(set(by_size.values())) == 1 and settings["max_steps"] in by_size.values():
        return str(settings["max_steps"])
    sizes = ", ".join(f"{limit} at {size} modules" for size, limit in by_size.items())
    return f"{settings['max_steps']} on the library pairs; {sizes} on random pairs"


def report(result: dict) -> str:
    """The result as Markdown tables (made from the JSON only, so it can be redone)."""
    lines = [
        "# The planner beside the lower bound on time",
        "",
        f"`python benchmarks/planner.py` ({'PARTIAL run' if result['partial'] else 'full run'},"
        f" {result['seconds']:.0f} s; step limit {_step_limits(result['settings'])}).",
        "",
        "| pair | success | congruence | collisions | loops | breaks | held by the shield | time "
        "| bound | time / bound | movers at once (mean / max) | planning s | why not "
        "| proven infeasible (at reset / at the end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for pair, r in result["pairs"].items():
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        lines.append(
            f"| {pair} | {int(r['success'])} | {r['congruence']:.3f} | {r['collisions']} | "
            f"{r['loops']} | {r['breaks']} | {r['shielded']} | "
            f"{r['time'] if r['time'] is not None else '-'} | "
            f"{_bound(r)} | {ratio} | {r.get('mean_movers', 0):.1f} / {r.get('max_movers', '-')} "
            f"| {r['planning_seconds']:.2f} | {_why(r)} | "
            f"{_proofs(r)} |"
        )
    if result["random"]:
        lines += [
            "",
            "| random pairs | episodes | success | congruence | collisions | loops | breaks "
            "| held by the shield | on slots at the end | time (mean / max) | mean time / bound "
            "| planning s (mean / max) | of which one pass of the replayed settings (mean) "
            "| settings rehearsed (mean) | successes by a later setting "
            "| failures by class (episodes) | failures with the done part in pieces |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for size, entry in result["random"].items():
            m = entry["summary"]
            ratio = f"{m['mean_ratio']:.2f}" if m["mean_ratio"] is not None else "-"
            times = f"{m['mean_time']:.0f} / {m['max_time']}" if m["mean_time"] else "-"
            failures = "; ".join(f"{k}: {v}" for k, v in sorted(m["failures"].items()))
            lines.append(
                f"| {size} modules | {m['episodes']} | {m['success']:.2f} | {m['congruence']:.3f} "
                f"| {m['collisions']} | {m['loops']} | {m['breaks']} | {m['shielded']} "
                f"| {m['mean_done_share']:.2f} | {times} | {ratio} | "
                f"{m['mean_planning_seconds']:.2f} / {m['max_planning_seconds']:.2f} | "
                f"{m.get('mean_one_pass_seconds', m['mean_planning_seconds']):.2f} | "
                f"{m.get('mean_rehearsals', 0):.2f} | {m.get('completed_by_later_settings', '-')} "
                f"| {failures} "
                f"| {m.get('failures_in_pieces', '-')} |"
            )
        lines += [
            "",
            "Feasibility (`freeform_reconfig.bounds.infeasibility`: a proof that no sequence of"
            " actions succeeds, from done modules walling in a slot or a module; no proof does"
            " not prove a pair feasible). The 95% target is judged on the pairs not proven"
            " infeasible at reset:",
            "",
            "| random pairs | episodes | proven infeasible at reset | not proven infeasible "
            "| of these, successes | success on them | failures that stopped in a state "
            "proven infeasible | done at reset (mean) | in pieces at reset (episodes) "
            "| new done pieces in the failures, started by the planner's movers / by the env "
            "settling others |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for size, entry in result["random"].items():
            m = entry["summary"]
            rate = m.get("success_not_proven_infeasible")
            lines.append(
                f"| {size} modules | {m['episodes']} | {m.get('proven_infeasible', '-')} "
                f"| {m.get('not_proven_infeasible', '-')} "
                f"| {m.get('successes_not_proven_infeasible', '-')} "
                f"| {f'{rate:.2f}' if rate is not None else '-'} "
                f"| {m.get('failures_ending_proven_infeasible', '-')} "
                f"| {m.get('mean_done_at_reset', 0):.2f} | {m.get('in_pieces_at_reset', '-')} "
                f"| {m.get('failure_pieces_started_by_planner', '-')} / "
                f"{m.get('failure_pieces_started_by_settling', '-')} |"
            )
        lines += ["", "Failed episodes (seed: class, why; proofs of infeasibility):", ""]
        for size, entry in result["random"].items():
            for r in entry["episodes"]:
                if r["success"]:
                    continue
                lines.append(
                    f"* {size} modules, seed {r['seed']}: {_why(r)}; proven infeasible at reset"
                    f" / at the end: {_proofs(r) or 'no proof / no proof'}"
                )
        lines += ["", "Why the planner stalled (episodes), per size:", ""]
        for size, entry in result["random"].items():
            stalls = entry["summary"]["stalls"]
            for reason, count in sorted(stalls.items(), key=lambda item: -item[1]):
                cls = STALL_CLASSES.get(reason, STEP_LIMIT)
                lines.append(f"* {size} modules, {cls}: {reason} ({count})")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
