"""The built-in configuration pairs and a generator of random valid configurations.

Every built-in shape has 12 modules. Pairs are ordered roughly from easy (one or two modules
must move a short way) to hard (most modules travel far), so curricula and benchmarks have
rungs; ``PAIR_DIFFICULTY`` records the order.
"""

from __future__ import annotations

import numpy as np

from .configuration import CONTACT_DISTANCE, MIN_CENTRE_DISTANCE, Configuration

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


def _blob() -> list[tuple[float, float]]:
    # three hexagonally packed rows of four: the most compact 12-module shape here
    return _line(4) + _line(4, y=ROW_HEIGHT, x0=0.5) + _line(4, y=2 * ROW_HEIGHT)


SHAPES: dict[str, list[tuple[float, float]]] = {
    "line": _line(12),
    # a line whose last module sits on top of its neighbour
    "hook": _line(11) + [(9.5, ROW_HEIGHT)],
    # a line with both end modules on top of their neighbours
    "arch": [(0.5, ROW_HEIGHT)] + _line(10, x0=1.0) + [(9.5, ROW_HEIGHT)],
    "L": _line(9) + _column(8.0, 1, 3),
    "T": _line(9) + _column(4.0, 1, 3),
    "U": _line(6) + _column(0.0, 1, 3) + _column(5.0, 1, 3),
    "square": _line(4) + _line(4, y=3.0) + _column(0.0, 1, 2) + _column(3.0, 1, 2),
    "ring": _ring(12),
    "blob": _blob(),
    "zigzag": _zigzag(12),
    "stairs": [(float((k + 1) // 2), float(k // 2)) for k in range(12)],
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


def shape(name: str) -> Configuration:
    if name not in SHAPES:
        raise ValueError(f"unknown shape {name!r}; known shapes: {sorted(SHAPES)}")
    return Configuration.from_positions(SHAPES[name], source=f"shape {name!r}")


def pair(name: str) -> tuple[Configuration, Configuration]:
    """The (start, target) of a built-in pair."""
    if name not in PAIRS:
        raise ValueError(
            f"pair: unknown pair name {name!r}; known pairs: {list(PAIRS) + [RANDOM_PAIR]}"
        )
    start, target = PAIRS[name]
    return shape(start), shape(target)


def random_configuration(num_modules: int, rng: np.random.Generator) -> Configuration:
    """A random valid connected configuration grown one module at a time.

    Each new module is placed touching a uniformly chosen module already placed, at a uniform
    angle (freeform: any contact point), and rejected if it overlaps another.
    """
    if num_modules < 1:
        raise ValueError(f"num_modules must be >= 1, got {num_modules}")
    positions = np.zeros((num_modules, 2))
    placed = 1
    while placed < num_modules:
        anchor = positions[rng.integers(placed)]
        angle = rng.uniform(0, 2 * np.pi)
        candidate = anchor + CONTACT_DISTANCE * np.array([np.cos(angle), np.sin(angle)])
        gaps = np.linalg.norm(positions[:placed] - candidate, axis=1)
        # a margin above the overlap limit keeps grown shapes clearly valid
        if gaps.min() >= MIN_CENTRE_DISTANCE + 0.5 * (CONTACT_DISTANCE - MIN_CENTRE_DISTANCE):
            positions[placed] = candidate
            placed += 1
    return Configuration.from_positions(positions, source="random configuration")


def random_pair(num_modules: int, rng: np.random.Generator) -> tuple[Configuration, Configuration]:
    return random_configuration(num_modules, rng), random_configuration(num_modules, rng)
