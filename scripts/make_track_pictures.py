"""Draw docs/track_frames.png and docs/track_arkit.png from a track of ``examples/track.mp4``.

    python scripts/make_track_pictures.py [--video examples/track.mp4] [--docs docs]

Runs :class:`fv_runtime.track.Tracker` (the defaults of ``fv-runtime track``) on the example
video, then draws:

- ``track_frames.png``: six frames of ``overlay.mp4`` (the fitted mesh over the video), two rows
  of three, each labelled with its frame number and fitted yaw;
- ``track_arkit.png``: a plot of six ARKit weights over time, the fitted ones (``params.jsonl``)
  as solid lines and the weights that made the frames (the example is synthetic:
  ``scripts/make_example_video.py`` renders it again from its seed) as dashed lines of the same
  colour. Drawn with OpenCV (matplotlib is not a dependency).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.arkit import readout_of
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.video_io import open_frames
sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling script, however it is run
from make_example_video import example_video  # noqa: E402

log = logging.getLogger("make_track_pictures")
ROOT = Path(__file__).resolve().parents[1]
#: the plotted weights and their colours (BGR)
CURVES = (("jawOpen", (200, 90, 30)), ("mouthSmileLeft", (40, 160, 40)), ("eyeBlinkLeft", (30, 30, 210)),
          ("mouthFunnel", (170, 60, 170)), ("mouthPucker", (0, 150, 220)), ("browInnerUp", (120, 120, 120)))
STRIP_FRAMES, STRIP_SCALE = (0, 15, 30, 45, 60, 75), 0.75
FONT = cv2.FONT_HERSHEY_SIMPLEX


def frame_strip(overlay: list[np.ndarray], records: list[dict]) -> np.ndarray:
    """``[2 h, 3 w, 3] uint8`` BGR: :data:`STRIP_FRAMES` of the overlay, labelled."""
    tiles = []
    for i in STRIP_FRAMES:
        tile = cv2.resize(overlay[i], None, fx=STRIP_SCALE, fy=STRIP_SCALE, interpolation=cv2.INTER_AREA)
        tile = np.ascontiguousarray(tile[..., ::-1])
        r = records[i]
        label = f"frame {i}" + (f", yaw {r['euler_deg'][1]:+.0f} deg" if r["face"] else ", no face")
        cv2.putText(tile, label, (8, 20), FONT, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, label, (8, 20), FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    rows = [np.concatenate(tiles[k:k + 3], axis=1) for k in (0, 3)]
    return np.concatenate(rows, axis=0)


def _dashed(img, points, colour, dash: int = 6) -> None:
    for k in range(0, len(points) - 1, 2 * dash // 3 or 1):
        seg = points[k:k + max(dash // 2, 2)]
        cv2.polylines(img, [seg], False, colour, 1, cv2.LINE_AA)


def weight_plot(t: np.ndarray, fitted: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                width: int = 900, height: int = 380) -> np.ndarray:
    """``[height, width, 3] uint8`` BGR: each curve of :data:`CURVES` over ``t`` (s), fitted solid,
    truth dashed, with axes, ticks and a legend."""
    img = np.full((height, width, 3), 255, np.uint8)
    x0, x1, y0, y1 = 60, width - 190, 20, height - 50  # plot area: left, right, top, bottom
    span = max(float(t[-1] - t[0]), 1e-9)

    def xy(ts, w):
        x = x0 + (ts - t[0]) / span * (x1 - x0)
        y = y1 - np.clip(w, 0, 1) * (y1 - y0)
        return np.round(np.stack([x, y], 1)).astype(np.int32)

    for v in np.linspace(0, 1, 6):
        y = int(round(y1 - v * (y1 - y0)))
        cv2.line(img, (x0, y), (x1, y), (230, 230, 230), 1)
        cv2.putText(img, f"{v:.1f}", (x0 - 38, y + 4), FONT, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    for s in np.arange(np.ceil(t[0] * 2) / 2, t[-1] + 1e-9, 0.5):
        x = int(round(x0 + (s - t[0]) / span * (x1 - x0)))
        cv2.line(img, (x, y1), (x, y1 + 5), (60, 60, 60), 1)
        cv2.putText(img, f"{s:g}", (x - 8, y1 + 20), FONT, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), 1)
    cv2.putText(img, "time (s)", ((x0 + x1) // 2 - 30, height - 10), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "ARKit weight", (6, 14), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (name, colour) in enumerate(CURVES):
        _dashed(img, xy(t, truth[name]), colour)
        cv2.polylines(img, [xy(t, fitted[name])], False, colour, 2, cv2.LINE_AA)
        ly = y0 + 14 + 22 * k
        cv2.line(img, (x1 + 12, ly - 4), (x1 + 40, ly - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(img, name, (x1 + 46, ly), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ly = y0 + 14 + 22 * len(CURVES) + 10
    cv2.putText(img, "solid: fitted", (x1 + 12, ly), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "dashed: truth", (x1 + 12, ly + 18), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--video", type=Path, default=ROOT / "examples" / "track.mp4")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "track"
        Tracker(fitter, TrackConfig()).run(open_frames(args.video), out)
        records = [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]
        overlay = [rgb for _, rgb in open_frames(out / "overlay.mp4")]
    truth_video = example_video(fitter.model)
    names = readout_of(fitter.bundle).names
    t = np.array([r["time"] for r in records])
    fitted = {n: np.array([r["arkit"][n] if r["face"] else np.nan for r in records]) for n, _ in CURVES}
    truth = {n: truth_video.weights[:, names.index(n)] for n, _ in CURVES}
    args.docs.mkdir(parents=True, exist_ok=True)
    for name, img in (("track_frames.png", frame_strip(overlay, records)), ("track_arkit.png", weight_plot(t, fitted, truth))):
        if not cv2.imwrite(str(args.docs / name), img):
            raise OSError(f"cannot write {args.docs / name}")
        log.info("wrote %s", args.docs / name)
    err = np.mean([np.nanmean(np.abs(fitted[n] - truth[n])) for n, _ in CURVES])
    log.info("mean absolute error of the plotted weights: %.3f", err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
