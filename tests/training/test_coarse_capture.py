"""Coarse capture synthesis: options, one capture's layout and truth, the resumable build."""

from pathlib import Path

import numpy as np
import pytest
from fv_training.synth.cloud_fusion import surface_distance
from fv_training.synth.coarse_capture import CoarseConfig, CoarseConfigError, make_coarse_capture, synth_coarse
from fv_training.synth.hybrid_dataset import DatasetError, open_dataset
from fv_training.models.ict_prior import load_face_prior
from synthetic import write_synthetic_prior

ICT_DIR = Path(__file__).resolve().parents[2] / "../shared/data/ict-facekit-light"
TINY = {"n": 3, "frames": 3, "depth_width": 160, "depth_height": 120, "depth_focal": 145.0, "rgb_width": 160,
        "rgb_height": 120, "rgb_focal": 131.0, "albedo_resolution": 32, "impl": "numpy"}


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return load_face_prior(write_synthetic_prior(tmp_path_factory.mktemp("prior")))


def test_options_fill_defaults_and_refuse_bad_values():
    cfg = CoarseConfig.from_options(n=5, seed=None, frames=None)
    assert cfg.n == 5 and cfg.seed == CoarseConfig().seed and cfg.frames == 5
    assert CoarseConfig().n >= 2000
    for options, word in [({"n": 0}, "n must"), ({"frames": 2.5}, "frames"), ({"noise_mm": -1.0}, "noise-mm"),
                          ({"distance_min": 90.0, "distance_max": 70.0}, "distance-min"),
                          ({"impl": "opengl"}, "impl"), ({"voxel_mm": 0.0}, "voxel-mm"),
                          ({"wobble": 1}, "unknown")]:
        with pytest.raises(CoarseConfigError, match=word):
            CoarseConfig.from_options(**options)
    assert issubclass(CoarseConfigError, ValueError)
    # every field is a plain scalar, so each can be a CLI option
    assert all(isinstance(v, (int, float, str)) for v in CoarseConfig().to_dict().values())


def test_capture_layout_and_ground_truth(prior):
    cfg = CoarseConfig(**TINY)
    s = make_coarse_capture(prior, 1, cfg)
    p = len(s.points)
    assert s.name == "c00001" and p > 500
    assert s.points.shape == s.normals.shape == s.colours.shape == (p, 3)
    assert s.rgb.shape == (3, 120, 160, 3) and s.rgb.dtype == np.uint8
    assert s.depth.shape == (3, 120, 160) and s.depth.dtype == np.float32
    assert s.frame_poses.shape == (3, 4, 4)
    np.testing.assert_array_equal(s.frame_poses[0], np.eye(4))
    assert s.gt_vertices.shape == s.gt_albedo.shape == (prior.n_vertices, 3)
    m = s.meta
    true = np.array(m["true_frame_poses"])
    np.testing.assert_allclose(true[0], np.eye(4), atol=1e-9)
    assert len(m["icp_error"]) == 3 and m["icp_error"][0]["rotation_deg"] == 0.0
    # frame 0 of the depth, moved by nothing, lies on the truth: gt is in the cloud's frame
    depth = s.depth[0]
    rows, cols = np.nonzero(depth > 0)
    f, cx, cy = s.depth_intrinsics
    z = depth[rows, cols]
    pts = np.stack([(cols + 0.5 - cx) / f * z, -(rows + 0.5 - cy) / f * z, -z], 1)
    assert np.median(surface_distance(pts, s.gt_vertices, prior.triangles)) < 0.15
    # the true poses map every frame onto the truth too
    head = np.array(m["head_to_camera"])
    np.testing.assert_allclose(true[2] @ head[2], head[0], atol=1e-6)
    # the fused cloud lies on the truth and is a face at 60..80 cm
    assert m["gt_distance_mm"]["median"] < 1.5
    assert 55 < -np.median(s.points[:, 2]) < 90
    assert 0 <= s.colours.min() and s.colours.max() <= 1


def test_captures_depend_on_seed_and_index_only(prior):
    a = make_coarse_capture(prior, 2, CoarseConfig(**TINY))
    b = make_coarse_capture(prior, 2, CoarseConfig(**{**TINY, "n": 50}))
    c = make_coarse_capture(prior, 2, CoarseConfig(**{**TINY, "seed": 1}))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.gt_vertices, c.gt_vertices)


def test_build_resumes_and_is_deterministic(prior, tmp_path):
    cfg = CoarseConfig(**TINY)
    out = tmp_path / "coarse"
    stats = synth_coarse(out, prior, cfg)
    assert stats["written"] == 3 and stats["skipped"] == 0 and stats["mean_points"] > 500
    info = open_dataset(out, "coarse")
    assert info.names() == ["c00000", "c00001", "c00002"]
    first = info.sample_path("c00001").read_bytes()
    info.sample_path("c00001").unlink()
    again = synth_coarse(out, prior, cfg)
    assert again["written"] == 1 and again["skipped"] == 2
    assert info.sample_path("c00001").read_bytes() == first
    loaded = info.load("c00001")
    assert loaded.rgb.shape == (3, 120, 160, 3) and loaded.meta["index"] == 1
    with pytest.raises(DatasetError, match="other settings"):
        synth_coarse(out, prior, CoarseConfig(**{**TINY, "seed": 7}))


@pytest.mark.skipif(not ICT_DIR.is_dir(), reason="the ICT prior (../shared/data/ict-facekit-light) is not here")
def test_default_capture_of_an_ict_identity():
    prior = load_face_prior(ICT_DIR)
    cfg = CoarseConfig(impl="numpy")
    s = make_coarse_capture(prior, 0, cfg)
    errors = s.meta["icp_error"]
    assert max(e["rotation_deg"] for e in errors) < 1.0
    assert max(e["translation_mm"] for e in errors) < 2.0
    assert s.meta["gt_distance_mm"]["median"] < 1.0
    assert 5000 < len(s.points) < 30000
    # the cheeks' sides are barely seen in a frontal frame; the turned frames fill them in
    from scipy.spatial import cKDTree

    f, cx, cy = s.depth_intrinsics
    rows, cols = np.nonzero(s.depth[0] > 0)
    z = s.depth[0][rows, cols]
    frame0 = np.stack([(cols + 0.5 - cx) / f * z, -(rows + 0.5 - cy) / f * z, -z], 1)
    gt = s.gt_vertices[:6706]  # the narrow face
    local = (gt - gt.mean(0)) @ np.array(s.meta["head_to_camera"])[0][:3, :3]  # back to the ICT axes
    across = np.abs(local[:, 0]) / np.abs(local[:, 0]).max()
    middle, side = (across > 0.2) & (across < 0.6), across > 0.85
    seen = cKDTree(frame0).query(gt)[0] < 0.4
    fused = cKDTree(s.points).query(gt)[0] < 0.4
    assert seen[middle].mean() > 0.55 and seen[side].mean() < 0.25
    assert fused[side].mean() > seen[side].mean() + 0.3
