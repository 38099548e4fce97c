"""Draw the detail model's pictures for docs/: random details over one base face, a detail-transfer
grid (3 bases x 3 details), and the preview (base / detailed / refined) of fits of the example
photo and of two held-out detailed renders.

    python scripts/make_detail_pictures.py [--bundle DIR] [--data build/detail_data] [--out docs]

Needs a bundle with a detail model (the default when it ships one) and, for the held-out renders,
a detail data folder and the ICT prior (benchmarks/detail_eval.py draws them the same way).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from fv_runtime import FaceModel, FitConfig, Fitter, detailed_face, read_image, write_fit_outputs  # noqa: E402
from fv_runtime.bundle import load_bundle  # noqa: E402
from fv_runtime.camera import euler_to_matrix, model_to_screen  # noqa: E402
from fv_runtime.detail_model import DetailModel  # noqa: E402
from fv_runtime.render import render_colours, vertex_normals  # noqa: E402

PANEL = 256


def shaded(positions: np.ndarray, triangles: np.ndarray, yaw: float = 0.25, zoom: float = 1.0) -> np.ndarray:
    """``[PANEL, PANEL, 3]`` grey shading of a mesh (model frame) from the front, turned by ``yaw``."""
    pose = np.zeros(6)
    pose[1] = yaw
    pose[3:] = -(euler_to_matrix(pose[:3]) @ positions.mean(0)) + [0, 0, -60.0]
    cam = np.array([PANEL * 3.0 * zoom, PANEL / 2, PANEL / 2])
    n = (vertex_normals(positions, triangles) @ euler_to_matrix(pose[:3]).T).astype(np.float32)
    img = render_colours(model_to_screen(positions, pose, cam), triangles, PANEL, PANEL, normals=n,
                         light_dir=(0.7, 0.5, 0.6))
    out = np.full((PANEL, PANEL, 3), 255, np.uint8)
    on = img[..., 3] > 0
    out[on] = img[on, :3]
    return out


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
    return img


def save(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {path} ({path.stat().st_size // 1024} KB)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=Path, default=None)
    p.add_argument("--data", type=Path, default=REPO / "build" / "detail_data")
    p.add_argument("--out", type=Path, default=REPO / "docs")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    bundle = load_bundle(args.bundle)
    model, details = FaceModel(bundle), DetailModel(bundle)
    tris = details.layout.triangles
    rng = np.random.default_rng(args.seed)

    # random details over one base face: the base, then 5 detail codes (whole face and close-up)
    coeffs = model.random_coefficients(np.random.default_rng([args.seed, 1]), 0.7)
    coeffs["exp"][:] = 0
    base = model.evaluate(**coeffs)
    grid = details.layout.sample(base.vertices)  # the base on the same UV-grid mesh: only the details differ
    top = [label(shaded(grid, tris), "base")]
    bottom = [label(shaded(grid, tris, zoom=2.0), "base, close-up")]
    for k in range(5):
        latents = {kind: details.random_latent(kind, rng) for kind in details.kinds}
        face = detailed_face(model, details, coeffs["shape"], coeffs["exp"], coeffs["tex"], latents)
        top.append(label(shaded(face.positions, tris), f"detail {k + 1}"))
        bottom.append(shaded(face.positions, tris, zoom=2.0))
    save(args.out / "detail_random.png", np.concatenate([np.concatenate(top, 1), np.concatenate(bottom, 1)], 0))

    # transfer grid: rows are bases, columns detail codes
    bases = []
    for i in range(3):
        c = model.random_coefficients(np.random.default_rng([args.seed, 10 + i]), 0.9)
        c["exp"] *= 0.5
        bases.append(c)
    codes = [{kind: details.random_latent(kind, rng) for kind in details.kinds} for _ in range(3)]
    rows = [np.concatenate([np.full((28, PANEL, 3), 255, np.uint8)] +
                           [label(np.full((28, PANEL, 3), 255, np.uint8), f"detail code {j + 1}") for j in range(3)], 1)]
    for i, c in enumerate(bases):
        row = [label(shaded(details.layout.sample(model.evaluate(**c).vertices), tris), f"base {i + 1}")]
        for code in codes:
            row.append(shaded(detailed_face(model, details, c["shape"], c["exp"], c["tex"], code).positions, tris))
        rows.append(np.concatenate(row, 1))
    save(args.out / "detail_transfer.png", np.concatenate(rows, 0))

    # previews of fits: the example photo and two held-out detailed renders
    fitter = Fitter(bundle, FitConfig())
    images = [("example", read_image(REPO / "examples" / "face.jpg"))]
    if args.data.is_dir():
        import json

        from detail_eval import DEFAULT_ICT, held_out_face, test_identities
        from fv_runtime.uv_maps import bundle_layout
        from fv_training.detail.data import MANIFEST, DetailDataConfig
        from fv_training.models.ict_prior import load_face_prior

        cfg = DetailDataConfig(**json.loads((args.data / MANIFEST).read_text())["config"])
        prior = load_face_prior(DEFAULT_ICT)
        layout = bundle_layout(bundle, cfg.resolution)
        mean_geometry = np.load(args.data / "mean_geometry.npy").astype(np.float64)
        for name, index in test_identities(cfg, 2):
            face = held_out_face(prior, cfg, args.data, layout, mean_geometry, name, index, 4, 3000)
            images.append((name, face["image"]))
    with tempfile.TemporaryDirectory() as tmp:
        for name, image in images:
            result = fitter.fit_image(image)[0]
            folder = write_fit_outputs(Path(tmp) / name, result, image.rgb, fitter.model)
            preview = cv2.cvtColor(cv2.imread(str(folder / "preview.png")), cv2.COLOR_BGR2RGB)
            small = cv2.resize(preview, (preview.shape[1] // 2, preview.shape[0] // 2), interpolation=cv2.INTER_AREA)
            save(args.out / f"detail_fit_{name}.png", small)
    return 0


if __name__ == "__main__":
    sys.exit(main())
