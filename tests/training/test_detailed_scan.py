"""Detailed scan synthesis on the synthetic prior: topology, ground truth, identities, resume."""

import numpy as np
import pytest
from fv_training.synth.detailed_scan import (
    DetailedConfig,
    DetailedConfigError,
    cylinder_grid,
    make_detailed_scan,
    surface_to_grid,
    synth_detailed,
)
from fv_training.synth.expressions import expression_index
from fv_training.synth.hybrid_dataset import DatasetError, load_sample, open_dataset, sample_to_bytes
from fv_training.models.ict_prior import load_face_prior
from fv_training.synth.identity_variation import apply_variation
from fv_runtime.render import vertex_normals
from synthetic import write_synthetic_prior

TINY = {"n_train": 2, "n_test": 1, "grid_width": 96, "grid_height": 96, "texture_size": 64, "pore_resolution": 256}


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return load_face_prior(write_synthetic_prior(tmp_path_factory.mktemp("prior")))


@pytest.fixture(scope="module")
def config():
    return DetailedConfig.from_options(**TINY)


def _canonical(scan, points):
    """Undo the scan's random pose."""
    rot = np.array(scan.meta["pose"]["matrix"])
    return (np.asarray(points, np.float64) - scan.meta["pose"]["translation_cm"]) @ rot


def _gt_points(scan, prior):
    return np.einsum("mk,mkc->mc", scan.gt_bary.astype(np.float64),
                     scan.gt_vertices.astype(np.float64)[prior.triangles[scan.gt_triangle]])


def test_config_defaults_and_errors():
    c = DetailedConfig.from_options(n_train=None, seed=None)
    assert (c.n_train, c.n_test, c.seed) == (110, 18, 0)
    assert len(c.names()) == 128 * 21 == 2688
    assert c.names()[:2] == ["id0000_exp00", "id0000_exp01"] and c.names()[-1] == "id0127_exp20"
    for bad, match in (({"grid_width": 2}, "grid-width"), ({"raster_impl": "gl"}, "raster-impl"),
                       ({"noise_mm": -1.0}, "noise-mm"), ({"n_train": 0, "n_test": 0}, "at least 1"),
                       ({"theta_deg": 200.0}, "theta-deg"), ({"texture_size": 1.5}, "integer"),
                       ({"colour": 1}, "unknown")):
        with pytest.raises(DetailedConfigError, match=match):
            DetailedConfig.from_options(**bad)
    assert issubclass(DetailedConfigError, ValueError)


def test_scan_has_its_own_denser_topology(prior, config):
    s = make_detailed_scan(prior, 2, config)
    assert (s.name, s.identity, s.expression, s.split) == ("id0000_exp02", "id0000", 2, "train")
    m = len(s.vertices)
    assert m != prior.n_vertices and s.triangles.shape[1] == 3 and s.triangles.max() == m - 1
    assert np.unique(s.triangles).size == m  # every vertex is used
    # denser than the template over the surface it covers
    v, t = prior.neutral.astype(np.float64), prior.triangles
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    covered = np.zeros(len(t), bool)
    covered[s.gt_triangle] = True
    assert m / area[covered].sum() > 1.5 * prior.n_vertices / area.sum()
    assert s.uv.min() >= 0 and s.uv.max() <= 1 and s.texture.shape == (64, 64, 3) and s.texture.dtype == np.uint8
    assert (s.texture.max(2) > 0).mean() > 0.2
    assert s.gt_vertices.shape == (9409, 3) and s.gt_bary.shape == (m, 3)
    np.testing.assert_allclose(s.gt_bary.sum(1), 1.0, atol=1e-5)
    assert s.gt_bary.min() >= 0
    # counter-clockwise seen from outside: face normals point away from the cylinder axis
    x = _canonical(s, s.vertices)
    fn = np.cross(x[s.triangles[:, 1]] - x[s.triangles[:, 0]], x[s.triangles[:, 2]] - x[s.triangles[:, 0]])
    centre = x[s.triangles].mean(1)
    radial = centre - [0.0, 0.0, cylinder_grid(prior, config).z_axis]
    radial[:, 1] = 0
    assert (np.einsum("fc,fc->f", fn, radial) > 0).mean() > 0.95
    # no long edges across depth discontinuities
    edges = np.linalg.norm(x[s.triangles] - x[np.roll(s.triangles, 1, axis=1)], axis=2)
    assert edges.max() < 2.0


