"""Congruence between two configurations, invariant to rigid motion, and robust to outliers.

Congruence is the share of modules that lie within ``CONGRUENCE_TOLERANCE`` of their slot after
the best rotation + translation (no reflection) and the best one-to-one assignment of modules
to slots. "Best" is robust, RANSAC-like: every rigid motion that lays one pair of modules
exactly onto a pair of slots as far apart is scored by how many modules it puts near a slot;
the best few are refined by trimmed ICP with capped assignment costs. So one misplaced module
of twelve costs 1/12 and does not spoil the alignment of the other eleven, as a least-squares
fit to all would.

Topological congruence is the Jaccard index of the bond sets under the same assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .configuration import Configuration

# A module counts as in place within a quarter diameter of its slot: well above the numerical
# noise of rolling, well below the one-diameter spacing of neighbouring slots.
CONGRUENCE_TOLERANCE = 0.25
# Hypotheses come from anchor pairs: each of the first ANCHORS modules with each of the
# PARTNERS modules farthest from it (far apart, so the rotation is well determined; several,
# because a misplaced module is often the farthest). Some pair of two well-placed modules is
# then almost surely among them.
ANCHORS = 6
PARTNERS = 3
# Grid of start rotations always tried as well.
FALLBACK_ROTATIONS = 12
# At most this many hypotheses are scored (only large configurations have more).
MAX_HYPOTHESES = 4096
# Hypotheses refined by ICP, best-scored first.
REFINED_HYPOTHESES = 3
FIT_ITERATIONS = 4
# Assignment costs are capped at this many tolerances (see _inlier_first_assignment).
INLIER_CAP = 2.0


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


def _inlier_first_assignment(points: np.ndarray, placed: np.ndarray, cap: float) -> np.ndarray:
    """Optimal assignment on distances capped at ``cap``.

    Capping is what makes it robust: with plain (let alone squared) distances, bringing one
    far module to its own slot costs more than shifting a whole chain of well-placed modules
    one slot along, so the solver shifts the chain and half the good modules look misplaced.
    With the cap, every module beyond it costs the same wherever it goes, and the modules that
    agree keep their slots.
    """
    _, assignment = linear_sum_assignment(np.minimum(cdist(points, placed), cap))
    return assignment


def _hypotheses(points: np.ndarray, slots: np.ndarray, tolerance: float):
    """Rigid motions (R, t) that lay an anchor pair of modules exactly on a pair of slots."""
    point_gaps, slot_gaps = cdist(points, points), cdist(slots, slots)
    rotations, translations = [], []
    pairs = [
        (a, int(b))
        for a in range(min(len(points), ANCHORS))
        for b in np.argsort(-point_gaps[a])[:PARTNERS]
        if b != a
    ]
    for a, b in pairs:
        s, t = np.nonzero(np.abs(slot_gaps - point_gaps[a, b]) <= 2 * tolerance)
        keep = s != t
        s, t = s[keep], t[keep]
        along_points = points[b] - points[a]
        along_slots = slots[t] - slots[s]
        angles = np.arctan2(along_points[1], along_points[0]) - np.arctan2(
            along_slots[:, 1], along_slots[:, 0]
        )
        c, sn = np.cos(angles), np.sin(angles)
        rotation = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)  # (H, 2, 2)
        rotations.append(rotation)
        translations.append(points[a] - np.einsum("hij,hj->hi", rotation, slots[s]))
    # Fallback starts for shapes too unlike for any pair to match (a stretched line against
    # a blob): a grid of rotations, centred by medians (one far module barely moves them).
    angles = 2 * np.pi * np.arange(FALLBACK_ROTATIONS) / FALLBACK_ROTATIONS
    c, sn = np.cos(angles), np.sin(angles)
    grid = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)
    rotations.append(grid)
    translations.append(np.median(points, axis=0) - np.median(slots @ grid.transpose(0, 2, 1), 1))
    return np.concatenate(rotations), np.concatenate(translations)


def _fit_from(
    points: np.ndarray,
    slots: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    tolerance: float,
) -> tuple[int, float, np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed ICP from a start motion; returns (inliers, residual, assignment, R, t)."""
    cap = INLIER_CAP * tolerance
    for _ in range(FIT_ITERATIONS):
        placed = slots @ rotation.T + translation
        assignment = _inlier_first_assignment(points, placed, cap)
        residuals = np.linalg.norm(points - placed[assignment], axis=1)
        within = np.nonzero(residuals <= tolerance)[0]
        if len(within) < 2:
            break
        rotation, translation = kabsch(slots[assignment[within]], points[within])
    placed = slots @ rotation.T + translation
    assignment = _inlier_first_assignment(points, placed, cap)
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
    if len(points) == 1:
        rotations, translations = np.eye(2)[None], (points - slots)
    else:
        rotations, translations = _hypotheses(points, slots, tolerance)
    if len(rotations) > MAX_HYPOTHESES:  # large N: an even, deterministic subsample
        keep = np.linspace(0, len(rotations) - 1, MAX_HYPOTHESES).astype(int)
        rotations, translations = rotations[keep], translations[keep]
    # score: modules within the cap of some slot, each hypothesis's points taken into the
    # target's frame and looked up in one batched k-d tree query
    in_target_frame = np.einsum("hji,hnj->hni", rotations, points[None] - translations[:, None])
    gaps, _ = cKDTree(slots).query(
        in_target_frame.reshape(-1, 2), distance_upper_bound=INLIER_CAP * tolerance
    )
    scores = np.isfinite(gaps).reshape(len(rotations), -1).sum(axis=1)
    best = None
    for h in np.argsort(-scores, kind="stable")[:REFINED_HYPOTHESES]:
        fit = _fit_from(points, slots, rotations[h], translations[h], tolerance)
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
