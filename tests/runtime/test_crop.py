"""The fit's square crop: the box rule, the resampling, and the crop camera."""

import numpy as np

from fv_runtime.camera import model_to_screen
from fv_runtime.crop import CROP_MARGIN, crop_box, make_crop, square_around


def test_square_around_and_crop_box():
    pts = np.array([[10.0, 20.0], [50.0, 30.0], [30.0, 100.0]])
    centre, side = square_around(pts, 2.0)
    np.testing.assert_allclose(centre, [30.0, 60.0])
    assert side == 160.0  # twice the larger extent (80 in y)
    x0, y0, s = crop_box(pts)
    assert s == round(CROP_MARGIN * 80) and (x0, y0) == (round(30 - s / 2), round(60 - s / 2))


def test_crop_maps_between_image_and_crop():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (300, 400, 3), np.uint8)
    pts = rng.uniform([-20, 10], [120, 200], (50, 2))  # partly outside the image
    crop = make_crop(image, pts, 96)
    assert crop.rgb.shape == (96, 96, 3) and crop.rgb.dtype == np.float32
    np.testing.assert_allclose(crop.crop_to_image(crop.image_to_crop(pts)), pts, atol=1e-9)
    assert not crop.valid.all() and crop.valid.any()  # the left part lies outside the photo
    # a crop pixel centre samples the photo where image_to_crop says
    one = make_crop(image, np.array([[100.0, 100.0], [196.0, 196.0]]), 144)  # side 144: scale 1
    assert one.scale == 1.0
    x, y = one.crop_to_image([[10.5, 20.5]])[0]
    np.testing.assert_allclose(one.rgb[20, 10] * 255, image[int(y), int(x)], atol=0.51)


def test_crop_camera_projects_like_the_photo_camera():
    image = np.zeros((240, 320, 3), np.uint8)
    crop = make_crop(image, np.array([[100.0, 60.0], [180.0, 150.0]]), 128)
    cam = np.array([640.0, 160.0, 120.0], np.float32)
    pts = np.random.default_rng(1).normal(0, 5, (20, 3)) + [0, 0, -60]
    screen = model_to_screen(pts, np.zeros(6), cam)[:, :2]
    screen_crop = model_to_screen(pts, np.zeros(6), crop.camera(cam))[:, :2]
    np.testing.assert_allclose(crop.image_to_crop(screen), screen_crop, rtol=1e-4, atol=1e-3)
