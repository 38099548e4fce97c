"""Steps 2-5 of the registration for one sample: similarity alignment, base-model fit,
non-rigid ICP, up-sampling in UV; and the registration of one coarse capture or detailed scan
with its colours and its error against the ground truth."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np
from fv_runtime.render import vertex_normals

from ..evaluation.face_metric import umeyama
from ..synth.hybrid_dataset import CoarseCapture, DetailedScan, Registration
from ..synth.identity_variation import NARROW_FACE_VERTICES
from .landmarks import capture_landmarks, mesh_landmarks
from .mesh_tools import SimilarityTransform
from .nonrigid_icp import nonrigid_icp
from .template import LandmarkSet, RegisterConfig, RegistrationError, Template
from .uv_upsampling import DetailResult, refine_detail


def robust_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, rounds: int = 2):
    """Similarity taking ``src [k, 3]`` onto ``dst [k, 3]`` (weighted by ``weights [k]``), re-solved
    ``rounds`` times without the points whose residual exceeds three times the median.
    Returns (:class:`~fv_training.registration.nonrigid_icp.SimilarityTransform`, ``[k] bool`` inliers)."""
    keep = weights > 0
    for _ in range(rounds + 1):
        scale, rotation, translation = umeyama(src[keep], dst[keep], weights=weights[keep])
        sim = SimilarityTransform(scale, rotation, translation)
        res = np.linalg.norm(sim.apply(src) - dst, axis=1)
        new_keep = (weights > 0) & (res <= 3.0 * np.median(res[weights > 0]))
        if (new_keep == keep).all():
            break
        keep = new_keep
    return sim, keep


def fit_base_model(template: Template, points: np.ndarray, normals: np.ndarray | None, lm_target: np.ndarray,
                   lm_keep: np.ndarray, config: RegisterConfig, landmark_set: LandmarkSet | None = None) -> tuple[np.ndarray, object, dict]:
    """Fit the template's PCA model (shape + expression) and a similarity to a sample.

    MAP estimate with unit-variance coefficients: ``min sum r^2 / sigma^2 + |c|^2`` where the
    residuals ``r`` are the landmarks' (first round: landmarks only) and then, each round, every
    vertex's point-to-plane distance (point-to-point without normals) to its nearest sample
    point, with the landmarks kept at ``base_fit_landmark_share`` of the surface's weight;
    ``sigma = base_fit_sigma`` cm. The similarity is re-solved on the landmarks after each round.

    Args:
        points: ``[m, 3]`` the sample's points; ``normals [m, 3]`` or None.
        lm_target: ``[k, 3]`` 3-D landmarks; ``lm_keep [k] bool`` those to use.
        landmark_set: where those landmarks lie on the template (default: MediaPipe's 468).

    Returns:
        (model-frame vertices ``[n, 3]``, similarity model -> sample, record with the
        coefficients and the landmark RMS per round).
    """
    from scipy.spatial import cKDTree

    n = template.n_vertices
    lms = landmark_set or template.mediapipe
    w = lms.weight * lm_keep
    basis = template.basis.reshape(len(template.basis), n, 3)
    lm_basis = (basis[:, lms.corners] * lms.bary[None, ..., None]).sum(2)  # [n_basis, k, 3]
    lm_mean = lms.points(template.vertices)
    inv_sigma2 = 1.0 / config.base_fit_sigma ** 2
    verts = template.vertices.copy()
    sim, keep = robust_similarity(lms.points(verts), lm_target, w)
    tree = cKDTree(points)
    record: dict = {"landmark_rms_cm": []}
    coeffs = np.zeros(len(basis))
    flat = basis.reshape(len(basis), -1)
    lm_flat = lm_basis.reshape(len(basis), -1)
    idx = ok = None  # closest-point correspondences, set at the end of each round
    for r in range(config.base_fit_rounds + 1):
        def to_model(x, sim=sim):
            return (x - sim.translation) @ sim.rotation / sim.scale
        lw = w * keep
        lw3 = np.repeat(lw, 3)
        gram_lm = (lm_flat * lw3) @ lm_flat.T
        rhs_lm = lm_flat @ (lw3 * (to_model(lm_target) - lm_mean).reshape(-1))
        if r == 0:
            scale_lm = n / max(lw.sum(), 1e-9)
            gram, rhs = scale_lm * gram_lm, scale_lm * rhs_lm
        else:
            target = to_model(points[idx[ok]]) - template.vertices[ok]
            if normals is not None:
                nrm = normals[idx[ok]] @ sim.rotation  # into the model frame
                rows = (basis[:, ok] * nrm[None]).sum(2)  # [k, n_ok] point-to-plane rows
                rhs = rows @ (target * nrm).sum(1)
            else:
                rows = basis[:, ok].reshape(len(basis), -1)
                rhs = rows @ target.reshape(-1)
            scale_lm = config.base_fit_landmark_share * ok.sum() / max(lw.sum(), 1e-9)
            gram = rows @ rows.T + scale_lm * gram_lm
            rhs = rhs + scale_lm * rhs_lm
        coeffs = np.linalg.solve(inv_sigma2 * gram + np.eye(len(basis)), inv_sigma2 * rhs)
        verts = template.vertices + (coeffs @ flat).reshape(n, 3)
        # the similarity: landmarks plus (after the first round) every vertex's closest point
        sim, keep = robust_similarity(lms.points(verts), lm_target, w)
        for _ in range(2):
            dist, idx = tree.query(sim.apply(verts))
            ok = dist < 3.0 * np.median(dist)
            lm_share = config.base_fit_landmark_share * ok.sum() / max((w * keep).sum(), 1e-9)
            src = np.concatenate([lms.points(verts)[keep], verts[ok]])
            dst = np.concatenate([lm_target[keep], points[idx[ok]]])
            wts = np.concatenate([lm_share * w[keep], np.ones(int(ok.sum()))])
            sim = SimilarityTransform(*umeyama(src, dst, weights=wts))
        res = np.linalg.norm(sim.apply(lms.points(verts)) - lm_target, axis=1)[keep]
        record["landmark_rms_cm"].append(float(np.sqrt((res ** 2).mean())))
    record["shape"] = coeffs[: template.n_shape].tolist()
    record["exp"] = coeffs[template.n_shape:].tolist()
    return verts, sim, record


# ------------------------------------------------------------------ the pipeline
def sample_colours(points: np.ndarray, colours: np.ndarray, vertices: np.ndarray, k: int = 4) -> np.ndarray:
    """Colour of each vertex: inverse-distance mean of its ``k`` nearest points: ``[n, 3] float32``."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(points)))
    dist, idx = cKDTree(points).query(vertices, k=k)
    dist, idx = dist.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    wt = 1.0 / np.maximum(dist, 1e-6)
    return ((colours[idx] * wt[..., None]).sum(1) / wt.sum(1, keepdims=True)).astype(np.float32)


def observed_vertices(vertices: np.ndarray, points: np.ndarray, max_mm: float) -> np.ndarray:
    """``[n] bool``: the registered ``vertices [n, 3]`` with a sample point (``points [m, 3]``, cm)
    within ``max_mm``; the others were extrapolated by the registration."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(points).query(vertices)
    return dist * 10.0 < max_mm


def surface_distance_mm(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``[k]`` distance (mm) of ``points [k, 3]`` to a mesh: point-to-plane at the nearest vertex."""
    from scipy.spatial import cKDTree

    _, j = cKDTree(vertices).query(points)
    return 10.0 * np.abs(np.einsum("ij,ij->i", points - vertices[j], vertex_normals(vertices, triangles, dtype=np.float64)[j]))


def ground_truth_error(vertices: np.ndarray, gt_vertices: np.ndarray,
                       triangles: np.ndarray | None = None) -> tuple[float, float, np.ndarray]:
    """Registration error over the narrow face, mm: the distance of every registered vertex to
    its ground-truth correspondence (the same vertex of the true surface in the template
    topology). Returns (mean, 95th percentile, ``[NARROW_FACE_VERTICES]`` distances).

    With the template ``triangles``, the distance to the true *surface* instead (insensitive to
    sliding along it): point-to-plane at the nearest true vertex, which is exact on flat parts
    and cheap (an exact point-to-triangle query costs more than the registration)."""
    v = np.asarray(vertices, np.float64)[:NARROW_FACE_VERTICES]
    gt = np.asarray(gt_vertices, np.float64)
    if triangles is None:
        d = 10.0 * np.linalg.norm(v - gt[:NARROW_FACE_VERTICES], axis=1)
    else:
        d = surface_distance_mm(v, gt, triangles)
    return float(d.mean()), float(np.percentile(d, 95)), d


def _error_meta(vertices: np.ndarray, gt_vertices: np.ndarray, triangles: np.ndarray) -> dict:
    mean, p95, _ = ground_truth_error(vertices, gt_vertices, triangles)
    return {"surface_error_mean_mm": mean, "surface_error_p95_mm": p95}


def register_points(template: Template, points: np.ndarray, normals: np.ndarray | None, lm_target: np.ndarray,
                    lm_valid: np.ndarray, config: RegisterConfig, base_fit: bool,
                    triangles: np.ndarray | None = None,
                    landmark_set: LandmarkSet | None = None) -> tuple[np.ndarray, dict]:
    """Steps 2–4 of the module docstring for a sample given as points ``[m, 3]`` (and optional
    normals ``[m, 3]`` or triangles ``[f, 3]``) with its 3-D landmarks ``lm_target [k, 3]``
    (``lm_valid [k] bool``) of ``landmark_set`` (default: MediaPipe's 468).
    Returns (``[n, 3]`` registered vertices, record)."""
    lms = landmark_set or template.mediapipe
    t0 = time.perf_counter()
    if int(lm_valid.sum()) < config.min_landmarks:
        raise RegistrationError(f"only {int(lm_valid.sum())} landmarks could be placed in 3-D "
                                f"(at least {config.min_landmarks} needed)")
    record: dict = {"landmarks_valid": int(lm_valid.sum())}
    if base_fit:
        verts, sim, record["base_fit"] = fit_base_model(template, points, normals, lm_target, lm_valid, config, lms)
    else:
        verts = template.vertices
        sim, _ = robust_similarity(lms.points(verts), lm_target, lms.weight * lm_valid)
    start = sim.apply(verts)
    record["similarity_scale"] = float(sim.scale)
    # landmarks far from the aligned template (detection or lifting errors) would pull NICP astray
    res = np.linalg.norm(lms.points(start) - lm_target, axis=1)
    inlier = lm_valid & (res <= config.landmark_outlier * np.median(res[lm_valid]))
    record["landmarks_inlier"] = int(inlier.sum())
    t1 = time.perf_counter()
    use = inlier & (lms.weight > 0)
    nicp = config.nicp_config()
    result = nonrigid_icp(start, template.triangles, points, normals, nicp, target_landmarks=lm_target[use],
                          target_triangles=triangles, template_landmark_bary=(lms.corners[use], lms.bary[use]),
                          landmark_point_weights=lms.weight[use] / lms.weight[use].mean(),
                          prepared=template.nicp_prepared(nicp))
    record.update(nicp_residuals_cm=list(result.stage_residuals), nicp_valid=list(result.stage_valid),
                  seconds_align=t1 - t0, seconds_nicp=time.perf_counter() - t1)
    return result.vertices, record


def add_detail(template: Template, registered: np.ndarray, points: np.ndarray, normals: np.ndarray,
               config: RegisterConfig) -> tuple[DetailResult | None, dict]:
    """Step 5: up-sample ``registered [n, 3]`` in UV and move it onto the scan (``points [k, 3]``,
    unit ``normals [k, 3]``). Returns the result (``None`` when ``uv_size`` is 0) and a record
    with the scan's distance to the registration before and after (over the scan points within
    two grid spacings of a matched dense vertex)."""
    if not config.uv_size:
        return None, {}
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    grid = template.uv_grid(config.uv_size)
    detail = refine_detail(grid, registered, points, normals, config.detail_config())
    base = grid.upsample(registered)
    dist, j = cKDTree(detail.vertices).query(points)
    near = points[detail.matched[j] & (dist < 2.0 * grid.spacing(base))]  # the scan where the dense mesh is
    record = {"uv_size": config.uv_size, "detail_vertices": grid.n_vertices,
              "detail_matched": float(detail.matched.mean()),
              "scan_distance_mm": float(surface_distance_mm(near, base, grid.triangles).mean()) if len(near) else np.nan,
              "scan_distance_detail_mm": (float(surface_distance_mm(near, detail.vertices, grid.triangles).mean())
                                          if len(near) else np.nan),
              "seconds_detail": time.perf_counter() - t0}
    return detail, record


def displacement_map(template: Template, detail: DetailResult | None, size: int) -> np.ndarray:
    """``[R, R] float16`` the displacement map of ``detail`` (``[0, 0]`` without one)."""
    if detail is None:
        return np.zeros((0, 0), np.float16)
    return template.uv_grid(size).to_map(detail.displacement_mm).astype(np.float16)


def register_capture(capture: CoarseCapture, template: Template, config: RegisterConfig) -> Registration:
    """Register the template to a coarse capture's fused cloud."""
    t0 = time.perf_counter()
    lm, valid = capture_landmarks(capture, template, config)
    t1 = time.perf_counter()
    verts, record = register_points(template, capture.points.astype(np.float64), capture.normals.astype(np.float64),
                                    lm, valid, config, config.base_fit_coarse)
    record["seconds_landmarks"] = t1 - t0
    mean, p95, _ = ground_truth_error(verts, capture.gt_vertices)
    record.update(_error_meta(verts, capture.gt_vertices, template.triangles))
    return Registration(name=capture.name, source_kind="coarse", vertices=verts.astype(np.float32),
                        colours=sample_colours(capture.points, capture.colours, verts, config.colour_neighbours),
                        landmarks=lm.astype(np.float32), identity=capture.name, error_mean=mean, error_p95=p95,
                        meta={**record, "config": asdict(config)},
                        observed=observed_vertices(verts, capture.points, config.observed_mm))


def texture_colours(uv: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Per-vertex colours ``[m, 3] float32`` in [0, 1] sampled (bilinear) from ``texture [T, T, 3]
    uint8`` at ``uv [m, 2]`` (v up, row 0 = top)."""
    import cv2

    h, w = texture.shape[:2]
    x = (uv[:, 0] * w - 0.5).astype(np.float32).reshape(1, -1)
    y = ((1.0 - uv[:, 1]) * h - 0.5).astype(np.float32).reshape(1, -1)
    out = cv2.remap(texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return (out.reshape(-1, 3).astype(np.float32) / 255.0)


def register_scan(scan: DetailedScan, template: Template, config: RegisterConfig) -> Registration:
    """Register the template to a detailed scan (base-model fit first, then NICP)."""
    t0 = time.perf_counter()
    colours = texture_colours(scan.uv, scan.texture)
    lm, valid = mesh_landmarks(scan.vertices, scan.triangles.astype(np.int64), colours, template, scan.name,
                               config.render_size, refine=config.refine_landmarks)
    t1 = time.perf_counter()
    v = scan.vertices.astype(np.float64)
    normals = vertex_normals(v, scan.triangles, dtype=np.float64)
    verts, record = register_points(template, v, normals, lm, valid, config, config.base_fit_detailed,
                                    triangles=scan.triangles)
    record["seconds_landmarks"] = t1 - t0
    detail, detail_record = add_detail(template, verts, v, normals, config)
    record.update(detail_record)
    mean, p95, _ = ground_truth_error(verts, scan.gt_vertices)
    record.update(_error_meta(verts, scan.gt_vertices, template.triangles))
    return Registration(name=scan.name, source_kind="detailed", vertices=verts.astype(np.float32),
                        colours=sample_colours(v, colours, verts, config.colour_neighbours),
                        landmarks=lm.astype(np.float32), identity=scan.identity, expression=int(scan.expression),
                        split=scan.split, error_mean=mean, error_p95=p95, meta={**record, "config": asdict(config)},
                        displacement=displacement_map(template, detail, config.uv_size),
                        observed=observed_vertices(verts, v, config.observed_mm))
