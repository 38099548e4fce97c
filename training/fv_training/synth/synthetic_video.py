"""Synthetic videos of one random face of a bundle's model that turns its head and changes its
expression, with known per-frame poses and expressions: the test and benchmark input of
``fv-runtime track`` (docs/tracking.md).

Frames are rendered by :func:`fv_training.models.landmark_embedding.render_view` (the runtime's
renderer: per-vertex albedo, one directional light, a grey background), the face centred at
``distance`` model units. Yaw follows ``yaw_amplitude * sin(2 pi t / period)``, pitch a smaller
sine at another rate, and the expression moves between two random expressions along a smooth
curve; the frames listed in ``blank`` show the background only (no face).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..models.landmark_embedding import BACKGROUND_GREY, render_view


@dataclass(frozen=True)
class SyntheticVideo:
    """A rendered sequence.

    Attributes:
        frames: ``[n, size, size, 3] uint8`` RGB.
        poses: ``[n, 6] float64`` the true pose of each frame (``render_view``'s; rows of blank
            frames are NaN).
        exps: ``[n, n_exp] float32`` the true expression coefficients (NaN on blank frames).
        shape: ``[n_shape] float32`` the identity; tex ``[n_tex] float32`` the albedo.
        fps: frames per second the sequence is meant to play at.
        blank: indices of the frames without a face.
    """

    frames: np.ndarray
    poses: np.ndarray
    exps: np.ndarray
    shape: np.ndarray
    tex: np.ndarray
    fps: float
    blank: tuple[int, ...]


def make_video(model, n_frames: int = 40, size: int = 320, seed: int = 0, fps: float = 30.0,
               yaw_amplitude: float = 30.0, pitch_amplitude: float = 8.0, period_s: float = 1.5,
               exp_scale: float = 1.0, blank: tuple[int, ...] = (), focal: float | None = None,
               distance: float = 60.0, noise: float = 0.0) -> SyntheticVideo:
    """Render ``n_frames`` frames of one random face (shape and albedo at 0.7 sigma) of ``model``
    (a :class:`fv_runtime.model.FaceModel`).

    Args:
        yaw_amplitude, pitch_amplitude: degrees; period_s: seconds per yaw cycle (pitch cycles
            1.7 times slower).
        exp_scale: standard deviation of the two expressions the face moves between.
        blank: frames rendered without the face.
        focal: pixels (default ``2 * size``, the runtime's default focal factor).
        noise: standard deviation (8-bit levels) of Gaussian camera noise added to every frame.
    """
    rng = np.random.default_rng(seed)
    coeffs = model.random_coefficients(rng, 0.7)
    exp_a, exp_b = (rng.standard_normal(model.dims["exp"]) * exp_scale for _ in range(2))
    focal = 2.0 * size if focal is None else float(focal)
    t = np.arange(n_frames) / fps
    yaw = yaw_amplitude * np.sin(2 * np.pi * t / period_s)
    pitch = pitch_amplitude * np.sin(2 * np.pi * t / (1.7 * period_s) + 0.5)
    mix = 0.5 - 0.5 * np.cos(2 * np.pi * t / (1.3 * period_s))  # 0 -> 1 -> 0, smooth
    frames = np.empty((n_frames, size, size, 3), np.uint8)
    poses = np.full((n_frames, 6), np.nan)
    exps = np.full((n_frames, model.dims["exp"]), np.nan, np.float32)
    blank = tuple(sorted({int(b) for b in blank if 0 <= int(b) < n_frames}))
    for i in range(n_frames):
        if i in blank:
            frames[i] = BACKGROUND_GREY
        else:
            exp = ((1 - mix[i]) * exp_a + mix[i] * exp_b).astype(np.float32)
            face = model.evaluate(coeffs["shape"], exp, coeffs["tex"])
            img, _, pose, _ = render_view(face.vertices, face.colours, model.triangles, yaw[i], pitch[i],
                                          size=size, focal=focal, distance=distance)
            frames[i], poses[i], exps[i] = img, pose, exp
        if noise > 0:
            frames[i] = np.clip(frames[i] + rng.normal(0, noise, frames[i].shape), 0, 255).astype(np.uint8)
    return SyntheticVideo(frames, poses, exps, coeffs["shape"], coeffs["tex"], float(fps), blank)


def write_video(video: SyntheticVideo, path, codec: str = "mp4v") -> None:
    """Write the frames to a video file (OpenCV, ``codec`` a FourCC) at ``video.fps``."""
    import cv2

    n, h, w = video.frames.shape[:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), video.fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write {path} with the {codec} codec")
    try:
        for frame in video.frames:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
    finally:
        writer.release()
