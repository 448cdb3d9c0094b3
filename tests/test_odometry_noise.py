"""The short-term odometry noise (FilterConfig.odometry_noise_windows): its variance over each
fitted window, and the fallback to the full noise, which must equal the filter that ran with the
full noise all along."""

import json
import math

import msgspec
import numpy as np
import pytest

from schemas.calibration import NOMINAL_MRCLAM
from schemas.errors import CalibrationError, ScenarioError
from schemas.scenario import parse_scenario
from slamcore import EkfSlam, FilterConfig, Observation, observe
from slamcore.models import short_window_noise
from zslam.importers import noise_window_ratios

WINDOWS = ((1.0, 0.5, 0.8), (4.0, 0.75, 0.9), (16.0, 1.0, 1.0))
STRONG = ((1.0, 0.4, 0.3), (4.0, 0.5, 0.45), (16.0, 1.0, 1.0))  # short-term noise well below the full


def accumulated(windows, t: float, dt: float = 1e-3) -> tuple[float, float]:
    """The variance factors summed over t seconds of steps of dt, over t: the fitted ratio squared."""
    steps = np.arange(0.0, t, dt)
    q = np.array([short_window_noise(windows, s) for s in steps])
    return tuple(q.sum(axis=0) * dt / t)


def test_the_noise_summed_since_a_sighting_is_what_was_fitted_over_each_window():
    for w, rv, rw in WINDOWS:
        v, om = accumulated(WINDOWS, w)
        assert v == pytest.approx(rv * rv, rel=2e-3) and om == pytest.approx(rw * rw, rel=2e-3)
    assert short_window_noise(WINDOWS, 0.2) == pytest.approx((0.25, 0.64))  # before the first window: its ratio
    assert short_window_noise(WINDOWS, 100.0) == (1.0, 1.0)  # after the last: the messages' noise
    # towards the last window the steps add more than the white model, to reach its variance there
    assert short_window_noise(WINDOWS, 15.0)[0] > 1.0
    # never less than the smallest fitted ratio, where the sigma falls with the window
    steps = [short_window_noise(((1.0, 1.0, 0.3), (4.0, 0.2, 1.0)), t) for t in np.linspace(0, 6, 121)]
    assert all(v >= 0.04 - 1e-12 and om >= 0.09 - 1e-12 for v, om in steps)


def drive(ekf: EkfSlam, steps: int, omega: float = 0.3, slip: float = 0.0) -> np.ndarray:
    """Predicts of 0.1 s at 0.5 m/s; returns the true pose after them (turning ``slip`` faster)."""
    pose = ekf.pose.copy()
    for _ in range(steps):
        ekf.predict(0.5, omega, 0.1, 0.2, 0.1)
        pose = np.array([pose[0] + 0.05 * math.cos(pose[2]), pose[1] + 0.05 * math.sin(pose[2]),
                         pose[2] + (omega + slip) * 0.1])
    return pose


LANDMARKS = {1: (3.0, 1.0), 2: (2.0, -2.0), 3: (-1.0, 3.0), 4: (4.0, 4.0)}


def sightings(pose) -> list[Observation]:
    return [Observation(*observe(pose, xy).tolist(), lid) for lid, xy in LANDMARKS.items()]


@pytest.mark.parametrize("turn_bias, slip", [(None, 0.05), (0.02, 0.085)])  # slip: beyond the short-term
@pytest.mark.parametrize("fej", [False, True])  # noise's gate for 4 s, inside the full noise's
def test_a_scan_the_short_term_noise_does_not_explain_is_fused_as_with_the_full_noise(turn_bias, slip, fej):
    base = dict(range_std=0.05, bearing_std=0.01, turn_bias_std=turn_bias, first_estimate_jacobians=fej)
    short = EkfSlam(FilterConfig(odometry_noise_windows=STRONG, **base))
    full = EkfSlam(FilterConfig(**base))
    for ekf in (short, full):  # map the landmarks, then drive blind with a slip of the heading
        ekf.update(sightings(ekf.pose))
        drive(ekf, 5)
        ekf.update(sightings(ekf.pose))
    truth = drive(short, 40, slip=slip)
    drive(full, 40)
    # the short-term noise is smaller, and what it left out is exactly the difference
    assert np.trace(short.pose_cov) < np.trace(full.pose_cov)
    r = short.config.robot_states
    gap = full.cov.copy()
    gap[:r, :r] -= short._fallback
    assert np.allclose(short.cov, gap, rtol=0, atol=1e-12)
    res_short = short.update(sightings(truth))
    res_full = full.update(sightings(truth))
    assert short.fallbacks == 1 and res_short.accepted == res_full.accepted and len(res_full.accepted) >= 3
    assert np.allclose(short.mean, full.mean, rtol=0, atol=1e-9)
    assert np.allclose(short.cov, full.cov, rtol=0, atol=1e-12)


def test_close_sightings_weigh_the_odometry_by_its_short_term_noise_and_need_no_fallback():
    short = EkfSlam(FilterConfig(odometry_noise_windows=WINDOWS, range_std=0.05, bearing_std=0.01))
    full = EkfSlam(FilterConfig(range_std=0.05, bearing_std=0.01))
    for ekf in (short, full):
        for _ in range(20):
            truth = drive(ekf, 3)
            ekf.update(sightings(truth))
    assert short.fallbacks == 0
    assert np.trace(short.pose_cov) < np.trace(full.pose_cov)


def test_ratios_of_one_are_the_white_noise_model():
    ones = EkfSlam(FilterConfig(odometry_noise_windows=((1.0, 1.0, 1.0), (8.0, 1.0, 1.0))))
    white = EkfSlam(FilterConfig())
    for ekf in (ones, white):
        for _ in range(5):
            drive(ekf, 4)
            ekf.update(sightings(ekf.pose))
    assert np.array_equal(ones.mean, white.mean) and np.array_equal(ones.cov, white.cov)


@pytest.mark.parametrize("windows, message", [
    ("[[4.0, 0.5, 0.5], [1.0, 0.8, 0.8]]", "windows must be positive and increasing"),
    ("[[1.0, 1.5, 0.5]]", r"ratios must be in \(0, 1\]"),
    ("[[1.0, 0.0, 0.5]]", r"ratios must be in \(0, 1\]"),
    ("[[0.0, 0.5, 0.5]]", "windows must be positive and increasing"),
])
def test_a_scenario_with_bad_noise_windows_is_refused_with_the_reason(windows, message):
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(f"[estimator]\nodometry_noise_windows = {windows}\n")
    with pytest.raises(ValueError, match=message):
        EkfSlam(FilterConfig(odometry_noise_windows=tuple(map(tuple, json.loads(windows)))))


def test_a_calibration_whose_noise_windows_are_out_of_order_is_refused_at_import():
    odometry = msgspec.structs.replace(NOMINAL_MRCLAM.odometry, noise_windows=[(4.0, 0.1, 0.2), (1.0, 0.05, 0.1)])
    with pytest.raises(CalibrationError, match="noise_windows: .*windows must be positive and increasing"):
        noise_window_ratios(odometry)
    ok = msgspec.structs.replace(NOMINAL_MRCLAM.odometry, noise_windows=[(1.0, 0.1, 0.15), (16.0, 0.2, 0.3)])
    assert noise_window_ratios(ok) == [(1.0, 0.5, 0.5), (16.0, 1.0, 1.0)]
