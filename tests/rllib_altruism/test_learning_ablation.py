"""The learning ablation's script: which trials a run with --only runs."""

import pytest
from test_readme_figures import ROOT, _benchmark

from rllib_altruism.studies.comparison import runner
from rllib_altruism.studies.comparison.spec import load_comparison_file


@pytest.fixture(scope="module")
def ablation():
    return _benchmark("learning_ablation")


@pytest.fixture(scope="module")
def fresh_plan():
    comparison = load_comparison_file(ROOT / "benchmarks" / "learning_ablation.yaml")
    return runner.Plan(comparison, ROOT, finished={}, to_run=list(comparison.trials))


def test_only_keeps_the_matching_trials_in_the_file_order(ablation, fresh_plan):
    plan = ablation.only_matching(fresh_plan, ["AltruismPPO.gaussian_seed*", "IPPO.gaussian_seed2"])
    wanted = {
        "AltruismPPO.gaussian_seed0",
        "AltruismPPO.gaussian_seed1",
        "AltruismPPO.gaussian_seed2",
        "IPPO.gaussian_seed2",
    }
    assert {t.name for t in plan.to_run} == wanted
    order = [t.name for t in fresh_plan.to_run]
    assert [order.index(t.name) for t in plan.to_run] == sorted(
        order.index(t.name) for t in plan.to_run
    )


def test_only_without_patterns_runs_the_whole_plan(ablation, fresh_plan):
    assert ablation.only_matching(fresh_plan, None) is fresh_plan


def test_a_pattern_that_matches_no_trial_is_named(ablation, fresh_plan):
    with pytest.raises(SystemExit, match="AltruismPPO.gausian"):
        ablation.only_matching(fresh_plan, ["AltruismPPO.gausian_seed*"])


def test_the_freeze_diagnosis_classes_a_frozen_step_by_what_holds_it():
    """Three modules in a line, 0-1-2 bonded; module 2 is done and holds."""
    import numpy as np

    classes = _benchmark("freeze_diagnosis").frozen_step_class
    bonded = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)
    no_collision = np.zeros(3, dtype=bool)
    # 0 and 1 both go: 1 has the holding 2 as pivot, so someone could roll; it collided
    assert classes(np.array([1, 1, 0], bool), bonded, np.array([0, 1, 0], bool)) == "collision loop"
    # the same without a collision: a request too small to roll
    assert classes(np.array([1, 1, 0], bool), bonded, no_collision) == "other"
    # 1 and 2 cut off from 0: 0 and 1 go with only each other to roll on
    apart = bonded & ~np.eye(3, k=1, dtype=bool) & ~np.eye(3, k=-1, dtype=bool)
    apart[0, 1] = apart[1, 0] = True
    assert classes(np.array([1, 1, 0], bool), apart, no_collision) == "no pivot"
    assert classes(np.zeros(3, bool), bonded, no_collision) == "all hold"