def test_ground_truth_reproduces_the_scan_up_to_detail(prior, config):
    bare = DetailedConfig.from_options(**TINY, noise_mm=0.0, pore_depth_mm=0.0, wrinkle_depth_mm=0.0)
    s = make_detailed_scan(prior, 2, bare)
    np.testing.assert_allclose(s.vertices, _gt_points(s, prior), atol=2e-4)
    s = make_detailed_scan(prior, 2, config)
    r = s.vertices - _gt_points(s, prior)
    dist = np.linalg.norm(r, axis=1)
    assert np.sqrt(np.mean(dist ** 2)) > 5e-4  # cm: the detail is there ...
    assert dist.max() < 0.12  # ... within pores + wrinkles + noise (< 1.2 mm)
    # ... and along the surface normal
    n = vertex_normals(s.gt_vertices, prior.triangles, dtype=np.float64)
    normal = np.einsum("mk,mkc->mc", s.gt_bary, n[prior.triangles[s.gt_triangle]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    big = dist > 1e-3
    cos = np.abs(np.einsum("mc,mc->m", r[big], normal[big])) / dist[big]
    assert np.median(cos) > 0.99


def test_holes_and_grazing_cells_are_dropped(prior):
    full = make_detailed_scan(prior, 0, DetailedConfig.from_options(**TINY, max_holes=0, grazing_deg=90.0))
    holey = make_detailed_scan(prior, 0, DetailedConfig.from_options(**TINY, max_holes=12, grazing_deg=60.0))
    assert len(holey.vertices) < len(full.vertices)
    assert len(full.meta["holes"]) == 0


def test_identity_is_shared_across_expressions(prior, config):
    a0, a5, b0 = (make_detailed_scan(prior, i, config) for i in (0, 5, 21))
    assert a0.meta["person"] == a5.meta["person"] != b0.meta["person"]
    assert a0.identity == a5.identity != b0.identity
    # the neutral scans' smooth surfaces: the person's own face (rebuilt from the record), and
    # different people differ
    g0, g_other = _canonical(a0, a0.gt_vertices), _canonical(b0, b0.gt_vertices)
    rec = a0.meta["person"]["shape"]
    ict = prior.neutral + np.einsum("k,kvc->vc", np.asarray(rec["id_coeffs"], np.float32), prior.id_deltas)
    np.testing.assert_allclose(g0, apply_variation(prior, ict, rec["variation"]), atol=1e-4)
    assert np.abs(g0 - g_other).max() > 0.05
    smile = make_detailed_scan(prior, expression_index("smile"), config)
    assert np.abs(_canonical(smile, smile.gt_vertices) - g0).max() > 0.05
    # random pose per scan: the scan frame is not the template frame
    assert a0.meta["pose"] != a5.meta["pose"]
    assert np.abs(a0.gt_vertices - g0).max() > 0.1


def test_test_split_follows_the_training_identities(prior, config):
    s = make_detailed_scan(prior, 2 * 21 + 3, config)
    assert (s.name, s.split) == ("id0002_exp03", "test")
    with pytest.raises(DetailedConfigError, match="outside"):
        make_detailed_scan(prior, 3 * 21, config)


def test_deterministic_whatever_the_order(prior, config):
    first = sample_to_bytes(make_detailed_scan(prior, 7, config))
    make_detailed_scan(prior, 30, config)  # another person in between (the cache changes)
    assert sample_to_bytes(make_detailed_scan(prior, 7, config)) == first
    other = DetailedConfig.from_options(**{**TINY, "seed": 1})
    assert sample_to_bytes(make_detailed_scan(prior, 7, other)) != first


def test_synth_resumes_and_refuses_other_settings(prior, tmp_path):
    cfg = DetailedConfig.from_options(**{**TINY, "n_train": 1, "n_test": 0, "grid_width": 48, "grid_height": 48})
    out = tmp_path / "detailed"
    stats = synth_detailed(out, prior, cfg)
    assert stats["total"] == stats["written"] == 21 and stats["skipped"] == 0
    info = open_dataset(out, "detailed")
    assert info.names() == cfg.names() and info.config == cfg.to_dict()
    paths = [info.sample_path(n) for n in ("id0000_exp03", "id0000_exp20")]
    before = [p.read_bytes() for p in paths]
    for p in paths:
        p.unlink()
    stats = synth_detailed(out, prior, cfg)
    assert (stats["written"], stats["skipped"]) == (2, 19)
    assert [p.read_bytes() for p in paths] == before
    scan = load_sample(paths[0], "detailed")
    assert scan.expression == 3 and scan.texture.shape == (64, 64, 3)
    with pytest.raises(DatasetError, match="other settings"):
        synth_detailed(out, prior, DetailedConfig.from_options(**{**TINY, "n_train": 1, "n_test": 0}))


def test_grid_projection_keeps_the_outermost_surface(prior, config):
    grid = cylinder_grid(prior, config)
    pts = np.array([[0.0, 0.0, grid.z_axis + 8.0], [0.0, 0.0, grid.z_axis + 4.0]])
    scr = surface_to_grid(pts, grid)
    assert scr[0, 2] < scr[1, 2] and np.allclose(scr[:, 0], grid.width / 2)
