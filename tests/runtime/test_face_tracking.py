"""Keyframes for the identity of a video: spread over head yaw and pitch, the most frontal first."""

import numpy as np
import pytest

from fv_runtime.face_tracking import Keyframe, KeyframePicker


def test_keyframes_spread_over_yaw_and_pitch():
    picker = KeyframePicker(4)
    yaw = 35 * np.sin(np.linspace(0, 2 * np.pi, 60))
    for k, y in enumerate(yaw):
        picker.offer(Keyframe(k, np.zeros((1, 1, 3), np.uint8), None, float(y), float(k % 5)))
    kept = picker.frames()
    yaws = sorted(f.yaw for f in kept)
    assert len(kept) == 4 and abs(kept[0].yaw) < 6  # the most frontal first
    assert yaws[0] < -25 and yaws[-1] > 25  # near both ends of the sweep (greedy max-min)
    assert min(np.diff(yaws)) > 8


def test_one_keyframe_is_the_most_frontal():
    picker = KeyframePicker(1)
    for k, y in enumerate([20.0, -12.0, 3.0, 15.0]):
        picker.offer(Keyframe(k, np.zeros((1, 1, 3), np.uint8), None, y, 0.0))
    assert [f.index for f in picker.frames()] == [2]
    with pytest.raises(ValueError):
        KeyframePicker(0)
