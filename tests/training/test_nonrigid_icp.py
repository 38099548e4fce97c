"""Tests of fv_training.nonrigid_icp on a curved grid template and a resampled deformed target."""

import numpy as np
import pytest

from fv_training.nonrigid_icp import (
    REJECT_DISTANCE,
    REJECT_TARGET_BOUNDARY,
    REJECT_TEMPLATE_BOUNDARY,
    NICPConfig,
    NICPConfigError,
    boundary_vertices,
    nonrigid_icp,
    rigid_align,
    vertex_normals,
)


def _grid(n, lo, hi, jitter=0.0, rng=None):
    u, v = np.meshgrid(np.linspace(lo, hi, n), np.linspace(lo, hi, n), indexing="ij")
    uv = np.stack([u.ravel(), v.ravel()], 1)
    if jitter:
        uv = uv + rng.uniform(-jitter, jitter, uv.shape) * (hi - lo) / (n - 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tri = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return uv, tri


def _surface(uv):
    x, y = uv[:, 0], uv[:, 1]
    z = (0.4 * (1 - 0.5 * (x**2 + y**2)) + 0.15 * np.exp(-((x - 0.3) ** 2 + y**2) / 0.08)
         + 0.1 * np.exp(-((x + 0.4) ** 2 + (y - 0.4) ** 2) / 0.05))
    return np.stack([x, y, z], 1)


def _deform(p):
    x, y = p[:, 0], p[:, 1]
    return p + np.stack([0.08 * x + 0.04 * y**2, -0.05 * y + 0.03 * x * y, 0.1 * np.sin(1.2 * x) * np.cos(0.8 * y)], 1)


LANDMARKS = np.array([0, 19, 380, 399, 210, 105, 294, 115, 284, 50, 350, 170, 230])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    uv, tri = _grid(20, -1.0, 1.0)
    tmpl = _surface(uv)
    gt = _deform(tmpl)
    tuv, ttri = _grid(120, -1.15, 1.15, jitter=0.3, rng=rng)  # denser, jittered, larger: no exact match
    tgt = _deform(_surface(tuv))
    return tmpl, tri, gt, tgt, ttri, vertex_normals(tgt, ttri)


def test_registration_recovers_deformation(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    cfg = NICPConfig(landmark_weights=(10.0,) * 5)
    res = nonrigid_icp(tmpl, tri, tgt, tn, cfg, LANDMARKS, gt[LANDMARKS])
    before = np.linalg.norm(tmpl - gt, axis=1).mean()
    after = np.linalg.norm(res.vertices - gt, axis=1).mean()
    print(f"registration error: before {before:.4f}, after {after:.4f} ({after / before:.1%})")
    assert after < 0.12 * before
    assert res.stage_residuals[-1] < 0.01 * before  # the surface itself is fitted closely
    assert len(res.stage_residuals) == 5 and res.vertices.shape == tmpl.shape


def test_landmark_term_pulls_vertices(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    goal = gt[LANDMARKS]
    no_lm = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig())
    with_lm = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(landmark_weights=(10.0,) * 5), LANDMARKS, goal)
    e0 = np.linalg.norm(no_lm.vertices[LANDMARKS] - goal, axis=1).mean()
    e1 = np.linalg.norm(with_lm.vertices[LANDMARKS] - goal, axis=1).mean()
    assert e1 < 0.05 * e0 and e1 < 1e-3


def test_rejects_far_and_boundary_correspondences(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    keep = tgt[:, 0] < 0.2  # a target missing everything beyond x = 0.2
    idx = np.flatnonzero(keep)
    remap = -np.ones(len(tgt), np.int64)
    remap[idx] = np.arange(len(idx))
    sub_tri = remap[ttri[keep[ttri].all(1)]]
    res = nonrigid_icp(tmpl, tri, tgt[keep], tn[keep], NICPConfig(max_distance=0.05), target_triangles=sub_tri)
    bnd = boundary_vertices(tri, len(tmpl))
    assert np.all(res.rejection[bnd] & REJECT_TEMPLATE_BOUNDARY)
    assert not np.any(res.rejection[~bnd] & REJECT_TEMPLATE_BOUNDARY)
    far = tmpl[:, 0] > 0.6  # well beyond the cut: farther than 0.05 * diagonal from any target point
    assert np.all(res.rejection[far] & (REJECT_DISTANCE | REJECT_TARGET_BOUNDARY))
    assert np.any(res.rejection & REJECT_TARGET_BOUNDARY)
    assert np.all(res.valid == (res.rejection == 0)) and res.valid[~bnd & (tmpl[:, 0] < -0.2)].all()


def test_rigid_align_recovers_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    dst = 1.7 * src @ rot.T + np.array([0.3, -2.0, 5.0])
    t = rigid_align(src, dst)
    assert t.scale == pytest.approx(1.7) and np.allclose(t.rotation, rot) and np.allclose(t.apply(src), dst)
    assert rigid_align(src, dst, scale=False).scale == 1.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"stiffness": ()}, "stiffness"),
        ({"stiffness": (5.0, -1.0)}, "stiffness"),
        ({"landmark_weights": (1.0,)}, "landmark_weights"),
        ({"iterations": 0}, "iterations"),
        ({"max_distance": 0.0}, "max_distance"),
        ({"max_normal_angle": 200.0}, "max_normal_angle"),
        ({"gamma": -1.0}, "gamma"),
        ({"tolerance": float("nan")}, "tolerance"),
    ],
)
def test_bad_config_raises(kwargs, field):
    with pytest.raises(NICPConfigError, match=field):
        NICPConfig(**kwargs)


def test_bad_shapes_raise(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    with pytest.raises(ValueError, match="template_vertices"):
        nonrigid_icp(tmpl[:, :2], tri, tgt)
    with pytest.raises(ValueError, match="template_triangles"):
        nonrigid_icp(tmpl, tri[:, :2], tgt)
    with pytest.raises(ValueError, match="target_normals"):
        nonrigid_icp(tmpl, tri, tgt, tn[:-1])
    with pytest.raises(ValueError, match="target_landmarks"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS, gt[LANDMARKS[:-1]])
    with pytest.raises(ValueError, match="both"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS, None)
