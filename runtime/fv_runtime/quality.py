"""How far a fitted photo lies outside what the detector and the fit handle well: head yaw and
pitch (the fitted pose), the face's size in pixels, blur and the landmark model's face presence.
:func:`assess_quality` gives the ``quality`` block of ``params.json`` (and of ``fit --json``);
each limit passed is a warning in words, which ``fv-runtime fit`` logs.
"""

from __future__ import annotations

import cv2
import numpy as np

#: |yaw| past which MediaPipe's landmark model (trained on mostly frontal faces) is unreliable
MAX_YAW_DEG = 50.0
#: |fitted yaw| at which to warn: the fit reads turned faces low (renders of held-out faces,
#: true yaw 45 / 55 / 65 / 75 degrees fitted as about 43 / 49 / 55 / 58), so a fitted 45 is about
#: a true 50
WARN_FITTED_YAW_DEG = 45.0
#: |pitch| past which it is unreliable
MAX_PITCH_DEG = 35.0
#: face width in pixels (MediaPipe's landmarks' extent) under which landmarks lose accuracy
MIN_FACE_PX = 120
#: variance of the Laplacian of the face resampled to SHARPNESS_SIDE pixels, under which the
#: photo counts as blurred (our sharp example render: 42; blurred by a 1.3-pixel Gaussian: 5)
MIN_SHARPNESS = 5.0
SHARPNESS_SIDE = 256
#: the landmark model's face presence under which its points may not be a face
MIN_PRESENCE = 0.5


def sharpness(image_rgb: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Variance of the Laplacian of the grey face region ``box = (x0, y0, x1, y1)`` of
    ``image_rgb [H, W, 3] uint8``, resampled to ``SHARPNESS_SIDE`` pixels square (comparable
    across face sizes)."""
    x0, y0, x1, y1 = box
    region = np.asarray(image_rgb)[y0:y1, x0:x1]
    if region.shape[0] < 2 or region.shape[1] < 2:
        return 0.0
    grey = cv2.cvtColor(np.ascontiguousarray(region), cv2.COLOR_RGB2GRAY)
    grey = cv2.resize(grey, (SHARPNESS_SIDE, SHARPNESS_SIDE), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey.astype(np.float32), cv2.CV_32F).var())


def assess_quality(result, image_rgb: np.ndarray) -> dict:
    """The ``quality`` block of a fit (a :class:`~fv_runtime.fit_result.FitResult` of the photo
    ``image_rgb [H, W, 3]``): ``yaw_deg``, ``pitch_deg`` (of the fitted pose; 0 is frontal),
    ``face_px`` (width of MediaPipe's landmarks), ``sharpness``, ``presence`` and ``warnings``
    (a sentence per limit passed; empty when none is)."""
    pose = np.asarray(result.params["pose"], np.float64)
    pitch, yaw = float(np.degrees(pose[0])), float(np.degrees(pose[1]))
    points = np.asarray(result.landmarks_mediapipe, np.float64)
    h, w = np.asarray(image_rgb).shape[:2]
    lo = np.clip(np.floor(points.min(0)), 0, [w, h]).astype(int)
    hi = np.clip(np.ceil(points.max(0)), 0, [w, h]).astype(int)
    face_px = int(hi[0] - lo[0])
    sharp = sharpness(image_rgb, (lo[0], lo[1], hi[0], hi[1]))
    warnings = []
    if abs(yaw) > WARN_FITTED_YAW_DEG:
        warnings.append(f"yaw {yaw:.0f}° as fitted, which reads turned faces low (a true 55° fits as about 49°): "
                        f"the landmark model is unreliable past about {MAX_YAW_DEG:.0f}°")
    if abs(pitch) > MAX_PITCH_DEG:
        warnings.append(f"pitch {pitch:.0f}°: the landmark model is unreliable past about {MAX_PITCH_DEG:.0f}°")
    if face_px < MIN_FACE_PX:
        warnings.append(f"the face is {face_px} px wide: landmarks lose accuracy under about {MIN_FACE_PX} px")
    if sharp < MIN_SHARPNESS:
        warnings.append(f"the face looks blurred (sharpness {sharp:.1f}, under {MIN_SHARPNESS:g})")
    if result.presence < MIN_PRESENCE:
        warnings.append(f"the landmark model's face presence is {result.presence:.2f} (under {MIN_PRESENCE:g})")
    return {"yaw_deg": round(yaw, 1), "pitch_deg": round(pitch, 1), "face_px": face_px,
            "sharpness": round(sharp, 2), "presence": round(float(result.presence), 4), "warnings": warnings}
