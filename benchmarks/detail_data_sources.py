"""The detail data's two sources against each other: registration-sourced targets against the
synthesis's ground truth of the same people.

    python benchmarks/detail_data_sources.py --registration DATA_REG --synthesis DATA_SYN [--bundle DIR]

Both folders from ``fv-train detail-data`` at the same resolution, of the same detailed set's people
(``--source registration`` of its registrations, and the default source with the same seed and
scan settings). For each person both hold, over the texels the registration-sourced target marks
observed, per expression: the target's distance to the true detailed surface (the synthesis's
geometry map as its UV-grid mesh) after the best rigid motion (the data's frame is the base fit's,
the truth's the prior's), the condition's (base fit with its expression) distance to the target
in the data's own frame, and the mean texture difference of the neutral. Not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fv_runtime.bundle import load_bundle
from fv_runtime.uv_maps import bundle_layout
from fv_training.evaluation.face_metric import umeyama
from fv_training.evaluation.surface_query import SurfaceQuery


def aligned_surface_mm(points: np.ndarray, surface: np.ndarray, triangles: np.ndarray, rounds: int = 4) -> np.ndarray:
    """``[k]`` mm: ``points [k, 3]`` to the mesh after rigid ICP onto it (closest points)."""
    query = SurfaceQuery(triangles, len(surface))
    x = points
    for _ in range(rounds):
        _, tri, bary = query.query(x, surface)
        _, r, t = umeyama(x, np.einsum("kc,kcd->kd", bary, surface[triangles[tri]]), with_scale=False)
        x = x @ r.T + t
    return 10 * query.query(x, surface)[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--registration", type=Path, required=True)
    p.add_argument("--synthesis", type=Path, required=True)
    p.add_argument("--bundle", type=Path, default=None, help="the bundle both were built with (default: embedded)")
    args = p.parse_args()
    res = json.loads((args.registration / "manifest.json").read_text())["config"]["resolution"]
    if json.loads((args.synthesis / "manifest.json").read_text())["config"]["resolution"] != res:
        sys.exit("the two folders have different resolutions")
    layout = bundle_layout(load_bundle(args.bundle), res)
    mean = np.load(args.registration / "mean_geometry.npy").astype(np.float64)

    def texels(a):
        return layout.from_map(np.moveaxis(a.astype(np.float64), 0, -1))

    print("| person | expression | target to truth mm (mean / median) | condition to target mm | texture diff /255 |")
    print("|---|---:|---:|---:|---:|")
    for path in sorted((args.registration / "identities").glob("*.npz")):
        other = args.synthesis / "identities" / path.name
        if not other.is_file():
            continue
        with np.load(path) as r, np.load(other) as s:
            for e in range(r["geometry"].shape[0]):
                seen = texels(r["observed"][e][None])[:, 0] > 0
                target = texels(r["geometry"][e] + mean)[seen]
                truth = texels(s["geometry"][e] + mean)
                cond = texels(r["base_geometry"] + r["exp_offset"][e] + mean)[seen]
                d_t = aligned_surface_mm(target, truth, layout.triangles)
                d_c = 10 * SurfaceQuery(layout.triangles, len(truth)).query(cond, texels(r["geometry"][e] + mean))[0]
                tex = (f"{255 * np.abs(texels(r['texture'])[seen] - texels(s['texture'])[seen]).mean():.2f}"
                       if e == 0 else "")
                print(f"| {path.stem} | {e} | {d_t.mean():.3f} / {np.median(d_t):.3f} | {d_c.mean():.3f} | {tex} |",
                      flush=True)


if __name__ == "__main__":
    main()
