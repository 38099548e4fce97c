"""The files ``fv-runtime track`` writes into its (staged) output folder (docs/tracking.md):

- ``params.jsonl``: one JSON object per frame (:func:`frame_record`);
- ``arkit.csv``: Live Link Face's CSV layout (:data:`LIVE_LINK_COLUMNS`): ``Timecode``,
  ``BlendShapeCount`` (61), ARKit's 52 blendshapes in that app's order and capitalisation, then
  ``HeadYaw, HeadPitch, HeadRoll`` and the six eye angles, one row per frame;
- ``overlay.mp4``: each frame with the fitted mesh shaded grey over it (:func:`overlay_frame`).

The identity (``identity/``) is written by :func:`fv_runtime.fit_outputs.write_fit_outputs`.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np

from .camera import euler_to_matrix, model_to_screen
from .contract import ArkitNames
from .render import DEFAULT_COLOUR, render_colours, vertex_normals
from .video_io import OverlayWriter

PARAMS_JSONL, ARKIT_CSV, OVERLAY_MP4, IDENTITY_DIR = "params.jsonl", "arkit.csv", "overlay.mp4", "identity"
#: Live Link Face's column names after ``Timecode,BlendShapeCount``: ARKit's blendshapes
#: (:data:`~fv_runtime.contract.ArkitNames.ALL`, capitalised) and the head and eye rotations
LIVE_LINK_COLUMNS = tuple(n[0].upper() + n[1:] for n in ArkitNames.ALL) + (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
LIVE_LINK_HEADER = ("Timecode", "BlendShapeCount") + LIVE_LINK_COLUMNS
OVERLAY_OPACITY = 0.6
#: the overlay's render resolution / the frame's, and the block its render size is rounded up to
OVERLAY_SCALE, OVERLAY_BLOCK = 0.5, 32


def timecode(seconds: float, fps: float) -> str:
    """Live Link Face's ``HH:MM:SS:FF.mmm`` (hours, minutes, seconds, frame within the second at
    ``fps``, and the frame's fraction in thousandths) of a time in seconds from the start."""
    whole = int(np.floor(seconds + 1e-9))
    frames = (seconds - whole) * fps
    ff = int(np.floor(frames + 1e-6))
    fraction = int(round((frames - ff) * 1000)) % 1000
    h, rest = divmod(whole, 3600)
    m, s = divmod(rest, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{fraction:03d}"


def csv_row(record: dict, fps: float) -> list[str]:
    """The ``arkit.csv`` row of a :func:`frame_record`: blendshape cells empty where the bundle has
    no ARKit readout; every value cell empty on a frame without a face; the head angles
    (:func:`head_angles_rad`) and the eye angles (:func:`eye_angles_rad`, 0 without a ``gaze``) in
    Live Link Face's conventions (docs/tracking.md)."""
    row = [timecode(record["time"], fps), str(len(LIVE_LINK_COLUMNS))]
    if not record["face"]:
        return row + [""] * len(LIVE_LINK_COLUMNS)
    arkit = record.get("arkit")
    row += [f"{arkit[n]:.5f}" for n in ArkitNames.ALL] if arkit else [""] * len(ArkitNames.ALL)
    gaze = record.get("gaze")
    eyes = ["0"] * 6 if gaze is None else [f"{v:.6f}" for v in eye_angles_rad(gaze)]
    return row + [f"{v:.6f}" for v in head_angles_rad(record["pose"])] + eyes


def head_angles_rad(pose) -> list[float]:
    """``arkit.csv``'s ``HeadYaw, HeadPitch, HeadRoll`` of a fitted ``pose [6]`` (docs/fitting.md:
    ``ry > 0`` turns the face towards the subject's left, ``rx > 0`` down, ``rz > 0`` tilts it
    towards the subject's right shoulder), radians in Live Link Face's signs: yaw and roll negated,
    pitch as it is (``HeadYaw < 0`` towards the subject's left, as the app's eye yaws are in its
    recordings; docs/tracking.md)."""
    rx, ry, rz = (float(v) for v in pose[:3])
    return [-ry, rx, -rz]


def eye_angles_rad(gaze: dict) -> list[float]:
    """``arkit.csv``'s six eye cells (``LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEye...``) of
    a ``params.jsonl`` ``gaze`` (degrees, yaw > 0 towards the subject's left, pitch > 0 up), as
    Live Link Face's recordings relate them to the same row's eyeLook weights (docs/tracking.md):
    radians, yaw < 0 towards the subject's left, pitch > 0 down, roll 0 (the eyeballs do not
    roll); the app's ``LeftEye*`` cells go with the ``*Right`` blendshapes, so they are the
    subject's right eye's and ``RightEye*`` the left eye's."""
    out = []
    for name in ("right", "left"):
        out += [float(-np.radians(gaze[name]["yaw"])), float(-np.radians(gaze[name]["pitch"])), 0.0]
    return out


def overlay_frame(rgb: np.ndarray, vertices: np.ndarray, pose: np.ndarray, camera: np.ndarray,
                  triangles: np.ndarray, impl: str = "egl", scale: float = OVERLAY_SCALE, eyes=None) -> np.ndarray:
    """``rgb [H, W, 3] uint8`` with the mesh (``vertices [n, 3]`` model frame, ``pose [6]``,
    ``camera (f, cx, cy)`` of the frame) shaded grey at :data:`OVERLAY_OPACITY` over it; with
    ``eyes = (vertices [2, m, 3], triangles [2, T, 3], colours [m, 3] in [0, 1])`` the eyeballs
    too, coloured (:func:`eye_vertex_colours`), where they are nearer than the face.

    Only the mesh's bounding box is rendered (its size rounded up to :data:`OVERLAY_BLOCK`
    pixels so that the renderer's framebuffer is reused), at ``scale`` times the frame's
    resolution and resized back (bilinear, the coverage blending the edges): the render, its
    read-back and the blend cost a fraction of a full-frame render (docs/tracking.md)."""
    if not 0 < scale <= 1:
        raise ValueError(f"overlay scale must be in (0, 1], got {scale!r}")
    h, w = rgb.shape[:2]
    colours = None
    if eyes is not None:
        eye_v, eye_t, eye_c = eyes
        n, m = len(vertices), eye_v.shape[1]
        triangles = np.concatenate([triangles] + [np.asarray(eye_t[e]) + n + e * m for e in range(len(eye_v))])
        colours = np.concatenate([np.broadcast_to(np.float32(DEFAULT_COLOUR), (n, 3))]
                                 + [eye_c] * len(eye_v)).astype(np.float32)
        vertices = np.concatenate([vertices, np.asarray(eye_v, np.float32).reshape(-1, 3)])
    screen = model_to_screen(vertices, pose, camera).astype(np.float32)
    front = screen[:, 2] > 0
    out = rgb.copy()
    if not front.any():
        return out
    lo = np.maximum(np.floor(screen[front, :2].min(0)).astype(int), 0)
    hi = np.minimum(np.ceil(screen[front, :2].max(0)).astype(int), (w, h))
    (x0, y0), (x1, y1) = lo, hi
    if x1 <= x0 or y1 <= y0:
        return out
    block = OVERLAY_BLOCK
    rw, rh = (-(-int(np.ceil(n * scale)) // block) * block for n in (x1 - x0, y1 - y0))
    screen[:, 0] = (screen[:, 0] - x0) * scale
    screen[:, 1] = (screen[:, 1] - y0) * scale
    normals = (vertex_normals(vertices, triangles) @ euler_to_matrix(pose[:3]).T).astype(np.float32)
    grey = render_colours(screen, triangles, rw, rh, colours, normals=normals, light_dir=(0.3, 0.4, 1.0), impl=impl)
    if scale != 1:
        grey = cv2.resize(grey, (int(round(rw / scale)), int(round(rh / scale))), interpolation=cv2.INTER_LINEAR)
    grey = grey[:y1 - y0, :x1 - x0]
    roi = out[y0:y1, x0:x1]
    a = grey[..., 3:].astype(np.float32) * np.float32(OVERLAY_OPACITY / 255)
    roi[:] = np.round(roi + a * (grey[..., :3].astype(np.float32) - roi)).astype(np.uint8)
    return out


def eye_vertex_colours(eye_model) -> np.ndarray:
    """``[m, 3] float32`` in [0, 1]: each eyeball vertex's colour in the bundle's eye texture (at
    its texture coordinate; the left eye's, the right's vertices being its mirror image), for
    :func:`overlay_frame`'s eyes."""
    uv_of = np.zeros((eye_model.vertices.shape[1], 2), np.float32)
    uv_of[np.asarray(eye_model.triangles[0]).reshape(-1)] = np.asarray(eye_model.uv)[np.asarray(eye_model.tri_uv).reshape(-1)]
    tex = np.asarray(eye_model.texture)
    s = tex.shape[0]
    col = np.clip(np.round(uv_of[:, 0] * (s - 1)), 0, s - 1).astype(int)
    row = np.clip(np.round((1 - uv_of[:, 1]) * (s - 1)), 0, s - 1).astype(int)
    return (tex[row, col, :3].astype(np.float32) / np.float32(255.0)).astype(np.float32)


def _floats(values, digits: int = 6) -> list:
    return [round(float(v), digits) for v in np.asarray(values).reshape(-1)]


def frame_record(index: int, time: float, how: str, pose=None, exp=None, arkit=None, quality=None,
                 landmark_error_px=None, loss=None, gaze=None) -> dict:
    """One line of ``params.jsonl``: ``frame``, ``time`` (s), ``face`` (whether one was
    found), ``landmarks`` (``"detector"``, ``"tracked"`` or ``"none"``), and for a frame with a
    face the smoothed ``pose`` ``[6]`` (also ``euler_deg``), ``exp`` ``[n_exp]``, ``arkit``
    (``{name: weight}`` or ``null`` without a readout), ``quality``
    (:func:`~fv_runtime.quality.assess_quality`), ``landmark_error_px`` and ``loss`` of the
    unsmoothed fit; ``gaze`` (:meth:`fv_runtime.gaze.GazeFit.as_dict`, per eye yaw and pitch in
    degrees) where the caller fitted one (docs/eyes.md)."""
    record = {"frame": int(index), "time": round(float(time), 6), "face": pose is not None, "landmarks": how}
    if pose is not None:
        record.update({"pose": _floats(pose), "euler_deg": _floats(np.degrees(np.asarray(pose)[:3]), 3),
                       "exp": _floats(exp, 5), "arkit": arkit, "quality": quality,
                       "landmark_error_px": round(float(landmark_error_px), 3), "loss": float(f"{loss:.6g}")})
        if gaze is not None:
            record["gaze"] = gaze
    return record


class TrackFiles:
    """``params.jsonl``, ``arkit.csv`` and (with ``overlay``) ``overlay.mp4`` in ``folder``,
    written frame by frame; a context manager (the files are closed on exit)."""

    def __init__(self, folder: Path, fps: float, size: tuple[int, int], overlay: bool = True):
        folder = Path(folder)
        self.fps = fps
        self._jsonl = open(folder / PARAMS_JSONL, "w", encoding="utf-8", newline="\n")
        self._csv_file = open(folder / ARKIT_CSV, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._csv_file, lineterminator="\n")
        self._csv.writerow(LIVE_LINK_HEADER)
        self._video = OverlayWriter(folder / OVERLAY_MP4, fps, size) if overlay else None

    def write(self, record: dict, overlay=None) -> None:
        """Write one frame's record (and its overlay image, ``[H, W, 3] uint8``, or a function
        that makes it in the video's thread: :class:`~fv_runtime.video_io.OverlayWriter`)."""
        self._jsonl.write(json.dumps(record) + "\n")
        self._csv.writerow(csv_row(record, self.fps))
        if self._video is not None:
            self._video.write(overlay)

    def close(self, raise_error: bool = True) -> None:
        """Close the files (the video after its queued frames); the video thread's error is
        raised unless ``raise_error`` is false (another exception is on its way)."""
        for f in (self._jsonl, self._csv_file):
            f.close()
        if self._video is not None:
            self._video.close(raise_error)

    def __enter__(self) -> TrackFiles:
        return self

    def __exit__(self, *exc) -> None:
        self.close(raise_error=exc[0] is None)
