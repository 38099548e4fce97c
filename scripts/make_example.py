"""Render the example photo the quickstart fits: ``examples/face.jpg``.

A held-out synthetic face from the ICT prior (``fv_training.synth.synthetic_faces``: ICT identity and
expression, procedural albedo, SH light, procedural background), our own rendering, so the
repository can ship it under its MIT licence. Needs the training extras and ../shared/data.

    python scripts/make_example.py [--seed 3] [--prior ../shared/data/ict-facekit-light]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from fv_training.models.ict_prior import load_face_prior
from fv_training.synth.synthetic_faces import make_test_face

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--prior", type=Path, default=REPO.parent / "shared/data/ict-facekit-light")
    p.add_argument("-o", "--out", type=Path, default=REPO / "examples/face.jpg")
    args = p.parse_args()
    face = make_test_face(load_face_prior(args.prior), np.random.default_rng(args.seed), size=640)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".jpg", face.image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise SystemExit("JPEG encoding failed")
    args.out.write_bytes(data.tobytes())
    print(f"wrote {args.out} ({len(data)} bytes; yaw {np.degrees(face.pose[1]):+.1f} deg)")


if __name__ == "__main__":
    main()
