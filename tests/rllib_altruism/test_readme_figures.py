"""The README's figures come from committed results: each marked block equals what its
command renders from the committed JSON (so a rerun that forgets the README, or a hand edit,
fails here)."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).parents[2]


def _benchmark(name: str):
    # as when run as a script: its folder first on the path (the scripts import each other)
    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(
        f"benchmarks_{name}", ROOT / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _block(text: str, begin: str, end: str) -> str:
    assert begin in text and end in text, f"README lacks the markers {begin!r} ... {end!r}"
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


def test_the_pair_ladder_is_the_committed_floors_and_planner():
    floors = _benchmark("floors")
    result = json.loads((ROOT / "benchmarks" / "results" / "floors.json").read_text())
    readme = (ROOT / "README.md").read_text()
    block = _block(readme, floors.README_BEGIN, floors.README_END)
    assert block == floors.ladder_table(result, floors.planner_results()).strip(), (
        "README's pair ladder differs from benchmarks/results/floors.json and planner.json: run "
        "`python benchmarks/floors.py --readme README.md --readme-only`"
    )


def test_the_learning_ablation_table_is_the_committed_ablation():
    ablation = _benchmark("learning_ablation")
    path = ROOT / "benchmarks" / "results" / "learning_ablation" / "learning_ablation.json"
    readme = (ROOT / "README.md").read_text()
    block = _block(readme, ablation.README_BEGIN, ablation.README_END)
    assert block == ablation.readme_table(json.loads(path.read_text())).strip(), (
        "README's learning ablation table differs from learning_ablation.json: run "
        "`python benchmarks/learning_ablation.py --report --readme README.md`"
    )
