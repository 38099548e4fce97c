"""Run a bundle's landmark refiner on MediaPipe's landmarks (numpy pre- and post-processing).

The refiner (graph ``landmark_refiner``, trained by :mod:`fv_training.refiner.landmark_refiner`) sees
the 192 x 192 crop of MediaPipe's second landmark pass and MediaPipe's 468 points in that crop,
and returns the points moved to where the bundle's landmark embedding lies on the face in the
photo. It is optional: a bundle without it fits to MediaPipe's points.

Graph: ``image [1, 192, 192, 3] float32`` (RGB in [0, 1], MediaPipe's input),
``landmarks [468, 3] float32`` (crop pixels, OpenCV indices; z the relative depth in crop
pixels) -> ``refined [468, 3] float32`` (same frame).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .detect import LANDMARK_SIZE, FaceLandmarks, crop_to_image_points, image_to_crop_points, warp_crop

INPUTS = ("image", "landmarks")
OUTPUT = "refined"


def refine_landmarks(image_rgb: np.ndarray, face: FaceLandmarks, session) -> FaceLandmarks:
    """``face`` with :attr:`~fv_runtime.detect.FaceLandmarks.refined` set to the refiner's points
    (MediaPipe's stay in ``landmarks``).

    Args:
        image_rgb: ``[H, W, 3] uint8`` the photo the face was found in.
        face: a :class:`~fv_runtime.detect.FaceLandmarks` with its crop (from
            :func:`~fv_runtime.detect.find_faces`).
        session: onnxruntime session of the ``landmark_refiner`` graph.

    Raises:
        ValueError: the face has no crop of the refiner's size.
    """
    if face.crop is None or face.crop.size != LANDMARK_SIZE:
        raise ValueError(f"the landmark refiner needs the {LANDMARK_SIZE}-pixel crop of the landmarks")
    patch = warp_crop(image_rgb, face.crop).astype(np.float32)[None] * np.float32(1.0 / 255.0)
    points = image_to_crop_points(face.landmarks, face.crop).astype(np.float32)
    (refined,) = session.run([OUTPUT], {INPUTS[0]: patch, INPUTS[1]: points})
    landmarks = crop_to_image_points(np.asarray(refined, np.float64).reshape(points.shape), face.crop)
    return dataclasses.replace(face, refined=landmarks.astype(np.float32))


__all__ = ["refine_landmarks"]
