"""Registration of a user's own scans (PLY, OBJ, OFF, STL read by trimesh), with optional
landmark files, into a folder of registered meshes and detail maps."""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np
from fv_runtime.contract import NoLandmarks68Error
from fv_runtime.render import vertex_normals

from ..synth.hybrid_dataset import Registration
from .datasets import summarize_registrations
from .landmarks import mesh_landmarks
from .register import add_detail, displacement_map, observed_vertices, register_points, sample_colours
from .template import RegisterConfig, RegistrationError, Template, template_sha256

log = logging.getLogger(__name__)


MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def read_landmark_file(path) -> np.ndarray:
    """3-D landmarks from a ``.json`` (a list of ``[x, y, z]``) or a text file (one ``x y z`` per
    line): ``[k, 3] float64`` with k = 468 (MediaPipe order) or 68 (Multi-PIE order)."""
    import json

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        pts = np.asarray(json.loads(text) if path.suffix.lower() == ".json" else
                         [line.split() for line in text.splitlines() if line.strip() and not line.startswith("#")],
                         np.float64)
    except (OSError, ValueError, TypeError) as exc:
        raise RegistrationError(f"cannot read landmarks from {path}: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) not in (468, 68) or not np.isfinite(pts).all():
        raise RegistrationError(f"{path}: expected 468 (MediaPipe) or 68 (Multi-PIE) finite x y z rows, "
                                f"got shape {pts.shape}")
    return pts


def read_scan(path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A user's scan through trimesh: (vertices ``[m, 3]``, triangles ``[f, 3]`` or None for a
    point cloud, colours ``[m, 3]`` in [0, 1] or None)."""
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for bad files
        raise RegistrationError(f"cannot read {path} as a mesh or point cloud: {exc}") from None
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if len(geoms) != 1:
            raise RegistrationError(f"{path} holds {len(geoms)} objects; give a file with one mesh or cloud")
        geom = geoms[0]
    vertices = np.asarray(geom.vertices, np.float64)
    if vertices.ndim != 2 or len(vertices) < 100 or not np.isfinite(vertices).all():
        raise RegistrationError(f"{path}: need at least 100 finite vertices, got {len(vertices)}")
    triangles = np.asarray(geom.faces, np.int64) if isinstance(geom, trimesh.Trimesh) and len(geom.faces) else None
    colours = None
    visual = getattr(geom, "visual", None)
    if isinstance(geom, trimesh.PointCloud):
        raw = getattr(geom, "colors", None)
    elif visual is not None and getattr(visual, "kind", None) == "vertex":
        raw = visual.vertex_colors
    elif visual is not None and getattr(visual, "kind", None) == "texture":
        try:
            raw = visual.to_color().vertex_colors
        except Exception:  # noqa: BLE001 - a texture trimesh cannot sample: treat as uncoloured
            raw = None
    else:
        raw = None
    raw = None if raw is None else np.asarray(raw)
    if raw is not None and raw.ndim == 2 and raw.shape[0] == len(vertices) and raw.shape[1] >= 3:
        colours = raw[:, :3].astype(np.float64) / 255.0
    return vertices, triangles, colours


def register_user_scan(path, template: Template, config: RegisterConfig,
                       landmarks: np.ndarray | None = None) -> Registration:
    """Register the template to a user's scan (PLY/OBJ/OFF/STL mesh or PLY point cloud).

    Landmarks: given (``[468, 3]`` MediaPipe or ``[68, 3]`` Multi-PIE order, in the scan's frame),
    or detected on a frontal rendering, which needs a coloured mesh whose face looks along +z
    with y up.
    """
    name = Path(path).stem
    vertices, triangles, colours = read_scan(path)
    lm_set = template.mediapipe
    if landmarks is not None:
        lm = np.asarray(landmarks, np.float64)
        valid = np.ones(len(lm), bool)
        if len(lm) == 68:
            if template.multipie is None:
                raise RegistrationError(f"{NoLandmarks68Error.of(template.bundle.root)}: give the scan's 468 "
                                        "MediaPipe landmarks instead of 68")
            lm_set = template.multipie
    elif triangles is None or colours is None:
        what = "a point cloud" if triangles is None else "a mesh without colours"
        raise RegistrationError(f"{path} is {what}: landmarks cannot be detected on it; give them with --landmarks")
    else:
        lm, valid = mesh_landmarks(vertices, triangles, colours, template, name, config.render_size,
                                   refine=config.refine_landmarks)
    normals = vertex_normals(vertices, triangles, dtype=np.float64) if triangles is not None else None
    verts, record = register_points(template, vertices, normals, lm, valid, config, config.base_fit_user,
                                    triangles=triangles,
                                    landmark_set=lm_set)
    detail = None
    if normals is not None:  # a point cloud has no normals to move the dense mesh along
        detail, detail_record = add_detail(template, verts, vertices, normals, config)
        record.update(detail_record)
    return Registration(name=name, source_kind="user", vertices=verts.astype(np.float32),
                        colours=(sample_colours(vertices, colours, verts, config.colour_neighbours) if colours is not None
                                else np.zeros_like(verts, np.float32)),
                        landmarks=lm.astype(np.float32), identity=name, meta={**record, "source": str(path),
                                                                               "config": asdict(config)},
                        displacement=displacement_map(template, detail, config.uv_size),
                        observed=observed_vertices(verts, vertices, config.observed_mm))


#: the displacement PNG: uint16, DISPLACEMENT_ZERO means 0, one step is DISPLACEMENT_STEP_MM.
DISPLACEMENT_ZERO, DISPLACEMENT_STEP_MM = 32768, 0.001


def write_detail_files(folder: Path, reg: Registration, template: Template, source: str) -> None:
    """``folder/NAME_detail.obj`` (the up-sampled, displaced registration with its UV-grid
    texture coordinates) and ``folder/NAME_displacement.png`` (16-bit grey in the template's UV
    layout: DISPLACEMENT_ZERO + mm / DISPLACEMENT_STEP_MM; mid-grey where there is none)."""
    import cv2
    from fv_runtime.atomic import write_bytes_atomic, write_text_atomic
    from fv_runtime.meshio import obj_text

    grid = template.uv_grid(reg.displacement.shape[0])
    dense = grid.displace(reg.vertices, reg.displacement)
    uv = grid.uv()
    write_text_atomic(folder / f"{reg.name}_detail.obj",
                      obj_text(dense, grid.triangles, uv=uv, tri_uv=grid.triangles,
                               header=f"fv registration of {source}, up-sampled in UV with its detail"))
    d = np.nan_to_num(reg.displacement.astype(np.float64))
    png = np.clip(np.round(DISPLACEMENT_ZERO + d / DISPLACEMENT_STEP_MM), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", png)
    if not ok:
        raise RegistrationError("could not PNG-encode the displacement map")
    write_bytes_atomic(folder / f"{reg.name}_displacement.png", buf.tobytes())


def register_scan_files(paths, out_dir, config: RegisterConfig, bundle=None, landmark_files=None) -> dict:
    """Register the template to each of the user's scan files; write the registrations as a
    "registered" dataset in ``out_dir`` and each as ``out_dir/meshes/NAME.obj`` (template
    topology, vertex colours), with its detail files (:func:`write_detail_files`) when the scan is a
    mesh. A scan that fails is reported and skipped; nothing half-written is left. Returns the summary of :func:`register_dataset` (no ground truth: errors NaN)."""
    import json

    from fv_runtime.atomic import write_text_atomic
    from fv_runtime.meshio import obj_text

    from ..synth.hybrid_dataset import DatasetWriter

    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.is_file():
            raise RegistrationError(f"{p}: no such file")
        if p.suffix.lower() not in MESH_SUFFIXES:
            raise RegistrationError(f"{p}: not a scan file (expected {', '.join(MESH_SUFFIXES)})")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise RegistrationError("two scans share a file name; their outputs would collide")
    if landmark_files is not None and len(landmark_files) != len(paths):
        raise RegistrationError(f"--landmarks: give one file per scan ({len(paths)}), got {len(landmark_files)}")
    landmarks = [read_landmark_file(f) for f in landmark_files] if landmark_files else [None] * len(paths)
    template = Template(bundle)
    writer = DatasetWriter(out_dir, "registered", {"source": "user scans",
                                                   "template_sha256": template_sha256(template.bundle),
                                                   "register": asdict(config)})
    (Path(out_dir) / "meshes").mkdir(exist_ok=True)
    failures = {}
    for path, lm in zip(paths, landmarks):
        try:
            reg = register_user_scan(path, template, config, lm)
        except RegistrationError as exc:
            failures[str(path)] = str(exc)
            log.error("register %s: %s", path, exc)
            continue
        write_text_atomic(Path(out_dir) / "meshes" / f"{reg.name}.obj",
                          obj_text(reg.vertices, template.triangles, colours=reg.colours,
                                   header=f"fv registration of {path.name} (template topology)"))
        if reg.displacement.size:
            write_detail_files(Path(out_dir) / "meshes", reg, template, path.name)
        writer.write(reg)
        log.info("registered %s: %d landmarks, NICP residual %.3f mm", path, reg.meta["landmarks_valid"],
                 10 * reg.meta["nicp_residuals_cm"][-1])
    summary = summarize_registrations(out_dir)
    summary["failures"] = failures
    write_text_atomic(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary
