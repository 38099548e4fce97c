"""Small synthetic data for the tests: a prior in the ICT file layout and a tiny base model.

A fresh clone has no ``../shared``; these stand in for the real ICT prior with the same file
formats and the same face-area counts (9,409 vertices, 9,230 polygons), so the real loaders,
samplers and builders run on them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from fv_export.base_model_file import BaseModelArrays

# The 68 Multi-PIE landmarks in the UV layout of the ICT face (rounded), for test layouts.
LANDMARKS_UV = np.array([
    [0.14, 0.711], [0.16, 0.615], [0.173, 0.534], [0.182, 0.456], [0.209, 0.368], [0.276, 0.297],
    [0.346, 0.275], [0.433, 0.285], [0.5, 0.283], [0.567, 0.285], [0.654, 0.275], [0.724, 0.297],
    [0.791, 0.368], [0.818, 0.456], [0.827, 0.534], [0.84, 0.615], [0.86, 0.711], [0.243, 0.796],
    [0.298, 0.814], [0.353, 0.814], [0.415, 0.809], [0.46, 0.802], [0.54, 0.802], [0.585, 0.809],
    [0.647, 0.814], [0.702, 0.814], [0.757, 0.796], [0.5, 0.723], [0.5, 0.68], [0.5, 0.65],
    [0.5, 0.607], [0.433, 0.543], [0.47, 0.541], [0.5, 0.541], [0.53, 0.541], [0.567, 0.543],
    [0.315, 0.719], [0.339, 0.723], [0.368, 0.722], [0.401, 0.714], [0.368, 0.712], [0.33, 0.712],
    [0.599, 0.714], [0.632, 0.722], [0.661, 0.723], [0.685, 0.719], [0.67, 0.712], [0.632, 0.712],
    [0.388, 0.442], [0.424, 0.493], [0.469, 0.51], [0.5, 0.51], [0.531, 0.51], [0.576, 0.493],
    [0.612, 0.442], [0.594, 0.385], [0.556, 0.363], [0.5, 0.359], [0.444, 0.363], [0.406, 0.385],
    [0.411, 0.434], [0.455, 0.466], [0.5, 0.469], [0.545, 0.466], [0.589, 0.434], [0.556, 0.395],
    [0.5, 0.391], [0.444, 0.395],
], np.float32)

GRID = 97  # 97 x 97 = 9,409 face vertices
EXP_NAMES = ["PupilDilate_L", "browDown_L", "browDown_R", "jawOpen", "mouthSmile_L", "mouthSmile_R"]


def grid_face(n: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """A dome-shaped face patch: vertices ``[n*n, 3]`` (cm) and their UVs ``[n*n, 2]``."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    x, y = (uv[:, 0] - 0.5) * 16, (uv[:, 1] - 0.5) * 22
    z = 8 * np.sqrt(np.clip(1 - (x / 11) ** 2 - (y / 15) ** 2, 0.05, None))
    return np.stack([x, y, z], 1).astype(np.float32), uv.astype(np.float32)


def grid_triangles(n: int = GRID) -> np.ndarray:
    """``[2 (n-1)^2, 3] int32`` triangles of the :func:`grid_face` grid."""
    tris = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c
            tris += [[a, b, d], [a, d, e]]
    return np.array(tris, np.int32)


