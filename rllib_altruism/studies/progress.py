"""The columns of Tune's progress table for our algorithms: the task's metrics, not RLlib's
counters.

``train file`` (and ``meta file``) hand `progress_reporter` to ``tune.RunConfig``: iteration,
time, world steps (`NUM_WORLD_STEPS_SAMPLED_LIFETIME`), mean congruence, conflict rate and
success of the iteration's episodes, and for AltruismPPO the mean alpha. Tune 2.60's default
output engine ignores a progress reporter (``RAY_AIR_NEW_OUTPUT``, on by default, has fixed
columns), so `tune_reporter_output` switches Tune to the reporter-driven output while a run is
being set up; that output prints one table every `REPORT_EVERY_S` seconds and at the end
(``verbose=1``, `TUNE_VERBOSITY`).
"""

from __future__ import annotations

import contextlib
import os

from freeform_reconfig.infos import CONFLICTS_PER_ATTEMPT, GO_REQUEST_RATE
from rllib_altruism.callbacks import (
    ALPHA_MEAN,
    ALPHA_METRICS_KEY,
    CONFLICT_RATE,
    CONGRUENCE,
    NUM_WORLD_STEPS_SAMPLED_LIFETIME,
    SUCCESS,
)

# Tune reads this variable when a run starts; "0" selects the output driven by reporters.
_NEW_OUTPUT_SWITCH = "RAY_AIR_NEW_OUTPUT"
# One table every 30 s: the main job's iterations took 5-49 s here (5 s on average idle, 21 s
# loaded: benchmarks/results/main_job/); Tune's 5 s floods a terminal.
REPORT_EVERY_S = 30
# Tune's Verbosity.V1_EXPERIMENT: the status tables only (2 adds a line per result naming
# RLlib's counters, 3 every result dict).
TUNE_VERBOSITY = 1

ENV_RUNNERS = "env_runners"
_ALGORITHMS_WITH_ALPHA = frozenset({"AltruismPPO"})


def progress_columns(run: str) -> dict[str, str]:
    """Result key -> column header of the progress table for algorithm ``run``."""
    columns = {
        "training_iteration": "iter",
        "time_total_s": "time (s)",
        NUM_WORLD_STEPS_SAMPLED_LIFETIME: "env steps",
        f"{ENV_RUNNERS}/{CONGRUENCE}": "congruence",
        f"{ENV_RUNNERS}/{CONFLICT_RATE}": "conflict rate",
        f"{ENV_RUNNERS}/{CONFLICTS_PER_ATTEMPT}": "conflicts/attempt",
        f"{ENV_RUNNERS}/{GO_REQUEST_RATE}": "go rate",
        f"{ENV_RUNNERS}/{SUCCESS}": "success",
    }
    if run in _ALGORITHMS_WITH_ALPHA:
        columns[f"{ENV_RUNNERS}/{ALPHA_METRICS_KEY}/{ALPHA_MEAN}"] = "alpha mean"
    return columns


def progress_reporter(
    run: str,
    *,
    extra_columns: dict[str, str] | None = None,
    parameter_columns: dict[str, str] | None = None,
):
    """Tune's ``CLIReporter`` with `progress_columns` (then ``extra_columns``: result key ->
    header) and ``parameter_columns`` (config key -> header; none by default: the config is
    printed by ``--dry-run`` and saved in each trial's params.json)."""
    from ray.tune import CLIReporter

    return CLIReporter(
        metric_columns=progress_columns(run) | dict(extra_columns or {}),
        parameter_columns=dict(parameter_columns or {}),
        max_report_frequency=REPORT_EVERY_S,
        # Without it Tune decides from its global verbosity at construction time, which the
        # previous run in the process left at `TUNE_VERBOSITY`: the tables would disappear.
        print_intermediate_tables=True,
    )


@contextlib.contextmanager
def tune_reporter_output():
    """While inside, Tune runs with its reporter-driven output (so `progress_reporter` is
    used); the variable is restored on exit."""
    previous = os.environ.get(_NEW_OUTPUT_SWITCH)
    os.environ[_NEW_OUTPUT_SWITCH] = "0"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(_NEW_OUTPUT_SWITCH, None)
        else:
            os.environ[_NEW_OUTPUT_SWITCH] = previous
