"""Iris and eye-contour landmarks: MediaPipe's iris model (the bundle's optional ``iris_landmarks``
graph, contract 1.4; docs/eyes.md) on two eye crops taken from the 468 face landmarks.

MediaPipe's recipe (``iris_landmark_left_and_right``): each eye's region is the square around
the two eye-corner landmarks (33 and 133 for the eye on the image's left, the subject's right;
362 and 263 for the other), rotated so the corner line runs along the crop's x axis, its side
2.3 times the corners' distance, resampled to 64x64 RGB in [0, 1]. The model was trained on one
eye only: the subject's left eye's crop is flipped horizontally before it runs and its points
are flipped back. Outputs per eye: 5 iris points (the centre, then 4 on the iris's edge) and 71
eye-contour and brow points (x, y, and a relative depth), which are taken back to the image.

Eye index 0 is the subject's left eye (+x of the model, the eyeball part's first eye), 1 the right.
Points are OpenCV pixel indices like :class:`~fv_runtime.detect.FaceLandmarks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bundle import Bundle
from .contract import BundleError, Names
from .detect import _eye_rotation, crop_to_image_points, roi_to_crop, warp_crop

IRIS_INPUT = 64
ROI_SCALE = 2.3
#: eye-corner landmarks (start, end) of each eye, and whether its crop is flipped (the model sees left eyes)
EYE_CORNERS = ((362, 263), (33, 133))
FLIPPED = (True, False)
N_IRIS, N_CONTOUR = 5, 71
#: the face-mesh landmarks (of the 468) that the first 16 eye-contour points of each eye stand for, in
#: their order (MediaPipe's iris-to-face-mesh refinement): corners at 0 (outer) and 8 (inner)
CONTOUR_LANDMARKS = ((263, 249, 390, 373, 374, 380, 381, 382, 362, 466, 388, 387, 386, 385, 384, 398),
                     (33, 7, 163, 144, 145, 153, 154, 155, 133, 246, 161, 160, 159, 158, 157, 173))


@dataclass(frozen=True)
class EyeLandmarks:
    """One eye's points in image pixels (OpenCV indices).

    Attributes:
        iris: ``[5, 3] float32`` the iris centre, then 4 points on its edge (x, y, relative depth).
        contour: ``[71, 3] float32`` the eye contour and brow points.
        crop_side: the side of the eye's crop region, image pixels.
    """

    iris: np.ndarray
    contour: np.ndarray
    crop_side: float

    @property
    def centre(self) -> np.ndarray:
        """``[2] float64`` the iris centre (OpenCV pixel indices)."""
        return np.asarray(self.iris[0, :2], np.float64)

    @property
    def radius(self) -> float:
        """The iris radius in pixels: the mean distance of the 4 edge points from the centre."""
        return float(np.linalg.norm(self.iris[1:, :2] - self.iris[:1, :2], axis=1).mean())


def available(bundle: Bundle) -> bool:
    """Whether ``bundle`` has the iris model."""
    return Names.IRIS_LANDMARKS in bundle.manifest.graphs


def eye_crop(landmarks: np.ndarray, eye: int):
    """The :class:`~fv_runtime.detect.FaceCrop` of eye ``eye`` (0: the subject's left) from the
    ``[468, 2+]`` face landmarks (image pixels)."""
    pts = np.asarray(landmarks, np.float64)
    if pts.ndim != 2 or pts.shape[0] < 468 or pts.shape[1] < 2 or not np.isfinite(pts[:, :2]).all():
        raise ValueError(f"landmarks must be a finite [468, 2 or 3] array, got {list(pts.shape)}")
    a, b = (pts[i, :2] for i in EYE_CORNERS[eye])
    side = ROI_SCALE * float(np.linalg.norm(b - a))
    if not side > 0:
        raise ValueError("the eye corners coincide: no eye region")
    return roi_to_crop((a + b) / 2.0, side, _eye_rotation(a, b), IRIS_INPUT)


def eye_inputs(image_rgb: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, list]:
    """``([2, 64, 64, 3] float32 in [0, 1], [crop, crop])``: both eyes' model inputs (the
    subject's left eye flipped) and their crops."""
    crops = [eye_crop(landmarks, e) for e in range(2)]
    x = np.stack([warp_crop(image_rgb, c) for c in crops]).astype(np.float32) / np.float32(255.0)
    for e in range(2):
        if FLIPPED[e]:
            x[e] = x[e, :, ::-1]
    return x, crops


def eye_landmarks(bundle: Bundle, image_rgb: np.ndarray, landmarks: np.ndarray) -> tuple[EyeLandmarks, EyeLandmarks]:
    """Run the bundle's iris model on both eyes of ``image_rgb [H, W, 3] uint8`` around the face
    ``landmarks [468, 2+]`` (image pixels). Raises BundleError without the iris model."""
    if not available(bundle):
        raise BundleError(f"bundle {bundle.root} has no iris model ({Names.IRIS_LANDMARKS}): see fv-export iris")
    session = bundle.session(Names.IRIS_LANDMARKS)
    x, crops = eye_inputs(image_rgb, landmarks)
    name = session.get_inputs()[0].name
    out = []
    for e in range(2):
        contour, iris = session.run(["output_eyes_contours_and_brows", "output_iris"], {name: x[e:e + 1]})
        pts = [np.asarray(contour, np.float64).reshape(N_CONTOUR, 3), np.asarray(iris, np.float64).reshape(N_IRIS, 3)]
        if FLIPPED[e]:
            for p in pts:
                p[:, 0] = (IRIS_INPUT - 1) - p[:, 0]
        contour_img, iris_img = (crop_to_image_points(p, crops[e]).astype(np.float32) for p in pts)
        out.append(EyeLandmarks(iris=iris_img, contour=contour_img, crop_side=float(crops[e].side)))
    return out[0], out[1]
