"""The fused step graph of fitting phase 2 against the chained graphs (docs/design.md §4).

    python benchmarks/detail_graph_speed.py [--bundle DIR] [--baseline DIR] [--pixels 6000] [--repeats 30]

A phase-2 step needs the loss of the rendered UV-grid mesh and its gradients with respect to
``z_detail`` and the noise maps. The chain runs three graphs (``fv_runtime.detail_fit`` with
``fused_detail_steps=False``): ``g_detail_forward`` (the maps, which the rasterizer needs),
``fit_detail`` (loss and gradients with respect to the mesh's positions and albedo) and
``g_detail_vjp`` (those gradients, as map gradients, to z and the noise; it computes the maps
again). The bundle's fused graph ``g_detail_step`` (contract 1.5, ``fv-export detail
--step-graphs``) takes z, the noise and the pixels and returns the loss, its gradients and the
maps in one run: with the pixels rasterized from the step before (the runtime's default), a
step is that one graph; with them rasterized from this step's maps it needs the forward graph
first as well; the torch reference fitter runs autograd of the same torch function
(``torch_step``). Rows: median seconds of each way over the same inputs, interleaved, and of
rasterizing the mesh (which every way adds once per step, or once per k steps with
``detail_raster_every``). The fused graph's gradients are checked against the chain's and
against torch autograd (``fv_export.detail_step_graphs.torch_step``). ``--baseline DIR``: a
copy of the bundle with other step graphs (for example the default bundle of an earlier commit:
``git worktree`` or ``git show``) adds the row of its fused step on the same inputs, interleaved.
Three more rows time the fused graph on one onnxruntime thread instead of the machine's cores,
and a step as the runtime runs it, the fused graph with the rasterization of a mesh at the fit's
``render_size`` after it (inline) or beside it in the raster thread
(``FitConfig.detail_raster_thread``, the default: :func:`fv_runtime.raster.raster_thread`).
Not a test.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import onnxruntime as ort
import torch
from fv_export import detail_fit_graph
from fv_export.detail_bundle import generator_from_bundle
from fv_export.detail_step_graphs import StepConstants, torch_step
from fv_runtime.bundle import load_bundle
from fv_runtime.camera import model_to_screen
from fv_runtime.contract import DetailNames, Names
from fv_runtime.raster import raster_thread
from fv_runtime.detail_model import DetailModel
from fv_runtime.fit_config import FitConfig
from fv_runtime.raster import rasterize


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=None)
    p.add_argument("--baseline", default=None, help="another bundle whose fused step graph is timed beside")
    p.add_argument("--pixels", type=int, default=6000, help="pixels per step (the fit's max_pixels)")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--impl", default="egl", help="rasterizer of the raster row (egl or numpy)")
    args = p.parse_args()
    bundle = load_bundle(args.bundle)
    d = DetailModel(bundle)
    rng = np.random.default_rng(1)
    a = bundle.array
    mean_shape = np.asarray(a(Names.MEAN_SHAPE), np.float64)
    example = detail_fit_graph.realistic_inputs(d.layout, mean_shape, np.asarray(a(Names.LM_VERTICES)),
                                                np.asarray(a(Names.LM_BARY)), rng, args.pixels)
    data = {k: example[k] for k in detail_fit_graph.STAGE.data}
    colours = np.full((len(mean_shape), 3), 0.6)
    condition = d.detail_condition(mean_shape, colours)
    features = d.encode("detail", condition)
    latent = d.random_latent("detail", rng)
    names_z = DetailNames.z("detail")
    rows, cols = d.layout.texel[:, 0], d.layout.texel[:, 1]

    def chained():
        maps = d.generate("detail", condition, latent)
        feeds = {**data, "texel_positions": d.texel_positions(maps[:, :3]),
                 "texel_albedo": np.clip((maps[0, 3:6, rows, cols] + 1.0) * 0.5, 0.0, 1.0).astype(np.float32)}
        value, g_pos, g_alb = bundle.session("fit_detail").run(None, feeds)[:3]
        raw = maps[0, 3:6, rows, cols]
        grad_maps = np.zeros_like(maps)
        grad_maps[0, :3, rows, cols] = g_pos / d.geometry_scale
        grad_maps[0, 3:6, rows, cols] = np.where(np.abs(raw) < 1.0, g_alb * 0.5, 0.0)
        _, gz, gn = d.vjp("detail", condition, features, latent, grad_maps)
        return float(value), gz, gn

    if not d.has_step("detail"):
        sys.exit(f"bundle {bundle.root} has no g_detail_step graph: fv-export detail --bundle DIR --step-graphs")
    extra = np.zeros_like(d.mean_geometry[:, :3])  # no expression offset
    feeds = {names_z: latent.z, "condition": condition, **{DetailNames.noise(i): n for i, n in enumerate(latent.noise)},
             **{DetailNames.feature(s[1]): f for s, f in zip(d.generators["detail"]["feature_shapes"], features)},
             "offset_map": extra, **data}

    def fused_only():
        return d.step("detail", condition, features, latent, extra, data)

    def forward_then_fused():
        d.generate("detail", condition, latent)
        return d.step("detail", condition, features, latent, extra, data)

    def raster():
        maps = d.generate("detail", condition, latent)
        screen = model_to_screen(d.texel_positions(maps[:, :3]), data["pose"], data["camera"])
        t = time.perf_counter()
        rasterize(screen, d.layout.triangles.astype(np.int32), 512, 512, impl=args.impl)
        return time.perf_counter() - t

    fit_size = FitConfig().render_size
    fit_screen = model_to_screen(d.texel_positions(d.generate("detail", condition, latent)[:, :3]), data["pose"],
                                 data["camera"])
    triangles = d.layout.triangles.astype(np.int32)

    def raster_fit_size():
        return rasterize(fit_screen, triangles, fit_size, fit_size, impl=args.impl)

    def fused_then_raster():
        out = fused_only()
        raster_fit_size()
        return out

    def fused_beside_raster():
        pending = raster_thread().submit(raster_fit_size)
        out = fused_only()
        pending.result()
        return out

    one_bundle = load_bundle(args.bundle)
    one_bundle.threads = 1
    one_thread = DetailModel(one_bundle)

    def fused_one_thread():
        return one_thread.step("detail", condition, features, latent, extra, data)

    def rel(x, y):
        return float(np.abs(x - y).max()) / max(float(np.abs(y).max()), 1e-12)

    ref_loss, ref_gz, ref_gn = chained()
    loss, gz, gn, _ = fused_only()
    err = max(rel(x, y) for x, y in zip([gz, *gn], [ref_gz, *ref_gn]))
    loss_err = abs(loss - ref_loss) / abs(ref_loss)
    c = StepConstants(d.layout, bundle.array(DetailNames.MEAN_GEOMETRY), d.geometry_scale)
    g = generator_from_bundle(bundle, "detail")
    auto = torch_step(g, "detail", c, feeds)
    auto_err = max(rel(x, y) for x, y in zip([gz, *gn], auto[1:-1]))

    def torch_fused():
        return torch_step(g, "detail", c, feeds)

    ways = {"chained: forward + fit_detail + vjp": chained,
            "fused, pixels of this step: forward + fused": forward_then_fused,
            "fused, pixels of the step before: the fused graph alone": fused_only,
            "torch reference of the fused step (autograd, the reference fitter's)": torch_fused,
            "fused, one onnxruntime thread": fused_one_thread,
            f"fused, then rasterizing inline ({fit_size} px)": fused_then_raster,
            f"fused, rasterizing beside it in the raster thread ({fit_size} px; the runtime's step)": fused_beside_raster}
    if args.baseline:
        other = DetailModel(load_bundle(args.baseline))
        if not other.has_step("detail"):
            sys.exit(f"bundle {args.baseline} has no g_detail_step graph")
        other_loss = other.step("detail", condition, features, latent, extra, data)[0]
        print(f"baseline  {args.baseline}: loss {other_loss:.6g} against {loss:.6g}")
        ways["fused, the baseline bundle's graph"] = lambda: other.step("detail", condition, features, latent, extra,
                                                                         data)
    times = {k: [] for k in ways}
    raster_times = []
    for _ in range(args.repeats):
        for k, fn in ways.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
        raster_times.append(raster())
    print(f"machine   {platform.machine()}  {os.cpu_count()} cores, {platform.system()} {platform.release()}")
    print(f"versions  python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, "
          f"torch {torch.__version__}")
    print(f"bundle    {bundle.root}; R = {d.resolution}, {d.layout.n_texels} texels, {args.pixels} pixels, "
          f"{args.repeats} repeats (interleaved)")
    print(f"parity    fused against chained: gradients {err:.1e} (largest relative), loss {loss_err:.1e}; "
          f"fused against torch autograd: gradients {auto_err:.1e}")
    print()
    base = float(np.median(times[next(iter(ways))]))
    print("| step | ms (median) | speed-up |")
    print("|---|---:|---:|")
    for k, v in times.items():
        med = float(np.median(v))
        print(f"| {k} | {med * 1000:.1f} | {base / med:.2f}x |")
    print(f"| rasterizing the UV-grid mesh ({len(d.layout.triangles)} triangles, 512 px, {args.impl}) | "
          f"{float(np.median(raster_times)) * 1000:.1f} | |")


if __name__ == "__main__":
    main()
