"""Fusing RGB-D frames: back-projection, point-to-plane ICP, voxel merge, the whole fusion."""

import numpy as np
import pytest
from fv_runtime.camera import euler_to_matrix
from fv_runtime.sh import ambient_light
from fv_training.synth.cloud_fusion import (
    FusionConfig,
    consistency,
    depth_to_points,
    fuse_frames,
    icp_point_to_plane,
    pose_error,
    surface_distance,
    transform_points,
    voxel_merge,
)
from fv_training.synth.rgbd_sensor import SensorConfig, capture_frame
from synthetic import grid_triangles

SENSOR = SensorConfig(rgb_width=160, rgb_height=120, rgb_focal=131.0)
PIVOT = np.array([0.0, -2.0, -4.0])  # the head turns about a point behind the face


def face_like(n: int = 70) -> tuple[np.ndarray, np.ndarray]:
    """A face-sized dome with a nose, brow ridge and eye sockets, facing +z: ``(vertices, triangles)``."""
    x, y = np.meshgrid(np.linspace(-8, 8, n), np.linspace(-11, 11, n))
    z = 8 * np.sqrt(np.clip(1 - (x / 10) ** 2 - (y / 13) ** 2, 0.05, None))
    z += 2.5 * np.exp(-(x ** 2 / (2 * 0.8 ** 2) + (y + 0.5) ** 2 / (2 * 2.0 ** 2)))  # nose
    z += 0.6 * np.exp(-(y - 3.5) ** 2 / (2 * 0.7 ** 2) - x ** 2 / (2 * 4.0 ** 2))  # brows
    z -= 0.8 * np.exp(-((np.abs(x) - 3.2) ** 2 + (y - 2) ** 2) / (2 * 1.0 ** 2))  # eye sockets
    z += 0.5 * np.exp(-(x ** 2 + (y + 5.5) ** 2) / (2 * 1.2 ** 2))  # lips
    return np.stack([x, y, z], -1).reshape(-1, 3), grid_triangles(n)


def head_pose(yaw: float, pitch: float = 0.0, distance: float = 65.0, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    r = euler_to_matrix(np.radians([pitch, yaw, 0.0]))
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = PIVOT - r @ PIVOT + np.array([0.0, 0.0, -distance]) + np.asarray(shift)
    return t


@pytest.fixture(scope="module")
def capture():
    """Five frames of the face-like mesh (frame 0 near frontal, then turns to either side)."""
    v, t = face_like()
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.3, 0.8, (len(v), 3))
    bg = np.full((SENSOR.rgb_height, SENSOR.rgb_width, 3), 90, np.uint8)
    poses = [head_pose(2, 1), head_pose(-20, -6, shift=(0.5, 0, 0)), head_pose(20, 5, shift=(-0.4, 0.3, 0)),
             head_pose(-10, 8), head_pose(12, -8, shift=(0, -0.5, 0.6))]
    frames = [capture_frame(transform_points(p, v), t, albedo, ambient_light(1.0), bg, SENSOR, rng, impl="numpy")
              for p in poses]
    return v, t, np.stack(poses), np.stack([f.depth for f in frames]), np.stack([f.rgb for f in frames])


def test_depth_to_points_of_a_plane():
    f = SENSOR.depth_intrinsics
    depth = np.zeros((SENSOR.depth_height, SENSOR.depth_width), np.float32)
    depth[60:180, 80:240] = 70.0
    p, n, px = depth_to_points(depth, f, radius=2)
    assert len(p) == 120 * 160  # every pixel with depth, the border ones too
    np.testing.assert_allclose(p[:, 2], -70.0)
    np.testing.assert_allclose(n, np.broadcast_to([0, 0, 1.0], n.shape), atol=1e-9)  # towards the camera
    i, j = px[0]
    assert p[0, 0] == pytest.approx((j + 0.5 - f[1]) / f[0] * 70)
    assert p[0, 1] == pytest.approx(-(i + 0.5 - f[2]) / f[0] * 70)


