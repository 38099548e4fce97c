"""Tests of fv_runtime.detect: model-free unit tests of the pre- and post-processing, then
end-to-end tests on the converted MediaPipe models (skipped when ``shared/data/mediapipe`` --
beside the repository, inside it, or ``FV_MEDIAPIPE_DIR`` -- is absent).

Pixel convention: OpenCV's, the top-left pixel's centre at (0, 0).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from synthetic import find_mediapipe_dir, synthetic_face_drawing

from fv_runtime import detect as D
from fv_runtime.detect import (
    Detection,
    FaceCrop,
    NoFaceError,
    crop_to_image_points,
    decode_boxes,
    detect_faces,
    detect_landmarks,
    face_crop,
    find_faces,
    landmarks_to_crop,
    roi_to_crop,
    ssd_anchors,
    warp_crop,
    weighted_nms,
)

DETECTOR = "face_detection_short_range.tflite"
LANDMARKS = "face_landmark.tflite"


# ------------------------------------------------------------ fake sessions
class FakeSession:
    """Stands in for an onnxruntime session: fixed outputs, records its input."""

    def __init__(self, input_name: str, input_shape, outputs: dict[str, np.ndarray]):
        self._input = SimpleNamespace(name=input_name, shape=list(input_shape))
        self._outputs = outputs
        self.fed: dict[str, np.ndarray] = {}

    def get_inputs(self):
        return [self._input]

    def get_outputs(self):
        return [SimpleNamespace(name=n) for n in self._outputs]

    def run(self, names, feed):
        self.fed = feed
        return [self._outputs[n] for n in (names or list(self._outputs))]


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def _fake_detector(entries: dict[int, tuple[list[float], float]]) -> FakeSession:
    """``entries``: anchor index -> (16 regressor values, probability); others score ~0."""
    reg = np.zeros((1, 896, 16), np.float32)
    cls = np.full((1, 896, 1), -20.0, np.float32)
    for i, (values, p) in entries.items():
        reg[0, i] = values
        cls[0, i, 0] = _logit(p)
    return FakeSession("input", (1, 128, 128, 3), {"regressors": reg, "classificators": cls})


# ------------------------------------------------------------------ anchors
def test_anchor_count_and_layout():
    a = ssd_anchors()
    assert a.shape == (896, 2) and a.dtype == np.float32
    # stride 8: 16 x 16 cells, 2 anchors each, row-major (y then x)
    np.testing.assert_allclose(a[0], [0.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[1], [0.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[2], [1.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[31], [15.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[32], [0.5 / 16, 1.5 / 16])
    np.testing.assert_allclose(a[511], [15.5 / 16, 15.5 / 16])
    # stride 16: 8 x 8 cells, 6 anchors each (three merged layers)
    np.testing.assert_allclose(a[512:518], np.tile([0.5 / 8, 0.5 / 8], (6, 1)))
    np.testing.assert_allclose(a[518], [1.5 / 8, 0.5 / 8])
    np.testing.assert_allclose(a[512 + 6 * 8], [0.5 / 8, 1.5 / 8])
    np.testing.assert_allclose(a[-1], [7.5 / 8, 7.5 / 8])
    assert len(np.unique(a[:512], axis=0)) == 256 and len(np.unique(a[512:], axis=0)) == 64


def test_decode_hand_made_regressors():
    reg = np.zeros((896, 16), np.float32)
    kps = np.arange(12, dtype=np.float32).reshape(6, 2) * 6.4 - 32.0
    reg[2] = [12.8, -6.4, 32.0, 64.0, *kps.ravel()]  # anchor (1.5/16, 0.5/16)
    boxes, keypoints = decode_boxes(reg)
    assert boxes.shape == (896, 4) and keypoints.shape == (896, 6, 2)
    cx, cy = 1.5 / 16 + 0.1, 0.5 / 16 - 0.05
    np.testing.assert_allclose(boxes[2], [cx - 0.125, cy - 0.25, cx + 0.125, cy + 0.25], atol=1e-6)
    np.testing.assert_allclose(keypoints[2], kps / 128 + [1.5 / 16, 0.5 / 16], atol=1e-6)
    # a zero regressor decodes to a degenerate box at its anchor
    np.testing.assert_allclose(boxes[600, :2], ssd_anchors()[600], atol=1e-7)
    np.testing.assert_allclose(boxes[600, 2:], ssd_anchors()[600], atol=1e-7)


# --------------------------------------------------------------------- NMS
def test_weighted_nms_merges_overlaps_and_keeps_distant():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], np.float64)
    kps = np.stack([np.full((6, 2), v) for v in (0.0, 1.0, 55.0)])
    scores = np.array([0.6, 0.9, 0.7])  # unsorted on purpose
    out = weighted_nms(boxes, kps, scores, iou_threshold=0.3)
    assert len(out) == 2
    (box0, kp0, s0), (box1, kp1, s1) = out
    assert s0 == pytest.approx(0.9) and s1 == pytest.approx(0.7)
    w = np.array([0.9, 0.6]) / 1.5
    np.testing.assert_allclose(box0, w[0] * boxes[1] + w[1] * boxes[0])
    np.testing.assert_allclose(kp0, np.full((6, 2), w[0] * 1.0))
    np.testing.assert_allclose(box1, boxes[2])
    np.testing.assert_allclose(kp1, kps[2])
    # below the threshold nothing merges
    assert len(weighted_nms(boxes, kps, scores, iou_threshold=0.9)) == 3


def test_detect_faces_letterbox_decoding_and_nms():
    image = np.zeros((100, 200, 3), np.uint8)  # W=200, H=100: square side 200, pad_y 50
    kp = [0.0] * 12
    det = _fake_detector({
        600: ([0, 0, 25.6, 25.6, *kp], 0.9),   # anchor (6.5/8, 1.5/8), box 0.2 wide
        601: ([1.28, 0, 25.6, 25.6, *kp], 0.6),  # same anchor, shifted by 0.01
        516: ([0, 0, 12.8, 12.8, *kp], 0.8),   # anchor (0.5/8, 0.5/8), far away
        700: ([0, 0, 12.8, 12.8, *kp], 0.3),   # below threshold
    })
    faces = detect_faces(image, det)
    x = det.fed["input"]
    assert x.shape == (1, 128, 128, 3) and x.dtype == np.float32
    assert x.min() == pytest.approx(-1.0) and x.max() == pytest.approx(-1.0)  # black image and pad
    assert [round(f.score, 3) for f in faces] == [0.9, 0.8]
    cx = (6.5 / 8 + 0.01 * 0.6 / 1.5) * 200 - 0.5  # anchors 600, 601: cell (x 6, y 1) of 8 x 8
    cy = 1.5 / 8 * 200 - 0.5 - 50
    np.testing.assert_allclose(faces[0].box, [cx - 20, cy - 20, cx + 20, cy + 20], atol=1e-3)
    np.testing.assert_allclose(faces[0].keypoints, np.tile([[6.5 / 8 * 200 - 0.5, cy]], (6, 1)), atol=1e-3)
    assert faces[0].box.dtype == np.float32 and faces[0].keypoints.shape == (6, 2)
    np.testing.assert_allclose(faces[1].box, [2, -48, 22, -28], atol=1e-3)  # anchor 516: (0.5/8, 0.5/8)


def test_letterbox_pads_the_short_side():
    image = np.full((60, 30, 3), 255, np.uint8)  # tall: pad_x = 15 each side
    x, side, pad = D.letterbox_to_detector(image)
    assert side == 60 and tuple(pad) == (15, 0)
    row = x[0, 64, :, 0]
    assert row[0] == pytest.approx(-1) and row[-1] == pytest.approx(-1) and row[64] == pytest.approx(1)
    assert (row > 0).sum() == pytest.approx(64, abs=2)


# -------------------------------------------------------------------- crops
def _detection(centre, angle_deg, eye_dist=40.0, w=100.0, h=120.0) -> Detection:
    a = math.radians(angle_deg)
    u = np.array([math.cos(a), math.sin(a)])
    c = np.asarray(centre, np.float64)
    kps = np.zeros((6, 2))
    kps[0], kps[1] = c - u * eye_dist / 2, c + u * eye_dist / 2
    box = np.array([c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2])
    return Detection(box.astype(np.float32), kps.astype(np.float32), 0.9)


@pytest.mark.parametrize("angle", [0.0, 30.0, -75.0, 170.0])
def test_face_crop_geometry(angle):
    det = _detection((300.0, 200.0), angle)
    crop = face_crop(det, size=192, scale=1.5)
    assert isinstance(crop, FaceCrop) and crop.size == 192 and crop.matrix.shape == (2, 3)
    assert crop.matrix.dtype == np.float64
    assert math.degrees(crop.rotation) == pytest.approx(angle, abs=1e-4)
    assert crop.side == pytest.approx(120 * 1.5) and crop.scale == pytest.approx(192 / 180)
    mid = (192 - 1) / 2
    np.testing.assert_allclose(D._apply_affine(crop.matrix, [[300.0, 200.0]]), [[mid, mid]], atol=1e-9)
    np.testing.assert_allclose(crop.center, [300, 200], atol=1e-9)
    eyes = D._apply_affine(crop.matrix, det.keypoints[:2])
    assert eyes[0, 1] == pytest.approx(eyes[1, 1], abs=1e-4)  # eye line horizontal
    assert eyes[1, 0] - eyes[0, 0] == pytest.approx(40 * 192 / 180, abs=1e-3)  # right eye at crop left
    pts = np.random.default_rng(0).uniform(0, 500, (20, 2))
    back = crop_to_image_points(D._apply_affine(crop.matrix, pts), crop)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_landmarks_to_crop():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(100, 180, 468), rng.uniform(50, 150, 468), rng.normal(0, 5, 468)])
    pts[33, :2], pts[263, :2] = [110, 100], [170, 90]
    crop = landmarks_to_crop(pts, size=192, scale=1.5)
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    np.testing.assert_allclose(crop.center, (lo + hi) / 2, atol=1e-9)
    assert crop.side == pytest.approx(max(hi - lo) * 1.5)
    assert crop.rotation == pytest.approx(math.atan2(-10, 60))
    with pytest.raises(ValueError, match="468"):
        landmarks_to_crop(pts[:100])


def test_warp_crop_pixel_convention_and_downscaling():
    for image_side, side in [(300, 150.0), (2000, 1200.0)]:  # the second takes the area-reduce path
        image = np.zeros((image_side, image_side, 3), np.uint8)
        centre = np.array([image_side * 0.55, image_side * 0.45])
        spot = (centre + [side * 0.2, -side * 0.1]).round().astype(int)
        r = max(1, image_side // 100)
        image[spot[1] - r:spot[1] + r + 1, spot[0] - r:spot[0] + r + 1] = 255
        crop = roi_to_crop(centre, side, math.radians(25), size=192)
        patch = warp_crop(image, crop).astype(np.float64)[..., 0]
        ys, xs = np.mgrid[:192, :192]
        got = np.array([(patch * xs).sum(), (patch * ys).sum()]) / patch.sum()
        want = D._apply_affine(crop.matrix, spot[None].astype(np.float64))[0]
        np.testing.assert_allclose(got, want, atol=0.35)


def test_detect_landmarks_back_projection():
    crop = roi_to_crop((320.0, 240.0), 200.0, math.radians(-20), size=192)
    rng = np.random.default_rng(2)
    crop_pts = np.column_stack([rng.uniform(20, 170, 468), rng.uniform(20, 170, 468), rng.normal(0, 10, 468)])
    model_out = crop_pts.copy()
    model_out[:, :2] += 0.5  # the model's convention: the first pixel covers [0, 1]
    session = FakeSession("input_1", (1, 192, 192, 3), {
        "conv2d_21": model_out.reshape(1, 1, 1, 1404).astype(np.float32),
        "conv2d_31": np.full((1, 1, 1, 1), _logit(0.8), np.float32),
    })
    image = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    landmarks, presence = detect_landmarks(image, crop, session)
    assert landmarks.shape == (468, 3) and landmarks.dtype == np.float32
    assert presence == pytest.approx(0.8, abs=1e-6)
    x = session.fed["input_1"]
    assert x.shape == (1, 192, 192, 3) and x.dtype == np.float32 and 0 <= x.min() and x.max() <= 1
    np.testing.assert_allclose(x[0] * 255, warp_crop(image, crop), atol=1e-3)
    np.testing.assert_allclose(D._apply_affine(crop.matrix, landmarks[:, :2]), crop_pts[:, :2], atol=1e-3)
    np.testing.assert_allclose(landmarks[:, 2], crop_pts[:, 2] * 200 / 192, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="crop size"):
        detect_landmarks(image, roi_to_crop((320.0, 240.0), 200.0, 0.0, size=128), session)


def test_user_errors():
    det = _fake_detector({})
    with pytest.raises(ValueError, match="uint8"):
        detect_faces(np.zeros((10, 10, 3), np.float32), det)
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        detect_faces(np.zeros((10, 10), np.uint8), det)
    wrong = FakeSession("input", (1, 128, 128, 3), {"other": np.zeros(1)})
    with pytest.raises(ValueError, match="regressors"):
        detect_faces(np.zeros((10, 10, 3), np.uint8), wrong)
    with pytest.raises(ValueError, match="border"):
        warp_crop(np.zeros((10, 10, 3), np.uint8), roi_to_crop((5, 5), 5.0, 0.0), border="wrap")
    with pytest.raises(ValueError, match="side"):
        roi_to_crop((5, 5), 0.0, 0.0)


def test_no_detection_raises_no_face_error():
    det = _fake_detector({})
    lm = FakeSession("input_1", (1, 192, 192, 3), {})
    with pytest.raises(NoFaceError, match="no face found in holiday.jpg"):
        find_faces(np.zeros((50, 80, 3), np.uint8), det, lm, image_name="holiday.jpg")
    assert issubclass(NoFaceError, ValueError)


# ------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    folder = find_mediapipe_dir()
    if folder is None:
        pytest.skip("MediaPipe models not found (shared/data/mediapipe or FV_MEDIAPIPE_DIR)")
    convert = pytest.importorskip("fv_export.tflite_to_onnx", reason="fv_export needs onnx/tflite").convert_tflite
    import onnxruntime as ort

    out = tmp_path_factory.mktemp("mediapipe_onnx")
    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    made = []
    for name in (DETECTOR, LANDMARKS):
        result = convert(folder / name, out / name.replace(".tflite", ".onnx"),
                         graph_name=name.removesuffix(".tflite"), metadata={})
        made.append(ort.InferenceSession(str(result.onnx_path), options, providers=["CPUExecutionProvider"]))
    return tuple(made)




def _scene(faces, width=640, height=480):
    """Paste synthetic faces ``(centre x, centre y, size, angle in degrees, counter-clockwise on
    screen)`` into a grey image. Returns the RGB image and, per face, a dict of image-pixel
    points: ``centre``, ``eyes [2, 2]`` (subject right, left), ``outer [2, 2]`` outer eye
    corners, ``corners [4, 2]`` of the pasted square."""
    image = np.full((height, width, 3), (90, 110, 130), np.uint8)
    truth = []
    for cx, cy, size, angle in faces:
        face = synthetic_face_drawing(size)
        k = size / 256.0
        local = {
            "centre": [[size / 2 - 0.5, size / 2 - 0.5]],
            "eyes": [[100 * k, 115 * k], [156 * k, 115 * k]],
            "outer": [[87 * k, 115 * k], [169 * k, 115 * k]],
            "corners": [[0, 0], [size, 0], [size, size], [0, size]],
        }
        m = cv2.getRotationMatrix2D((size / 2 - 0.5, size / 2 - 0.5), angle, 1.0)
        m[:, 2] += [cx - size / 2 + 0.5, cy - size / 2 + 0.5]  # face centre -> (cx, cy)
        cv2.warpAffine(face, m, (width, height), dst=image, borderMode=cv2.BORDER_TRANSPARENT)
        truth.append({key: np.asarray(v, np.float64) @ m[:, :2].T + m[:, 2] for key, v in local.items()})
    return image, truth


def _inside(points, polygon) -> np.ndarray:
    poly = polygon.astype(np.float32).reshape(-1, 1, 2)
    return np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in points])


def test_rotated_synthetic_face_end_to_end(sessions):
    detector, landmarker = sessions
    image, (truth,) = _scene([(360, 250, 220, 20.0)])
    eye_dist = float(np.linalg.norm(truth["eyes"][1] - truth["eyes"][0]))
    tol = 0.25 * eye_dist

    (det,) = detect_faces(image, detector)
    assert det.score > 0.7
    x0, y0, x1, y1 = det.box
    cx, cy = truth["centre"][0]
    assert x0 < cx < x1 and y0 < cy < y1
    assert 0.5 * 220 < x1 - x0 < 1.2 * 220
    # keypoint order: 0 = subject's right eye (image left), 1 = left eye
    np.testing.assert_allclose(det.keypoints[:2], truth["eyes"], atol=tol)
    assert det.keypoints[0, 0] < det.keypoints[1, 0]

    crop = face_crop(det)
    # the detector's eye keypoints are coarse (a few degrees); the refined crop below is tighter
    assert math.degrees(crop.rotation) == pytest.approx(-20.0, abs=7.0)  # eye line rises on screen

    (face,) = find_faces(image, detector, landmarker)  # its speed: benchmarks/fit_speed.py
    assert face.presence > 0.9 and face.detection.score == pytest.approx(det.score)
    lm = face.landmarks
    assert lm.shape == (468, 3) and lm.dtype == np.float32 and np.isfinite(lm).all()
    assert _inside(lm[:, :2], truth["corners"]).all()
    # 33 / 263: the subject's right / left outer eye corners (observed error ~2 px)
    np.testing.assert_allclose(lm[[33, 263], :2], truth["outer"], atol=0.15 * eye_dist)
    assert lm[33, 0] < lm[263, 0]
    assert math.degrees(face.crop.rotation) == pytest.approx(-20.0, abs=3.0)
    # z is in image pixels: a face-sized depth range, not 192-crop units
    assert 0.1 * eye_dist < float(np.ptp(lm[:, 2])) < 3 * eye_dist


def test_two_faces(sessions):
    detector, landmarker = sessions
    image, truth = _scene([(160, 240, 200, 0.0), (480, 240, 160, -10.0)])
    faces = find_faces(image, detector, landmarker, all_faces=True)
    assert len(faces) == 2
    assert faces[0].detection.score >= faces[1].detection.score
    by_x = sorted(faces, key=lambda f: f.detection.box[0])
    for face, t in zip(by_x, truth):
        np.testing.assert_allclose(face.landmarks[[33, 263], :2], t["outer"], atol=12.0)
    best = find_faces(image, detector, landmarker)
    assert len(best) == 1 and best[0].detection.score == pytest.approx(faces[0].detection.score)


@pytest.mark.parametrize("kind", ["noise", "flat"])
def test_no_face_raises(sessions, kind):
    detector, landmarker = sessions
    if kind == "noise":
        image = np.random.default_rng(5).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    else:
        image = np.full((480, 640, 3), 128, np.uint8)
    assert detect_faces(image, detector) == []
    with pytest.raises(NoFaceError, match=f"no face found in {kind}.png"):
        find_faces(image, detector, landmarker, image_name=f"{kind}.png")
