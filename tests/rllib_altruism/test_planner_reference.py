"""The comparison report shows the centralised planner as a reference beside the floors: per
library pair its congruence with its time (or that it stalls), its conflicts, and the
rolling-path lower bound on time, from a planner benchmark result."""

from rllib_altruism.studies.comparison import report


def _planner_run(congruence, success, time, bound, loops):
    return {
        "congruence": congruence,
        "success": success,
        "collisions": 0,
        "loops": loops,
        "breaks": 0,
        "time": time,
        "bound": bound,
        "max_steps": 2000,
    }


def _results(planner_reference):
    per_pair = {
        "pairs": ["line_to_L@12", "line_to_ring@12", "p@24"],
        "algorithms": {
            "A": {
                task: {"mean": 0.5, "ci95": 0.1, "per_seed": [0.4, 0.6]}
                for task in ["line_to_L@12", "line_to_ring@12", "p@24"]
            }
        },
        "floors": {"hold_still": {"line_to_L@12": 0.25}},
    }
    return {"per_pair": {"training": per_pair}, "planner_reference": planner_reference}


def test_planner_reference_names_library_pairs_at_their_size():
    planner = {
        "pairs": {
            "line_to_L": _planner_run(1.0, True, 40, 15, 3),
            "line_to_ring": _planner_run(0.917, False, None, 21, 9),
        }
    }
    reference = report.planner_reference(planner)
    assert set(reference) == {"line_to_L@12", "line_to_ring@12"}
    assert reference["line_to_L@12"]["time"] == 40 and reference["line_to_L@12"]["bound"] == 15
    assert report.planner_reference(None) == {}


def test_per_pair_table_has_the_planner_beside_the_floors():
    planner = {
        "pairs": {
            "line_to_L": _planner_run(1.0, True, 40, 15, 3),
            "line_to_ring": _planner_run(0.917, False, None, 21, 9),
        }
    }
    lines = report._per_pair_tables(_results(report.planner_reference(planner)))
    table = "\n".join(lines)
    assert "*planner (reference)* | *planner conflicts* | *time bound* |" in table
    assert "| line_to_L@12 | 0.500 ± 0.100 | 0.250 | 1.000 (40 steps) | 0 / 3 / 0 | 15 |" in table
    assert "| line_to_ring@12 | 0.500 ± 0.100 | – | 0.917 (stalls) | 0 / 9 / 0 | 21 |" in table
    # a pair the planner did not run has no reference
    assert "| p@24 | 0.500 ± 0.100 | – | – | – | – |" in table


def test_without_a_planner_result_the_table_has_no_reference_columns():
    table = "\n".join(report._per_pair_tables(_results({})))
    assert "planner" not in table
    assert "| line_to_L@12 | 0.500 ± 0.100 | 0.250 |" in table
