"""Held-out synthetic test faces: determinism, image content, pose, light, ground truth."""

import numpy as np
import pytest
from fv_runtime.camera import model_to_screen
from fv_training.models.ict_prior import load_face_prior
from fv_training.synth.synthetic_faces import (
    MAX_IRRADIANCE,
    MIN_IRRADIANCE,
    irradiance_range,
    make_test_face,
    sample_background,
    sample_light,
)
from synthetic import write_synthetic_prior


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return load_face_prior(write_synthetic_prior(tmp_path_factory.mktemp("prior")))


def test_deterministic_for_a_seed(prior):
    a = make_test_face(prior, np.random.default_rng(1000), size=128)
    b = make_test_face(prior, np.random.default_rng(1000), size=128)
    c = make_test_face(prior, np.random.default_rng(1001), size=128)
    for name in ("image", "vertices", "pose", "camera", "light", "landmarks_2d", "albedo"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not np.array_equal(a.image, c.image)
    assert not np.allclose(a.vertices, c.vertices)


def test_image_mask_and_ground_truth(prior):
    for seed in range(1000, 1006):
        face = make_test_face(prior, np.random.default_rng(seed), size=160)
        assert face.image.shape == (160, 160, 3) and face.image.dtype == np.uint8
        assert face.mask.shape == (160, 160)
        assert face.vertices.shape == (prior.n_vertices, 3) and face.triangles.shape == prior.triangles.shape
        assert 0.08 < face.mask.mean() < 0.8  # the face covers a sensible part of the image
        assert face.image[face.mask].std() > 3 and face.image[~face.mask].std() > 3  # neither part is flat
        np.testing.assert_allclose(face.camera, [2.0 * 160, 80, 80])
        pitch, yaw, roll = np.degrees(face.pose[:3])
        assert abs(yaw) <= 40 and abs(pitch) <= 20 and abs(roll) <= 10
        assert face.pose[5] < 0  # in front of the camera (which looks down -z)
        expected = model_to_screen(face.vertices[prior.landmarks], face.pose, face.camera)[:, :2]
        np.testing.assert_allclose(face.landmarks_2d, expected, atol=1e-4)
        assert ((face.landmarks_2d > 0) & (face.landmarks_2d < 160)).all()
        assert face.light.shape == (27,)
        lo, hi = irradiance_range(face.light)
        assert MIN_IRRADIANCE <= lo and hi <= MAX_IRRADIANCE


def test_identity_and_expression_vary(prior):
    faces = [make_test_face(prior, np.random.default_rng(s), size=64) for s in (1, 2, 3)]
    assert all(f.exp_weights.max() > 0 and f.exp_weights.max() <= 0.7 + 1e-6 for f in faces)
    assert all(f.id_coeffs.shape == (prior.id_deltas.shape[0],) for f in faces)
    assert np.abs(faces[0].vertices - faces[1].vertices).max() > 0.1


def test_focal_factor_and_fill(prior):
    near = make_test_face(prior, np.random.default_rng(7), size=200, focal_factor=1.0)
    far = make_test_face(prior, np.random.default_rng(7), size=200, focal_factor=4.0)
    assert near.camera[0] == 200 and far.camera[0] == 800
    # the same face fills the same fraction: the longer lens stands further away
    assert far.pose[5] < 2.5 * near.pose[5]
    assert abs(far.mask.mean() - near.mask.mean()) < 0.05
    with pytest.raises(ValueError, match="focal_factor"):
        make_test_face(prior, np.random.default_rng(7), focal_factor=0.0)


def test_sampled_light_stays_positive():
    for seed in range(50):
        lo, hi = irradiance_range(sample_light(np.random.default_rng(seed)))
        assert MIN_IRRADIANCE <= lo and hi <= MAX_IRRADIANCE


def test_background_is_not_flat():
    bg = sample_background(np.random.default_rng(0), 96)
    assert bg.shape == (96, 96, 3) and bg.dtype == np.uint8
    assert bg.std(axis=(0, 1)).min() > 2


def test_render_photo_like_matches_the_given_pose(prior):
    from fv_training.synth.synthetic_faces import render_photo_like

    face = make_test_face(prior, np.random.default_rng(5), size=128)
    image, screen = render_photo_like(face.vertices, face.albedo, face.triangles, prior.landmarks, face.pose,
                                      face.camera, 128, np.random.default_rng(0))
    np.testing.assert_allclose(screen, model_to_screen(face.vertices, face.pose, face.camera), rtol=1e-5)
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8
    assert image[face.mask].std() > 1 and not np.array_equal(image, face.image)  # other light and background
