"""Reference policies: the floors a learned policy must beat.

Each takes the observation dict of a parallel env and returns an action dict. Report a
learned policy beside all of them: ``hold_still_policy`` shows how much of a pair is done
before anyone moves (9 of 12 modules of ``line_to_L`` start on their slots), the random
policy what blind motion does, the scripted one what a simple local rule reaches, and the
coin-flip greedy one (``CoinFlipGreedyPolicy``: roll to your slot, but only with probability
p) how far plain turn-taking by chance goes.
"""

from __future__ import annotations

import numpy as np

from .observations import BOND_COUNT, MAX_BONDS, MOVED, SLOT_DIRECTION, SLOT_DISTANCE

GO, HOLD = 1.0, -1.0  # the action's third entry: roll, or hold still


def _toward_slot(obs: np.ndarray, go: float) -> np.ndarray:
    return np.array([*obs[SLOT_DIRECTION], go], dtype=np.float32)


def hold_still_policy(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Nobody moves: the episode ends as it started (the congruence of the start itself)."""
    return {agent: np.array([0.0, 0.0, HOLD], dtype=np.float32) for agent in observations}


def greedy_policy(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every module off its slot asks to roll straight toward it; the env picks the pivot.

    Naive: neighbours that all want to move leave each other no pivot, and interior modules
    that leave split the structure, so this floor stalls on most pairs.
    """
    return {
        agent: _toward_slot(obs, GO if obs[SLOT_DISTANCE] > 0 else HOLD)
        for agent, obs in observations.items()
    }


def scripted_policy(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Leaves first: a leaf (a single bond) starts rolling toward its slot and keeps rolling
    while it moves; all others hold still.

    A leaf can leave without splitting the structure and its neighbour holds still as its
    pivot. It completes pairs whose leaves roll straight round to their slots
    (``line_to_hook``, ``line_to_arch``), and stalls early elsewhere: on ``line_to_L`` the
    rolling end of the line sinks into the dip beside its neighbour, which is then a leaf
    too, the two wedge and stop, and after step 21 nothing moves (congruence 0.83, one module
    more on its slot than at the start; ``benchmarks/results/floors.json``); on shapes
    without leaves (rings, blobs) nobody ever starts. The scripted floor a learned policy
    must beat.
    """
    actions = {}
    for agent, obs in observations.items():
        is_leaf = round(float(obs[BOND_COUNT]) * MAX_BONDS) == 1
        rolls = (is_leaf or obs[MOVED]) and obs[SLOT_DISTANCE] > 0
        actions[agent] = _toward_slot(obs, GO if rolls else HOLD)
    return actions


class RandomPolicy:
    """Uniform actions in the box, from its own seeded generator."""

    def __init__(self, seed: int | None = None):
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {agent: self.rng.uniform(-1, 1, size=3).astype(np.float32) for agent in observations}


class CoinFlipGreedyPolicy:
    """Greedy, with a coin flip: every module off its slot rolls straight toward it and asks
    to go with probability ``p``, else holds still; modules on their slots hold.

    Turn-taking by chance: a module that holds is a pivot for its neighbours, so some p < 1
    lets more modules through than greedy's everyone-at-once (``p = 1``, the same actions as
    ``greedy_policy``; ``p = 0`` holds everyone). The coins come from the policy's own seeded
    generator, one per agent per call in the order of the observation dict (also for modules
    on their slots, so the stream does not depend on the state): the same seed and the same
    observations give the same actions.
    """

    def __init__(self, p: float, seed: int | None = None):
        if isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)):
            raise ValueError(f"p must be a probability (a real number), got {p!r}")
        if not 0.0 <= float(p) <= 1.0:  # NaN fails too
            raise ValueError(f"p must lie in [0, 1], got {p!r}")
        self.p = float(p)
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        coins = self.rng.random(len(observations))
        return {
            agent: _toward_slot(obs, GO if obs[SLOT_DISTANCE] > 0 and coin < self.p else HOLD)
            for (agent, obs), coin in zip(observations.items(), coins, strict=True)
        }


# The floors a learned policy is judged against, by name: the one table the benchmarks, the
# episode recorder and rllib_altruism's evaluate and compare build them from.
FLOOR_POLICIES = ("hold_still", "random", "scripted", "greedy", "coin_flip")
# Floors whose actions depend on the observations alone: on a built-in pair (a fixed start,
# a deterministic world) every seed plays the same episode.
DETERMINISTIC_FLOORS = ("hold_still", "scripted", "greedy")
COIN_FLIP_P = 0.5  # the coin flip's go probability unless a caller names another
# A floor tuned per pair: the coin flip with the best p of COIN_FLIP_GRID on that pair's
# episodes (highest mean congruence, then success, then the smaller p; `best_coin_flip_p`).
# Chosen on the episodes it is reported on, so it flatters itself a little: a floor errs on
# the strong side. It needs its pair's episodes to be chosen, so `floor_policy` cannot build it.
TUNED_FLOORS = ("coin_flip_best",)
COIN_FLIP_GRID = (0.1, 0.2, 0.3, 0.5, 0.7)


def best_coin_flip_p(strength_by_p: dict[float, tuple[float, float]]) -> float:
    """The best coin flip's p from each p's (mean congruence, success) on the same episodes:
    the highest congruence, then success, then the smaller p. Rounded to 1e-9, so that equal
    means summed in another order tie."""
    return max(
        strength_by_p,
        key=lambda p: (round(strength_by_p[p][0], 9), round(strength_by_p[p][1], 9), -p),
    )


def floor_policy(name: str, seed: int | None = None, *, p: float = COIN_FLIP_P):
    """The floor policy ``name`` (one of ``FLOOR_POLICIES``); ``seed`` seeds the ones that draw
    random numbers, ``p`` is the coin flip's go probability."""
    factories = {
        "hold_still": lambda: hold_still_policy,
        "random": lambda: RandomPolicy(seed),
        "scripted": lambda: scripted_policy,
        "greedy": lambda: greedy_policy,
        "coin_flip": lambda: CoinFlipGreedyPolicy(p, seed),
    }
    if name not in factories:
        raise ValueError(f"unknown floor policy {name!r}; known: {list(FLOOR_POLICIES)}")
    return factories[name]()