def write_synthetic_prior(root: Path, n_id: int = 8, seed: int = 0) -> Path:
    """Write a prior directory in the ICT FaceKit Light layout to ``root`` and return it.

    The face area is a 97 x 97 grid (9,409 vertices) with 9,216 quads of which 14 are split
    into triangles (9,230 polygons), followed by a small "head" that the loader must drop.
    """
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    verts, uv = grid_face()
    n = GRID
    polys = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c
            polys.append([a, b, d, e])
    for _ in range(14):  # split 14 quads: 9,216 - 14 + 28 = 9,230 polygons
        a, b, d, e = polys.pop(0)
        polys += [[a, b, d], [a, d, e]]
    head = verts[:3] + np.array([0, 0, -5], np.float32)
    all_verts = np.vstack([verts, head])
    head_poly = [len(verts), len(verts) + 1, len(verts) + 2]
    lines = ["# synthetic prior for tests"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in all_verts]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in np.vstack([uv, uv[:3]])]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in p) for p in polys + [head_poly]]
    (root / "neutral.obj").write_text("\n".join(lines) + "\n")
    # smooth, localized identity and expression modes
    centres = rng.uniform(-6, 6, size=(n_id + len(EXP_NAMES), 2))
    modes = []
    for cx, cy in centres:
        w = np.exp(-((all_verts[:, 0] - cx) ** 2 + (all_verts[:, 1] - cy) ** 2) / 20.0)
        modes.append(w[:, None] * rng.normal(0, 0.5, size=3))
    modes = np.asarray(modes, np.float32)
    exp = modes[n_id:].copy()
    exp[0] = 0  # the pupils do not move the face
    np.savez(root / "ict_face_model.npz", neutral=all_verts, id_deltas=modes[:n_id], exp_deltas=exp,
             exp_names=np.array(EXP_NAMES))
    nearest = [int(np.argmin(((uv - p) ** 2).sum(1))) for p in LANDMARKS_UV]
    (root / "vertex_indices.json").write_text(json.dumps({"idx_to_landmark_verts": nearest}))
    (root / "LICENSE").write_text("Synthetic test prior: no licence terms.\n")
    return root


def tiny_model(n_vertices: int = 40, dims: tuple[int, int, int] = (6, 4, 5), seed: int = 0,
               embedding: bool = False) -> BaseModelArrays:
    """A random base model of a small triangulated strip (orthonormal bases); with
    ``embedding``, 12 landmarks at random points of random triangles."""
    rng = np.random.default_rng(seed)
    n = n_vertices

    def basis(k: int) -> np.ndarray:
        q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
        return q.T.astype(np.float32)

    tris = np.array([[i, i + 1, i + 2] if i % 2 == 0 else [i + 1, i, i + 2] for i in range(n - 2)], np.int32)
    m, l, k = dims
    return BaseModelArrays(
        mean_shape=rng.normal(size=(n, 3)).astype(np.float32) * 5,
        shape_basis=basis(m), shape_std=np.linspace(2, 0.5, m).astype(np.float32),
        exp_basis=basis(l), exp_std=np.linspace(1, 0.2, l).astype(np.float32),
        mean_tex=rng.uniform(0.3, 0.7, size=(n, 3)).astype(np.float32),
        tex_basis=basis(k), tex_std=np.linspace(0.1, 0.01, k).astype(np.float32),
        triangles=tris, uv=rng.uniform(size=(n, 2)).astype(np.float32), tri_uv=tris.copy(),
        landmarks_68=np.arange(68, dtype=np.int32) % n,
        **({"lm_vertices": tris[rng.integers(0, len(tris), 12)],
            "lm_bary": rng.dirichlet([2, 2, 2], 12).astype(np.float32),
            "lm_weight": rng.uniform(0, 1, 12).astype(np.float32),
            "lm_depth_offset": rng.normal(0, 0.02, 12).astype(np.float32)} if embedding else {}),
        meta={"name": "tiny", "units": "cm", "licence_files": {"LICENSE.test.txt": "test data\n"}},
    )


#: ICT-named blendshapes of :func:`tiny_arkit_shapes`: four ARKit shapes (browInnerUp from two
#: halves) and two without an ARKit counterpart
TINY_ICT_NAMES = ("jawOpen", "mouthSmile_L", "mouthSmile_R", "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L",
                  "PupilDilate_L")


