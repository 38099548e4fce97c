"""Face detection and 468-point face landmarks with the MediaPipe models, run by onnxruntime.

The two models are MediaPipe's short-range BlazeFace detector (``[1, 128, 128, 3]`` RGB in
[-1, 1] -> ``regressors [1, 896, 16]``, ``classificators [1, 896, 1]`` logits) and the 468-point
face-mesh model (``[1, 192, 192, 3]`` RGB in [0, 1] -> ``conv2d_21 [1, 1, 1, 1404]`` = 468 x
(x, y, z) in input pixels, ``conv2d_31 [1, 1, 1, 1]`` face-presence logit), converted to ONNX by
``fv_export.tflite_to_onnx``. This module holds the numpy/OpenCV pre- and post-processing that
MediaPipe's calculators do around them (SSD anchors, box decoding, weighted NMS, letterbox
removal, the rotated face ROI, landmark projection); the caller makes the
``onnxruntime.InferenceSession`` objects.

Coordinates: image pixels in OpenCV's convention -- x right, y down, the centre of the top-left
pixel at (0, 0) -- so an image of width W spans x in [-0.5, W - 0.5]. Crop pixels likewise. The
models' outputs (continuous coordinates where the first pixel covers [0, 1]) are shifted by half
a pixel into this convention.

Detector keypoints, in the model's order (subject's right/left; the subject's right eye is on
the image's left in a frontal photo): right eye, left eye, nose tip, mouth centre, right ear
tragion, left ear tragion. Mesh landmarks 33 and 263 are the subject's right and left outer eye
corners.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .crop import square_around

LOG = logging.getLogger(__name__)

DETECTOR_SIZE = 128
LANDMARK_SIZE = 192
N_ANCHORS = 896
N_KEYPOINTS = 6
N_LANDMARKS = 468
KEYPOINT_NAMES = ("right_eye", "left_eye", "nose_tip", "mouth", "right_ear_tragion", "left_ear_tragion")
#: mesh landmarks that set the crop rotation when re-cropping from landmarks (outer eye corners).
RIGHT_EYE_OUTER, LEFT_EYE_OUTER = 33, 263
#: MediaPipe's face-oval contour (FACEMESH_FACE_OVAL): the silhouette landmarks, in order.
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
             152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
#: the eye contours (subject's right, then left), each from the outer corner, the inner corner
#: fourth (the Multi-PIE eye order), and the inner lip contour, as mesh landmarks.
EYE_CONTOURS = ((33, 160, 158, 133, 153, 144), (263, 387, 385, 362, 380, 373))
INNER_LIPS = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 324, 318, 402, 317, 14, 87, 178, 88, 95)
DETECTOR_OUTPUTS = ("regressors", "classificators")
LANDMARK_OUTPUTS = ("conv2d_21", "conv2d_31")
SCORE_CLIP = 100.0
#: the short-range detector's anchor layers (MediaPipe's SsdAnchorsCalculator options).
ANCHOR_STRIDES = (8, 16, 16, 16)
ANCHOR_OFFSET = 0.5


class NoFaceError(ValueError):
    """No face was found in an image (no detection or no landmarks above threshold)."""


@dataclass(frozen=True)
class Detection:
    """One detected face.

    Attributes:
        box: ``[4] float32`` ``(x0, y0, x1, y1)`` axis-aligned box in image pixels.
        keypoints: ``[6, 2] float32`` image pixels, in :data:`KEYPOINT_NAMES` order.
        score: detector probability in [0, 1].
    """

    box: np.ndarray
    keypoints: np.ndarray
    score: float


@dataclass(frozen=True)
class FaceCrop:
    """A square, possibly rotated, region of an image resampled to ``size x size`` pixels.

    Attributes:
        matrix: ``[2, 3] float64`` affine from image pixels to crop pixels (a rotation, a
            uniform scale and a shift; the form ``cv2.warpAffine`` takes).
        size: side of the crop in pixels.
    """

    matrix: np.ndarray
    size: int

    @property
    def scale(self) -> float:
        """Crop pixels per image pixel."""
        return float(math.hypot(self.matrix[0, 0], self.matrix[0, 1]))

    @property
    def rotation(self) -> float:
        """Radians: the angle, in image coordinates (y down, so positive is clockwise on
        screen), of the crop's x axis; MediaPipe's ``NormalizedRect.rotation``."""
        return float(math.atan2(self.matrix[0, 1], self.matrix[0, 0]))

    @property
    def side(self) -> float:
        """Side of the region in image pixels."""
        return self.size / self.scale

    @property
    def center(self) -> np.ndarray:
        """``[2] float64`` the crop centre in image pixels."""
        c = (self.size - 1) / 2.0
        return crop_to_image_matrix(self) @ np.array([c, c, 1.0])

    def crop_to_image(self) -> np.ndarray:
        """``[2, 3] float64`` the inverse affine (crop pixels to image pixels)."""
        return crop_to_image_matrix(self)


@dataclass(frozen=True)
class FaceLandmarks:
    """A face found by :func:`find_faces`.

    Attributes:
        detection: the detector's :class:`Detection`.
        landmarks: ``[468, 3] float32`` MediaPipe's mesh points; x, y in image pixels, z in image
            pixels too (relative depth, negative towards the camera).
        presence: face-presence probability of the landmark model, in [0, 1].
        crop: the :class:`FaceCrop` the landmarks were computed in.
        refined: ``[468, 3] float32`` the same points moved by a bundle's landmark refiner
            (:func:`fv_runtime.refine.refine_landmarks`), or ``None`` when not refined.
    """

    detection: Detection
    landmarks: np.ndarray
    presence: float
    crop: FaceCrop | None = None
    refined: np.ndarray | None = None

    @property
    def target(self) -> np.ndarray:
        """``[468, 3] float32`` the points a fit matches: :attr:`refined` when there are any,
        else MediaPipe's :attr:`landmarks`."""
        return self.landmarks if self.refined is None else self.refined


