"""Up-sampling in UV: the dense UV-grid mesh of the template and the detail stage on it."""

from __future__ import annotations

import numpy as np
import pytest

from fv_runtime.render import vertex_normals
from fv_training.registration.mesh_tools import mesh_edges
from fv_training.registration import Template, surface_distance_mm
from fv_training.registration.uv_upsampling import DetailConfig, UVGridError, build_uv_grid, refine_detail


@pytest.fixture(scope="module")
def template():
    return Template()


@pytest.fixture(scope="module")
def grid(template):
    return template.uv_grid(128)


def test_grid_samples_the_template_surface_in_uv(template, grid):
    dense = grid.upsample(template.vertices)
    assert grid.matrix.shape == (grid.n_vertices, template.n_vertices) and grid.n_vertices > 5000
    # every dense vertex is on the template (a convex combination of one triangle's corners)
    assert np.allclose(grid.matrix.sum(1), 1.0) and (grid.bary >= 0).all()
    assert template.face_region[template.triangles[grid.triangle]].all()
    assert np.allclose(dense, (template.vertices[template.triangles[grid.triangle]] * grid.bary[..., None]).sum(1))
    # the texture coordinate of a dense vertex is where its triangle's UVs put it
    a = template.bundle.array
    uv = (a("uv")[a("tri_uv")[grid.triangle]] * grid.bary[..., None]).sum(1)
    assert np.abs(uv - grid.uv()).max() < 0.5 / grid.size + 1e-6
    # a manifold triangulation, no edge across a seam, oriented like the template
    edges, counts = mesh_edges(grid.triangles)
    assert counts.max() <= 2
    lengths = np.linalg.norm(dense[edges[:, 0]] - dense[edges[:, 1]], axis=1)
    assert lengths.max() <= 3.0 * np.median(lengths) + 1e-9
    ref = np.asarray(grid.matrix @ vertex_normals(template.vertices, template.triangles, dtype=np.float64))
    assert (np.einsum("ij,ij->i", vertex_normals(dense, grid.triangles, dtype=np.float64), ref) > 0).mean() > 0.99
    # maps: per-vertex values to an image and back
    values = np.arange(grid.n_vertices, dtype=np.float64)
    image = grid.to_map(values)
    assert image.shape == (128, 128) and np.isnan(image).sum() == 128 * 128 - grid.n_vertices
    assert np.array_equal(grid.from_map(image), values)


def test_grid_errors(template):
    a = template.bundle.array
    with pytest.raises(UVGridError, match="size"):
        build_uv_grid(template.vertices, template.triangles, a("uv"), a("tri_uv"), 4)
    with pytest.raises(UVGridError, match="covers"):
        build_uv_grid(template.vertices, template.triangles, a("uv"), a("tri_uv"), 64,
                      region=np.zeros(template.n_vertices, bool))


def _bumpy_scan(grid, template, centre, height_mm, sigma_cm=0.6):
    """The up-sampled template with a Gaussian bump along the normal, and its normals."""
    dense = grid.upsample(template.vertices)
    normal = vertex_normals(dense, grid.triangles, dtype=np.float64)
    bump = height_mm / 10.0 * np.exp(-np.sum((dense - dense[centre]) ** 2, 1) / (2 * sigma_cm**2))
    points = dense + bump[:, None] * normal
    return points, vertex_normals(points, grid.triangles, dtype=np.float64), bump


def test_detail_stage_recovers_a_bump_and_fills_holes(template, grid):
    dense = grid.upsample(template.vertices)
    # a flat spot of the forehead, facing the viewer
    face = template.vertices[template.face_region]
    spot = np.array([face[:, 0].mean(), np.percentile(face[:, 1], 85), face[:, 2].max()])
    flat = vertex_normals(dense, grid.triangles, dtype=np.float64)[:, 2] > 0.95
    centre = int(np.flatnonzero(flat)[np.argmin(np.linalg.norm(dense[flat] - spot, axis=1))])
    points, normals, bump = _bumpy_scan(grid, template, centre, 0.5)
    # the registration is a little off (0.1 mm along the normal everywhere) and the scan has a hole
    off = template.vertices - 0.01 * vertex_normals(template.vertices, template.triangles, dtype=np.float64)
    hole = np.linalg.norm(dense - dense[centre], axis=1) < 1.0  # about four grid spacings
    keep = ~hole
    res = refine_detail(grid, off, points[keep], normals[keep], DetailConfig(smoothness=0.2))
    truth_mm = 10.0 * bump + 0.1  # the bump plus the registration's 0.1 mm offset
    far = np.linalg.norm(dense - dense[centre], axis=1) > 3.0
    assert np.median(np.abs(res.displacement_mm[far] - truth_mm[far])) < 0.02
    ring = ~hole & (np.linalg.norm(dense - dense[centre], axis=1) < 1.5)
    assert np.abs(res.displacement_mm[ring] - truth_mm[ring]).max() < 0.1
    # in the hole the membrane interpolates between its borders: above the flat 0.1 mm level,
    # below the bump's top
    assert (res.displacement_mm[hole] > 0.1).all() and (res.displacement_mm[hole] < 0.6).all()
    assert not res.matched[centre]
    assert surface_distance_mm(points[keep], res.vertices, grid.triangles).mean() < 0.02


def test_detail_config_errors():
    with pytest.raises(ValueError, match="rounds"):
        DetailConfig(rounds=0)
    with pytest.raises(ValueError, match="smoothness"):
        DetailConfig(smoothness=0)


def test_registrations_store_the_displacement_map_and_older_files_load(tmp_path):
    from fv_training.synth.hybrid_dataset import Registration, load_sample, sample_to_bytes

    disp = np.full((8, 8), np.nan, np.float16)
    disp[2:5, 3:6] = 0.25
    reg = Registration(name="r", source_kind="user", vertices=np.zeros((4, 3), np.float32),
                       colours=np.zeros((4, 3), np.float32), landmarks=np.zeros((2, 3), np.float32), identity="r",
                       displacement=disp)
    (tmp_path / "r.npz").write_bytes(sample_to_bytes(reg))
    back = load_sample(tmp_path / "r.npz", "registered")
    assert back.displacement.dtype == np.float16 and np.array_equal(back.displacement, disp, equal_nan=True)
    # a file written before the displacement field existed
    with np.load(tmp_path / "r.npz") as npz:
        old = {k: npz[k] for k in npz.files if k != "displacement"}
    np.savez(tmp_path / "old.npz", **old)
    assert load_sample(tmp_path / "old.npz", "registered").displacement.shape == (0, 0)
    # ... and one written when the colours were stored as "colors"
    old["colors"] = old.pop("colours") + 0.5
    np.savez(tmp_path / "older.npz", **old)
    np.testing.assert_array_equal(load_sample(tmp_path / "older.npz", "registered").colours, 0.5)
