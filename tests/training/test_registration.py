"""Registration of the template to coarse captures, detailed scans and user scans."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fv_training.synth.hybrid_dataset import open_dataset
from fv_training.registration import (
    RegisterConfig, RegistrationError, Template, lift_with_depth, read_landmark_file, read_scan,
    register_dataset, register_scan, register_scan_files, robust_similarity,
)
from synthetic import find_ict_prior_dir


ICT = find_ict_prior_dir()
needs_ict = pytest.mark.skipif(ICT is None, reason="the ICT prior (../shared/data) is not available")


@pytest.fixture(scope="module")
def template():
    return Template()  # the embedded default bundle: mean face, landmark embedding, detector


@pytest.fixture(scope="module")
def prior():
    from fv_training.models.ict_prior import load_face_prior

    return load_face_prior(ICT)


def _random_rotation(rng, degrees):
    from fv_runtime.camera import euler_to_matrix

    return euler_to_matrix(np.radians(rng.uniform(-degrees, degrees, 3)))


def test_robust_similarity_recovers_a_transform_despite_outliers():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(200, 3))
    rot = _random_rotation(rng, 40)
    dst = 1.3 * src @ rot.T + [1.0, -2.0, 0.5]
    dst[:20] += rng.normal(scale=3.0, size=(20, 3))  # 10 % gross outliers
    sim, keep = robust_similarity(src, dst, np.ones(200))
    assert abs(sim.scale - 1.3) < 1e-6 and np.abs(sim.rotation - rot).max() < 1e-6
    assert not keep[:20].any() and keep[20:].all()


def test_lift_with_depth_inverts_the_projection_and_drops_edges():
    rgb_k, depth_k = (500.0, 320.0, 240.0), (250.0, 160.0, 120.0)
    depth = np.full((240, 320), 70.0, np.float32)
    depth[:, 200:] = 0.0  # no data on the right
    depth[20:30, :] = 50.0  # a step: windows across it are dropped
    pts = np.array([[3.0, -2.0, -70.0], [-5.0, 4.0, -70.0]])
    xy = np.stack([rgb_k[1] + rgb_k[0] * pts[:, 0] / 70.0, rgb_k[2] - rgb_k[0] * pts[:, 1] / 70.0], 1)
    out, ok = lift_with_depth(xy, depth, rgb_k, depth_k, window=2)
    assert ok.all()
    np.testing.assert_allclose(out, pts, atol=1e-9)
    edge = np.array([[2 * 200.0 + 10, 100.0], [200.0, 40.5], [-50.0, 10.0]])
    assert not lift_with_depth(edge, depth, rgb_k, depth_k, window=2)[1].any()


def test_config_errors_name_the_option():
    with pytest.raises(RegistrationError, match="min-landmarks"):
        RegisterConfig(min_landmarks=1)
    with pytest.raises(RegistrationError, match="NICP schedule"):
        RegisterConfig(nicp_stiffness=(1.0, 2.0), nicp_landmark_weights=(1.0,))
    assert RegisterConfig.from_options(min_landmarks=None, render_size=256).render_size == 256


def test_landmark_files(tmp_path):
    pts = np.random.default_rng(1).normal(size=(68, 3))
    (tmp_path / "a.json").write_text(json.dumps(pts.tolist()))
    np.savetxt(tmp_path / "b.txt", pts)
    np.testing.assert_allclose(read_landmark_file(tmp_path / "a.json"), pts)
    np.testing.assert_allclose(read_landmark_file(tmp_path / "b.txt"), pts)
    np.savetxt(tmp_path / "c.txt", pts[:10])
    with pytest.raises(RegistrationError, match="468 .* or 68"):
        read_landmark_file(tmp_path / "c.txt")
    with pytest.raises(RegistrationError, match="cannot read"):
        read_landmark_file(tmp_path / "missing.txt")


def test_scan_file_errors(tmp_path, template):
    (tmp_path / "bad.ply").write_text("this is not a ply file\n")
    with pytest.raises(RegistrationError, match="cannot read .*bad.ply"):
        read_scan(tmp_path / "bad.ply")
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(RegistrationError, match="not a scan file"):
        register_scan_files([tmp_path / "x.png"], tmp_path / "out", RegisterConfig())
    with pytest.raises(RegistrationError, match="no such file"):
        register_scan_files([tmp_path / "nope.ply"], tmp_path / "out", RegisterConfig())
    assert not (tmp_path / "out").exists()  # refused before anything was written


def _aligned_mean_error(template, gt):
    """Error (mm, narrow face) of the mean face aligned to the truth by the best similarity: what
    a registration must beat."""
    from fv_training.evaluation.face_metric import umeyama
    from fv_training.registration import ground_truth_error

    s, r, t = umeyama(template.vertices[:6706], gt[:6706].astype(np.float64))
    return ground_truth_error(s * template.vertices @ r.T + t, gt)[0]


@needs_ict
def test_register_a_detailed_scan(prior, template):
    from fv_training.synth.detailed_scan import DetailedConfig, make_detailed_scan

    scan = make_detailed_scan(prior, 2, DetailedConfig(n_train=1, n_test=0, grid_width=128, grid_height=160,
                                                       texture_size=256, pore_resolution=512))
    reg = register_scan(scan, template, RegisterConfig())
    assert reg.vertices.shape == (template.n_vertices, 3) and reg.source_kind == "detailed"
    assert reg.identity == scan.identity and reg.expression == scan.expression
    assert reg.meta["landmarks_valid"] >= 300
    # on the true surface to about a millimetre; correspondences (which slide along the surface)
    # about as good as those of the mean face under the best similarity, which knows the truth
    assert reg.error_mean < 1.2 * _aligned_mean_error(template, scan.gt_vertices)
    assert reg.meta["surface_error_mean_mm"] < 1.5
    assert reg.meta["nicp_residuals_cm"][-1] < 0.05
    assert reg.observed.shape == (template.n_vertices,) and reg.observed[:6706].mean() > 0.8  # a dense scan
    assert np.all((reg.colours >= 0) & (reg.colours <= 1)) and reg.colours.std() > 0.01
    # step 5, up-sampling in UV: the dense registration follows the scan much closer than the
    # template-resolution one
    assert reg.displacement.shape == (256, 256) and reg.displacement.dtype == np.float16
    assert np.isfinite(reg.displacement).mean() > 0.3 and reg.meta["detail_matched"] > 0.8
    assert reg.meta["scan_distance_detail_mm"] < 0.4 * reg.meta["scan_distance_mm"]


@needs_ict
def test_register_a_coarse_capture_and_resume(prior, template, tmp_path):
    from fv_training.synth.coarse_capture import CoarseConfig, synth_coarse

    synth_coarse(tmp_path / "coarse", prior, CoarseConfig(n=2, impl="numpy"))
    summary = register_dataset(tmp_path / "coarse", tmp_path / "reg", RegisterConfig(), limit=1)
    assert summary["samples"] == 1 and not summary["failures"]
    reg = open_dataset(tmp_path / "reg", "registered")
    capture = open_dataset(tmp_path / "coarse").load("c00000")
    r = reg.load("c00000")
    assert r.error_mean < 1.3 * _aligned_mean_error(template, capture.gt_vertices)
    assert r.meta["surface_error_mean_mm"] < 2.0
    # near-frontal RGB-D frames: the cheeks' sides and the chin's underside are not observed
    assert r.observed.shape == (template.n_vertices,) and r.observed.dtype == bool
    assert 0.3 < r.observed.mean() < 0.95
    before = (tmp_path / "reg/samples/c00000.npz").stat().st_mtime_ns
    summary = register_dataset(tmp_path / "coarse", tmp_path / "reg", RegisterConfig())
    assert summary["samples"] == 2
    assert (tmp_path / "reg/samples/c00000.npz").stat().st_mtime_ns == before  # resumed, not redone
    with pytest.raises(Exception, match="other settings"):
        register_dataset(tmp_path / "coarse", tmp_path / "reg", RegisterConfig(min_landmarks=100))
    assert json.loads((tmp_path / "reg/summary.json").read_text())["samples"] == 2


def _check_detail_files(folder, reg, template):
    """The up-sampled mesh (with UV) and the 16-bit displacement map of a user scan."""
    import cv2

    from fv_runtime.meshio import read_obj
    from fv_training.registration import DISPLACEMENT_STEP_MM, DISPLACEMENT_ZERO

    grid = template.uv_grid(reg.displacement.shape[0])
    dense = read_obj(folder / f"{reg.name}_detail.obj")
    assert dense["vertices"].shape == (grid.n_vertices, 3) and dense["uv"].shape == (grid.n_vertices, 2)
    png = cv2.imread(str(folder / f"{reg.name}_displacement.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == reg.displacement.shape
    mm = (grid.from_map(png).astype(np.float64) - DISPLACEMENT_ZERO) * DISPLACEMENT_STEP_MM
    assert np.allclose(mm, np.nan_to_num(grid.from_map(reg.displacement).astype(np.float64)), atol=2e-3)
    assert np.abs(mm).max() > 0.01  # a real scan is not the registration


@needs_ict
def test_register_user_scans(prior, template, tmp_path):
    import trimesh

    from fv_training.synth.detailed_scan import DetailedConfig, make_detailed_scan
    from fv_training.registration import texture_colours

    scan = make_detailed_scan(prior, 0, DetailedConfig(n_train=1, n_test=0, grid_width=128, grid_height=160,
                                                       texture_size=256, pore_resolution=512))
    colours = (255 * texture_colours(scan.uv, scan.texture)).astype(np.uint8)
    trimesh.Trimesh(scan.vertices, scan.triangles, vertex_colors=colours, process=False).export(tmp_path / "mesh.ply")
    trimesh.PointCloud(scan.vertices).export(tmp_path / "cloud.ply")
    np.savetxt(tmp_path / "cloud.txt", scan.gt_vertices[prior.landmarks])  # 68 Multi-PIE points
    summary = register_scan_files([tmp_path / "mesh.ply", tmp_path / "cloud.ply"], tmp_path / "out",
                                  RegisterConfig(), landmark_files=None)
    assert "cloud.ply" in next(iter(summary["failures"])) and "--landmarks" in next(iter(summary["failures"].values()))
    assert (tmp_path / "out/meshes/mesh.obj").is_file() and not (tmp_path / "out/meshes/cloud.obj").exists()
    reg = open_dataset(tmp_path / "out", "registered").load("mesh")
    _check_detail_files(tmp_path / "out/meshes", reg, template)
    assert reg.source_kind == "user" and np.isnan(reg.error_mean)
    from fv_training.registration import ground_truth_error

    assert ground_truth_error(reg.vertices, scan.gt_vertices, template.triangles)[0] < 1.5
    summary = register_scan_files([tmp_path / "cloud.ply"], tmp_path / "out2", RegisterConfig(),
                                  landmark_files=[tmp_path / "cloud.txt"])
    assert not summary["failures"]
    reg = open_dataset(tmp_path / "out2", "registered").load("cloud")
    assert ground_truth_error(reg.vertices, scan.gt_vertices, template.triangles)[0] < 1.5


def test_template_sha256_follows_only_what_registration_reads(tmp_path):
    """A registered folder resumes across bundle changes registration does not read (here the
    provenance; in practice re-traced gradient graphs) and refuses the others (the embedding)."""
    import dataclasses
    import shutil

    from fv_runtime.bundle import default_bundle_path, load_bundle, sha256_file
    from fv_runtime.contract import Names
    from fv_training.registration import template_sha256

    original = load_bundle(None)
    copy = tmp_path / "bundle"
    shutil.copytree(default_bundle_path(), copy)
    m = original.manifest
    (copy / "manifest.json").write_text(dataclasses.replace(m, provenance={**m.provenance, "note": "x"}).to_json())
    renamed = load_bundle(copy)
    assert renamed.sha256 != original.sha256 and template_sha256(renamed) == template_sha256(original)
    weights = copy / m.arrays[Names.LM_WEIGHT].file
    np.save(weights, np.load(weights) * 0.5)
    files = {**m.files, m.arrays[Names.LM_WEIGHT].file: sha256_file(weights)}
    (copy / "manifest.json").write_text(dataclasses.replace(m, files=files).to_json())
    assert template_sha256(load_bundle(copy)) != template_sha256(original)