def tiny_arkit_shapes(model: BaseModelArrays, seed: int = 0) -> tuple[list[str], np.ndarray]:
    """ICT-named blendshape offsets ``[7, n_vertices, 3]`` (cm) for :func:`tiny_model`: the four
    ARKit shapes are expressions of the model (offsets of random coefficients), so that the
    readout on the mean face is exact; cheekRaiser_L is another one, PupilDilate_L zero."""
    rng = np.random.default_rng(seed + 7)
    coeffs = rng.normal(size=(6, len(model.exp_std))) * 1.5
    deltas = ((coeffs * model.exp_std) @ model.exp_basis).reshape(6, -1, 3)
    deltas[4] = deltas[3] * 0.5  # browInnerUp = the halves' sum
    deltas[3] *= 0.5
    return list(TINY_ICT_NAMES), np.concatenate([deltas, np.zeros((1, *deltas.shape[1:]))]).astype(np.float32)


def synthetic_face_drawing(size: int) -> np.ndarray:
    """A frontal, face-like RGB uint8 ``[size, size, 3]`` drawing (eyes at (100, 115) and
    (156, 115) of a 256 canvas, eye half-width 13)."""
    import cv2

    s = size / 256.0
    img = np.zeros((size, size, 3), np.uint8)
    ramp = np.linspace(60, 160, size, dtype=np.float32)
    img[:] = np.stack([ramp * 0.6, ramp * 0.7, ramp], -1)[:, None, :].astype(np.uint8)

    def p(x, y):
        return int(round(x * s)), int(round(y * s))

    def r(v):
        return max(1, int(round(v * s)))

    cv2.ellipse(img, p(128, 118), (r(70), r(82)), 0, 180, 360, (40, 30, 25), -1, cv2.LINE_AA)  # hair
    cv2.rectangle(img, p(90, 200), p(166, 256), (205, 160, 135), -1)  # neck
    cv2.ellipse(img, p(128, 132), (r(62), r(80)), 0, 0, 360, (224, 180, 150), -1, cv2.LINE_AA)
    for x in (100, 156):
        cv2.ellipse(img, p(x, 115), (r(13), r(6)), 0, 0, 360, (250, 250, 250), -1, cv2.LINE_AA)
        cv2.circle(img, p(x, 115), r(5), (70, 45, 30), -1, cv2.LINE_AA)
        cv2.circle(img, p(x, 115), r(2), (10, 10, 10), -1, cv2.LINE_AA)
        cv2.line(img, p(x - 15, 98), p(x + 15, 96), (60, 40, 30), r(4), cv2.LINE_AA)  # brow
    nose = np.array([p(128, 118), p(118, 152), p(138, 152)], np.int32)
    cv2.polylines(img, [nose], False, (170, 120, 100), r(2), cv2.LINE_AA)
    cv2.ellipse(img, p(128, 176), (r(22), r(8)), 0, 0, 180, (160, 60, 70), -1, cv2.LINE_AA)
    cv2.ellipse(img, p(128, 176), (r(22), r(3)), 0, 180, 360, (170, 70, 80), -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (3, 3), 0)


MEDIAPIPE_MODELS = ("face_detection_short_range.tflite", "face_landmark.tflite")


def find_mediapipe_dir() -> Path | None:
    """The folder with the MediaPipe source models: ``$FV_MEDIAPIPE_DIR``, else ``shared/`` in
    or beside the repository; ``None`` in a clone without them (those tests skip)."""
    repo = Path(__file__).resolve().parents[1]
    for candidate in (os.environ.get("FV_MEDIAPIPE_DIR"), repo / "shared/data/mediapipe",
                      repo.parent / "shared/data/mediapipe"):
        if candidate and all((Path(candidate) / m).is_file() for m in MEDIAPIPE_MODELS):
            return Path(candidate)
    return None


def find_ict_prior_dir() -> Path | None:
    """The real ICT prior for the tests that need it: ``$FV_ICT_DIR``, else
    ``shared/data/ict-facekit-light`` in or beside the repository; None when absent."""
    repo = Path(__file__).resolve().parents[1]
    for c in (os.environ.get("FV_ICT_DIR"), repo / "shared/data/ict-facekit-light",
              repo.parent / "shared/data/ict-facekit-light"):
        if c and (Path(c) / "ict_face_model.npz").is_file():
            return Path(c)
    return None


