"""Deterministic rules: how far a decentralised policy gets without drawing random numbers.

    python benchmarks/deterministic_rules.py [--episodes N] [--seed S] [--pairs ...]
        [--out benchmarks/results/deterministic_rules.json]

Issue 18 asks a learned policy to score, with the mode of its actions, within 0.02 of its
sampled congruence. The learned modes stall (benchmarks/freeze_diagnosis.py); this benchmark
asks whether that is a failure of learning or of determinism itself here: it plays hand-written
deterministic rules, each reading only a module's own observation (with the env's turn-taking
block: requests, waits, priorities, the cut-vertex bit), on the comparison's training pairs,
episode length and evaluation episodes (tuned_examples/comparison.yaml), beside the coin flips
on the same episodes. A rule is a velocity (where to roll) and a go
decision (whether to ask):

* velocity ``slot``: straight toward the slot (the floors' choice); ``tangent``: along the
  tangent of a bonded neighbour's circle, of the two senses and of all bonded neighbours the
  one nearest the slot direction (edge following, as self-assembling swarms crawl round their
  structure); ``turn60``: the slot direction, turned 60 degrees counter-clockwise after a step
  in which the module asked to go and did not move (so a wedged module tries another way).
* go ``always``: every module off its slot asks (greedy); ``mutex``: unless a not-done module
  in contact with it that asked to go last step has a higher priority (a local mutual
  exclusion by priority, how distributed algorithms break ties among anonymous processes);
  ``mutex_backoff``: mutex, and a module that asked last step and did not move yields one
  step; ``clock P``: a module asks in half of every P steps, its phase set by its priority
  (time division, with a step counter the policy keeps); ``hashed``: a module asks when the
  env's schedule number (`freeform_reconfig.observations.schedule_numbers`, a hash of its
  priority and the step number in [-1, 1)) lies below 0 (a pseudo-random schedule: a
  deterministic function of what the module knows, which draws no random number at run time,
  yet decorrelates neighbours and steps as a coin does);
  ``no_cut``: the go decision also holds a module that is a cut vertex of what it senses (its
  roll would split it).

Each rule's mean congruence and success per pair, over ``--episodes`` episodes (the
priorities, and so the rules' episodes, differ by seed), and the mean over pairs; printed as a
table and written as JSON. The coin flips (``CoinFlipGreedyPolicy``, p in the floors' grid) on
the same episodes are the reference: the best of them is the floor a policy must beat.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig.observations import (
    MOVED,
    NEIGHBOUR_FEATURES,
    OWN_FEATURES,
    SLOT_DIRECTION,
    SLOT_DISTANCE,
    TURN_NEIGHBOUR_FEATURES,
    TURN_OWN_FEATURES,
    schedule_numbers,
)
from freeform_reconfig.policies import COIN_FLIP_GRID, GO, HOLD, CoinFlipGreedyPolicy
from rllib_altruism.studies.comparison.spec import load_comparison_file
from rllib_altruism.studies.evaluation import run_episode

ROOT = Path(__file__).resolve().parents[1]
# The comparison's protocol fixes the pairs, episode length, episode seeds and count.
COMPARISON = load_comparison_file(ROOT / "tuned_examples" / "comparison.yaml").spec
MAX_STEPS = COMPARISON.env_config["max_steps"]
# Neighbours in contact: the observation's offsets are over the sensing radius; a bonded
# neighbour is one diameter (1) away, so 1.05 diameters takes contacts and no more.
CONTACT_RANGE = 1.05
TURN_ANGLE = np.pi / 3


@dataclass(frozen=True)
class Layout:
    """Where the turn-taking block's entries sit in a module's observation."""

    max_neighbours: int
    sensing_radius: float

    @property
    def turn_block(self) -> int:
        return OWN_FEATURES + NEIGHBOUR_FEATURES * self.max_neighbours

    def neighbours(self, obs: np.ndarray) -> np.ndarray:
        return obs[OWN_FEATURES : self.turn_block].reshape(self.max_neighbours, -1)

    def neighbour_turns(self, obs: np.ndarray) -> np.ndarray:
        start = self.turn_block + TURN_OWN_FEATURES
        return obs[start : start + TURN_NEIGHBOUR_FEATURES * self.max_neighbours].reshape(
            self.max_neighbours, -1
        )

    def requested(self, obs) -> bool:
        return obs[self.turn_block] > 0

    def priority(self, obs) -> float:
        return float(obs[self.turn_block + 2])

    def cut_vertex(self, obs) -> bool:
        return obs[self.turn_block + 3] > 0


# Neighbour columns (freeform_reconfig.observations): offset x, y, bonded, moved, done, present.
OFFSET, BONDED, DONE, PRESENT = slice(0, 2), 2, 4, 5


class DeterministicRule:
    """One rule (module docstring): ``velocity`` in (slot, tangent, turn60), ``go`` in
    (always, mutex, mutex_backoff, clock, hashed); ``clock_period`` for the clock; ``no_cut`` also
    holds cut vertices. Keeps a step counter (for the clock and the hash), so build one per
    episode."""

    def __init__(self, layout: Layout, velocity: str, go: str, *, clock_period=0, no_cut=False):
        self.layout, self.velocity, self.go = layout, velocity, go
        self.clock_period, self.no_cut = clock_period, no_cut
        self.step = 0

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        actions = {agent: self.act(obs) for agent, obs in observations.items()}
        self.step += 1
        return actions

    def act(self, obs: np.ndarray) -> np.ndarray:
        if obs[SLOT_DISTANCE] <= 0:
            return np.array([0.0, 0.0, HOLD], dtype=np.float32)
        return np.array([*self.direction(obs), GO if self.asks(obs) else HOLD], dtype=np.float32)

    def stuck(self, obs) -> bool:
        """It asked to go last step and did not roll (no pivot, or blocked)."""
        return self.layout.requested(obs) and not obs[MOVED] > 0

    def direction(self, obs: np.ndarray) -> np.ndarray:
        toward = obs[SLOT_DIRECTION].astype(float)
        if self.velocity == "turn60" and self.stuck(obs):
            c, s = np.cos(TURN_ANGLE), np.sin(TURN_ANGLE)
            return np.array([c * toward[0] - s * toward[1], s * toward[0] + c * toward[1]])
        if self.velocity == "tangent":
            neighbours = self.layout.neighbours(obs)
            bonded = neighbours[(neighbours[:, PRESENT] > 0) & (neighbours[:, BONDED] > 0)]
            if len(bonded):
                offsets = bonded[:, OFFSET]
                tangents = np.stack([offsets[:, 1], -offsets[:, 0]], axis=1)
                tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
                both_senses = np.concatenate([tangents, -tangents])
                return both_senses[np.argmax(both_senses @ toward)]
        return toward

    def asks(self, obs: np.ndarray) -> bool:
        if self.no_cut and self.layout.cut_vertex(obs):
            return False
        if self.go == "hashed":  # below 0 half the time, as the coin flip with p = 0.5
            number = schedule_numbers(np.float32([self.layout.priority(obs)]), self.step)
            return bool(number[0] < 0.0)
        if self.go == "clock":
            phase = (self.layout.priority(obs) + 1.0) / 2.0
            return (self.step / self.clock_period + phase) % 1.0 < 0.5
        if self.go in ("mutex", "mutex_backoff"):
            if self.go == "mutex_backoff" and self.stuck(obs):
                return False
            neighbours = self.layout.neighbours(obs)
            turns = self.layout.neighbour_turns(obs)
            distance = np.hypot(*neighbours[:, OFFSET].T) * self.layout.sensing_radius
            rivals = (
                (neighbours[:, PRESENT] > 0)
                & (neighbours[:, DONE] == 0)
                & (distance <= CONTACT_RANGE)
                & (turns[:, 0] > 0)
                & (turns[:, 1] > self.layout.priority(obs))
            )
            return not rivals.any()
        return True


# name: (velocity, go, options)
RULES = {
    "greedy": ("slot", "always", {}),
    "greedy_no_cut": ("slot", "always", {"no_cut": True}),
    "mutex": ("slot", "mutex", {}),
    "mutex_no_cut": ("slot", "mutex", {"no_cut": True}),
    "mutex_backoff": ("slot", "mutex_backoff", {}),
    "mutex_turn60": ("turn60", "mutex", {}),
    "tangent": ("tangent", "always", {}),
    "tangent_mutex": ("tangent", "mutex", {}),
    "clock_2": ("slot", "clock", {"clock_period": 2}),
    "clock_10": ("slot", "clock", {"clock_period": 10}),
    "clock_20": ("slot", "clock", {"clock_period": 20}),
    "hashed": ("slot", "hashed", {}),
}


def rule_policy(name: str, env) -> DeterministicRule:
    velocity, go, options = RULES[name]
    return DeterministicRule(
        Layout(env.max_neighbours, env.sensing_radius), velocity, go, **options
    )


def play(pair: str, make_policy, episodes: int, seed: int) -> list[dict]:
    env = freeform_reconfig.parallel_env(
        pair=pair, max_steps=MAX_STEPS, turn_taking_observations=True
    )
    return [run_episode(env, make_policy(env, seed + i), seed + i) for i in range(episodes)]


def summary(runs: list[dict]) -> dict:
    return {
        "congruence": float(np.mean([run["congruence"] for run in runs])),
        "success": float(np.mean([run["success"] for run in runs])),
        "episodes": len(runs),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=COMPARISON.evaluation_episodes)
    parser.add_argument("--seed", type=int, default=COMPARISON.evaluation_seed)
    parser.add_argument("--pairs", nargs="+", default=list(COMPARISON.training_pairs))
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).parent / "results" / "deterministic_rules.json",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    policies = {name: (lambda env, _seed, name=name: rule_policy(name, env)) for name in RULES}
    for p in COIN_FLIP_GRID:
        policies[f"coin_flip_{p:g}"] = lambda env, seed, p=p: CoinFlipGreedyPolicy(p, seed)
    rows = {}
    for name, make_policy in policies.items():
        per_pair = {
            pair: summary(play(pair, make_policy, args.episodes, args.seed)) for pair in args.pairs
        }
        rows[name] = {
            "deterministic": not name.startswith("coin_flip"),
            "mean_congruence": float(np.mean([v["congruence"] for v in per_pair.values()])),
            "mean_success": float(np.mean([v["success"] for v in per_pair.values()])),
            "pairs": per_pair,
        }
        cells = " ".join(f"{v['congruence']:.2f}" for v in per_pair.values())
        print(
            f"{name:>16} {rows[name]['mean_congruence']:.3f} "
            f"{rows[name]['mean_success']:.2f}  {cells}",
            flush=True,
        )
    deterministic = {k: v for k, v in rows.items() if v["deterministic"]}
    coin_flips = {k: v for k, v in rows.items() if not v["deterministic"]}
    best_rule = max(deterministic, key=lambda k: deterministic[k]["mean_congruence"])
    best_coin = max(coin_flips, key=lambda k: coin_flips[k]["mean_congruence"])
    result = {
        "benchmark": "deterministic_rules",
        "python": platform.python_version(),
        "command": "python benchmarks/deterministic_rules.py",
        "settings": {
            "episodes": args.episodes,
            "seed": args.seed,
            "max_steps": MAX_STEPS,
            "pairs": args.pairs,
        },
        "rules": rows,
        "best_deterministic_rule": best_rule,
        "best_coin_flip": best_coin,
        "best_coin_flip_minus_best_rule": rows[best_coin]["mean_congruence"]
        - rows[best_rule]["mean_congruence"],
        # The floors' coin_flip_best: each pair's best p (so it flatters itself a little).
        "coin_flip_best_per_pair_mean": float(
            np.mean(
                [
                    max(v["pairs"][pair]["congruence"] for v in coin_flips.values())
                    for pair in args.pairs
                ]
            )
        ),
        "seconds": time.perf_counter() - start,
    }
    print(
        f"best deterministic rule {best_rule}: {rows[best_rule]['mean_congruence']:.3f}; "
        f"best coin flip {best_coin}: {rows[best_coin]['mean_congruence']:.3f}; "
        f"best p per pair: {result['coin_flip_best_per_pair_mean']:.3f}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out} ({result['seconds']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
