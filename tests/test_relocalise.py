"""Relocalising a lost robot against its map (slamcore.relocalise): the pose algebra, the fix and
its covariance against seeded Monte-Carlo runs, and the verdicts between re-mapping, relocalising
and waiting."""

import math

import numpy as np
import pytest

from slamcore import EkfSlam, FilterConfig, Observation, motion, observe
from slamcore.angles import wrap_angle
from slamcore.consistency import chi2_bounds, nees, pose_error
from slamcore.models import compose_odometry, compose_poses, invert_pose
from slamcore.relocalise import MapUpkeep, Relocaliser

LANDMARKS = np.array([[4.0, 1.0], [2.0, 5.0], [-3.0, 4.0], [-4.0, -2.0], [1.0, -4.0], [6.0, -3.0]])
V_STD, W_STD, R_STD, B_STD = 0.05, 0.02, 0.1, 0.02


def numeric_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        dx = np.zeros_like(x)
        dx[i] = eps
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return np.stack(cols, axis=1)


def test_pose_composition_and_inversion_have_the_jacobians_of_their_numerical_derivatives():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=3) * [2, 2, 2], rng.normal(size=3) * [2, 2, 2]
        pose, ja, jb = compose_poses(a, b)
        np.testing.assert_allclose(ja, numeric_jacobian(lambda x: compose_poses(x, b)[0], a), atol=1e-8)
        np.testing.assert_allclose(jb, numeric_jacobian(lambda x: compose_poses(a, x)[0], b), atol=1e-8)
        inv, j = invert_pose(a)
        np.testing.assert_allclose(j, numeric_jacobian(lambda x: invert_pose(x)[0], a), atol=1e-8)
        back, _, _ = compose_poses(a, inv)
        np.testing.assert_allclose([back[0], back[1], wrap_angle(back[2])], 0.0, atol=1e-12)
        stack = rng.normal(size=(4, 3))  # a stack of poses composes row by row
        poses, jas, jb_stack = compose_poses(a, stack)
        for row, p_row, ja_row in zip(stack, poses, jas):
            p1, ja1, jb1 = compose_poses(a, row)
            np.testing.assert_array_equal(p_row, p1)
            np.testing.assert_array_equal(ja_row, ja1)
            np.testing.assert_array_equal(jb_stack, jb1)
        # composing with b and then b^-1 returns to a
        there, _, _ = compose_poses(pose, invert_pose(b)[0])
        np.testing.assert_allclose([*there[:2], wrap_angle(there[2] - a[2])], [*a[:2], 0.0], atol=1e-12)


def test_each_scan_pose_relative_to_now_is_the_inverse_of_the_odometry_composed_since_it():
    reloc = Relocaliser(5, V_STD, W_STD)
    rng = np.random.default_rng(1)
    controls = []
    for k in range(5):
        for _ in range(k + 2):  # an uneven number of steps between scans
            c = (float(rng.uniform(0.2, 1.0)), float(rng.uniform(-0.5, 0.5)), 0.1, V_STD, W_STD)
            reloc.odometry_sink(c)
            controls.append(c)
        reloc.scan([Observation(3.0, 0.1, 0)], R_STD ** 2, B_STD ** 2)
        controls.append(None)  # where the scan was
    for c in [(0.5, 0.3, 0.1, V_STD, W_STD)] * 3:  # and steps after the last one
        reloc.odometry_sink(c)
        controls.append(c)
    d, joint = reloc._relative_poses()
    scan_at = [i for i, c in enumerate(controls) if c is None]
    for j, at in enumerate(scan_at):
        since = [c for c in controls[at:] if c is not None]
        v, w, dt, sv, sw = (np.array(x) for x in zip(*since))
        ahead, cov = compose_odometry(v, w, dt, sv, sw)
        back, jinv = invert_pose(ahead)
        np.testing.assert_allclose(d[j], back, atol=1e-12)
        np.testing.assert_allclose(joint[3 * j:3 * j + 3, 3 * j:3 * j + 3], jinv @ cov @ jinv.T, atol=1e-12)
    # the joint covariance, cross terms included: the scan poses' Jacobian to every control, numerically
    steps = [c for c in controls if c is not None]

    def scan_poses(u):
        poses, pose = [], np.zeros(3)
        it = iter(u.reshape(-1, 2))
        for c in controls:
            if c is None:
                poses.append(pose)
            else:
                pose = motion(pose, *next(it), c[2])
        inv, _ = invert_pose(pose)
        return np.concatenate([compose_poses(inv, p)[0] for p in poses])

    J = numeric_jacobian(scan_poses, np.array([c[:2] for c in steps]).ravel())
    Q = np.diag([x for c in steps for x in (c[3] ** 2, c[4] ** 2)])
    np.testing.assert_allclose(joint, J @ Q @ J.T, atol=1e-9)


