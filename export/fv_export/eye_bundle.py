"""The eyes of a bundle (contract 1.4, optional; docs/eyes.md):

- ``fv-export iris --bundle DIR --mediapipe DIR``: MediaPipe's iris landmark model
  (``iris_landmark.tflite``) converted by :mod:`fv_export.tflite_to_onnx` into the graph
  ``iris_landmarks`` (role ``forward``; :mod:`fv_runtime.iris` runs it on 64x64 eye crops);
- ``fv-export eyes --bundle DIR --prior ICT_DIR``: ICT FaceKit's two eyeballs as a mesh part of
  their own (:class:`~fv_runtime.contract.EyeNames`): the outer shell of each eyeball (770
  vertices, its UVs from ICT's ``neutral.obj``), a procedural texture (ours, MIT: white sclera,
  iris, pupil, drawn by the angle from the eyeball's axis) and a rigid placement (centre and
  scale) regressed from the identity's eye-socket vertices by ridge least squares over random
  ICT identities.

ICT's vertex ranges (the full mesh's 26,719 vertices): the left eyeball (+x) is 21451-23020, the
right 23021-24590, each two closed shells: the outer one with the corneal bulge (770 vertices,
21451-22220 / 23021-23790, UVs a front projection with the cornea's apex at (0.5, 0.5)) and an
inner one (800 vertices). :func:`read_ict_eyeballs` checks the ranges against the data (each
shell a connected component, its vertices within a few mm of a fitted sphere) before using them.
Every addition is written beside the bundle, checked, moved in, and the manifest replaced last.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from fv_runtime.atomic import write_text_atomic
from fv_runtime.bundle import load_bundle, sha256_file
from fv_runtime.contract import (
    CONTRACT_VERSION, MANIFEST_NAME, META_CONTRACT_VERSION, ArraySpec, EyeNames, GraphSpec, Manifest, Names, TensorSpec,
)

from .onnx_graphs import ExportError, export_versions
from .tflite_to_onnx import convert_tflite

log = logging.getLogger(__name__)

IRIS_SOURCE = "iris_landmark.tflite"
#: ICT's outer eyeball shells (0-based, inclusive): the subject's left eye (+x), then the right
ICT_EYE_SHELLS = ((21451, 22220), (23021, 23790))
ICT_OBJ, ICT_NPZ = "neutral.obj", "ict_face_model.npz"
SHELL_SPHERE_TOLERANCE_CM = 0.3  # every shell vertex within this of its fitted sphere
CORNEA_ANGLE_DEG = 40.0  # vertices nearer the axis than this are the cornea (not used for the sphere)
SOCKET_RADIUS_CM = 1.9  # face vertices this near an eyeball's rest centre are its socket
TEXTURE_SIZE = 128
IRIS_ANGLE_DEG = 33.0  # the limbus: the iris's edge, seen from the eyeball's centre
PUPIL_ANGLE_DEG = 9.0
RIDGE = 1e-3  # the placement's ridge weight, relative to the features' mean squared norm
N_TRAIN, N_TEST = 600, 200  # random ICT identities to fit the placement and to measure it


# ------------------------------------------------------------------ iris model
def add_iris_model(bundle_dir: Path | str, mediapipe_dir: Path | str) -> GraphSpec:
    """Convert ``mediapipe_dir/iris_landmark.tflite`` into the bundle's ``iris_landmarks`` graph
    (``input_1 [1, 64, 64, 3]`` RGB in [0, 1] -> ``output_eyes_contours_and_brows [1, 213]``,
    ``output_iris [1, 15]``: 71 and 5 points ``(x, y, z)`` in crop pixels); replaces one there."""
    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    src = Path(mediapipe_dir) / IRIS_SOURCE
    if not src.is_file():
        raise ExportError(f"{mediapipe_dir} has no {IRIS_SOURCE}")
    name = Names.IRIS_LANDMARKS
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.iris.", dir=root.parent))
    try:
        out = convert_tflite(src, work / f"{name}.onnx", name, {META_CONTRACT_VERSION: CONTRACT_VERSION,
                                                                 "fv.source": IRIS_SOURCE})
        spec = GraphSpec(file=f"{name}.onnx", role="forward",
                         inputs=tuple(TensorSpec(n, "float32", s) for n, s in zip(out.input_names, out.input_shapes)),
                         outputs=tuple(TensorSpec(n, "float32", s) for n, s in zip(out.output_names, out.output_shapes)))
        if [t.shape for t in spec.inputs] != [(1, 64, 64, 3)] or [t.shape for t in spec.outputs] != [(1, 213), (1, 15)]:
            raise ExportError(f"{src} is not MediaPipe's iris landmark model (inputs {[t.shape for t in spec.inputs]}, "
                              f"outputs {[t.shape for t in spec.outputs]})")
        manifest = Manifest(CONTRACT_VERSION, m.model, m.dims, m.arrays, {**m.graphs, name: spec},
                            {**m.files, spec.file: out.sha256}, m.licences,
                            {**m.provenance, "iris_landmarks": {"source": f"MediaPipe {IRIS_SOURCE} (Apache-2.0)",
                                                                "source_sha256": sha256_file(src),
                                                                "exported_with": export_versions()}})
        Manifest.from_json(manifest.to_json())
        os.replace(work / spec.file, root / spec.file)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load_bundle(root).session(name)
    log.info("added %s to %s (%d bytes)", name, root, (root / spec.file).stat().st_size)
    return spec


# ------------------------------------------------------------------ eyeballs
def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, list[list[tuple[int, int]]]]:
    """``(vertices [n, 3], uv [n_uv, 2], polygons)`` of an OBJ; a polygon is a list of 0-based
    ``(vertex, uv)`` pairs."""
    v, vt, polys = [], [], []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("v "):
                v.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                vt.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("f "):
                polys.append([(int(c.split("/")[0]) - 1, int(c.split("/")[1]) - 1) for c in line.split()[1:]])
    return np.asarray(v, np.float64), np.asarray(vt, np.float64), polys


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least squares sphere through ``points [n, 3]``: ``(centre [3], radius)``."""
    p = np.asarray(points, np.float64)
    x = np.linalg.lstsq(np.c_[2 * p, np.ones(len(p))], (p ** 2).sum(1), rcond=None)[0]
    return x[:3], float(np.sqrt(x[3] + x[:3] @ x[:3]))


