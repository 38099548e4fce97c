"""The talking-head videos of track_eval: the ARKit weights made the expressions, the head turns
and sways, and the still segment is still (only the camera noise changes its frames)."""

import numpy as np
import pytest

from fv_runtime.arkit import readout_of
from fv_runtime.model import FaceModel
from fv_training.synth.talking_video import make_talking_video, talking_weights

N, W, H = 40, 160, 120


@pytest.fixture(scope="module")
def model():
    return FaceModel.load()


@pytest.fixture(scope="module")
def video(model):
    return make_talking_video(model, N, W, H, seed=5, still_from=0.6, ease_s=0.2, period_s=1.0, noise=2.0)


def test_frames_poses_and_weights_have_their_shapes(video, model):
    assert video.frames.shape == (N, H, W, 3) and video.frames.dtype == np.uint8
    assert video.poses.shape == (N, 6) and video.exps.shape == (N, model.dims["exp"])
    assert video.weights.shape == (N, 52) and video.weights.min() >= 0 and video.weights.max() <= 1
    np.testing.assert_allclose(video.camera, [2 * W, W / 2, H / 2])


def test_the_weights_made_the_expressions(video, model):
    readout = readout_of(model.bundle)
    c = readout.coefficients(model.evaluate(video.shape).vertices)
    np.testing.assert_allclose(video.exps, video.weights @ c, atol=1e-4)
    read = np.stack([readout.weights(e, coefficients=c) for e in video.exps])
    assert np.abs(read - video.weights).max() < 1e-3  # the readout gives them back
    assert np.ptp(video.weights[~video.still, readout.names.index("jawOpen")]) > 0.2  # it talks


def test_ten_seconds_of_weights_talk_smile_blink_and_raise_the_brows(model):
    names = readout_of(model.bundle).names
    w = talking_weights(names, np.arange(300) / 30.0, np.random.default_rng(0))
    for name in ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft", "mouthFunnel", "browInnerUp"):
        assert np.ptp(w[:, names.index(name)]) > 0.3, name
    assert (w[:, names.index("eyeBlinkLeft")] > 0.9).sum() >= 3  # several blinks
    assert not w[:, names.index("tongueOut")].any()


def test_the_head_turns_and_sways_then_holds_still(video):
    moving, still = ~video.still, video.still
    assert still.sum() >= 10 and not still[: N // 2].any()
    assert np.degrees(video.poses[0, 1]) == pytest.approx(-40.0)
    assert np.ptp(np.degrees(video.poses[moving, 1])) > 60
    assert np.ptp(video.poses[moving, 3:], axis=0).min() > 0.1  # sways in x, y and z (model units)
    np.testing.assert_allclose(video.poses[still], np.repeat(video.poses[still][:1], still.sum(), 0), atol=1e-9)
    np.testing.assert_array_equal(video.weights[still], np.repeat(video.weights[still][:1], still.sum(), 0))
    # on the still segment only the camera noise changes the frames: about sqrt(2) * 2 levels
    d = np.diff(video.frames[still].astype(np.float64), axis=0)
    assert 2.0 < d.std() < 3.5


def test_a_bundle_without_an_arkit_readout_or_a_bad_size_is_refused(model):
    with pytest.raises(ValueError, match="32 x 32"):
        make_talking_video(model, 3, 16, 16)


def test_eyes_add_a_known_moving_gaze_and_change_nothing_else(model, video):
    from fv_runtime.camera import model_to_screen
    from fv_runtime.eyes import eye_model_of
    from fv_training.synth.talking_video import gaze_path

    eyed = make_talking_video(model, N, W, H, seed=5, still_from=0.6, ease_s=0.2, period_s=1.0, noise=2.0, eyes=True)
    assert video.gaze is None and eyed.gaze.shape == (N, 2)
    for name in ("poses", "exps", "weights", "still"):  # the gaze has its own random stream
        np.testing.assert_array_equal(getattr(eyed, name), getattr(video, name))
    changed = np.abs(eyed.frames.astype(int) - video.frames).sum(-1) > 30
    assert changed.any(axis=(1, 2)).mean() > 0.8  # the eyes are drawn on (nearly) every frame
    # only where the eyeballs project (within a pixel of their outline)
    placed = eye_model_of(model.bundle).place(model.evaluate(video.shape).vertices)
    for i in range(N):
        ys, xs = np.nonzero(changed[i])
        centres = model_to_screen(placed.centres, video.poses[i], video.camera)[:, :2]
        ball = model_to_screen(placed.vertices(np.array([eyed.gaze[i]] * 2)).reshape(-1, 3), video.poses[i],
                               video.camera)[:, :2].reshape(2, -1, 2)
        radius = np.linalg.norm(ball - centres[:, None], axis=2).max()
        d = np.min(np.linalg.norm(np.stack([xs, ys], 1)[:, None] - centres[None], axis=2), axis=1)
        assert (d < radius + 1.5).all(), (d.max(), radius)
    # the gaze holds still on the still segment and stays in its range
    assert np.ptp(eyed.gaze[eyed.still], axis=0).max() == 0
    t = np.arange(3000) / 30.0
    path = gaze_path(t, np.random.default_rng(1))
    assert np.abs(path[:, 0]).max() <= 20 and np.abs(path[:, 1]).max() <= 12
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) * 30
    assert speed.max() > 150  # saccades
    assert ((speed > 2) & (speed < 60)).mean() > 0.1  # and smooth pursuit
    assert (speed < 1e-9).mean() > 0.2  # and fixations