def lost_robot_window(rng, window=10, truth_start=(0.0, 0.0, 0.3), odometry_noise=True, landmarks=LANDMARKS):
    """A robot driving an arc through LANDMARKS, sighting each within 7 m every step; returns the
    relocaliser after ``window`` scans and the true pose now."""
    reloc = Relocaliser(window, V_STD, W_STD)
    pose = np.array(truth_start)
    for _ in range(window):
        v, w = 0.8, 0.25
        tv = v + (rng.normal(0, V_STD) if odometry_noise else 0.0)
        tw = w + (rng.normal(0, W_STD) if odometry_noise else 0.0)
        pose = motion(pose, tv, tw, 0.1)
        reloc.odometry_sink((v, w, 0.1, None, None))  # the stds the relocaliser was given
        obs = []
        for lid, m in enumerate(landmarks):
            r, b = observe(pose, m)
            if r < 7.0:
                obs.append(Observation(r + rng.normal(0, R_STD), wrap_angle(b + rng.normal(0, B_STD)), lid))
        reloc.scan(obs, R_STD ** 2, B_STD ** 2)
    return reloc, pose


def filter_with_map(pose, landmarks=LANDMARKS, map_std=1e-3, pose_std=0.01):
    n = len(landmarks)
    mean = np.r_[pose, landmarks.ravel()]
    cov = np.diag(np.r_[[pose_std ** 2] * 3, [map_std ** 2] * (2 * n)])
    return EkfSlam.from_prior(FilterConfig(range_std=R_STD, bearing_std=B_STD), mean, cov, range(n))


@pytest.mark.parametrize("slip", [0.5, 2.0, -3.0])
def test_a_lost_robot_is_found_at_its_true_pose_within_the_fix_covariance(slip):
    """Seeded Monte-Carlo: a filter sure of a pose 1 m and ``slip`` rad off; the window's fix is
    where the robot is, and its error's NEES averages to the 3-dof chi-square band."""
    runs = 100
    rng = np.random.default_rng(7)
    scores = []
    for _ in range(runs):
        reloc, truth = lost_robot_window(rng)
        lost = np.r_[truth[:2] + [1.0, 0.0], wrap_angle(truth[2] + slip)]
        verdict = reloc.assess(filter_with_map(lost), due=[0], recent=3)
        assert verdict.action == "relocalise"
        fix = verdict.fix
        scores.append(nees(pose_error(fix.pose, truth), fix.cov))
    lo, hi = chi2_bounds(3, runs)
    assert lo <= np.mean(scores) <= hi, np.mean(scores)


def test_a_misplaced_landmark_is_remapped_when_the_pose_agrees_with_the_others():
    rng = np.random.default_rng(11)
    reloc, truth = lost_robot_window(rng)
    moved = LANDMARKS.copy()
    moved[0] += [1.0, 0.5]  # landmark 0 is wrong in the map, the pose is right
    assert reloc.assess(filter_with_map(truth, moved), due=[0], recent=3).action == "remap"


def test_a_lost_robot_waits_a_window_for_a_fix_before_falling_back_to_remapping():
    """Sightings no pose explains (the map is wrong everywhere): no fix, so the landmarks are kept
    for a window's worth of assessments, then re-mapped, and the wait starts again."""
    rng = np.random.default_rng(5)
    reloc, truth = lost_robot_window(rng, window=6)
    wrong = LANDMARKS + rng.normal(0, 1.5, LANDMARKS.shape)
    ekf = filter_with_map(truth, wrong)
    actions = [reloc.assess(ekf, due=[0], recent=3).action for _ in range(8)]
    assert actions == ["wait"] * 6 + ["remap", "wait"]


def test_with_one_landmark_in_the_window_nothing_can_be_fixed_so_it_is_remapped_at_once():
    rng = np.random.default_rng(2)
    one = LANDMARKS[:1]
    reloc, truth = lost_robot_window(rng, landmarks=one)
    lost = np.r_[truth[:2], truth[2] + 1.0]
    assert reloc.assess(filter_with_map(lost, one), due=[0], recent=3).action == "remap"


def test_relocalising_moves_the_robot_and_keeps_the_map():
    rng = np.random.default_rng(4)
    ekf = filter_with_map(np.zeros(3))
    for _ in range(5):  # correlate robot and map
        ekf.predict(0.5, 0.1, 0.1)
        ekf.update([Observation(*observe(ekf.pose, m), lid) for lid, m in enumerate(LANDMARKS)])
    mean, cov = ekf.mean.copy(), ekf.cov
    new_cov = np.diag([0.01, 0.02, 0.003])
    ekf.relocalise([1.0, 2.0, 7.0], new_cov)
    np.testing.assert_allclose(ekf.pose, [1.0, 2.0, wrap_angle(7.0)])
    np.testing.assert_array_equal(ekf.mean[3:], mean[3:])
    after = ekf.cov
    np.testing.assert_allclose(after[:3, :3], new_cov)
    np.testing.assert_array_equal(after[3:, :3], 0.0)
    np.testing.assert_array_equal(after[3:, 3:], cov[3:, 3:])
    for bad in (([1.0, 2.0], new_cov), ([1.0, math.nan, 0.0], new_cov), ([0.0, 0.0, 0.0], np.eye(2))):
        with pytest.raises(ValueError, match="finite pose"):
            ekf.relocalise(*bad)
    del rng


