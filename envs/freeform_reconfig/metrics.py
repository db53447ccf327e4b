"""Congruence between two configurations, invariant to rigid motion, and robust to outliers.

Congruence is the share of modules that lie within ``CONGRUENCE_TOLERANCE`` of their slot after
the best rotation + translation (no reflection) and the best one-to-one assignment of modules
to slots. "Best" is robust: the rigid motion is fitted to the modules that agree with it
(trimmed ICP from several start rotations), so one misplaced module of twelve costs 1/12 and
does not spoil the alignment of the other eleven, as a least-squares fit to all would.

Topological congruence is the Jaccard index of the bond sets under the same assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from .configuration import Configuration

# A module counts as in place within a quarter diameter of its slot: well above the numerical
# noise of rolling, well below the one-diameter spacing of neighbouring slots.
CONGRUENCE_TOLERANCE = 0.25
# Start rotations of the robust fit; ICP converges from within about +-30 degrees.
START_ROTATIONS = 12
FIT_ITERATIONS = 8


@dataclass(frozen=True)
class CongruenceResult:
    congruence: float  # share of modules within tolerance of their slot, in [0, 1]
    topological_congruence: float  # Jaccard of bond sets under the assignment, in [0, 1]
    assignment: np.ndarray  # assignment[i] = target slot of module i
    rotation: np.ndarray  # 2 x 2, maps target coordinates onto the configuration's frame
    translation: np.ndarray  # 2


def kabsch(source: np.ndarray, destination: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (no reflection) and translation t minimising sum |R s + t - d|^2."""
    source_mean, destination_mean = source.mean(axis=0), destination.mean(axis=0)
    covariance = (source - source_mean).T @ (destination - destination_mean)
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, sign]) @ u.T
    return rotation, destination_mean - rotation @ source_mean


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _fit_from(
    points: np.ndarray, slots: np.ndarray, rotation: np.ndarray, tolerance: float
) -> tuple[int, float, np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed ICP from one start rotation; returns (inliers, residual, assignment, R, t)."""
    # Start translation from medians: unlike means, one far module barely moves them.
    translation = np.median(points, axis=0) - np.median(slots @ rotation.T, axis=0)
    n = len(points)
    for iteration in range(FIT_ITERATIONS):
        placed = slots @ rotation.T + translation
        rows, assignment = linear_sum_assignment(cdist(points, placed, "sqeuclidean"))
        residuals = np.linalg.norm(points - placed[assignment], axis=1)
        # Fit to the best-agreeing half at first, then to everything within tolerance of it.
        keep = np.argsort(residuals)[: max(2, (n + 1) // 2)]
        if iteration > 0:
            within = np.nonzero(residuals <= tolerance)[0]
            if len(within) >= 2:
                keep = within
        if n < 2:
            break
        rotation, translation = kabsch(slots[assignment[keep]], points[keep])
    placed = slots @ rotation.T + translation
    _, assignment = linear_sum_assignment(cdist(points, placed, "sqeuclidean"))
    residuals = np.linalg.norm(points - placed[assignment], axis=1)
    inliers = int(np.count_nonzero(residuals <= tolerance))
    return (
        inliers,
        float(residuals[residuals <= tolerance].sum()),
        assignment,
        rotation,
        translation,
    )


def congruence(
    configuration: Configuration | np.ndarray,
    target: Configuration | np.ndarray,
    *,
    tolerance: float = CONGRUENCE_TOLERANCE,
) -> CongruenceResult:
    """Robust, rigid-motion invariant similarity of ``configuration`` to ``target``.

    Accepts :class:`Configuration` objects or bare (N x 2) position arrays (bonds are then
    inferred from contact). Both must hold the same number of modules.
    """
    configuration = _as_configuration(configuration, "configuration")
    target = _as_configuration(target, "target")
    if configuration.num_modules != target.num_modules:
        raise ValueError(
            f"congruence: configuration has {configuration.num_modules} modules but target has "
            f"{target.num_modules}"
        )
    points, slots = configuration.positions, target.positions
    best = None
    for k in range(START_ROTATIONS):
        fit = _fit_from(points, slots, _rotation(2 * np.pi * k / START_ROTATIONS), tolerance)
        # more inliers first, then the tighter fit
        if best is None or (fit[0], -fit[1]) > (best[0], -best[1]):
            best = fit
    inliers, _, assignment, rotation, translation = best
    return CongruenceResult(
        congruence=inliers / configuration.num_modules,
        topological_congruence=topological_congruence(configuration, target, assignment),
        assignment=assignment,
        rotation=rotation,
        translation=translation,
    )


def topological_congruence(
    configuration: Configuration, target: Configuration, assignment: np.ndarray
) -> float:
    """Jaccard index of the bond sets, with module i standing in for slot assignment[i]."""
    mapped = {
        tuple(sorted((int(assignment[i]), int(assignment[j])))) for i, j in configuration.bonds
    }
    union = mapped | target.bonds
    return len(mapped & target.bonds) / len(union) if union else 1.0


def _as_configuration(value, name: str) -> Configuration:
    if isinstance(value, Configuration):
        return value
    return Configuration.from_positions(value, source=name, require_connected=False)