def eyeball_frame(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(centre [3], axis [3], iris [3])`` of one eyeball shell ``[n, 3]`` facing +z: the axis
    points from the centre to the cornea's apex (the vertex farthest out), the centre is the sphere through
    the sclera (the vertices more than :data:`CORNEA_ANGLE_DEG` off the axis; two rounds), the
    iris point is the centre of the iris disc: on the axis, in the plane of the limbus (the
    texture's iris edge, :data:`IRIS_ANGLE_DEG` off the axis), which is what an iris detector
    sees the iris's centre at from any side (the cornea's apex, nearer the camera, shifts
    sideways against it when the eye is seen obliquely)."""
    v = np.asarray(vertices, np.float64)
    centre, _ = fit_sphere(v)
    for _ in range(3):
        d = v - centre
        norm, front = np.linalg.norm(d, axis=1), d @ [0.0, 0.0, 1.0]
        # the farthest vertex within 60 degrees of +z (a sphere without a bulge: its front pole)
        apex = v[np.argmax(np.where(front > 0.5 * norm, norm + 1e-3 * front, -np.inf))]
        axis = (apex - centre) / np.linalg.norm(apex - centre)
        d = v - centre
        cos = d @ axis / np.linalg.norm(d, axis=1)
        centre, _ = fit_sphere(v[cos < np.cos(np.radians(CORNEA_ANGLE_DEG))])
    apex = v[np.argmax((v - centre) @ axis)]
    axis = (apex - centre) / np.linalg.norm(apex - centre)
    d = v - centre
    angle = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
    rim = np.abs(angle - IRIS_ANGLE_DEG) < 4.0  # the vertices about the limbus
    depth = float((d[rim] @ axis).mean()) if rim.any() else float(np.linalg.norm(apex - centre))
    return centre, axis, centre + depth * axis


def read_ict_eyeballs(prior_dir: Path | str) -> dict:
    """The two outer eyeball shells of ICT FaceKit (``neutral.obj``'s faces and UVs): ``vertices
    [2, n, 3]`` (cm), ``triangles [2, T, 3]`` (local indices, outward winding per eye), ``uv [m,
    2]``, ``tri_uv [T, 3]`` and the ``ranges`` used. Raises ExportError where the ranges are not two
    closed, near-spherical shells of the same topology."""
    path = Path(prior_dir) / ICT_OBJ
    if not path.is_file():
        raise ExportError(f"{prior_dir} is not an ICT FaceKit prior folder: it has no {ICT_OBJ}")
    v, vt, polys = _read_obj(path)
    (lo, hi), (rlo, rhi) = ICT_EYE_SHELLS
    if max(hi, rhi) >= len(v):
        raise ExportError(f"{path} has {len(v)} vertices: no eyeballs at {lo}-{hi} and {rlo}-{rhi}")
    inside = [p for p in polys if lo <= p[0][0] <= hi]
    if not inside or any(not lo <= i <= hi for p in inside for i, _ in p):
        raise ExportError(f"{path}: vertices {lo}-{hi} are not a mesh part of their own")
    if len({i for p in inside for i, _ in p}) != hi - lo + 1:
        raise ExportError(f"{path}: not every vertex of {lo}-{hi} is in a face of the shell")
    left, right = v[lo:hi + 1], v[rlo:rhi + 1]
    if right.shape != left.shape or np.abs(left * [-1, 1, 1] - right).max() > 1e-4:
        raise ExportError(f"{path}: vertices {rlo}-{rhi} are not the mirror image of {lo}-{hi} (the right eyeball)")
    centre, radius = fit_sphere(left)
    dev = float(np.abs(np.linalg.norm(left - centre, axis=1) - radius).max())
    if dev > SHELL_SPHERE_TOLERANCE_CM:
        raise ExportError(f"{path}: vertices {lo}-{hi} lie up to {dev:.2f} cm off a sphere: not an eyeball")
    tris = np.asarray([[p[0][0], p[k][0], p[k + 1][0]] for p in inside for k in range(1, len(p) - 1)]) - lo
    tuv = np.asarray([[p[0][1], p[k][1], p[k + 1][1]] for p in inside for k in range(1, len(p) - 1)])
    normal = np.cross(left[tris[:, 1]] - left[tris[:, 0]], left[tris[:, 2]] - left[tris[:, 0]])
    if ((normal * (left[tris].mean(1) - centre)).sum(1) > 0).mean() < 0.5:  # wound inwards: turn
        tris, tuv = tris[:, ::-1], tuv[:, ::-1]
    used, tri_uv = np.unique(tuv, return_inverse=True)
    # the right eyeball is the left's mirror image: the same vertex order, the winding reversed
    return {"vertices": np.stack([left, right]), "triangles": np.stack([tris, tris[:, ::-1]]).astype(np.int32),
            "uv": vt[used].astype(np.float32), "tri_uv": tri_uv.reshape(-1, 3).astype(np.int32),
            "ranges": [list(r) for r in ICT_EYE_SHELLS]}


def eyeball_texture(vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
                    size: int = TEXTURE_SIZE, seed: int = 0) -> np.ndarray:
    """``[size, size, 3] uint8`` sRGB: the procedural eyeball texture baked to ``uv`` (row 0 at
    v = 1): each texel coloured by its surface point's angle from the eyeball's axis
    (:func:`eyeball_frame` of ``vertices [n, 3]``): a dark pupil, a brown-green iris with radial
    fibres and a darker limbal ring, white sclera going slightly pink towards the back."""
    centre, axis, _ = eyeball_frame(vertices)
    d = np.asarray(vertices, np.float64) - centre
    helper = np.cross(axis, [0.0, 1.0, 0.0])
    e1 = helper / np.linalg.norm(helper)
    e2 = np.cross(axis, e1)
    # per-vertex attributes: angle from the axis, and the direction around it as (cos, sin)
    ang = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
    around = np.stack([d @ e1, d @ e2], 1)
    around /= np.maximum(np.linalg.norm(around, axis=1, keepdims=True), 1e-9)
    attr = np.c_[ang, around]
    image_attr = np.full((size, size, 3), np.nan)
    corners = np.asarray(uv, np.float64)[tri_uv] * [size, -size] + [0, size]  # texel units, y down
    for t in range(len(triangles)):
        xy = corners[t]
        x0, y0 = np.floor(xy.min(0)).astype(int)
        x1, y1 = np.ceil(xy.max(0)).astype(int)
        jj, ii = np.meshgrid(np.arange(max(x0, 0), min(x1 + 1, size)), np.arange(max(y0, 0), min(y1 + 1, size)))
        px = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], 1)
        m = np.c_[xy[1] - xy[0], xy[2] - xy[0]]
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        b12 = np.linalg.solve(m, (px - xy[0]).T).T
        bary = np.c_[1 - b12.sum(1), b12]
        ok = (bary >= -1e-3).all(1)
        if ok.any():
            image_attr[ii.ravel()[ok], jj.ravel()[ok]] = bary[ok] @ attr[triangles[t]]
    empty = np.isnan(image_attr[..., 0])
    image_attr[empty] = [180.0, 1.0, 0.0]
    a, c, s = image_attr[..., 0], image_attr[..., 1], image_attr[..., 2]
    phi = np.arctan2(s, c)
    rng = np.random.default_rng(seed)
    fibres = sum(np.cos(k * phi + rng.uniform(0, 2 * np.pi)) / k ** 0.5 for k in (23, 37, 61, 89))
    sclera = np.array([0.93, 0.91, 0.88]) - np.clip((a[..., None] - 60) / 120, 0, 1) * [0.05, 0.15, 0.15]
    r = np.clip((a - PUPIL_ANGLE_DEG) / (IRIS_ANGLE_DEG - PUPIL_ANGLE_DEG), 0, 1)[..., None]
    iris = (np.array([0.36, 0.25, 0.13]) * (1 - r) + np.array([0.25, 0.30, 0.18]) * r) * (1 + 0.12 * fibres[..., None])
    iris *= 1 - 0.5 * np.clip((r - 0.85) / 0.15, 0, 1)  # the limbal ring
    pupil = np.array([0.03, 0.03, 0.03])
    edge = lambda lo, w: np.clip((a[..., None] - lo) / w + 0.5, 0, 1)  # noqa: E731 (a soft step at angle lo)
    colour = pupil * (1 - edge(PUPIL_ANGLE_DEG, 1.0)) + iris * edge(PUPIL_ANGLE_DEG, 1.0)
    colour = colour * (1 - edge(IRIS_ANGLE_DEG, 1.5)) + sclera * edge(IRIS_ANGLE_DEG, 1.5)
    return np.clip(np.round(colour * 255), 0, 255).astype(np.uint8)


def socket_vertices(mean_shape: np.ndarray, centres: np.ndarray, radius: float = SOCKET_RADIUS_CM) -> np.ndarray:
    """``[k] int32`` indices of the face vertices within ``radius`` of either rest eyeball centre.
    (Which vertices hardly matters where the identity lies in the prior's span, as a fitted one
    does: the placement is then the one linear function of the identity coefficients.)"""
    d = np.linalg.norm(np.asarray(mean_shape)[:, None, :] - np.asarray(centres)[None], axis=2).min(1)
    return np.flatnonzero(d < radius).astype(np.int32)


def rigid_placement(rest: np.ndarray, target: np.ndarray, rest_centre: np.ndarray) -> np.ndarray:
    """``[4]`` ``(cx, cy, cz, s)``: where :func:`place` puts ``rest_centre`` and the scale about it
    that bring ``rest [n, 3]`` nearest ``target [n, 3]`` (least squares; no rotation)."""
    r0, t0 = rest - rest.mean(0), target - target.mean(0)
    s = (r0 * t0).sum() / (r0 * r0).sum()
    return np.r_[target.mean(0) - s * (rest.mean(0) - rest_centre), s]


def place(rest: np.ndarray, rest_centre: np.ndarray, placement: np.ndarray) -> np.ndarray:
    """``rest [n, 3]`` moved so ``rest_centre`` goes to ``placement[:3]`` and scaled by ``placement[3]``."""
    return placement[:3] + placement[3] * (rest - rest_centre)


def fit_placement(eyes: np.ndarray, rest_c: np.ndarray, eye_deltas: np.ndarray, face_deltas: np.ndarray,
                  socket: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Ridge least squares of the eyeballs' rigid placements on the socket vertices' offsets over
    :data:`N_TRAIN` random identities ``c ~ N(0, 1)`` of the prior (``eye_deltas [n_id, 2, n_eye,
    3]``, ``face_deltas [n_id, n_face, 3]``, rest ``eyes [2, n_eye, 3]`` about their rotation
    centres ``rest_c [2, 3]``).
    Returns ``([2, 4, 3 k + 1] float32, report)``: the report holds the RMS (mm) of the placed
    eyeballs against the true ones on :data:`N_TEST` other identities, against the best rigid
    placement there and against no placement (the mean eyeballs)."""
    n_id = len(face_deltas)
    coeff = rng.standard_normal((N_TRAIN + N_TEST, n_id))
    feats = np.einsum("ni,ikc->nkc", coeff, face_deltas[:, socket]).reshape(len(coeff), -1)
    x = np.c_[feats, np.ones(len(coeff))]
    truth = eyes[None] + np.einsum("ni,iekc->nekc", coeff, eye_deltas)  # [N, 2, n_eye, 3]
    y = np.array([[rigid_placement(eyes[e], truth[n, e], rest_c[e]) for e in range(2)] for n in range(len(coeff))])  # [N, 2, 4]
    tr, te = slice(0, N_TRAIN), slice(N_TRAIN, None)
    lam = RIDGE * float((feats[tr] ** 2).sum(1).mean())
    reg = np.eye(x.shape[1]) * lam
    reg[-1, -1] = 0.0
    w = np.linalg.solve(x[tr].T @ x[tr] + reg, x[tr].T @ y[tr].reshape(N_TRAIN, -1)).T.reshape(2, 4, -1)
    pred = np.einsum("efk,nk->nef", w, x[te])

    def rms_mm(placements):
        err = [place(eyes[e], rest_c[e], placements[n, e]) - truth[N_TRAIN + n, e]
               for n in range(N_TEST) for e in range(2)]
        return round(10 * float(np.sqrt(np.mean(np.square(err).sum(-1)))), 3)

    none = np.broadcast_to(np.c_[rest_c, np.ones(2)], pred.shape)
    report = {"identities_train": N_TRAIN, "identities_test": N_TEST, "ridge": RIDGE,
              "rms_mm_regressed": rms_mm(pred), "rms_mm_best_rigid": rms_mm(y[te]), "rms_mm_unplaced": rms_mm(none),
              "centre_error_mm_max": round(10 * float(np.linalg.norm(pred[..., :3] - y[te][..., :3], axis=-1).max()), 3)}
    return w.astype(np.float32), report


def add_eyes(bundle_dir: Path | str, eyeballs: dict, eye_deltas: np.ndarray, face_deltas: np.ndarray,
             source: str, seed: int = 0, socket_radius_cm: float = SOCKET_RADIUS_CM) -> dict:
    """Add (or replace) the eyeball part of the bundle at ``bundle_dir`` from ``eyeballs``
    (:func:`read_ict_eyeballs`'s dict, centimetres) and the prior's identity modes on the eyeballs
    (``eye_deltas [n_id, 2, n_eye, 3]``) and on the face (``face_deltas [n_id, n_vertices, 3]``).
    ``socket_radius_cm``: face vertices this near a rest eyeball centre feed the placement.
    Returns the provenance recorded (the placement's accuracy, :func:`fit_placement`)."""
    from fv_runtime.gltf_io import METRES_PER_UNIT

    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    n = m.dims["n_vertices"]
    if face_deltas.shape[1:] != (n, 3):
        raise ExportError(f"identity modes of {face_deltas.shape[1]} face vertices do not fit the bundle's {n}")
    units = m.model.get("units", "cm")
    if units not in METRES_PER_UNIT:
        raise ExportError(f"the bundle's unit {units!r} is none of {', '.join(METRES_PER_UNIT)}")
    k = 0.01 / METRES_PER_UNIT[units]  # bundle units per cm
    eyes = np.asarray(eyeballs["vertices"], np.float64) * k
    frames = [eyeball_frame(e) for e in eyes]
    centres = np.stack([f[0] for f in frames])
    socket = socket_vertices(bundle.array(Names.MEAN_SHAPE), centres, socket_radius_cm * k)
    if not len(socket):
        raise ExportError(f"no face vertex lies within {socket_radius_cm} cm of the eyeballs: another model")
    placement, report = fit_placement(eyes, centres, np.asarray(eye_deltas, np.float64) * k,
                                      np.asarray(face_deltas, np.float64) * k, socket, np.random.default_rng(seed))
    texture = eyeball_texture(eyes[0], eyeballs["triangles"][0], eyeballs["uv"], eyeballs["tri_uv"], seed=seed)
    arrays = {EyeNames.VERTICES: eyes.astype(np.float32), EyeNames.TRIANGLES: eyeballs["triangles"],
              EyeNames.UV: eyeballs["uv"], EyeNames.TRI_UV: eyeballs["tri_uv"], EyeNames.TEXTURE: texture,
              EyeNames.SOCKET: socket, EyeNames.PLACEMENT: placement}
    dims = {"n_eye_vertices": eyes.shape[1], "n_eye_triangles": len(eyeballs["tri_uv"]), "n_eye_uv": len(eyeballs["uv"]),
            "eye_texture_size": texture.shape[0], "n_eye_socket": len(socket), "n_eye_features": 3 * len(socket) + 1}
    info = {"centre": [[round(float(x), 6) for x in c] for c in centres],
            "iris": [[round(float(x), 6) for x in f[2]] for f in frames],
            "eyes": "index 0 the subject's left eye (+x), 1 the right",
            "placement": "(cx, cy, cz, s) = eye_placement[e] @ [(S[eye_socket] - mean_shape[eye_socket]).ravel(), 1] "
                         "for the identity's neutral face S; the eyeball's vertices are c + s (eye_vertices[e] - centre[e])",
            "gaze": "per eye (yaw, pitch) degrees: the eyeball turned about its centre by Ry(yaw) Rx(-pitch) from its rest "
                    "orientation (ICT's, looking straight ahead); yaw > 0 towards +x (the face's left), pitch > 0 up",
            "texture": "procedural (fv, MIT): pupil, iris and sclera by the angle from the eyeball's axis"}
    provenance = {"source": source, "ict_ranges": eyeballs["ranges"], "placement": report,
                  "texture_angles_deg": {"pupil": PUPIL_ANGLE_DEG, "iris": IRIS_ANGLE_DEG},
                  "socket_radius": socket_radius_cm * k, "exported_with": export_versions()}
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.eyes.", dir=root.parent))
    try:
        (work / "arrays").mkdir()
        specs, files = {}, {}
        for name, (dtype, shape) in EyeNames.ARRAYS.items():
            file = f"arrays/{name}.npy"
            np.save(work / file, np.ascontiguousarray(arrays[name], dtype), allow_pickle=False)
            specs[name] = ArraySpec(file, dtype, shape)
            files[file] = sha256_file(work / file)
        manifest = Manifest(CONTRACT_VERSION, {**m.model, "eyes": info}, {**m.dims, **dims}, {**m.arrays, **specs},
                            m.graphs, {**m.files, **files}, m.licences, {**m.provenance, "eyes": provenance})
        Manifest.from_json(manifest.to_json())
        (root / "arrays").mkdir(exist_ok=True)
        for file in files:
            os.replace(work / file, root / file)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    b = load_bundle(root)
    for name in EyeNames.ARRAYS:
        b.array(name)
    log.info("added the eyeballs to %s: %d vertices each, %d socket vertices; placement on %d held-out identities: "
             "%.2f mm RMS (best rigid %.2f, unplaced %.2f)", root, eyes.shape[1], len(socket), N_TEST,
             report["rms_mm_regressed"], report["rms_mm_best_rigid"], report["rms_mm_unplaced"])
    return provenance


def add_eyes_from_prior(bundle_dir: Path | str, prior_dir: Path | str) -> dict:
    """:func:`add_eyes` with the eyeballs and identity modes of the ICT prior folder ``prior_dir``."""
    bundle = load_bundle(bundle_dir)
    n = bundle.manifest.dims["n_vertices"]
    eyeballs = read_ict_eyeballs(prior_dir)
    path = Path(prior_dir) / ICT_NPZ
    try:
        with np.load(path, allow_pickle=False) as npz:
            ids = npz["id_deltas"]
            eye_deltas = np.stack([ids[:, lo:hi + 1] for lo, hi in ICT_EYE_SHELLS], 1)
            face_deltas = np.asarray(ids[:, :n])
    except (KeyError, ValueError, OSError) as exc:
        raise ExportError(f"{path}: not an ICT face model ({exc})") from None
    return add_eyes(bundle_dir, eyeballs, eye_deltas, face_deltas,
                    source=f"ICT FaceKit Light eyeballs and identity modes ({Path(prior_dir).name}, MIT licence)")
