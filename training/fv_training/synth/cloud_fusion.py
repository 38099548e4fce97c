"""Fusing a few RGB-D frames into one coloured point cloud (paper §3.1: "about 5 RGB-D frames
for each volunteer ... fused by ICP registration to generate a smooth facial point cloud").

1. :func:`depth_to_points`: each depth frame to camera-frame points and normals (normals from
   the cross product of neighbour differences of a locally smoothed depth, oriented towards
   the camera), :func:`sample_colours` their colour in the frame's RGB image.
2. :func:`fuse_frames`: frame 0 starts the cloud; each further frame is aligned to the cloud
   grown so far by point-to-plane ICP (:func:`icp_point_to_plane`, Chen & Medioni 1992, the
   linearised least-squares step of Low 2004, with a shrinking rejection distance). The start
   is what a real capture knows, nothing about the head's motion beyond the capture protocol
   (the person sits and turns the head): the best of a few head turns about a vertical axis
   behind the face, judged by how well the depth frames agree with each other (a face is
   nearly a cylinder about that axis, so ICP from a single start often ends at a wrong
   turn). Optional refinement passes then align every frame again to all the others (off by
   default: on the simulated captures they did not improve the poses).
3. :func:`voxel_merge`: the union is averaged per voxel (points, normals and colours
   weighted by how squarely the sensor saw each point), so the cloud is not over-dense.

Units are those of the depth (centimetres); the cloud is in the frame of camera 0. Camera
convention of :mod:`fv_runtime.camera` (looking down -z, y up).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class FusionConfig:
    """Options of :func:`fuse_frames`.

    Attributes:
        voxel_cm: side of the merge voxels, cm.
        iterations: ICP iterations per frame and pass.
        samples: source points used by ICP per frame (evenly strided).
        max_distance_cm: (start, end) rejection distance of ICP pairs, shrunk geometrically
            over the first two thirds of the iterations.
        refine_passes: passes aligning every frame to all the others after the sequential one.
        normal_radius: half size of the depth smoothing window of the normals, pixels.
        yaw_candidates_deg: head turns tried as starting points before the sequential ICP of
            each frame (a face is nearly a cylinder about the vertical axis, so ICP from a single
            start often stops at a wrong turn). Each turns about a vertical axis through the
            frame's centroid moved ``pivot_depth_cm`` away from the camera (the head turns
            about the neck, behind the face) and is refined for ``search_iterations`` on
            ``search_samples`` points; the one most consistent with the depth frames wins
            (:func:`consistency` both ways, a violation of seen-empty space costing three
            agreements).
        pivot_depth_cm: see ``yaw_candidates_deg``.
        target_voxel_cm: the cloud a frame is aligned to keeps one point per voxel of this
            side (0 keeps all), which makes the nearest-neighbour queries cheaper.
    """

    voxel_cm: float = 0.15
    iterations: int = 15
    samples: int = 1000
    max_distance_cm: tuple[float, float] = (2.0, 0.3)
    refine_passes: int = 0
    normal_radius: int = 2
    yaw_candidates_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0)
    search_iterations: int = 6
    search_samples: int = 300
    pivot_depth_cm: float = 8.0
    target_voxel_cm: float = 0.25

    def __post_init__(self) -> None:
        if not self.voxel_cm > 0:
            raise ValueError(f"voxel_cm must be positive, got {self.voxel_cm!r}")
        if self.iterations < 1 or self.samples < 10 or self.refine_passes < 0 or self.normal_radius < 1:
            raise ValueError("iterations >= 1, samples >= 10, refine_passes >= 0 and normal_radius >= 1 needed")
        a, b = self.max_distance_cm
        if not 0 < b <= a:
            raise ValueError(f"max_distance_cm must be (start, end) with start >= end > 0, got {self.max_distance_cm}")


@dataclass(frozen=True)
class FusedCloud:
    """The result of :func:`fuse_frames`.

    Attributes:
        points: ``[p, 3] float32`` cm, camera-0 frame.
        normals: ``[p, 3] float32`` unit normals towards the cameras.
        colours: ``[p, 3] float32`` sRGB in [0, 1].
        poses: ``[k, 4, 4] float64`` camera-j-to-cloud transforms (``poses[0]`` = identity).
        residuals: ``[k] float64`` final point-to-plane RMS of each frame's ICP, cm (0 for frame 0).
        frame_points: ``[k] int64`` points of each frame before the merge.
    """

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    poses: np.ndarray
    residuals: np.ndarray
    frame_points: np.ndarray


def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray, radius: int = 2) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
    """Back-project a depth frame to points with normals.

    Every pixel with depth gives a point. Normals come from a smoothed copy of the depth (the
    mean of the valid depths in the ``(2 radius + 1)^2`` window, which also bridges holes
    narrower than the window), back-projected, as the cross product of its central
    differences along the rows and columns; so pixels beside holes keep their normals.

    Args:
        depth: ``[h, w]`` depth along the view axis, cm, 0 = no data.
        intrinsics: ``[3]`` (f, cx, cy) pixels.
        radius: half size of the smoothing window, pixels.

    Returns:
        ``(points [m, 3] float64`` cm camera frame, ``normals [m, 3] float64`` unit, towards
        the camera, ``pixels [m, 2] int64`` (row, column)).
    """
    d = np.asarray(depth, np.float32)
    h, w = d.shape
    f, cx, cy = (float(c) for c in intrinsics)
    valid = d > 0
    rows, cols = np.nonzero(valid)
    if not len(rows):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2), np.int64)
    k = (2 * int(radius) + 1,) * 2
    weight = cv2.boxFilter(valid.astype(np.float32), -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    total = cv2.boxFilter(d * valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    smooth = np.divide(total, weight, out=np.zeros_like(total), where=weight > 0).astype(np.float64)

    def back(r, c, z):
        return np.stack([(c + 0.5 - cx) / f * z, -(r + 0.5 - cy) / f * z, -z], -1)

    def at(r, c):  # smoothed point at pixel (r, c), falling back to the centre pixel off the data
        r, c = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        z = smooth[r, c]
        z = np.where(z > 0, z, smooth[rows, cols])
        return back(r, c, z)

    du = at(rows, cols + 1) - at(rows, cols - 1)
    dv = at(rows - 1, cols) - at(rows + 1, cols)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    p = back(rows, cols, d[rows, cols].astype(np.float64))
    flip = (n * p).sum(1) > 0  # towards the camera: n . (0 - p) > 0
    n[flip] *= -1
    return p, n, np.stack([rows, cols], 1).astype(np.int64)


def sample_colours(points: np.ndarray, rgb: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Bilinear colour of camera-frame ``points [m, 3]`` in ``rgb [H, W, 3] uint8`` with
    ``intrinsics [3]`` (same camera centre): ``[m, 3] float32`` in [0, 1] (border-clamped)."""
    p = np.asarray(points, np.float64)
    f, cx, cy = (float(c) for c in intrinsics)
    z = np.maximum(-p[:, 2], 1e-9)
    x = (cx + f * p[:, 0] / z - 0.5).astype(np.float32)
    y = (cy - f * p[:, 1] / z - 0.5).astype(np.float32)
    img = np.asarray(rgb, np.float32)
    out = cv2.remap(img, x[:, None], y[:, None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return (out.reshape(-1, 3) / 255.0).astype(np.float32)


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle ``[3]`` -> ``[3, 3]`` rotation (float64)."""
    w = np.asarray(w, np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``transform [4, 4]`` to ``points [m, 3]``: ``[m, 3] float64``."""
    t = np.asarray(transform, np.float64)
    return np.asarray(points, np.float64) @ t[:3, :3].T + t[:3, 3]


def icp_point_to_plane(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                       init: np.ndarray | None = None, iterations: int = 20,
                       max_distance_cm: tuple[float, float] = (2.0, 0.3),
                       tree: cKDTree | None = None) -> tuple[np.ndarray, float, int]:
    """Rigidly align ``source [m, 3]`` to the surface ``target [p, 3]`` with unit
    ``target_normals [p, 3]``.

    Each iteration pairs every transformed source point with its nearest target point,
    rejects pairs farther than the current distance (shrinking geometrically from
    ``max_distance_cm[0]`` to ``[1]`` over the first two thirds of the iterations), and solves
    the linearised point-to-plane least squares for a small rotation and translation.

    Returns:
        ``(transform [4, 4] float64`` source-to-target, final RMS point-to-plane distance cm,
        pairs used in the last iteration).
    """
    src = np.asarray(source, np.float64)
    tgt = np.asarray(target, np.float64)
    nrm = np.asarray(target_normals, np.float64)
    tree = cKDTree(tgt) if tree is None else tree
    t = np.eye(4) if init is None else np.array(init, np.float64)
    rot, trans = t[:3, :3].copy(), t[:3, 3].copy()
    d0, d1 = max_distance_cm
    shrink = max(1, (2 * iterations) // 3)
    rms, used = float("nan"), 0
    a = np.empty((len(src), 6))
    for it in range(iterations):
        md = d0 * (d1 / d0) ** min(it / shrink, 1.0)
        p = src @ rot.T + trans
        dist, idx = tree.query(p, distance_upper_bound=md)
        ok = np.isfinite(dist)
        m = int(ok.sum())
        if m < 6:
            break
        p, q, n = p[ok], tgt[idx[ok]], nrm[idx[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        aa = a[:m]
        aa[:, 0] = p[:, 1] * n[:, 2] - p[:, 2] * n[:, 1]  # cross(p, n) = d r / d omega
        aa[:, 1] = p[:, 2] * n[:, 0] - p[:, 0] * n[:, 2]
        aa[:, 2] = p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]
        aa[:, 3:] = n
        # Geman-McClure-like weights keep the few wrong pairs from dragging the solution
        wgt = 1.0 / (1.0 + (r / (0.5 * md)) ** 2)
        aw = aa * wgt[:, None]
        try:
            x = -np.linalg.solve(aw.T @ aa + 1e-9 * np.eye(6), aw.T @ r)
        except np.linalg.LinAlgError:
            break
        step = rotation_from_vector(x[:3])
        rot, trans = step @ rot, step @ trans + x[3:]
        rms, used = float(np.sqrt(np.mean(r * r))), m
        if md <= d1 and np.linalg.norm(x[:3]) < 1e-6 and np.linalg.norm(x[3:]) < 1e-5:
            break
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, trans
    return t, rms, used


def voxel_merge(points: np.ndarray, normals: np.ndarray, colours: np.ndarray, voxel_cm: float,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average points, normals (renormalised) and colours per voxel of side ``voxel_cm``.

    ``points, normals, colours [m, 3]``, ``weights [m]`` (default 1). Returns three ``[v, 3]
    float32`` arrays, one row per occupied voxel, in voxel order.
    """
    p = np.asarray(points, np.float64)
    if not len(p):
        z = np.zeros((0, 3), np.float32)
        return z, z.copy(), z.copy()
    wgt = np.ones(len(p)) if weights is None else np.asarray(weights, np.float64)
    key = np.floor(p / voxel_cm).astype(np.int64)
    key -= key.min(0)
    span = key.max(0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv = np.unique(flat, return_inverse=True)
    inv = inv.reshape(-1)
    total = np.bincount(inv, wgt)

    def mean(a):
        return np.stack([np.bincount(inv, wgt * a[:, c]) for c in range(3)], 1) / total[:, None]

    n = mean(np.asarray(normals, np.float64))
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return (mean(p).astype(np.float32), n.astype(np.float32),
            mean(np.asarray(colours, np.float64)).astype(np.float32))


def voxel_subsample(points: np.ndarray, voxel_cm: float) -> np.ndarray:
    """Indices ``[v] int64`` of one point (the first) of ``points [m, 3]`` per occupied voxel."""
    key = np.floor(np.asarray(points, np.float64) / voxel_cm).astype(np.int64)
    key -= key.min(0)
    span = key.max(0) + 1
    _, first = np.unique((key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2], return_index=True)
    return np.sort(first)


def _strided(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(np.int64)


def _turn_about(angle_deg: float, pivot: np.ndarray) -> np.ndarray:
    """``[4, 4]``: a turn by ``angle_deg`` about the y axis through ``pivot [3]``."""
    a = np.radians(angle_deg)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, pivot - r @ pivot
    return t


def consistency(points: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
                tolerance_cm: float = 0.5) -> tuple[int, int]:
    """How camera-frame ``points [m, 3]`` agree with a depth frame ``[h, w]`` (cm, 0 = none).

    Returns ``(agree, violate)``: the points that project onto a pixel with depth within
    ``tolerance_cm`` of their own, and those lying in front of the observed surface by more
    (in space the sensor saw to be empty). Points behind it (occluded) or off the data count
    as neither.
    """
    p = np.asarray(points, np.float64)
    f, cx, cy = (float(c) for c in intrinsics)
    z = -p[:, 2]
    front = z > 1e-6
    zz = np.where(front, z, 1.0)
    j = np.floor(cx + f * p[:, 0] / zz).astype(np.int64)
    i = np.floor(cy - f * p[:, 1] / zz).astype(np.int64)
    h, w = depth.shape
    ok = front & (i >= 0) & (i < h) & (j >= 0) & (j < w)
    obs = np.zeros(len(p))
    obs[ok] = depth[i[ok], j[ok]]
    has = obs > 0
    r = obs - z
    return int((has & (np.abs(r) < tolerance_cm)).sum()), int((has & (r > tolerance_cm)).sum())


def _search_start(j: int, aligned: list[int], frames: list, poses: np.ndarray, depths: np.ndarray,
                  intrinsics: np.ndarray, tgt: np.ndarray, tgt_n: np.ndarray, tree: cKDTree,
                  config: FusionConfig) -> np.ndarray:
    """The best ``[4, 4]`` start of frame ``j`` among the turn candidates (see :class:`FusionConfig`)."""
    src = frames[j][0]
    small = src[_strided(len(src), config.search_samples)]
    centre = src.mean(0)
    pivot = centre + config.pivot_depth_cm * centre / np.linalg.norm(centre)
    others = [(o, frames[o][0][_strided(len(frames[o][0]), config.search_samples)]) for o in aligned]
    d0 = config.max_distance_cm[0]
    best, best_score = None, -np.inf
    for yaw in config.yaw_candidates_deg:
        t, _, _ = icp_point_to_plane(small, tgt, tgt_n, _turn_about(yaw, pivot), config.search_iterations,
                                     (2 * d0, d0 / 4), tree=tree)
        agree = violate = total = 0
        for o, pts in others:  # frame j seen by camera o, and frame o seen by camera j
            rel = np.linalg.inv(poses[o]) @ t
            for a, v in (consistency(transform_points(rel, small), depths[o], intrinsics),
                         consistency(transform_points(np.linalg.inv(rel), pts), depths[j], intrinsics)):
                agree, violate = agree + a, violate + v
            total += len(small) + len(pts)
        score = (agree - 3 * violate) / max(total, 1)
        if score > best_score:
            best, best_score = t, score
    return best


def fuse_frames(depths: np.ndarray, rgbs: np.ndarray, depth_intrinsics: np.ndarray,
                rgb_intrinsics: np.ndarray, config: FusionConfig = FusionConfig()) -> FusedCloud:
    """Fuse ``k`` RGB-D frames into one coloured point cloud in the frame of camera 0.

    Args:
        depths: ``[k, h, w]`` depth frames, cm, 0 = no data.
        rgbs: ``[k, H, W, 3] uint8`` colour frames of the same cameras.
        depth_intrinsics, rgb_intrinsics: ``[3]`` (f, cx, cy) pixels.
        config: :class:`FusionConfig`.

    Returns:
        :class:`FusedCloud`.

    Raises:
        ValueError: no frames, or a frame without enough valid depth for ICP.
    """
    k = len(depths)
    if k < 1 or len(rgbs) != k:
        raise ValueError(f"need as many colour frames as depth frames (>= 1), got {len(rgbs)} and {k}")
    frames = []
    for j in range(k):
        p, n, _ = depth_to_points(depths[j], depth_intrinsics, config.normal_radius)
        if len(p) < 50:
            raise ValueError(f"depth frame {j} has only {len(p)} usable points")
        view = np.abs((n * p).sum(1)) / np.linalg.norm(p, axis=1)  # cos of the viewing angle
        frames.append((p, n, sample_colours(p, rgbs[j], rgb_intrinsics), view))
    poses = np.tile(np.eye(4), (k, 1, 1))
    residuals = np.zeros(k)
    samples = [_strided(len(f[0]), config.samples) for f in frames]

    def align(j: int, others: list[int], init: np.ndarray | None) -> None:
        tgt = np.concatenate([transform_points(poses[o], frames[o][0]) for o in others])
        tgt_n = np.concatenate([frames[o][1] @ poses[o][:3, :3].T for o in others])
        if config.target_voxel_cm > 0:
            keep = voxel_subsample(tgt, config.target_voxel_cm)
            tgt, tgt_n = tgt[keep], tgt_n[keep]
        tree = cKDTree(tgt)
        if init is None:
            init = _search_start(j, others, frames, poses, depths, depth_intrinsics, tgt, tgt_n, tree, config)
        poses[j], residuals[j], _ = icp_point_to_plane(frames[j][0][samples[j]], tgt, tgt_n, init,
                                                       config.iterations, config.max_distance_cm, tree=tree)

    for j in range(1, k):  # sequential: each frame to the cloud grown so far
        align(j, list(range(j)), None)
    for _ in range(config.refine_passes if k > 1 else 0):  # every frame against all the others
        for j in range(1, k):
            align(j, [o for o in range(k) if o != j], poses[j])
    pts = np.concatenate([transform_points(poses[j], f[0]) for j, f in enumerate(frames)])
    nrm = np.concatenate([f[1] @ poses[j][:3, :3].T for j, f in enumerate(frames)])
    col = np.concatenate([f[2] for f in frames])
    wgt = np.concatenate([f[3] for f in frames])
    points, normals, colours = voxel_merge(pts, nrm, col, config.voxel_cm, wgt)
    return FusedCloud(points=points, normals=normals, colours=colours, poses=poses, residuals=residuals,
                      frame_points=np.array([len(f[0]) for f in frames], np.int64))


def surface_distance(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Approximate unsigned distance of ``points [m, 3]`` to the mesh ``vertices [n, 3]``,
    ``triangles [t, 3]``: the distance to the tangent plane of the nearest vertex, or to the
    vertex itself where the point lies beyond the mesh's border (farther from the vertex than
    twice its mean edge length). Accurate to the mesh's curvature times the squared vertex
    spacing (hundredths of a millimetre on the ICT face). Returns ``[m] float64``."""
    from fv_runtime.render import vertex_normals

    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles)
    vn = vertex_normals(v, tri).astype(np.float64)
    edge = np.linalg.norm(v[tri] - v[np.roll(tri, 1, axis=1)], axis=2)  # [t, 3]
    spacing = np.bincount(tri.reshape(-1), edge.reshape(-1), len(v)) / np.maximum(
        np.bincount(tri.reshape(-1), minlength=len(v)), 1)
    dist, idx = cKDTree(v).query(np.asarray(points, np.float64))
    plane = np.abs(((np.asarray(points, np.float64) - v[idx]) * vn[idx]).sum(1))
    return np.where(dist > 2 * spacing[idx], dist, plane)


def pose_error(estimated: np.ndarray, true: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """Error of an estimated rigid transform ``[4, 4]`` against the ``true`` one: (rotation
    angle of ``true^-1 estimated`` in degrees, distance in the target frame between where the
    two map ``centre [3]`` in the units of ``centre``)."""
    d = np.linalg.inv(np.asarray(true, np.float64)) @ np.asarray(estimated, np.float64)
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)))
    c = np.asarray(centre, np.float64)
    return float(angle), float(np.linalg.norm(transform_points(estimated, c[None]) - transform_points(true, c[None])))


__all__ = ["FusedCloud", "FusionConfig", "consistency", "depth_to_points", "fuse_frames", "icp_point_to_plane", "pose_error",
           "rotation_from_vector", "sample_colours", "surface_distance", "transform_points", "voxel_merge"]
