"""The simulated structured-light RGB-D sensor: noise, quantization, holes, colour."""

import numpy as np
import pytest
from fv_runtime.sh import ambient_light
from fv_training.synth.rgbd_sensor import (
    SensorConfig,
    capture_frame,
    depth_noise_sigma,
    quantize_depth,
    render_depth,
)

SMALL = SensorConfig(depth_width=160, depth_height=120, depth_focal=145.0, rgb_width=160, rgb_height=120,
                     rgb_focal=131.0)


def plane(z: float, half: float, x0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel square at depth ``z`` facing the camera: ``(vertices [4, 3], triangles [2, 3])``."""
    v = np.array([[x0 - half, -half, -z], [x0 + half, -half, -z], [x0 + half, half, -z], [x0 - half, half, -z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def cylinder(radius: float, z: float, n: int = 90) -> tuple[np.ndarray, np.ndarray]:
    """The front half of a vertical cylinder whose axis is ``z`` cm in front of the camera."""
    phi, y = np.meshgrid(np.linspace(-np.pi / 2, np.pi / 2, n), np.linspace(-8, 8, 20))
    v = np.stack([radius * np.sin(phi), y, -z + radius * np.cos(phi)], -1).reshape(-1, 3)
    tris = []
    for r in range(19):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c
            tris += [[a, b, d], [a, d, e]]
    return v, np.array(tris, np.int32)


def capture(vertices, triangles, sensor, seed=0, albedo=0.5, light=None):
    n = len(vertices)
    light = ambient_light(1.0) if light is None else light
    bg = np.full((sensor.rgb_height, sensor.rgb_width, 3), 40, np.uint8)
    return capture_frame(vertices, triangles, np.full((n, 3), albedo), light, bg, sensor,
                         np.random.default_rng(seed), impl="numpy")


def depth_error_std(z: float, sensor: SensorConfig) -> float:
    f = capture(*plane(z, 0.3 * z), sensor)
    valid = f.depth > 0
    assert valid.sum() > 500
    return float(np.std(f.depth[valid] - z))


def test_noise_grows_with_the_square_of_the_distance():
    sensor = SensorConfig(speckle=0.0)
    near, far = depth_error_std(50.0, sensor), depth_error_std(100.0, sensor)
    assert 3.0 < far / near < 5.3
    # at 1 m: Gaussian noise plus rounding to the disparity step
    expected = np.hypot(sensor.noise_mm, sensor.step_mm / np.sqrt(12)) / 10
    assert far == pytest.approx(expected, rel=0.25)
    assert depth_noise_sigma(200.0, sensor) == pytest.approx(4 * depth_noise_sigma(100.0, sensor))


def test_quantization_step_grows_with_depth():
    sensor = SensorConfig()
    steps = []
    for z in (50.0, 100.0):
        q = np.unique(quantize_depth(np.linspace(z - 1, z + 1, 20001), sensor))
        steps.append(float(np.median(np.diff(q))))
    assert steps[1] == pytest.approx(sensor.step_mm / 10, rel=0.05)  # the step at 1 m, in cm
    assert steps[1] / steps[0] == pytest.approx(4.0, rel=0.05)
    # the frames hold quantized values: K / z is an integer number of disparity steps
    f = capture(*plane(80.0, 20.0), SensorConfig(noise_mm=0.0, speckle=0.0))
    u = 1e4 / (sensor.step_mm / 10) / f.depth[f.depth > 0]
    np.testing.assert_allclose(u, np.round(u), atol=1e-3)


def test_grazing_surfaces_have_no_depth():
    sensor = SensorConfig(speckle=0.0)
    v, t = cylinder(12.0, 60.0)
    clean, normals = render_depth(v, t, sensor)
    f = capture(v, t, sensor)
    rows, cols = np.nonzero(clean > 0)
    ray = np.stack([(cols + 0.5 - sensor.depth_width / 2) / sensor.depth_focal,
                    -(rows + 0.5 - sensor.depth_height / 2) / sensor.depth_focal, -np.ones(len(rows))], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(-(normals[rows, cols] * ray).sum(1), -1, 1)))
    has = f.depth[rows, cols] > 0
    assert (angle > 72).sum() > 100
    assert has[angle < 45].mean() > 0.9  # facing the sensor: nearly complete
    assert has[angle > 72].mean() < 0.05  # the sides (the cheeks of a face): gone
    assert 0.1 < has[(angle > 55) & (angle < 70)].mean() < 0.8  # in between: patchy


def test_projector_shadow_beside_an_occluder():
    def holes(baseline):
        sensor = SensorConfig(speckle=0.0, baseline_cm=baseline)
        back, tb = plane(80.0, 25.0)
        bar = np.array([[-1, -15, -60], [1, -15, -60], [1, 15, -60], [-1, 15, -60]], float)
        v = np.vstack([back, bar])
        f = capture(v, np.vstack([tb, tb + 4]), sensor)
        cx, fpx = sensor.depth_width / 2, sensor.depth_focal
        col = lambda x, z: int(cx + fpx * x / z)
        rows = slice(sensor.depth_height // 2 - 20, sensor.depth_height // 2 + 20)
        left = f.depth[rows, col(-3.4, 80):col(-2.0, 80)]  # background just left of the bar
        right = f.depth[rows, col(2.0, 80):col(3.4, 80)]
        return (left == 0).mean(), (right == 0).mean()

    left, right = holes(7.5)  # projector at +x: the shadow falls on the -x side
    assert left > 0.8 and right < 0.1
    assert max(holes(0.0)) < 0.1


def test_speckle_makes_holes_and_range_limits():
    v, t = plane(70.0, 20.0)
    clean = capture(v, t, SensorConfig(speckle=0.0)).depth
    speckled = capture(v, t, SensorConfig(speckle=0.02)).depth
    assert (speckled > 0).sum() < 0.95 * (clean > 0).sum()
    assert not capture(*plane(30.0, 10.0), SensorConfig()).depth.any()  # closer than the minimum range


def test_rgb_is_lit_over_the_background():
    v, t = plane(60.0, 8.0)
    dim = capture(v, t, SMALL, light=ambient_light(1.0)).rgb
    bright = capture(v, t, SMALL, light=ambient_light(1.5)).rgb
    c = (SMALL.rgb_height // 2, SMALL.rgb_width // 2)
    assert dim.shape == (SMALL.rgb_height, SMALL.rgb_width, 3) and dim.dtype == np.uint8
    assert abs(float(dim[c].mean()) - 127.5) < 10
    assert abs(float(bright[c].mean()) - 191) < 10
    np.testing.assert_array_equal(dim[0, 0], [40, 40, 40])  # the background, not the plane


def test_capture_is_deterministic_for_a_generator():
    v, t = cylinder(8.0, 70.0)
    a, b = capture(v, t, SMALL, seed=3), capture(v, t, SMALL, seed=3)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.depth, capture(v, t, SMALL, seed=4).depth)


@pytest.mark.parametrize("kwargs", [{"depth_width": 8}, {"noise_mm": -1.0}, {"speckle": 1.0},
                                    {"grazing_start_deg": 80.0, "grazing_end_deg": 70.0},
                                    {"min_range_cm": 200.0, "max_range_cm": 100.0}])
def test_bad_sensor_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        SensorConfig(**kwargs)
