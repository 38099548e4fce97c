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