# ------------------------------------------------------------------ helpers
def _check_image(image_rgb: np.ndarray) -> np.ndarray:
    image = np.asarray(image_rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 [H, W, 3] RGB, got {image.dtype} {list(image.shape)}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"image is too small: {list(image.shape)}")
    return np.ascontiguousarray(image)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float64), -SCORE_CLIP, SCORE_CLIP)
    return 1.0 / (1.0 + np.exp(-x))


def _run(session, x: np.ndarray, outputs: tuple[str, ...]) -> list[np.ndarray]:
    """Run a one-input session; ``outputs`` are the output names in the order wanted."""
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise ValueError(f"expected a session with one input, got {[i.name for i in inputs]}")
    available = [o.name for o in session.get_outputs()]
    missing = [name for name in outputs if name not in available]
    if missing:
        raise ValueError(f"session has no output {missing} (outputs: {available}); "
                         "is it the right MediaPipe model?")
    return session.run(list(outputs), {inputs[0].name: x})


def crop_to_image_matrix(crop: FaceCrop) -> np.ndarray:
    """``[2, 3] float64`` the affine from crop pixels back to image pixels."""
    return cv2.invertAffineTransform(np.asarray(crop.matrix, np.float64))


def _apply_affine(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``[n, 2]`` points through a ``[2, 3]`` affine."""
    points = np.asarray(points, np.float64)
    return points @ matrix[:, :2].T + matrix[:, 2]


# ------------------------------------------------------------------ detector
def ssd_anchors() -> np.ndarray:
    """Anchor centres of the short-range detector, ``[896, 2] float32`` (x, y) in [0, 1].

    MediaPipe's SSD anchors for it: 4 layers with strides 8, 16, 16, 16 on a 128-pixel input,
    anchor offset 0.5, one aspect ratio plus the interpolated scale (2 anchors per layer and
    cell), fixed anchor size (width = height = 1). Consecutive layers with the same stride are
    merged: 16x16 cells x 2 anchors, then 8x8 cells x 6 anchors. Cells are row-major (y, then
    x), the anchors of a cell consecutive.
    """
    centres = []
    layer = 0
    while layer < len(ANCHOR_STRIDES):
        stride = ANCHOR_STRIDES[layer]
        n_layers = 0
        while layer < len(ANCHOR_STRIDES) and ANCHOR_STRIDES[layer] == stride:
            n_layers += 1
            layer += 1
        cells = int(math.ceil(DETECTOR_SIZE / stride))
        grid = (np.arange(cells, dtype=np.float64) + ANCHOR_OFFSET) / cells
        yy, xx = np.meshgrid(grid, grid, indexing="ij")
        cell = np.stack([xx.ravel(), yy.ravel()], -1)
        centres.append(np.repeat(cell, 2 * n_layers, axis=0))
    anchors = np.concatenate(centres).astype(np.float32)
    if anchors.shape != (N_ANCHORS, 2):  # a programming error, not a user one
        raise RuntimeError(f"anchor layout gives {anchors.shape}")
    return anchors


_ANCHORS = ssd_anchors()


def decode_boxes(regressors: np.ndarray, anchors: np.ndarray | None = None,
                 scale: float = DETECTOR_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Decode the detector's raw regressors relative to the anchors.

    Args:
        regressors: ``[n, 16] float`` per anchor ``(dx, dy, w, h, kx0, ky0, ..., kx5, ky5)`` in
            input pixels relative to the anchor centre.
        anchors: ``[n, 2]`` anchor centres in [0, 1]; :func:`ssd_anchors` when ``None``.
        scale: input pixels per unit (128).

    Returns:
        boxes ``[n, 4] float64`` ``(x0, y0, x1, y1)`` and keypoints ``[n, 6, 2] float64``, both
        normalised to the model input ([0, 1] over the letterboxed square).
    """
    raw = np.asarray(regressors, np.float64).reshape(-1, 4 + 2 * N_KEYPOINTS)
    anchors = _ANCHORS if anchors is None else np.asarray(anchors, np.float64)
    if anchors.shape != (raw.shape[0], 2):
        raise ValueError(f"anchors {anchors.shape} do not match regressors {raw.shape}")
    centre = raw[:, 0:2] / scale + anchors
    half = raw[:, 2:4] / scale / 2.0
    boxes = np.concatenate([centre - half, centre + half], -1)
    keypoints = raw[:, 4:].reshape(-1, N_KEYPOINTS, 2) / scale + anchors[:, None, :]
    return boxes, keypoints


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Intersection over union of one ``[4]`` box with ``[n, 4]`` boxes ``(x0, y0, x1, y1)``;
    ``[n] float64``."""
    box, boxes = np.asarray(box, np.float64), np.asarray(boxes, np.float64).reshape(-1, 4)
    wh = np.clip(np.minimum(box[2:], boxes[:, 2:]) - np.maximum(box[:2], boxes[:, :2]), 0, None)
    inter = wh[:, 0] * wh[:, 1]
    area = lambda b: np.clip(b[..., 2] - b[..., 0], 0, None) * np.clip(b[..., 3] - b[..., 1], 0, None)  # noqa: E731
    union = area(box) + area(boxes) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray,
                 iou_threshold: float = 0.3) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """MediaPipe's weighted non-maximum suppression.

    The best remaining detection takes every remaining one whose IoU with it exceeds
    ``iou_threshold`` (itself included); the group's box and keypoints are their
    score-weighted mean, its score that of the best. Repeat on what is left.

    Args:
        boxes: ``[n, 4]``; keypoints: ``[n, k, 2]``; scores: ``[n]``.

    Returns:
        ``(box [4] float64, keypoints [k, 2] float64, score)`` tuples, best first.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    keypoints = np.asarray(keypoints, np.float64).reshape(boxes.shape[0], -1, 2)
    scores = np.asarray(scores, np.float64).reshape(-1)
    remaining = np.argsort(-scores, kind="stable")
    out = []
    while remaining.size:
        best = remaining[0]
        group = box_iou(boxes[best], boxes[remaining]) > iou_threshold
        group[0] = True
        members = remaining[group]
        w = scores[members] / max(scores[members].sum(), 1e-12)
        out.append((w @ boxes[members], np.tensordot(w, keypoints[members], axes=1),
                    float(scores[best])))
        remaining = remaining[~group]
    return out


def letterbox_to_detector(image_rgb: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Pad an image to a centred square (black) and resize it to the detector input.

    Returns:
        ``x [1, 128, 128, 3] float32`` in [-1, 1], the side ``L`` of the padded square, and
        ``[2]`` the image's offset ``(pad_x, pad_y)`` inside it: a point at normalised ``n`` of
        the model input is at image pixel ``n * L - 0.5 - pad``.
    """
    h, w = image_rgb.shape[:2]
    side = max(h, w)
    pad_x, pad_y = (side - w) // 2, (side - h) // 2
    square = cv2.copyMakeBorder(image_rgb, pad_y, side - h - pad_y, pad_x, side - w - pad_x,
                                cv2.BORDER_CONSTANT, value=(0, 0, 0))
    interp = cv2.INTER_AREA if side > DETECTOR_SIZE else cv2.INTER_LINEAR
    small = cv2.resize(square, (DETECTOR_SIZE, DETECTOR_SIZE), interpolation=interp)
    x = small.astype(np.float32) * np.float32(2.0 / 255.0) - np.float32(1.0)
    return x[None], float(side), np.array([pad_x, pad_y], np.float64)


def detect_faces(image_rgb: np.ndarray, session, score_threshold: float = 0.5,
                 nms_iou: float = 0.3) -> list[Detection]:
    """Faces found by the short-range detector.

    Args:
        image_rgb: ``[H, W, 3] uint8`` RGB.
        session: onnxruntime session of the converted ``face_detection_short_range`` model.
        score_threshold: minimum detector probability.
        nms_iou: IoU above which overlapping detections are blended.

    Returns:
        :class:`Detection` list in image pixels, highest score first (may be empty).
    """
    image = _check_image(image_rgb)
    x, side, pad = letterbox_to_detector(image)
    regressors, logits = _run(session, x, DETECTOR_OUTPUTS)
    scores = _sigmoid(np.asarray(logits).reshape(-1))
    if scores.shape[0] != N_ANCHORS:
        raise ValueError(f"detector gave {scores.shape[0]} scores, expected {N_ANCHORS}")
    keep = scores >= score_threshold
    if not keep.any():
        LOG.debug("no detection above %.2f (best %.3f)", score_threshold, scores.max())
        return []
    boxes, keypoints = decode_boxes(np.asarray(regressors).reshape(N_ANCHORS, -1)[keep], _ANCHORS[keep])
    detections = []
    for box, kps, score in weighted_nms(boxes, keypoints, scores[keep], nms_iou):
        box_px = box * side - 0.5 - np.tile(pad, 2)
        kps_px = kps * side - 0.5 - pad
        detections.append(Detection(box_px.astype(np.float32), kps_px.astype(np.float32), score))
    LOG.debug("%d face(s) detected, scores %s", len(detections), [round(d.score, 3) for d in detections])
    return detections


# ------------------------------------------------------------------ crops
def roi_to_crop(center: np.ndarray, side: float, rotation: float, size: int = LANDMARK_SIZE) -> FaceCrop:
    """The :class:`FaceCrop` of a square region.

    Args:
        center: ``[2]`` region centre in image pixels.
        side: region side in image pixels (> 0).
        rotation: radians, the direction of the crop's x axis in the image (y down).
        size: crop side in pixels.
    """
    if not (side > 0 and math.isfinite(side)):
        raise ValueError(f"crop side must be positive and finite, got {side}")
    if size < 1:
        raise ValueError(f"crop size must be positive, got {size}")
    k = size / side
    c, s = math.cos(rotation), math.sin(rotation)
    linear = k * np.array([[c, s], [-s, c]])
    mid = (size - 1) / 2.0
    shift = np.array([mid, mid]) - linear @ np.asarray(center, np.float64)
    return FaceCrop(np.concatenate([linear, shift[:, None]], 1), int(size))


def _eye_rotation(start: np.ndarray, end: np.ndarray, target: float = 0.0) -> float:
    """Radians that make the line from ``start`` to ``end`` run at ``target`` in the crop."""
    d = np.asarray(end, np.float64) - np.asarray(start, np.float64)
    angle = math.atan2(d[1], d[0]) - target
    return math.atan2(math.sin(angle), math.cos(angle))


def face_crop(detection: Detection, size: int = LANDMARK_SIZE, scale: float = 1.5) -> FaceCrop:
    """MediaPipe's face-mesh ROI from a detection: centred on the box centre, side
    ``max(box w, h) * scale``, rotated so that the right-eye -> left-eye keypoint line is
    horizontal (pointing to +x) in the crop."""
    box = np.asarray(detection.box, np.float64)
    centre = (box[:2] + box[2:]) / 2.0
    side = max(box[2] - box[0], box[3] - box[1]) * scale
    kps = np.asarray(detection.keypoints, np.float64)
    return roi_to_crop(centre, side, _eye_rotation(kps[0], kps[1]), size)


def landmarks_to_crop(landmarks: np.ndarray, size: int = LANDMARK_SIZE, scale: float = 1.5) -> FaceCrop:
    """The ROI MediaPipe tracks from the previous landmarks: centred on their axis-aligned
    bounding box, side ``max(w, h) * scale``, rotated by the line from landmark 33 to 263.

    Args:
        landmarks: ``[468, 2 or 3]`` image pixels.
    """
    pts = np.asarray(landmarks, np.float64)
    if pts.ndim != 2 or pts.shape[0] != N_LANDMARKS or pts.shape[1] < 2:
        raise ValueError(f"landmarks must be [{N_LANDMARKS}, 2 or 3], got {list(pts.shape)}")
    centre, side = square_around(pts, scale)
    return roi_to_crop(centre, side, _eye_rotation(pts[RIGHT_EYE_OUTER, :2], pts[LEFT_EYE_OUTER, :2]), size)


def warp_crop(image_rgb: np.ndarray, crop: FaceCrop, border: str = "replicate") -> np.ndarray:
    """Resample a crop, ``[size, size, 3] uint8``.

    Bilinear; when the crop shrinks the image by more than 2x the image is first reduced with
    area averaging (no aliasing). ``border``: ``"replicate"`` or ``"zero"``.
    """
    modes = {"replicate": cv2.BORDER_REPLICATE, "zero": cv2.BORDER_CONSTANT}
    if border not in modes:
        raise ValueError(f"border must be one of {sorted(modes)}, got {border!r}")
    image = _check_image(image_rgb)
    matrix = np.asarray(crop.matrix, np.float64)
    factor = 1.0 / crop.scale
    if factor > 2.0:
        h, w = image.shape[:2]
        sw, sh = max(1, int(round(w / factor))), max(1, int(round(h / factor)))
        image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
        ax, ay = sw / w, sh / h  # image x -> (x + 0.5) * ax - 0.5 in the reduced image
        small_to_image = np.array([[1 / ax, 0.0, 0.5 / ax - 0.5], [0.0, 1 / ay, 0.5 / ay - 0.5]])
        matrix = np.concatenate([matrix[:, :2] @ small_to_image[:, :2],
                                 (matrix[:, :2] @ small_to_image[:, 2] + matrix[:, 2])[:, None]], 1)
    return cv2.warpAffine(image, matrix, (crop.size, crop.size), flags=cv2.INTER_LINEAR,
                          borderMode=modes[border], borderValue=(0, 0, 0))


def crop_to_image_points(points: np.ndarray, crop: FaceCrop) -> np.ndarray:
    """Crop-pixel points to image pixels.

    Args:
        points: ``[n, 2 or 3]``; a third column (depth in crop pixels) is scaled by the same
            factor as x and y.

    Returns:
        ``[n, 2 or 3] float64``.
    """
    pts = np.asarray(points, np.float64)
    out = pts.copy()
    out[:, :2] = _apply_affine(crop_to_image_matrix(crop), pts[:, :2])
    if pts.shape[1] > 2:
        out[:, 2:] = pts[:, 2:] / crop.scale
    return out


def image_to_crop_points(points: np.ndarray, crop: FaceCrop) -> np.ndarray:
    """Image-pixel points to crop pixels, the inverse of :func:`crop_to_image_points`.

    Args:
        points: ``[n, 2 or 3]``; a third column (depth in image pixels) is scaled like x and y.

    Returns:
        ``[n, 2 or 3] float64``.
    """
    pts = np.asarray(points, np.float64)
    out = pts.copy()
    out[:, :2] = _apply_affine(np.asarray(crop.matrix, np.float64), pts[:, :2])
    if pts.shape[1] > 2:
        out[:, 2:] = pts[:, 2:] * crop.scale
    return out


def detect_landmarks(image_rgb: np.ndarray, crop: FaceCrop, session,
                     border: str = "replicate") -> tuple[np.ndarray, float]:
    """468 face-mesh landmarks inside a crop.

    Args:
        image_rgb: ``[H, W, 3] uint8`` RGB.
        crop: the region (``crop.size`` must be the model's 192).
        session: onnxruntime session of the converted ``face_landmark`` model.
        border: how the crop is padded outside the image (see :func:`warp_crop`).

    Returns:
        ``([468, 3] float32`` landmarks in image pixels (z scaled like x, y), face-presence
        probability).
    """
    shape = session.get_inputs()[0].shape
    if len(shape) == 4 and isinstance(shape[1], int) and shape[1] != crop.size:
        raise ValueError(f"crop size {crop.size} does not match the landmark model input {shape}")
    patch = warp_crop(image_rgb, crop, border)
    x = (patch.astype(np.float32) * np.float32(1.0 / 255.0))[None]
    coords, logit = _run(session, x, LANDMARK_OUTPUTS)
    pts = np.asarray(coords, np.float64).reshape(N_LANDMARKS, 3)
    pts[:, :2] -= 0.5  # model: the first pixel covers [0, 1]; ours: centred on 0
    landmarks = crop_to_image_points(pts, crop).astype(np.float32)
    return landmarks, float(_sigmoid(np.asarray(logit).reshape(-1)[0]))


# ------------------------------------------------------------------ pipeline
def find_faces(image_rgb: np.ndarray, detector_session, landmark_session, all_faces: bool = False,
               *, score_threshold: float = 0.5, presence_threshold: float = 0.5,
               second_pass: bool = True, image_name: str = "image") -> list[FaceLandmarks]:
    """Detect faces and their 468 landmarks.

    Each detection gives a crop (:func:`face_crop`) and landmarks; with ``second_pass`` the
    landmarks are computed again in the crop that the first landmarks give
    (:func:`landmarks_to_crop`), which is better aligned than the detector's.

    Args:
        image_rgb: ``[H, W, 3] uint8`` RGB.
        detector_session, landmark_session: onnxruntime sessions of the two converted models.
        all_faces: every face (best first) instead of the best one only.
        score_threshold: minimum detector probability.
        presence_threshold: minimum face-presence probability of the landmark model.
        second_pass: run the second, re-cropped landmark pass (MediaPipe's tracking ROI).
        image_name: what the :class:`NoFaceError` message calls the image (a file name).

    Returns:
        :class:`FaceLandmarks` list, best detection first, one element unless ``all_faces``.

    Raises:
        NoFaceError: when no face passes both thresholds.
    """
    image = _check_image(image_rgb)
    detections = detect_faces(image, detector_session, score_threshold)
    found = []
    for det in detections:
        crop = face_crop(det, LANDMARK_SIZE)
        landmarks, presence = detect_landmarks(image, crop, landmark_session)
        if second_pass and presence >= presence_threshold:
            crop2 = landmarks_to_crop(landmarks, LANDMARK_SIZE)
            landmarks2, presence2 = detect_landmarks(image, crop2, landmark_session)
            if presence2 >= presence_threshold:
                crop, landmarks, presence = crop2, landmarks2, presence2
        if presence < presence_threshold:
            LOG.debug("detection %.3f dropped: face presence %.3f", det.score, presence)
            continue
        found.append(FaceLandmarks(det, landmarks, presence, crop))
        if not all_faces:
            break
    if not found:
        what = ("no detection scored" if not detections else
                f"{len(detections)} detection(s) but no landmarks with face presence")
        raise NoFaceError(f"no face found in {image_name} ({what} >= "
                          f"{score_threshold if not detections else presence_threshold})")
    LOG.info("%s: %d face(s); best detector score %.3f, face presence %.3f",
             image_name, len(found), found[0].detection.score, found[0].presence)
    return found
