"""The built-in configuration pairs and a generator of random valid configurations.

The built-in shapes have 12 modules, the paper's setting; each is also built at other sizes
(``shape(name, num_modules)``, ``pair(name, num_modules)``: the same family of shape, scaled),
so that swarm size can be studied apart from the kind of pair. Pairs are ordered roughly from
easy (one or two modules must move a short way) to hard (most modules travel far), so
curricula and benchmarks have rungs; ``PAIR_DIFFICULTY`` records the order.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.spatial.distance import pdist

from . import kernels
from .configuration import (
    BOND_DISTANCE,
    CONTACT_DISTANCE,
    MAX_COORDINATE,
    MIN_CENTRE_DISTANCE,
    Configuration,
)

FULL_TURN = 2 * np.pi

ROW_HEIGHT = np.sqrt(3) / 2  # vertical spacing of hexagonally packed rows of touching disks


def _line(n: int, y: float = 0.0, x0: float = 0.0) -> list[tuple[float, float]]:
    return [(x0 + k, y) for k in range(n)]


def _column(x: float, y_from: int, y_to: int) -> list[tuple[float, float]]:
    return [(x, float(k)) for k in range(y_from, y_to + 1)]


def _ring(n: int) -> list[tuple[float, float]]:
    radius = CONTACT_DISTANCE / (2 * np.sin(np.pi / n))  # neighbours on the ring just touch
    angles = 2 * np.pi * np.arange(n) / n
    return [(radius * np.cos(a), radius * np.sin(a)) for a in angles]


def _zigzag(n: int) -> list[tuple[float, float]]:
    up, down = np.array([0.5, ROW_HEIGHT]), np.array([0.5, -ROW_HEIGHT])
    points, current = [np.zeros(2)], np.zeros(2)
    for k in range(n - 1):
        current = current + (up if (k // 2) % 2 == 0 else down)
        points.append(current)
    return [tuple(p) for p in points]


def _blob(n: int) -> list[tuple[float, float]]:
    # hexagonally packed rows, every other row shifted by half a diameter, as wide as about
    # 4/3 of the rows are high: 3 rows of 4 at 12 modules, the most compact shape here
    width = int(np.ceil(np.sqrt(n * 4 / 3)))
    points = []
    for row in range(int(np.ceil(n / width))):
        points += _line(min(width, n - len(points)), y=row * ROW_HEIGHT, x0=0.5 * (row % 2))
    return points


def _with_column(n: int, column_of_base) -> list[tuple[float, float]]:
    """A line of n - n // 4 modules with a column of n // 4 standing on it (L, T)."""
    height = n // 4
    base = n - height
    return _line(base) + _column(float(column_of_base(base)), 1, height)


def _u(n: int) -> list[tuple[float, float]]:
    height = n // 4
    base = n - 2 * height
    return _line(base) + _column(0.0, 1, height) + _column(float(base - 1), 1, height)


