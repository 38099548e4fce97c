"""The online gaze calibration and the refinement schedule (fv_runtime.gaze_calibration): a known
gain and offset per eye and axis recovered from noisy pairs, the prior's pull to the identity,
outliers down-weighted, forgetting, the schedule's frames, and the settings' validation."""

import numpy as np
import pytest

from fv_runtime.config import ConfigError
from fv_runtime.gaze_calibration import CalibrationConfig, GazeCalibration, RefineSchedule


def _pairs(rng, gain, offset, n, noise=1.0):
    a = rng.uniform(-12, 12, (n, 2, 2))
    return a, gain * a + offset + rng.normal(0, noise, a.shape)


def test_a_known_gain_and_offset_per_eye_and_axis_are_recovered(rng):
    gain = rng.uniform(1.5, 3.0, (2, 2))
    offset = rng.uniform(-6, 6, (2, 2))
    cal = GazeCalibration()
    np.testing.assert_allclose(cal.apply(np.full((2, 2), 7.0)), 7.0)  # no pairs yet: the identity
    for a, r in zip(*_pairs(rng, gain, offset, 200)):
        cal.add(a, r)
    # the prior's pull to 1 and the ~30 pairs remembered: over 2,000 seeds the largest gain error
    # was 0.103 (0.9 % of them over 0.08); the identity would be 0.5-2 off
    np.testing.assert_allclose(cal.gains, gain, atol=0.15)
    np.testing.assert_allclose(cal.offsets, offset, atol=0.6)
    probe = rng.uniform(-10, 10, (2, 2))
    np.testing.assert_allclose(cal.apply(probe), gain * probe + offset, atol=1.2)
    assert cal.pairs.tolist() == [200, 200]


def test_few_pairs_stay_near_the_identity_and_a_masked_eye_learns_nothing(rng):
    cal = GazeCalibration(CalibrationConfig(sigma_gain=0.2, sigma_offset_deg=1.0))
    a = rng.uniform(6, 12, (2, 2, 2)) * np.array([1.0, -1.0])[:, None, None]  # one pair each side of 0
    r = 3.0 * a + 5.0  # the gain is then seen by both pairs, not only an offset
    for x, y in zip(a, r):
        cal.add(x, y, mask=[True, False])
    assert np.all(cal.gains[0] > 1.0) and np.all(cal.gains[0] < 3.0)  # on its way, held back by the prior
    np.testing.assert_array_equal(cal.gains[1], 1.0)
    np.testing.assert_array_equal(cal.offsets[1], 0.0)
    assert cal.pairs.tolist() == [2, 0]


def test_outliers_are_down_weighted(rng):
    a, r = _pairs(rng, 2.0, 1.0, 150)
    wild = rng.random(150) < 0.15
    r[wild] += rng.choice([-40.0, 40.0], (wild.sum(), 2, 2))
    fits = {}
    for name, huber in (("robust", 4.0), ("plain", 1e6)):
        cal = GazeCalibration(CalibrationConfig(huber_deg=huber))
        for x, y in zip(a, r):
            cal.add(x, y)
        fits[name] = np.abs(cal.gains - 2.0).max() + np.abs(cal.offsets - 1.0).max() / 10
    assert fits["robust"] < 0.5 * fits["plain"], fits


def test_memory_follows_a_change_that_a_calibration_without_it_averages(rng):
    a1, r1 = _pairs(rng, 1.0, 0.0, 150)
    a2, r2 = _pairs(rng, 2.5, 4.0, 60)
    short, long = GazeCalibration(CalibrationConfig(memory=20.0)), GazeCalibration(CalibrationConfig(memory=0.0))
    for x, y in zip(np.r_[a1, a2], np.r_[r1, r2]):
        short.add(x, y)
        long.add(x, y)
    assert np.abs(short.gains - 2.5).max() < 0.25
    assert np.all(long.gains < 2.0)


def test_the_gain_is_clipped_when_applied():
    cal = GazeCalibration(CalibrationConfig(max_gain=2.0))
    for v in (1.0, -2.0, 3.0, 5.0, -4.0):
        cal.add(np.full((2, 2), v), np.full((2, 2), 10 * v))
    np.testing.assert_allclose(cal.gains, 2.0)


def test_the_schedule_refines_the_first_and_every_nth_frame():
    s = RefineSchedule(3)
    assert [s.due() for _ in range(8)] == [True, False, False, True, False, False, True, False]
    assert all(RefineSchedule(1).due() for _ in range(4))


@pytest.mark.parametrize("bad", [{"sigma_gain": 0}, {"sigma_offset_deg": -1}, {"memory": 0.5},
                                 {"memory": float("inf")}, {"huber_deg": float("nan")}, {"min_gain": 1.5},
                                 {"max_gain": 0.9}, {"sigma_refined_deg": True},
                                 {"sigma_gain": float("inf")}])
def test_bad_settings_are_config_errors(bad):
    with pytest.raises(ConfigError):
        CalibrationConfig(**bad)


def test_a_bad_schedule_is_a_config_error():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ConfigError):
            RefineSchedule(bad)
