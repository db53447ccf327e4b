"""Configurations of freeform modules: centre positions and the bond graph they imply.

Lengths are in module diameters: a module is a disk of radius ``MODULE_RADIUS`` = 0.5, so two
modules touch when their centres are 1.0 apart. Freeform modules bond wherever their surfaces
touch (no connector alignment), so the bond graph is not stored: it is inferred from contact.

A configuration is *valid* when no two disks overlap beyond ``OVERLAP_TOLERANCE`` and the bond
graph is connected.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import pdist, squareform

MODULE_RADIUS = 0.5
CONTACT_DISTANCE = 2 * MODULE_RADIUS
# Two modules are bonded when their centres are within CONTACT_DISTANCE * (1 + BOND_TOLERANCE).
# 5% absorbs the numerical slack of rolling and of hand-written coordinates while staying far
# below the gap of a module that has rolled away (a rolling module leaves contact quickly).
BOND_TOLERANCE = 0.05
BOND_DISTANCE = CONTACT_DISTANCE * (1 + BOND_TOLERANCE)
# Disks may interpenetrate by at most this share of a diameter: the simulator stops a module
# that penetrates another by more than its collision margin, so valid states stay above it.
OVERLAP_TOLERANCE = 0.05
MIN_CENTRE_DISTANCE = CONTACT_DISTANCE * (1 - OVERLAP_TOLERANCE)


def bond_matrix(positions: np.ndarray) -> np.ndarray:
    """Boolean N x N adjacency of the bond graph (touching modules), zero diagonal."""
    distances = squareform(pdist(positions))
    bonded = distances <= BOND_DISTANCE
    np.fill_diagonal(bonded, False)
    return bonded


def bonds_of(adjacency: np.ndarray) -> frozenset[tuple[int, int]]:
    """The bond set {(i, j), i < j} of an adjacency matrix."""
    rows, cols = np.nonzero(np.triu(adjacency, k=1))
    return frozenset(zip(rows.tolist(), cols.tolist(), strict=True))


def reachable(adjacency: np.ndarray, source: int) -> np.ndarray:
    """Boolean mask of the modules connected to ``source`` through bonds.

    By repeated squaring of the reachability matrix (log2 N small matrix products): on the
    env's hot path this is several times faster than building a sparse graph for scipy.
    """
    n = len(adjacency)
    reach = adjacency.astype(np.float32)
    np.fill_diagonal(reach, 1.0)
    for _ in range(max(1, int(np.ceil(np.log2(max(n, 2)))))):
        reach = np.minimum(reach @ reach, 1.0)
        if reach[source].all():
            break
    return reach[source] > 0


def is_connected(adjacency: np.ndarray) -> bool:
    return bool(reachable(adjacency, 0).all())


@dataclass(frozen=True)
class Configuration:
    """Centre positions (N x 2, module diameters) and the bond set they imply.

    Build one with :meth:`from_positions`, which validates; the constructor trusts its input.
    """

    positions: np.ndarray
    bonds: frozenset[tuple[int, int]] = field(compare=False)

    @classmethod
    def from_positions(
        cls, positions, *, source: str = "configuration", require_connected: bool = True
    ) -> Configuration:
        """Validate ``positions`` and infer bonds; ``source`` names the input in error messages.

        ``require_connected=False`` accepts a disconnected configuration (for measuring one).
        """
        array = validate_positions(positions, source=source, require_connected=require_connected)
        return cls(positions=array, bonds=bonds_of(bond_matrix(array)))

    @property
    def num_modules(self) -> int:
        return len(self.positions)

    def adjacency(self) -> np.ndarray:
        adjacency = np.zeros((self.num_modules, self.num_modules), dtype=bool)
        for i, j in self.bonds:
            adjacency[i, j] = adjacency[j, i] = True
        return adjacency

    def to_list(self) -> list[list[float]]:
        return self.positions.round(6).tolist()

    def __eq__(self, other) -> bool:
        if not isinstance(other, Configuration):
            return NotImplemented
        return self.positions.shape == other.positions.shape and bool(
            np.allclose(self.positions, other.positions)
        )

    def __hash__(self) -> int:
        return hash(self.positions.round(6).tobytes())


def validate_positions(positions, *, source: str, require_connected: bool = True) -> np.ndarray:
    """Return positions as a float (N x 2) array or raise ValueError naming ``source``."""
    try:
        array = np.asarray(positions, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{source}: positions are not numbers ({error})") from None
    if array.ndim != 2 or array.shape[1] != 2 or len(array) == 0:
        raise ValueError(
            f"{source}: positions must be a non-empty list of [x, y] pairs, got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0, 0])
        raise ValueError(f"{source}: module {bad} has a non-finite position {array[bad].tolist()}")
    if len(array) > 1:
        distances = squareform(pdist(array))
        np.fill_diagonal(distances, np.inf)
        i, j = np.unravel_index(np.argmin(distances), distances.shape)
        if distances[i, j] < MIN_CENTRE_DISTANCE:
            raise ValueError(
                f"{source}: modules {min(i, j)} and {max(i, j)} overlap (centre distance "
                f"{distances[i, j]:.3f} < {MIN_CENTRE_DISTANCE:.3f} module diameters)"
            )
        if require_connected and not is_connected(bond_matrix(array)):
            count, labels = connected_components(coo_matrix(bond_matrix(array)), directed=False)
            stray = np.nonzero(labels != labels[0])[0].tolist()
            raise ValueError(
                f"{source}: the configuration is disconnected ({count} parts); modules {stray} "
                "do not touch the part that holds module 0"
            )
    return array


# --- pair files ---------------------------------------------------------------------------------

PAIR_FILE_SCHEMA = """\
A pairs file (JSON or YAML) maps pair names to a start and a target configuration, each a list
of [x, y] module centres in module diameters (two modules touch at distance 1.0):

    pairs:
      my_pair:
        start:  [[0, 0], [1, 0], [2, 0]]
        target: [[0, 0], [1, 0], [0.5, 0.866]]