def _square(n: int) -> list[tuple[float, float]]:
    """The outline of a rectangle, as square as n allows: 2 w + 2 (h - 2) = n modules."""
    if n % 2 or n < 4:
        raise ValueError(f"shape 'square' needs an even number of modules >= 4, got {n}")
    width = int(np.ceil((n // 2 + 2) / 2))
    height = n // 2 + 2 - width
    top = float(height - 1)
    sides = _column(0.0, 1, height - 2) + _column(float(width - 1), 1, height - 2)
    return _line(width) + _line(width, y=top) + sides


# Each shape built for any number of modules; at 12 they are the library's shapes.
SHAPE_BUILDERS = {
    "line": _line,
    # a line whose last module sits on top of its neighbour
    "hook": lambda n: _line(n - 1) + [(n - 2.5, ROW_HEIGHT)],
    # a line with both end modules on top of their neighbours
    "arch": lambda n: [(0.5, ROW_HEIGHT)] + _line(n - 2, x0=1.0) + [(n - 2.5, ROW_HEIGHT)],
    "L": lambda n: _with_column(n, lambda base: base - 1),
    "T": lambda n: _with_column(n, lambda base: (base - 1) // 2),
    "U": _u,
    "square": _square,
    "ring": _ring,
    "blob": _blob,
    "zigzag": _zigzag,
    "stairs": lambda n: [(float((k + 1) // 2), float(k // 2)) for k in range(n)],
}
LIBRARY_SIZE = 12  # the size of the named pairs as the paper's setting has them
SHAPES: dict[str, list[tuple[float, float]]] = {
    name: build(LIBRARY_SIZE) for name, build in SHAPE_BUILDERS.items()
}

# name -> (start shape, target shape); easiest first.
PAIRS: dict[str, tuple[str, str]] = {
    "line_to_hook": ("line", "hook"),
    "line_to_arch": ("line", "arch"),
    "line_to_L": ("line", "L"),
    "line_to_T": ("line", "T"),
    "L_to_T": ("L", "T"),
    "line_to_U": ("line", "U"),
    "stairs_to_line": ("stairs", "line"),
    "zigzag_to_line": ("zigzag", "line"),
    "square_to_blob": ("square", "blob"),
    "line_to_ring": ("line", "ring"),
    "blob_to_line": ("blob", "line"),
    "line_to_blob": ("line", "blob"),
}
PAIR_DIFFICULTY: tuple[str, ...] = tuple(PAIRS)
DEFAULT_PAIR = "line_to_L"
RANDOM_PAIR = "random"  # a fresh random start and target per episode, any num_modules


def shape(name: str, num_modules: int = LIBRARY_SIZE) -> Configuration:
    """A named shape of ``num_modules`` modules (the library's own at 12, scaled otherwise:
    longer lines, taller columns, wider rows)."""
    if name not in SHAPE_BUILDERS:
        raise ValueError(f"unknown shape {name!r}; known shapes: {sorted(SHAPE_BUILDERS)}")
    if not isinstance(num_modules, (int, np.integer)) or num_modules < 2:
        raise ValueError(
            f"shape {name!r}: num_modules must be an integer >= 2, got {num_modules!r}"
        )
    positions = SHAPES[name] if num_modules == LIBRARY_SIZE else SHAPE_BUILDERS[name](num_modules)
    source = f"shape {name!r} at {num_modules} modules"
    return Configuration.from_positions(positions, source=source)


def pair(name: str, num_modules: int = LIBRARY_SIZE) -> tuple[Configuration, Configuration]:
    """The (start, target) of a built-in pair, at ``num_modules`` modules (scaled shapes)."""
    if name not in PAIRS:
        raise ValueError(
            f"pair: unknown pair name {name!r}; known pairs: {list(PAIRS) + [RANDOM_PAIR]}"
        )
    start, target = PAIRS[name]
    return shape(start, num_modules), shape(target, num_modules)


def random_configuration(
    num_modules: int, rng: np.random.Generator, compiled: bool = True
) -> Configuration:
    """A random valid connected configuration grown one module at a time.

    Each new module is placed touching a uniformly chosen module already placed, at a uniform
    angle (freeform: any contact point), and rejected if it overlaps another. ``compiled``:
    grown by :func:`freeform_reconfig.kernels.grow_shape` (the default), else by the Python
    loop that the tests hold it to (the same shape and the same draws, bit for bit).
    """
    if num_modules < 1:
        raise ValueError(f"num_modules must be >= 1, got {num_modules}")
    # a margin above the overlap limit keeps grown shapes clearly valid
    closest = MIN_CENTRE_DISTANCE + 0.5 * (CONTACT_DISTANCE - MIN_CENTRE_DISTANCE)
    if compiled:
        positions = np.empty((num_modules, 2))
        kernels.grow_shape(rng, CONTACT_DISTANCE, closest, FULL_TURN, positions)
    else:
        positions = _grown_positions(num_modules, rng, closest)
    if num_modules > MAX_COORDINATE:  # beyond this, a shape may reach past the limit
        return Configuration.from_positions(positions, source="random configuration")
    # valid by construction (validating was a third of the time): every module touches its
    # anchor and keeps ``closest`` from the others, and a shape of N modules lies within N
    # diameters of the origin
    return Configuration(positions=positions, bonds=_touching_pairs(positions))


def _touching_pairs(positions: np.ndarray) -> frozenset[tuple[int, int]]:
    """``bonds_of(bond_matrix(positions))`` without the square matrix: the same distances
    (``pdist``'s, which ``bond_matrix`` lays out), in their condensed order, that of the pairs
    (i, j), i < j, row by row."""
    first, second = _upper_pairs(len(positions))
    touching = pdist(positions) <= BOND_DISTANCE
    return frozenset(zip(first[touching].tolist(), second[touching].tolist(), strict=True))


@functools.lru_cache(maxsize=16)
def _upper_pairs(num_modules: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(num_modules, k=1)``, kept per size (read only)."""
    first, second = np.triu_indices(num_modules, k=1)
    first.flags.writeable = second.flags.writeable = False
    return first, second


def _grown_positions(num_modules: int, rng: np.random.Generator, closest: float) -> np.ndarray:
    """The growth of :func:`random_configuration` in Python, the kernel's reference."""
    # Python floats, not small arrays (numpy's cost per call on arrays of a few rows would
    # be most of the time: some 26 draws make a shape of 12). The same draws
    # (``2 pi * random()`` is ``uniform(0, 2 pi)``'s arithmetic on the same double) and the
    # same arithmetic (numpy's cos and sin, each gap the root of x * x + y * y), so the same
    # shapes bit for bit (tests/freeform_reconfig/test_kernels.py pins them).
    xs, ys = [0.0], [0.0]
    while len(xs) < num_modules:
        anchor = int(rng.integers(len(xs)))
        angle = FULL_TURN * rng.random()
        x = xs[anchor] + float(CONTACT_DISTANCE * np.cos(angle))
        y = ys[anchor] + float(CONTACT_DISTANCE * np.sin(angle))
        if all(
            math.sqrt((px - x) * (px - x) + (py - y) * (py - y)) >= closest
            for px, py in zip(xs, ys, strict=True)
        ):
            xs.append(x)
            ys.append(y)
    return np.stack([np.array(xs), np.array(ys)], axis=-1)


def random_pair(num_modules: int, rng: np.random.Generator) -> tuple[Configuration, Configuration]:
    return random_configuration(num_modules, rng), random_configuration(num_modules, rng)
