"""The keys of the env's ``infos`` and of its ``episode_metrics``: the step contract between the
simulator and its users (the env faces write them; RLlib connectors, callbacks, evaluation and
the benchmarks read them). Each key is explained in the env's docstring
(:mod:`freeform_reconfig.env`, section Rewards) and the vector env's
(:mod:`freeform_reconfig.vector_env`, section Infos)."""

from __future__ import annotations

CONFLICT_KINDS = ("collision", "loop", "break")

# ---- per step, every agent (the vector env: arrays over slots) ----
MEAN_FIELD_REWARD = "mean_field_reward"
GLOBAL_REWARD = "global_reward"
NEIGHBOURS = "neighbours"
CONFLICTS = "conflicts"
DONE = "done"
# the last step of an episode only
EPISODE_METRICS = "episode_metrics"
# the vector env only: slot b * N + i -> i, and the id of a world's episode (all its slots)
MODULE_INDEX = "module_index"
WORLD_EPISODE_ID = "world_episode_id"

# ---- episode metrics ----
CONGRUENCE = "congruence"
CONGRUENCE_EXACT = "congruence_exact"
TOPOLOGICAL_CONGRUENCE = "topological_congruence"
CONFLICT_RATE = "conflict_rate"  # the paper's headline: share of modules that caused one
RECONFIGURATION_TIME = "reconfiguration_time"
SUCCESS = "success"
ATTEMPTS = "attempts"
# attempts over the module-steps spent not done: how often a module that could hold (and so be
# a pivot for its neighbours) asks to go instead; 1 means no module ever takes a turn to hold
GO_REQUEST_RATE = "go_request_rate"
# the share of an episode's steps after the last one in which any module rolled: a world that
# stands still stays so under a deterministic policy (its observations repeat), so this is how
# much of the episode such a policy spent frozen; 1 if nothing ever rolled
FROZEN_TAIL = "frozen_tail"
DIAMETERS_TRAVELLED = "diameters_travelled"
# avoidance measures that do not saturate when every module must move, over all kinds
CONFLICTS_PER_ATTEMPT = "conflicts_per_attempt"
CONFLICTS_PER_DIAMETER = "conflicts_per_diameter"
MOVED_CONFLICT_RATE = "moved_conflict_rate"


def kind_rate(kind: str) -> str:
    """Share of modules that caused a conflict of this kind."""
    return f"{kind}_rate"


def kind_count(kind: str) -> str:
    return f"{kind}_count"


def kind_per_attempt(kind: str) -> str:
    return f"{kind}_per_attempt"


def kind_per_diameter(kind: str) -> str:
    return f"{kind}_per_diameter"


def moved_kind_rate(kind: str) -> str:
    """The kind's conflict rate among the modules that moved at all."""
    return f"moved_{kind}_rate"


# What a training run logs per episode (the counts and the exactness flag stay in the infos)
LOGGED_EPISODE_METRICS = (
    CONGRUENCE,
    TOPOLOGICAL_CONGRUENCE,
    CONFLICT_RATE,
    *(kind_rate(kind) for kind in CONFLICT_KINDS),
    CONFLICTS_PER_ATTEMPT,
    CONFLICTS_PER_DIAMETER,
    MOVED_CONFLICT_RATE,
    GO_REQUEST_RATE,
    FROZEN_TAIL,
    *(kind_per_attempt(kind) for kind in CONFLICT_KINDS),
    *(moved_kind_rate(kind) for kind in CONFLICT_KINDS),
    RECONFIGURATION_TIME,
    SUCCESS,
)