Bonds are inferred from contact. Start and target must hold the same number of modules, must
not overlap and must each be connected."""


def load_pairs_file(path) -> dict[str, tuple[Configuration, Configuration]]:
    """Read a pairs file (see ``PAIR_FILE_SCHEMA``); every fault names the file and the pair."""
    import yaml  # local: only pair files need it

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"pairs_file {str(path)!r} does not exist")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as error:
        raise ValueError(f"pairs_file {str(path)!r} is not valid JSON/YAML: {error}") from None
    if not isinstance(data, dict) or not isinstance(data.get("pairs"), dict) or not data["pairs"]:
        raise ValueError(
            f"pairs_file {str(path)!r} must hold a non-empty mapping under 'pairs'.\n"
            + PAIR_FILE_SCHEMA
        )
    pairs = {}
    for name, entry in data["pairs"].items():
        where = f"pairs_file {str(path)!r}, pair {name!r}"
        if not isinstance(entry, dict) or set(entry) != {"start", "target"}:
            keys = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
            raise ValueError(f"{where}: needs exactly the keys 'start' and 'target', got {keys}")
        start = Configuration.from_positions(entry["start"], source=f"{where}, start")
        target = Configuration.from_positions(entry["target"], source=f"{where}, target")
        if start.num_modules != target.num_modules:
            raise ValueError(
                f"{where}: start has {start.num_modules} modules but target has "
                f"{target.num_modules}"
            )
        pairs[str(name)] = (start, target)
    return pairs


def write_pairs_file(path, pairs: dict[str, tuple[Configuration, Configuration]]) -> None:
    """Write pairs in the format :func:`load_pairs_file` reads (JSON or YAML by suffix)."""
    import yaml

    data = {
        "pairs": {
            name: {"start": start.to_list(), "target": target.to_list()}
            for name, (start, target) in pairs.items()
        }
    }
    path = Path(path)
    if path.suffix == ".json":
        path.write_text(json.dumps(data, indent=1))
    else:
        path.write_text(yaml.safe_dump(data, default_flow_style=None))
