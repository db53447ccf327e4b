"""Writes ``comparison_held_out_pairs.yaml``: the 12-module pairs ``comparison.yaml`` evaluates
on and never trains on.

    python tuned_examples/make_held_out_pairs.py

Six pairs of the library's shapes that are not library pairs (reversed or recombined
directions, so no training pair has the same start and target), and two random pairs of
`freeform_reconfig.random_configuration` (fixed seed), all of 12 modules.
"""

from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig import library

SHAPE_PAIRS = {
    "L_to_line": ("L", "line"),
    "U_to_line": ("U", "line"),
    "line_to_stairs": ("line", "stairs"),
    "line_to_zigzag": ("line", "zigzag"),
    "arch_to_T": ("arch", "T"),
    "blob_to_square": ("blob", "square"),
}
RANDOM_PAIRS = 2
SEED = 20261213
OUT = Path(__file__).with_name("comparison_held_out_pairs.yaml")


def held_out_pairs() -> dict:
    pairs = {name: (library.shape(a), library.shape(b)) for name, (a, b) in SHAPE_PAIRS.items()}
    rng = np.random.default_rng(SEED)
    for k in range(RANDOM_PAIRS):
        pairs[f"random_pair_{k}"] = library.random_pair(12, rng)
    assert not set(pairs) & set(library.PAIRS)
    return pairs


def main(path: Path = OUT) -> None:
    freeform_reconfig.write_pairs_file(path, held_out_pairs())
    assert len(freeform_reconfig.load_pairs_file(path)) == len(SHAPE_PAIRS) + RANDOM_PAIRS
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
