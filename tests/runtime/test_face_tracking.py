"""Keyframes for the identity of a video: spread over head yaw and pitch, the most frontal first;
the landmarks tracked a few frames ahead in a second thread, in order, errors passed on."""

import threading

import numpy as np
import pytest

from fv_runtime.face_tracking import Keyframe, KeyframePicker, in_thread, tracked_frames
from fv_runtime.video_io import VideoError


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


class _Numbering:
    """A tracker stand-in that tags each frame with its first pixel (the plumbing under test is
    the thread, not the landmarks)."""

    detector_runs = 0

    def __call__(self, rgb, name="frame"):
        return int(rgb[0, 0, 0]), "tracked"


def _frames(n, fail_at=None):
    for k in range(n):
        if k == fail_at:
            raise VideoError(f"frame {k} cannot be read")
        yield k, np.full((2, 2, 3), k, np.uint8)


def test_tracked_frames_come_in_order_with_their_landmarks():
    out = list(tracked_frames(_frames(25), _Numbering(), ahead=3))
    assert [i for i, *_ in out] == list(range(25))
    assert all(face == i and how == "tracked" for i, _, face, how in out)


def test_tracked_frames_raise_the_readers_error_after_the_frames_before_it():
    seen = []
    with pytest.raises(VideoError, match="frame 7"):
        for index, *_ in tracked_frames(_frames(20, fail_at=7), _Numbering()):
            seen.append(index)
    assert seen == list(range(7))


def test_closing_tracked_frames_early_stops_the_thread():
    before = threading.active_count()
    frames = tracked_frames(_frames(10**6), _Numbering(), ahead=2)
    assert next(frames)[0] == 0
    frames.close()
    assert threading.active_count() == before


def _tagged(frames):
    """A second stage: each frame's face doubled."""
    for index, rgb, face, how in frames:
        yield index, rgb, 2 * face, how


def test_a_stage_in_its_own_thread_after_tracked_frames_keeps_the_order_the_errors_and_closes_both():
    before = threading.active_count()
    out = list(in_thread(_tagged(tracked_frames(_frames(30), _Numbering(), ahead=2)), ahead=2, name="t"))
    assert [(i, face) for i, _, face, _ in out] == [(k, 2 * k) for k in range(30)]
    seen = []
    with pytest.raises(VideoError, match="frame 4"):  # the reader's error, through both threads, in order
        for index, *_ in in_thread(_tagged(tracked_frames(_frames(20, fail_at=4), _Numbering()))):
            seen.append(index)
    assert seen == [0, 1, 2, 3]
    frames = in_thread(_tagged(tracked_frames(_frames(10**6), _Numbering())))
    assert next(frames)[2] == 0
    frames.close()  # the outer stage's thread closes the inner generator, whose thread stops too
    assert threading.active_count() == before


def test_an_error_in_the_eyes_stage_stops_the_landmark_thread_at_once():
    from fv_runtime.track_gaze import with_eyes

    def endless():
        k = 0
        while True:
            yield k, np.zeros((2, 2, 3), np.uint8)
            k += 1

    class Face:  # with_eyes copies a FaceLandmarks' fields: a face it cannot read fails in the stage
        pass
    before = threading.active_count()
    frames = in_thread(with_eyes(tracked_frames(endless(), lambda rgb, name: (Face(), "tracked")), None))
    with pytest.raises(Exception) as kept:  # the exception (and its traceback) kept alive, as a caller may
        next(frames)
    assert kept.value is not None and threading.active_count() == before  # both threads gone
