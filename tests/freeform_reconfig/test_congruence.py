"""Congruence is the optimum over rigid motions and assignments: checked against a plain
exhaustive reference, for label invariance, against the env's own placement, and on
hand-computed cases."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist, pdist

import freeform_reconfig
from freeform_reconfig import library
from freeform_reconfig.configuration import MIN_CENTRE_DISTANCE
from freeform_reconfig.library import shape
from freeform_reconfig.metrics import CONGRUENCE_TOLERANCE, congruence, kabsch

TOL = CONGRUENCE_TOLERANCE
# The reference's refinement: capped-assignment ICP passes, caps in tolerances; at the
# REFERENCE_MINIMAX_CAPS passes also REFERENCE_MINIMAX_STEPS minimax steps.
REFERENCE_CAPS = (3.0, 2.0, 1.5, 1.0)
REFERENCE_MINIMAX_CAPS = (1.5,)
REFERENCE_MINIMAX_STEPS = 6
# The reference's second family of start motions: every module onto every slot, at every
# REFERENCE_ANGLE_STEP; the REFERENCE_GRID_REFINED best of them are refined as well.
REFERENCE_ANGLE_STEP = np.deg2rad(3.0)
REFERENCE_GRID_REFINED = 20


def _rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _rigid(points, angle, shift):
    return points @ _rotation(angle).T + shift


def _plain_kabsch(source, destination):
    """Least-squares rotation (no reflection) and translation, written out for the test."""
    source_mean, destination_mean = source.mean(0), destination.mean(0)
    u, _, vt = np.linalg.svd((source - source_mean).T @ (destination - destination_mean))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, d]) @ u.T
    return rotation, destination_mean - rotation @ source_mean


def _inliers(points, slots, rotation, translation):
    """Most modules within TOL of a slot under a one-to-one assignment. Modules and slots are
    at least MIN_CENTRE_DISTANCE > 2 TOL apart, so no two modules are within TOL of one slot
    and the maximum matching is simply the modules with a slot within TOL."""
    return int((cdist(points, slots @ rotation.T + translation).min(axis=1) <= TOL).sum())


def _weighted_kabsch(source, destination, weights):
    """Weighted least-squares rotation (no reflection) and translation, written out."""
    weights = weights / weights.sum()
    source_mean, destination_mean = weights @ source, weights @ destination
    covariance = (weights[:, None] * (source - source_mean)).T @ (destination - destination_mean)
    u, _, vt = np.linalg.svd(covariance)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, d]) @ u.T
    return rotation, destination_mean - rotation @ source_mean


def _reference_refine(points, slots, rotation, translation):
    """Capped-assignment ICP (assign on distances capped at cap, Kabsch on the pairs within
    it), with minimax steps on the pairs within each REFERENCE_MINIMAX_CAPS (Lawson: weights times
    residuals) and an ICP pass at TOL after them. Returns the best inlier count of every
    motion visited."""
    best = _inliers(points, slots, rotation, translation)
    for cap in REFERENCE_CAPS:
        distances = cdist(points, slots @ rotation.T + translation)
        rows, cols = linear_sum_assignment(np.minimum(distances, cap * TOL))
        close = distances[rows, cols] <= cap * TOL
        if close.sum() < 2:
            return best
        if cap in REFERENCE_MINIMAX_CAPS:
            modules, assigned = rows[close], cols[close]
            weights = np.ones(len(modules))
            for _ in range(REFERENCE_MINIMAX_STEPS):
                minimax = _weighted_kabsch(slots[assigned], points[modules], weights)
                best = max(best, _inliers(points, slots, *minimax))
                residuals = np.linalg.norm(
                    points[modules] - slots[assigned] @ minimax[0].T - minimax[1], axis=1
                )
                weights = weights * residuals + 1e-12
            best = max(best, _icp_pass(points, slots, *minimax))
        rotation, translation = _plain_kabsch(slots[cols[close]], points[rows[close]])
        best = max(best, _inliers(points, slots, rotation, translation))
    return best


def _icp_pass(points, slots, rotation, translation):
    """One least-squares pass on the pairs within TOL; the inliers after it."""
    distances = cdist(points, slots @ rotation.T + translation)
    rows, cols = linear_sum_assignment(np.minimum(distances, TOL))
    close = distances[rows, cols] <= TOL
    if close.sum() < 2:
        return 0
    return _inliers(points, slots, *_plain_kabsch(slots[cols[close]], points[rows[close]]))


def _exhaustive_congruence(points, slots):
    """Best inlier count, by brute force: every module pair against every slot pair whose gap
    matches within 2 TOL (the pair laid on the pair, midpoint on midpoint), the identity, and
    every module onto every slot at every REFERENCE_ANGLE_STEP; each start refined."""
    n = len(points)
    best = _reference_refine(points, slots, np.eye(2), np.zeros(2))
    best = max(best, 1)  # any module onto any slot
    for a in range(n):
        for b in range(a + 1, n):
            module_gap = np.linalg.norm(points[b] - points[a])
            for s in range(n):
                for t in range(n):
                    slot_gap = np.linalg.norm(slots[t] - slots[s])
                    if s == t or abs(module_gap - slot_gap) > 2 * TOL:
                        continue
                    along_p, along_s = points[b] - points[a], slots[t] - slots[s]
                    angle = np.arctan2(along_p[1], along_p[0]) - np.arctan2(along_s[1], along_s[0])
                    rotation = _rotation(angle)
                    shift = (points[a] + points[b]) / 2 - rotation @ (slots[s] + slots[t]) / 2
                    best = max(best, _reference_refine(points, slots, rotation, shift))
    # a second, independent family: rotations on a grid, each module exactly on each slot
    module, slot = np.divmod(np.arange(n * n), n)
    starts = []
    for angle in np.arange(0.0, 2 * np.pi, REFERENCE_ANGLE_STEP):
        placed = slots @ _rotation(angle).T
        shifted = placed[None] + (points[module] - placed[slot])[:, None]  # (n * n, n, 2)
        gaps = np.linalg.norm(points[None, :, None] - shifted[:, None], axis=3).min(axis=2)
        counts = (gaps <= TOL).sum(axis=1)
        starts += [(int(c), angle, i, j) for c, i, j in zip(counts, module, slot, strict=True)]
    starts.sort(key=lambda start: -start[0])
    for _, angle, i, j in starts[:REFERENCE_GRID_REFINED]:
        rotation = _rotation(angle)
        best = max(
            best, _reference_refine(points, slots, rotation, points[i] - rotation @ slots[j])
        )
    return best


def _displaced(target, count, rng):
    """``target`` with ``count`` modules moved off their slots (to free, valid places)."""
    positions = target.copy()
    low, high = positions.min(0) - 3.0, positions.max(0) + 3.0
    for module in rng.choice(len(positions), size=count, replace=False):
        while True:
            candidate = rng.uniform(low, high)
            others = np.delete(positions, module, axis=0)
            off_slot = np.linalg.norm(target[module] - candidate) > 2 * TOL
            if off_slot and np.linalg.norm(others - candidate, axis=1).min() >= 1.0:
                positions[module] = candidate
                break
    return positions


def _moved_and_relabelled(positions, rng):
    order = rng.permutation(len(positions))
    return _rigid(positions, rng.uniform(0, 2 * np.pi), rng.uniform(-6, 6, 2))[order]


def _count(points, target):
    return round(congruence(points, target).congruence * len(points))


def _achieved(points, target):
    """The score, checked to be achieved by the reported motion and assignment."""
    result = congruence(points, target)
    placed = target @ result.rotation.T + result.translation
    within = np.linalg.norm(points - placed[result.assignment], axis=1) <= TOL
    assert sorted(result.assignment) == list(range(len(points))), "one slot per module"
    assert within.sum() == round(result.congruence * len(points)), "the score is achieved"
    return int(within.sum())


def _assert_at_least_the_reference(points, target, expected=None):
    """Never below the exhaustive reference (both are achieved motions, so both are lower
    bounds of the optimum: the search may find one the reference's refinement misses)."""
    expected = _exhaustive_congruence(points, target) if expected is None else expected
    assert _achieved(points, target) >= expected


# --- the exhaustive reference ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["line_to_L", "L_to_T"])
def test_library_pairs_never_below_the_exhaustive_reference(name):
    start, target = (c.positions for c in library.pair(name))
    _assert_at_least_the_reference(start, target)


@pytest.mark.parametrize("displaced", range(7))
def test_displaced_moved_relabelled_random_shapes_never_below_the_reference(displaced):
    rng = np.random.default_rng(100 + displaced)
    target = library.random_configuration(9, rng).positions
    points = _moved_and_relabelled(_displaced(target, displaced, rng), rng)
    expected = _exhaustive_congruence(points, target)
    assert expected >= len(target) - displaced, "the reference must find the undisplaced rest"
    _assert_at_least_the_reference(points, target, expected)


@pytest.mark.parametrize("name, displaced", [("T", 3), ("zigzag", 5)])
def test_displaced_moved_relabelled_library_shapes_never_below_the_reference(name, displaced):
    rng = np.random.default_rng(200 + displaced)
    target = shape(name).positions
    points = _moved_and_relabelled(_displaced(target, displaced, rng), rng)
    _assert_at_least_the_reference(points, target)


@pytest.mark.parametrize("seed", range(2))
def test_random_pairs_never_below_the_exhaustive_reference(seed):
    start, target = (c.positions for c in library.random_pair(9, np.random.default_rng(seed)))
    _assert_at_least_the_reference(start, target)


# --- the issue's examples, invariances and the env's placement --------------------------------


def _issue_line():
    line = np.array([[k, 0.0] for k in range(12)])
    moved = line.copy()
    moved[9:] = [[4, 10], [5, 10], [6, 10]]
    return line, moved


def test_three_modules_lifted_off_a_line_leave_nine_in_place():
    line, moved = _issue_line()
    assert congruence(moved, line).congruence == pytest.approx(0.75)


def test_the_same_rotated_by_twenty_degrees_still_leaves_nine():
    line, moved = _issue_line()
    assert congruence(_rigid(moved, np.deg2rad(20), [0.0, 0.0]), line).congruence == (
        pytest.approx(0.75)
    )


@pytest.mark.parametrize("name", ["zigzag", "L", "blob"])
def test_relabelling_never_changes_the_score(name):
    rng = np.random.default_rng(5)
    target = shape(name).positions
    points = _moved_and_relabelled(_displaced(target, 3, rng), rng)
    counts = {_count(points[rng.permutation(12)], target) for _ in range(15)}
    counts |= {_count(points, target[rng.permutation(12)]) for _ in range(15)}
    assert len(counts) == 1, counts


def _on_their_slots(env):
    gaps = env.configuration().positions - env.target_configuration().positions
    return int((np.linalg.norm(gaps, axis=1) <= env.slot_tolerance).sum())


@pytest.mark.parametrize("name", ["line_to_ring", "line_to_blob", "square_to_blob", "random"])
def test_never_below_the_modules_the_env_has_on_their_slots(name):
    from freeform_reconfig.policies import RandomPolicy

    env = freeform_reconfig.parallel_env(pair=name)
    observations, _ = env.reset(seed=0)
    policy = RandomPolicy(seed=0)
    for _ in range(3):  # at reset, then after some random steps
        result = congruence(env.configuration(), env.target_configuration())
        assert _on_their_slots(env) <= round(result.congruence * env.num_modules)
        for _ in range(20):
            observations, *_ = env.step(policy(observations))


def test_the_reported_motion_and_assignment_achieve_the_score():
    rng = np.random.default_rng(11)
    target = shape("T").positions
    points = _moved_and_relabelled(_displaced(target, 4, rng), rng)
    result = congruence(points, target)
    assert sorted(result.assignment) == list(range(12)), "one slot per module"
    placed = target @ result.rotation.T + result.translation
    within = np.linalg.norm(points - placed[result.assignment], axis=1) <= TOL
    assert within.sum() == round(result.congruence * 12)
    assert np.allclose(result.rotation @ result.rotation.T, np.eye(2))
    assert np.linalg.det(result.rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("tolerance", [0.0, -0.1, 0.5])
def test_tolerances_the_search_cannot_honour_are_refused(tolerance):
    with pytest.raises(ValueError, match="tolerance must lie in"):
        congruence(shape("L"), shape("L"), tolerance=tolerance)


def test_a_single_module_is_always_in_place():
    assert congruence([[3.0, 4.0]], [[-1.0, 2.0]]).congruence == 1.0


# --- hand-computed cases ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["L", "T", "ring", "blob", "zigzag"])
@pytest.mark.parametrize("angle", [0.0, 0.7, 2.5, -1.9])
def test_rotated_translated_relabelled_copy_is_fully_congruent(name, angle):
    target = shape(name)
    order = np.random.default_rng(0).permutation(target.num_modules)
    moved = _rigid(target.positions, angle, [4.2, -7.5])[order]
    result = congruence(moved, target)
    assert result.congruence == 1.0
    assert result.topological_congruence == 1.0
    if name in ("L", "T"):  # no rotational symmetry: the assignment is unique
        assert np.array_equal(result.assignment, order), "module i must map to its own slot"


@pytest.mark.parametrize("displaced", [0, 4, 11])
def test_one_displaced_module_costs_one_twelfth(displaced):
    target = shape("L")
    positions = target.positions.copy()
    positions[displaced] += [0.3, 3.0]  # lifted off the L, clear of every slot
    result = congruence(_rigid(positions, 1.1, [3.3, -2.0]), target)
    assert result.congruence == pytest.approx(11 / 12)


def test_mirror_image_is_not_a_rigid_motion():
    target = shape("L")
    mirrored = target.positions * [-1, 1]
    assert congruence(mirrored, target).congruence < 1.0


def test_topological_congruence_is_the_jaccard_of_bond_sets():
    # a line of three against a triangle: bonds {01, 12} vs {01, 12, 02}
    line = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    triangle = np.array([[0, 0], [1, 0], [0.5, np.sqrt(3) / 2]])
    result = congruence(line, triangle)
    assert result.topological_congruence == pytest.approx(2 / 3)


def test_congruence_rejects_size_mismatch():
    with pytest.raises(ValueError, match="12 modules but target has 11"):
        congruence(shape("L"), shape("L").positions[:11])


def test_kabsch_recovers_a_known_motion():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(6, 2))
    rotation, translation = kabsch(points, _rigid(points, 0.4, [1.0, 2.0]))
    assert np.allclose(rotation, _rotation(0.4))
    assert np.allclose(translation, [1.0, 2.0])


@pytest.mark.parametrize("name", ["L", "T", "U", "ring", "blob", "zigzag", "stairs"])
def test_any_single_misplaced_module_costs_exactly_one_twelfth(name):
    target = shape(name)
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 12:
        positions = target.positions.copy()
        module = rng.integers(12)
        positions[module] += rng.uniform(-5, 5, 2)
        clear_of_slots = np.linalg.norm(target.positions - positions[module], axis=1).min() > 0.6
        if not clear_of_slots or pdist(positions).min() < MIN_CENTRE_DISTANCE:
            continue
        moved = _rigid(positions, rng.uniform(0, 2 * np.pi), rng.uniform(-9, 9, 2))
        assert congruence(moved, target).congruence == pytest.approx(11 / 12), (module, positions)
        checked += 1


def test_a_misplaced_module_beside_the_chain_does_not_shift_the_others():
    # module 11 of the L rests at (7, 1), touching the base: a squared-distance assignment
    # would rather slide the column's modules one slot along than leave slot (8, 3) empty
    target = shape("L")
    positions = target.positions.copy()
    positions[11] = [7.0, 1.0]
    assert congruence(positions, target).congruence == pytest.approx(11 / 12)


def test_a_refinement_budget_gives_a_flagged_lower_bound():
    from freeform_reconfig.library import random_pair

    rng = np.random.default_rng(5)
    start, target = random_pair(24, rng)
    exact = congruence(start, target)
    budgeted = congruence(start, target, max_refinements=1)
    assert exact.exact and not budgeted.exact
    assert budgeted.congruence <= exact.congruence
    assert congruence(start, target, max_refinements=10**9).congruence == exact.congruence
    with pytest.raises(ValueError, match="max_refinements"):
        congruence(start, target, max_refinements=0)


def test_a_cached_target_raster_gives_the_cold_search_result():
    """Rasters are shared between calls with the same target (`metrics._slot_raster`): a
    warm call, after other targets and after the caller changed its array, scores as a cold
    one does, motion and assignment included."""
    from freeform_reconfig import metrics

    rng = np.random.default_rng(5)
    pairs = (
        [c.positions for c in library.random_pair(12, rng)],
        [c.positions for c in library.random_pair(12, rng)],
    )
    cold = []
    for start, target in pairs:
        metrics._RASTER_CACHE.clear()
        cold.append(congruence(start, target))
    for (start, target), expected in zip(pairs * 2, cold * 2, strict=True):
        given = target.copy()
        warm = congruence(start, given)
        given += 100.0  # the cached raster holds its own copy
        assert warm.congruence == expected.congruence
        np.testing.assert_array_equal(warm.rotation, expected.rotation)
        np.testing.assert_array_equal(warm.translation, expected.translation)
        np.testing.assert_array_equal(warm.assignment, expected.assignment)
    assert 1 <= len(metrics._RASTER_CACHE) <= metrics._RASTER_CACHE_SIZE