def test_map_upkeep_without_a_window_remaps_as_the_rejection_streaks_say():
    ekf = filter_with_map(np.zeros(3))
    upkeep = MapUpkeep(remap_after=2)
    seen = [Observation(9.0, 0.0, 0)]  # landmark 0 is at 4.1 m: rejected
    results = []
    for _ in range(3):
        upkeep.odometry(0.0, 0.0, 0.1)
        results.append(upkeep.after_scan(ekf, seen, ekf.update(seen), R_STD ** 2, B_STD ** 2).remapped)
    assert results == [[], [0], []]  # removed after two rejections; the third sighting maps it afresh
    assert ekf.has_landmark(0) and ekf.landmark(0)[0] == pytest.approx([9.0, 0.0], abs=1e-9)


def test_odometry_beyond_what_the_window_holds_drops_the_scans_it_can_no_longer_relate_to_now():
    reloc = Relocaliser(4, V_STD, W_STD, max_steps=10)
    seen = [Observation(3.0, 0.1, 0)]
    for steps in (3, 3, 10, 2):  # the third gap fills the bound: older steps may have been dropped
        for _ in range(steps):
            reloc.odometry_sink((0.5, 0.1, 0.1, None, None))
        reloc.scan(seen, R_STD ** 2, B_STD ** 2)
    d, _ = reloc._relative_poses()
    assert len(d) == 2  # the scan after the long gap and the one after it
    np.testing.assert_allclose(d[1], 0.0)
    ahead, _ = compose_odometry(*(np.full(2, x) for x in (0.5, 0.1, 0.1, V_STD, W_STD)))
    np.testing.assert_allclose(d[0], invert_pose(ahead)[0], atol=1e-12)


def test_a_fix_does_not_depend_on_the_number_of_blas_threads_of_the_process_it_is_made_in():
    """A replay in-process (BLAS threads as the machine has) and over Zenoh (one BLAS thread per
    node) must give the same bytes; LAPACK's factorisations of a window's stacked sightings round
    differently with the thread count unless the relocaliser pins it."""
    from threadpoolctl import threadpool_limits

    reloc, truth = lost_robot_window(np.random.default_rng(8), window=40)
    lost = np.r_[truth[:2] + [1.0, 0.0], wrap_angle(truth[2] + 1.0)]
    fixes = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            fixes.append(reloc.assess(filter_with_map(lost), due=[0], recent=3).fix)
    assert fixes[0] is not None
    np.testing.assert_array_equal(fixes[0].pose, fixes[1].pose)
    np.testing.assert_array_equal(fixes[0].cov, fixes[1].cov)


def slipping_run(seed: int, slip: float, steps: int = 30, slip_at: int = 10):
    """A filter sure of its map (LANDMARKS) and pose; the robot's heading slips by ``slip`` at step
    ``slip_at`` without the odometry knowing. Landmark 10 is mapped at the start, from the right
    pose; landmark 11 is first seen after the slip, from the lost pose. Runs until the robot is
    relocalised (or ``steps``); returns the filter, the upkeep outcomes and the true positions of
    10 and 11."""
    rng = np.random.default_rng(seed)
    extra = {10: np.array([3.0, 3.0]), 11: np.array([1.0, 5.5])}
    truth = np.array([0.0, 0.0, 0.3])
    ekf = filter_with_map(truth)
    upkeep = MapUpkeep(remap_after=3, window=20, config=ekf.config)
    done = []
    for step in range(steps):
        v, w = 0.8, 0.25
        truth = motion(truth, v + rng.normal(0, V_STD), w + rng.normal(0, W_STD), 0.1)
        if step == slip_at:
            truth[2] = wrap_angle(truth[2] + slip)
        ekf.predict(v, w, 0.1, V_STD, W_STD)
        upkeep.odometry(v, w, 0.1, V_STD, W_STD)
        visible = list(enumerate(LANDMARKS)) + [(10, extra[10])] + ([(11, extra[11])] if step > slip_at else [])
        obs = []
        for lid, m in visible:
            r, b = observe(truth, m)
            if r < 7.0:
                obs.append(Observation(r + rng.normal(0, R_STD), wrap_angle(b + rng.normal(0, B_STD)), lid))
        done.append(upkeep.after_scan(ekf, obs, ekf.update(obs), R_STD ** 2, B_STD ** 2))
        if done[-1].fix is not None:
            break
    return ekf, done, extra


@pytest.mark.parametrize("slip", [0.6, -1.5])
def test_a_landmark_mapped_from_the_lost_pose_moves_with_the_robot_when_it_is_found(slip):
    """The fix moves the robot; landmark 11, mapped from the lost pose, moves with it (else it would
    stay where the lost pose put it, metres off); landmark 10, mapped from the right pose before the
    slip, stays. Both are then where they are, within their covariance."""
    ekf, done, extra = slipping_run(3, slip)
    fixes = [d for d in done if d.fix is not None]
    assert len(fixes) == 1
    assert fixes[0].carried == [11]
    for lid in (10, 11):
        mean, cov = ekf.landmark(lid)
        assert nees(mean - extra[lid], cov) < 13.8, (lid, mean, extra[lid])
