"""Draw docs/eyes_example.png: the fitted eyes on the example photo (docs/eyes.md).

    python scripts/make_eye_pictures.py [IMAGE] [--bundle DIR] [--out docs/eyes_example.png]

Fits the photo as ``fv-runtime fit --stages base`` does (the gaze is fitted with the base model:
the iris step, then the photometric refinement) and draws a band across both eyes, three rows of
the same crop: the photo; the photo with the iris model's points (its 5 iris points red, its 16
eyelid points green) and the fitted irises' centres projected (blue crosses); the fit's preview
render (texture times the SH light, the eyeballs at the fitted gaze where they are nearer than
the face). Each row is labelled with the fitted angles. Needs a bundle with eyes and the iris
model (the default).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

from fv_runtime import FitConfig, Fitter, read_image  # noqa: E402
from fv_runtime.eye_outputs import eye_meshes  # noqa: E402
from fv_runtime.fit_outputs import make_preview, preview_box, unwrap_texture  # noqa: E402
from fv_runtime.iris import CONTOUR_LANDMARKS  # noqa: E402

PANEL = 768  # the preview's panel side: the eye band is cut from it
WIDTH = 1024  # the band's width in the picture
EYELID_POINTS = len(CONTOUR_LANDMARKS[0])  # the eye contour, the first of the iris model's 71 points (then the brow)


def eye_band(points: np.ndarray, box: tuple[int, int, int]) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` panel pixels of a 3:1 band around ``points [n, 2]`` (image pixels),
    with ``box`` the preview's square crop ``(x0, y0, side)``."""
    bx, by, side = box
    p = (np.asarray(points, np.float64) - [bx, by]) * (PANEL / side)
    cx, cy = p.mean(0)
    half_w = 0.75 * (p[:, 0].max() - p[:, 0].min())
    half_h = half_w / 3.0
    x0, y0 = int(max(cx - half_w, 0)), int(max(cy - half_h, 0))
    return x0, y0, int(min(cx + half_w, PANEL)), int(min(cy + half_h, PANEL))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("image", nargs="?", default=str(REPO / "examples" / "face.jpg"))
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--out", default=str(REPO / "docs" / "eyes_example.png"))
    args = ap.parse_args()
    fitter = Fitter(args.bundle, FitConfig(stages="base"))
    image = read_image(args.image)
    result = fitter.fit_image(image)[0]
    gaze = getattr(result, "gaze", None)
    if gaze is None:
        print("the fit has no gaze: the bundle needs eyes and the iris model", file=sys.stderr)
        return 1
    model = fitter.model
    texture, visibility = unwrap_texture(result, image.rgb, model.triangles, model.uv, model.tri_uv, size=512,
                                         impl=fitter.config.impl)
    preview = make_preview(result, image.rgb, model.triangles, model.uv, model.tri_uv, texture, panel=PANEL,
                           impl=fitter.config.impl, visibility=visibility, eyes=eye_meshes(fitter.bundle, result))
    width, height = (int(s) for s in result.image_size)
    box = preview_box(np.asarray(result.landmarks_target, np.float64), width, height)
    contours = [np.asarray(e.contour[:EYELID_POINTS, :2], np.float64) for e in gaze.eyes]
    x0, y0, x1, y1 = eye_band(np.concatenate(contours), box)
    scale = PANEL / box[2]

    def to_panel(p):
        return (np.asarray(p, np.float64)[..., :2] - box[:2]) * scale

    photo = preview[:, :PANEL].copy()
    marked = photo.copy()
    for e, eye in enumerate(gaze.eyes):
        for q in to_panel(eye.contour[:EYELID_POINTS]):
            cv2.circle(marked, (int(round(q[0])), int(round(q[1]))), 2, (0, 220, 0), -1, cv2.LINE_AA)
        for q in to_panel(eye.iris):
            cv2.circle(marked, (int(round(q[0])), int(round(q[1]))), 3, (255, 0, 0), -1, cv2.LINE_AA)
        c = to_panel(gaze.iris_fitted[e] - 0.5)  # continuous pixels -> OpenCV indices
        cv2.drawMarker(marked, (int(round(c[0])), int(round(c[1]))), (40, 90, 255), cv2.MARKER_CROSS, 14, 2)
    render = preview[:, 3 * PANEL:4 * PANEL]
    rows = []
    angles = gaze.angles
    labels = ("photo", "iris model: iris (red), eyelids (green); fitted iris centres (blue)",
              f"fit: yaw/pitch of the subject's left eye (on the right) {angles[0, 0]:+.1f}/{angles[0, 1]:+.1f}, "
              f"right {angles[1, 0]:+.1f}/{angles[1, 1]:+.1f} deg")
    for img, text in zip((photo, marked, render), labels):
        band = img[y0:y1, x0:x1]
        band = cv2.resize(band, (WIDTH, int(round(WIDTH * band.shape[0] / band.shape[1]))),
                          interpolation=cv2.INTER_LINEAR)
        band = np.ascontiguousarray(band)
        (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)
        band[:h + base + 8, :w + 8] //= 3
        cv2.putText(band, text, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(band)
    out = np.concatenate(rows, axis=0)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        print(f"cannot write {args.out}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({out.shape[1]} x {out.shape[0]}); gaze {np.round(angles, 2).tolist()} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
