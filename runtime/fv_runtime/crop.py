"""The square face crop the fit works in, and the one rule that places square crops around
landmarks (the fit's crop, the preview's crop and MediaPipe's landmark ROI all use it).

Pixel coordinates are continuous (docs/design.md §6): the image's top-left corner is (0, 0) and
pixel (row i, column j) has its centre at (j + 0.5, i + 0.5). A crop whose corner ``(x0, y0)``
is an integer and whose scale is 1 has its pixel centres on the photo's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: side of the fit's crop (and of the preview's) / the larger extent of the landmarks
CROP_MARGIN = 1.5
MIN_SIDE = 8


def square_around(points: np.ndarray, margin: float) -> tuple[np.ndarray, float]:
    """The square around ``points [n, >=2]`` (x, y first): ``(centre [2] float64, side)``,
    centred on their axis-aligned bounding box, with side ``margin`` times its larger extent."""
    xy = np.asarray(points, np.float64)[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    return (lo + hi) / 2.0, float(margin * (hi - lo).max())


def crop_box(points: np.ndarray, margin: float = CROP_MARGIN) -> tuple[int, int, int]:
    """:func:`square_around` on whole pixels: ``(x0, y0, side)`` integers (side at least
    :data:`MIN_SIDE`), so that pixel edges stay at integers."""
    centre, side = square_around(points, margin)
    side = max(int(round(side)), MIN_SIDE)
    x0, y0 = (int(round(c - side / 2)) for c in centre)
    return x0, y0, side


@dataclass(frozen=True)
class WorkCrop:
    """The square face crop the fit works in.

    Attributes:
        x0, y0: its top-left corner in image pixels (integers); side: its side in image pixels.
        scale: crop pixels per image pixel (``render_size / side``).
        rgb: ``[R, R, 3] float32`` the resampled photo in [0, 1].
        valid: ``[R, R] bool`` crop pixels that lie inside the photo.
    """

    x0: int
    y0: int
    side: int
    scale: float
    rgb: np.ndarray
    valid: np.ndarray

    def image_to_crop(self, xy: np.ndarray) -> np.ndarray:
        """``[n, 2]`` image pixels -> ``[n, 2] float64`` crop pixels."""
        return (np.asarray(xy, np.float64) - (self.x0, self.y0)) * self.scale

    def crop_to_image(self, xy: np.ndarray) -> np.ndarray:
        """``[n, 2]`` crop pixels -> ``[n, 2] float64`` image pixels."""
        return np.asarray(xy, np.float64) / self.scale + (self.x0, self.y0)

    def camera(self, image_camera: np.ndarray) -> np.ndarray:
        """``[3] float32`` the crop's pinhole ``(f, cx, cy)`` from the photo's."""
        f, cx, cy = image_camera
        return np.array([f * self.scale, (cx - self.x0) * self.scale, (cy - self.y0) * self.scale], np.float32)


def make_crop(image_rgb: np.ndarray, landmarks_xy: np.ndarray, size: int) -> WorkCrop:
    """The :func:`crop_box` of ``landmarks_xy [n, 2]`` (continuous image pixels) cut from
    ``image_rgb [H, W, 3] uint8`` and resampled to ``size`` pixels (area averaging when
    shrinking); parts outside the photo are edge-padded and marked invalid."""
    x0, y0, side = crop_box(landmarks_xy)
    h, w = image_rgb.shape[:2]
    pad = ((max(0, -y0), max(0, y0 + side - h)), (max(0, -x0), max(0, x0 + side - w)))
    ys, xs = slice(max(0, y0), min(h, y0 + side)), slice(max(0, x0), min(w, x0 + side))
    roi = np.pad(image_rgb[ys, xs], pad + ((0, 0),), mode="edge")
    inside = np.pad(np.ones((ys.stop - ys.start, xs.stop - xs.start), np.uint8), pad)
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    rgb = cv2.resize(roi, (size, size), interpolation=interp).astype(np.float32) / 255.0
    valid = cv2.resize(inside * 255, (size, size), interpolation=cv2.INTER_AREA) == 255
    return WorkCrop(x0, y0, side, size / side, rgb, valid)
