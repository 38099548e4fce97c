"""Draw ``docs/gallery.png``: base fits of the real photos in ``examples/photos`` (public domain
and CC0, see its LICENSE.md), one row each: the photo, the fitted mesh over it, the texture under
the fitted light, and the fitted shape seen from its side, with the fit's quality warnings.

    python scripts/make_gallery.py [--photos examples/photos] [-o docs/gallery.png] [--bundle DIR]

Needs only the runtime (the default bundle unless ``--bundle``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

from fv_runtime import FitConfig, Fitter, read_image  # noqa: E402
from fv_runtime.fit_outputs import make_preview, unwrap_texture  # noqa: E402
from fv_runtime.image_io import IMAGE_SUFFIXES  # noqa: E402
from fv_runtime.quality import assess_quality  # noqa: E402
from make_detail_pictures import PANEL, label, save, shaded  # noqa: E402


def gallery_row(fitter: Fitter, path: Path) -> np.ndarray:
    """``[PANEL, 4 * PANEL, 3] uint8``: photo, mesh over it, textured, side view of one photo's fit."""
    image = read_image(path)
    (r,) = fitter.fit_image(image)
    m = fitter.model
    texture, visibility = unwrap_texture(r, image.rgb, m.triangles, m.uv, m.tri_uv, 512)
    preview = make_preview(r, image.rgb, m.triangles, m.uv, m.tri_uv, texture, panel=PANEL, visibility=visibility)
    photo, _, overlay, textured = np.split(preview[:PANEL], 4, axis=1)
    side = label(shaded(np.asarray(r.vertices), m.triangles, yaw=np.radians(-60) * np.sign(r.params["pose"][1] or 1), zoom=0.7),
                 "fitted shape, side")
    q = assess_quality(r, image.rgb)
    note = f"{path.name}: yaw {q['yaw_deg']:.0f}, {q['face_px']} px" + ("; warned" if q["warnings"] else "")
    photo = photo.copy()
    cv2.putText(photo, note, (6, PANEL - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    for w in q["warnings"]:
        print(f"{path.name}: {w}")
    return np.concatenate([photo, overlay, textured, side], axis=1)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--photos", type=Path, default=REPO / "examples/photos")
    p.add_argument("-o", "--out", type=Path, default=REPO / "docs/gallery.png")
    p.add_argument("--bundle", type=Path, default=None)
    args = p.parse_args()
    photos = sorted(f for f in args.photos.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not photos:
        print(f"no photos in {args.photos}", file=sys.stderr)
        return 1
    fitter = Fitter(bundle=args.bundle, config=FitConfig.from_options(stages="base"))
    save(args.out, np.concatenate([gallery_row(fitter, f) for f in photos], axis=0))
    return 0


if __name__ == "__main__":
    sys.exit(main())