DETAIL_R = 16  # the tiny detail generators' UV-map side


def tiny_generator(kind: str, seed: int = 0, gain: float = 50.0):
    """A tiny generator whose noise strengths are not zero (as after training), so that the
    noise gradients are tested too; ``gain`` scales its output layers (50: outputs that depend
    visibly on z and the noise; a few: detail of a few millimetres over the condition)."""
    import torch

    from fv_export.detail_networks import ConditionalGenerator, NetConfig

    torch.manual_seed(seed)
    out = 6 if kind == "detail" else 3
    g = ConditionalGenerator(NetConfig(resolution=DETAIL_R, in_channels=6, out_channels=out, z_dim=16, w_dim=16,
                                       mapping_layers=2, channel_base=128, channel_max=16))
    with torch.no_grad():
        for name, p in g.named_parameters():
            if name.endswith("noise_strength"):
                p.fill_(0.3)
            if "to_maps" in name and name.endswith("weight"):
                p.mul_(gain)
    return g.eval()


def tiny_eyeballs(model: BaseModelArrays, n_id: int = 6, seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
    """Eyeballs for :func:`tiny_model` (``fv_export.eye_bundle.add_eyes``'s inputs): two mirrored
    UV spheres (radius 1.2 cm, 6 x 8 segments, UVs azimuthal about the front) with identity modes that
    move each rigidly by an amount linear in the mean face's first vertices' offsets, so that the
    placement is exact. Returns ``(eyeballs, eye_deltas [n_id, 2, n, 3], face_deltas [n_id,
    n_vertices, 3])``."""
    rng = np.random.default_rng(seed + 11)
    rings, segs, r = 6, 8, 1.2
    pts = [[0.0, 0.0, -r]]
    for i in range(1, rings):
        t = np.pi * (1 - i / rings)
        pts += [[r * np.sin(t) * np.cos(2 * np.pi * j / segs), r * np.sin(t) * np.sin(2 * np.pi * j / segs),
                 r * np.cos(t)] for j in range(segs)]
    pts.append([0.0, 0.0, r])
    pts = np.asarray(pts)
    tris = []
    ring = lambda i, j: 1 + (i - 1) * segs + j % segs  # noqa: E731
    for j in range(segs):
        tris.append([0, ring(1, j + 1), ring(1, j)])
        tris.append([len(pts) - 1, ring(rings - 1, j), ring(rings - 1, j + 1)])
        for i in range(1, rings - 1):
            tris += [[ring(i, j), ring(i, j + 1), ring(i + 1, j + 1)], [ring(i, j), ring(i + 1, j + 1), ring(i + 1, j)]]
    tris = np.asarray(tris, np.int32)
    theta = np.arccos(np.clip(pts[:, 2] / r, -1, 1)) / np.pi  # azimuthal equidistant about +z
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    uv = (0.5 + 0.45 * theta[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)).astype(np.float32)
    left = pts + [3.0, 2.0, 1.0]
    eyeballs = {"vertices": np.stack([left, left * [-1, 1, 1]]), "triangles": np.stack([tris, tris[:, ::-1]]),
                "uv": uv, "tri_uv": tris.copy(), "ranges": [[0, len(pts) - 1], [len(pts), 2 * len(pts) - 1]]}
    n = len(model.mean_shape)
    face_deltas = rng.normal(0, 0.1, (n_id, n, 3))
    # eye e moves by the mean offset of the face vertices nearest its centre and scales with their spread
    eye_deltas = np.zeros((n_id, 2, len(pts), 3))
    for e in range(2):
        centre = eyeballs["vertices"][e].mean(0)
        near = np.argsort(np.linalg.norm(model.mean_shape - centre, axis=1))[:3]
        for i in range(n_id):
            shift = face_deltas[i, near].mean(0)
            grow = 0.2 * face_deltas[i, near, 0].mean()
            eye_deltas[i, e] = shift + grow * (eyeballs["vertices"][e] - centre)
    return eyeballs, eye_deltas.astype(np.float32), face_deltas.astype(np.float32)