def test_icp_recovers_a_known_rigid_motion(capture):
    v, t, _, _, _ = capture
    rng = np.random.default_rng(1)
    bg = np.zeros((SENSOR.rgb_height, SENSOR.rgb_width, 3), np.uint8)
    a0, a1 = head_pose(0), head_pose(6, 3, shift=(0.6, -0.4, 0.3))
    frames = [capture_frame(transform_points(a, v), t, np.full((len(v), 3), 0.5), ambient_light(1.0), bg, SENSOR,
                            rng, impl="numpy") for a in (a0, a1)]
    (p0, n0, _), (p1, _, _) = (depth_to_points(f.depth, SENSOR.depth_intrinsics) for f in frames)
    est, rms, used = icp_point_to_plane(p1, p0, n0)  # from the identity
    true = a0 @ np.linalg.inv(a1)  # camera 1 to camera 0
    rot, trans = pose_error(est, true, transform_points(a1, v.mean(0)[None])[0])
    assert rot < 0.5 and trans < 0.15  # degrees, cm
    assert rms < 0.2 and used > 0.5 * len(p1)


def test_fusion_recovers_the_head_motion_and_the_surface(capture):
    v, t, poses, depths, rgbs = capture
    cloud = fuse_frames(depths, rgbs, SENSOR.depth_intrinsics, SENSOR.rgb_intrinsics, FusionConfig())
    np.testing.assert_array_equal(cloud.poses[0], np.eye(4))
    for j in range(1, len(poses)):
        true = poses[0] @ np.linalg.inv(poses[j])
        rot, trans = pose_error(cloud.poses[j], true, transform_points(poses[j], v.mean(0)[None])[0])
        assert rot < 1.0 and trans < 0.2, (j, rot, trans)  # degrees, cm
    gt = transform_points(poses[0], v)
    dist = surface_distance(cloud.points, gt, t)
    assert np.median(dist) < 0.1  # 1 mm
    assert np.percentile(dist, 95) < 0.3
    # merged: fewer points than the frames gave, unit normals towards the camera, colours sampled
    assert len(cloud.points) < cloud.frame_points.sum()
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", cloud.normals, -cloud.points) > 0).mean() > 0.99
    assert cloud.colours.min() >= 0 and cloud.colours.max() <= 1 and 0.3 < cloud.colours.mean() < 0.8


def test_fusion_covers_more_than_one_frame(capture):
    from scipy.spatial import cKDTree

    v, _, poses, depths, rgbs = capture
    gt = transform_points(poses[0], v)
    one = fuse_frames(depths[:1], rgbs[:1], SENSOR.depth_intrinsics, SENSOR.rgb_intrinsics)
    five = fuse_frames(depths, rgbs, SENSOR.depth_intrinsics, SENSOR.rgb_intrinsics)
    covered = lambda c: (cKDTree(c.points).query(gt)[0] < 0.3).mean()
    assert covered(five) > covered(one) + 0.05  # the turned frames fill the sides and shadows


def test_voxel_merge_averages_per_voxel():
    p = np.array([[0.01, 0.01, 0.01], [0.09, 0.05, 0.02], [1.0, 1.0, 1.0]])
    n = np.array([[0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0]])
    c = np.array([[0.0, 0, 0], [1.0, 1, 1], [0.5, 0.5, 0.5]])
    pts, nrm, col = voxel_merge(p, n, c, 0.15, weights=np.array([1.0, 3.0, 1.0]))
    assert len(pts) == 2
    k = int(np.argmin(pts[:, 0]))
    np.testing.assert_allclose(pts[k], (p[0] + 3 * p[1]) / 4, rtol=1e-6)
    np.testing.assert_allclose(col[k], [0.75] * 3, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, rtol=1e-6)


def test_consistency_counts_agreement_and_seen_empty_space():
    depth = np.full((SENSOR.depth_height, SENSOR.depth_width), 70.0, np.float32)
    on = np.array([[0.0, 0.0, -70.1], [1.0, 1.0, -69.9]])
    in_front = np.array([[0.0, 0.0, -60.0]])
    behind = np.array([[0.0, 0.0, -90.0]])
    assert consistency(np.vstack([on, in_front, behind]), depth, SENSOR.depth_intrinsics) == (2, 1)


def test_fusion_config_is_validated():
    with pytest.raises(ValueError):
        FusionConfig(max_distance_cm=(0.1, 0.5))
    with pytest.raises(ValueError):
        FusionConfig(voxel_cm=0.0)
    with pytest.raises(ValueError, match="colour frames"):
        fuse_frames(np.zeros((2, 8, 8)), np.zeros((1, 8, 8, 3), np.uint8), SENSOR.depth_intrinsics,
                    SENSOR.rgb_intrinsics)
