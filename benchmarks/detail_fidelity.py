"""Fidelity of G_detail apart from fitting: how close its best output comes to held-out detailed
faces, and whether the detail it makes has the right size.

    python benchmarks/detail_fidelity.py --data build/detail_data [--bundle DIR] [--n 8]
                                         [--steps 300] [--samples 4] [--seed 0]

For each test identity's neutral pair of a detail data folder (condition: the base fit's maps;
target: the true detailed maps):

- errors against the target over the UV mask (geometry in mm, texture in sRGB levels of 255): of
  the base maps themselves, of G_detail with random z and noise (mean over ``--samples``), and of
  G_detail with its best z and noise (Adam on the masked squared error of all six channels,
  ``--steps`` steps, lr 0.03);
- the radially averaged power spectrum of the detail height ``h = (S - S_base) . n_base`` (the
  geometry's offset from the base along the base's normals, mm) over the face's bounding box,
  Hann-windowed, in period bands (mm, from the UV map's mean scale), for the truth, the best fit
  and the random samples: does the generator make detail of the right size, or blur it?

Not a test; needs torch (the bundle's generator rebuilt as a module).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np
import torch
from fv_export.detail_bundle import generator_from_bundle
from fv_export.uv_ops import normal_map
from fv_runtime.bundle import load_bundle
from fv_runtime.detail_model import DetailModel
from fv_training.detail.dataset import GEOMETRY_SCALE, DetailDataset

BANDS_MM = ((20.0, np.inf), (10.0, 20.0), (5.0, 10.0), (2.0, 5.0), (0.0, 2.0))


def masked_abs(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    return float(((a - b).abs() * mask).sum() / (mask.sum() * a.shape[1]))


def height_map(maps: torch.Tensor, base: torch.Tensor, data: DetailDataset) -> np.ndarray:
    """``[R, R]`` mm: the geometry offset of ``maps`` from ``base`` along the base's normals."""
    n = normal_map(data.absolute_geometry(base[:, :3]), data.mask)
    h = ((maps[:, :3] - base[:, :3]) / GEOMETRY_SCALE * n).sum(1)[0] * 10.0
    return (h * data.mask[0, 0]).numpy()


def band_power(h: np.ndarray, mask: np.ndarray, mm_per_texel: float) -> list[float]:
    """Power of ``h`` per band of :data:`BANDS_MM` (squared mm, summed over the band's frequencies)."""
    rows, cols = np.nonzero(mask)
    box = h[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    win = np.outer(np.hanning(box.shape[0]), np.hanning(box.shape[1]))
    spec = np.abs(np.fft.fftshift(np.fft.fft2(box * win))) ** 2 / box.size
    fy = np.fft.fftshift(np.fft.fftfreq(box.shape[0]))
    fx = np.fft.fftshift(np.fft.fftfreq(box.shape[1]))
    radius = np.hypot(*np.meshgrid(fy, fx, indexing="ij"))  # cycles per texel
    with np.errstate(divide="ignore"):
        period = np.where(radius > 0, mm_per_texel / radius, np.inf)
    return [float(spec[(period >= lo) & (period < hi)].sum()) for lo, hi in BANDS_MM]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--bundle", type=Path, default=None)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--samples", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cm-per-uv", type=float, default=30.0, help="the UV map's mean scale (ICT: about 30 cm per unit)")
    args = p.parse_args(argv)
    bundle = load_bundle(args.bundle)
    details = DetailModel(bundle)
    g = generator_from_bundle(bundle, "detail")
    data = DetailDataset(args.data, "detail", "test")
    if data.resolution != details.resolution:
        raise SystemExit(f"the data are at R = {data.resolution}, the model at R = {details.resolution}")
    mask = data.mask
    mm_per_texel = args.cm_per_uv * 10.0 / data.resolution
    torch.manual_seed(args.seed)
    rows = {"base maps": [], "G_detail, random z and noise": [], "G_detail, best z and noise": []}
    power = {"truth": [], "best fit": [], "random": []}
    for i in range(min(args.n, len(data))):
        batch = data.pair(i)
        cond, target = batch.condition, batch.target
        rows["base maps"].append((masked_abs(cond[:, :3], target[:, :3], mask) / GEOMETRY_SCALE * 10,
                                  masked_abs(cond[:, 3:], target[:, 3:], mask) * 0.5 * 255))
        feats = [f.detach() for f in g.encode(cond)]
        samples = []
        for _ in range(args.samples):
            with torch.no_grad():
                out = g.synthesize_z(torch.randn(1, g.cfg.z_dim), feats, g.random_noise(1), cond, mask)
            samples.append(out)
        rows["G_detail, random z and noise"].append(tuple(np.mean([
            (masked_abs(s[:, :3], target[:, :3], mask) / GEOMETRY_SCALE * 10, masked_abs(s[:, 3:], target[:, 3:], mask)
             * 0.5 * 255) for s in samples], axis=0)))
        z = torch.randn(1, g.cfg.z_dim).requires_grad_(True)
        noise = [n.requires_grad_(True) for n in g.random_noise(1)]
        opt = torch.optim.Adam([z, *noise], lr=0.03)
        for _ in range(args.steps):
            out = g.synthesize_z(z, feats, noise, cond, mask)
            loss = (((out - target) ** 2) * mask).sum() / mask.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        best = g.synthesize_z(z, feats, noise, cond, mask).detach()
        rows["G_detail, best z and noise"].append((masked_abs(best[:, :3], target[:, :3], mask) / GEOMETRY_SCALE * 10,
                                                   masked_abs(best[:, 3:], target[:, 3:], mask) * 0.5 * 255))
        m = mask[0, 0].numpy().astype(bool)
        power["truth"].append(band_power(height_map(target, cond, data), m, mm_per_texel))
        power["best fit"].append(band_power(height_map(best, cond, data), m, mm_per_texel))
        power["random"].append(np.mean([band_power(height_map(s, cond, data), m, mm_per_texel) for s in samples], 0))
        print(f"pair {i}: base {rows['base maps'][-1][0]:.4f} mm, best {rows['G_detail, best z and noise'][-1][0]:.4f} mm",
              flush=True)
    print(f"\nmachine: {platform.platform()}, {os.cpu_count()} CPUs; torch {torch.__version__}; bundle {bundle.root}")
    print(f"pairs: {len(rows['base maps'])} test identities (neutral), R = {data.resolution} "
          f"({mm_per_texel:.2f} mm per texel), {args.steps} Adam steps for the best fit\n")
    print("| maps | geometry error mm | texture error (0-255) |")
    print("|---|---:|---:|")
    for name, vals in rows.items():
        v = np.mean(vals, axis=0)
        print(f"| {name} | {v[0]:.4f} | {v[1]:.2f} |")
    print("\nPower of the detail height (mm^2, summed over each band's frequencies), by period:\n")
    labels = [f"{lo:g}-{hi:g} mm" if np.isfinite(hi) else f"> {lo:g} mm" for lo, hi in BANDS_MM]
    print("| detail | " + " | ".join(labels) + " |")
    print("|---|" + "---:|" * len(labels))
    for name, vals in power.items():
        v = np.mean(vals, axis=0)
        print(f"| {name} | " + " | ".join(f"{x:.3g}" for x in v) + " |")
    print(json.dumps({"rows": {k: np.mean(v, 0).tolist() for k, v in rows.items()},
                      "power": {k: np.mean(v, 0).tolist() for k, v in power.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
