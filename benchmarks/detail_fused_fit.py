"""Does the lagged fused step fit phases 2-3 as well as the chain? One photo fitted with each.

    python benchmarks/detail_fused_fit.py [IMAGE] [--bundle DIR] [--raster-every 1,2,4]

The runtime fits the photo (default: examples/face.jpg) with the chained phases 2-3
(``FitConfig(fused_detail_steps=False)``: each step rasterizes its own mesh) and with the fused
step graphs (contract 1.5), whose steps render over the pixel-triangle pairs of the mesh of the
step before (rasterized inline), of the step before that (in the raster thread, the default:
``detail_raster_thread``), or of every k-th step (``detail_raster_every``, in the thread). Phase 1 is the same for all. For
each way and phase: the loss of its result evaluated afresh as the chain evaluates a step (its
maps rasterized, every covered pixel up to ``max_pixels``, the same pixel draw for all ways: a
lagged step's own loss was computed over stale pixels, so the stage's best loss is not
comparable), the noise term included; the best loss the stage logged; seconds; and the
difference of the result from the chain's: the detailed mesh (mm, mean and max over the texels)
and the texture (mean absolute, in 1/255). Both start from the same random latents. Not a test.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fv_runtime.bundle import load_bundle
from fv_runtime.detail_fit import DetailFitter
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import read_image

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "face.jpg"


def fit_with(bundle, config: FitConfig, image, face) -> tuple[object, dict]:
    """The fit and what phase 2-3 were given (phase 1's parameters and crop), recorded."""
    captured, fit = {}, DetailFitter.fit

    def record(self, params, context, *args, **kwargs):
        captured.update(fitter=self, params=params, context=context)
        return fit(self, params, context, *args, **kwargs)

    DetailFitter.fit = record
    try:
        result = Fitter(bundle, config).fit_face(image, face)
    finally:
        DetailFitter.fit = fit
    return result, captured


def fresh_losses(captured: dict, result) -> dict[str, float]:
    """Each phase's result's loss as a chained step evaluates it (fixed pixel draw)."""
    df, params = captured["fitter"], captured["params"]
    context = {**captured["context"], "pose": np.asarray(params["pose"], np.float32),
               "light": np.asarray(params["light"], np.float32)}
    detail = result.detail
    albedo = df._albedo(detail.detail_maps)
    out = {}
    for name, positions, kind in (("fit_detail", detail.detailed_positions, "detail"), ("fit_exp", detail.positions, "exp")):
        if kind not in detail.latents:
            continue
        loss, _, _ = df._render_step(positions, albedo, context, np.random.default_rng(0))
        out[name] = loss + df._noise_term(detail.latents[kind])[0]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("image", nargs="?", default=str(EXAMPLE))
    p.add_argument("--bundle", default=None)
    p.add_argument("--raster-every", default="1,2,4", help="the fused ways' detail_raster_every values")
    p.add_argument("--seeds", default="0", help="FitConfig seeds (pixel draws and starting latents), comma separated")
    args = p.parse_args()
    bundle = load_bundle(args.bundle)
    image = read_image(args.image)
    face = Fitter(bundle).find_faces(image)[0]
    seeds = [int(v) for v in args.seeds.split(",")]
    ways = {"chain (this step's pixels)": {},
            "fused, pixels of the step before (inline)": {"detail_raster_thread": False}}
    for k in (int(v) for v in args.raster_every.split(",")):
        ways[f"fused, rasterized every {k} steps (thread)" if k > 1 else
             "fused, pixels of the step before the last (thread, the default)"] = {"detail_raster_every": k}
    rows = {name: [] for name in ways}
    for seed in seeds:
        chain = None
        for name, settings in ways.items():
            config = FitConfig(seed=seed, fused_detail_steps=bool(settings), **settings)
            result, captured = fit_with(bundle, config, image, face)
            fresh = fresh_losses(captured, result)
            stages = {s.name: s for s in result.stages}
            d = result.detail
            chain = d if chain is None else chain
            mesh = np.linalg.norm(d.positions - chain.positions, axis=1) * 10.0  # cm -> mm
            tex = np.abs(d.detail_maps[:, 3:6] - chain.detail_maps[:, 3:6]).sum() / (3 * len(d.positions)) * 0.5 * 255
            rows[name].append([fresh["fit_detail"], fresh["fit_exp"], stages["fit_detail"].loss_end,
                               stages["fit_exp"].loss_end, stages["fit_detail"].seconds, stages["fit_exp"].seconds,
                               mesh.mean(), mesh.max(), tex])
    print(f"image {args.image}; bundle {bundle.root}; default FitConfig but for the ways below; seeds {seeds} "
          f"(means over them)")
    print("\n| way | phase 2 loss (fresh) | phase 3 loss (fresh) | phase 2 best logged | phase 3 best logged | "
          "phase 2 s | phase 3 s | final mesh vs chain mm (mean / max) | texture vs chain /255 |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        m = np.mean(r, axis=0)
        print(f"| {name} | {m[0]:.5f} | {m[1]:.5f} | {m[2]:.5f} | {m[3]:.5f} | {m[4]:.2f} | {m[5]:.2f} | "
              f"{m[6]:.4f} / {m[7]:.3f} | {m[8]:.3f} |")
    if len(seeds) > 1:
        print("\nper seed, fresh phase 2 / phase 3 loss:")
        for name, r in rows.items():
            print(f"  {name}: " + ", ".join(f"{x[0]:.4f} / {x[1]:.4f}" for x in r))

if __name__ == "__main__":
    main()
