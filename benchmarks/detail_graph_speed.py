"""One fused graph against the chained graphs of a fitting phase-2 step (docs/design.md §4).

    python benchmarks/detail_graph_speed.py [--bundle DIR] [--pixels 6000] [--repeats 30]

A phase-2 step needs the loss of the rendered UV-grid mesh and its gradients with respect to
``z_detail`` and the noise maps. The runtime chains three graphs (``fv_runtime.detail_fit``):
``g_detail_forward`` (the maps, which the rasterizer needs), ``fit_detail`` (loss and gradients
with respect to the mesh's positions and albedo) and ``g_detail_vjp`` (those gradients, as map
gradients, to z and the noise; it computes the maps again). The fused graph, traced here from
the bundle's generator (rebuilt in torch) and the same loss, takes z, the noise and the pixels
and returns the loss, its gradients and the maps in one run: with the pixels rasterized from the
step before, a step is that one graph; with them rasterized from this step's maps, it needs the
forward graph first as well. Rows: median seconds of each way over the same inputs, interleaved;
the gradients of the fused graph are checked against the chain's (the same decompositions and
kernels: they may agree to the bit) and the chain's against torch autograd. Rasterizing (the
same for all) is left out. Not a test.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from fv_export import detail_fit_graph
from fv_export.decompositions import gradient_decompositions
from fv_export.detail_bundle import generator_from_bundle
from fv_export.onnx_graphs import OPSET, quiet_tracing
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import DetailNames, Names
from fv_runtime.detail_model import DetailModel
from torch.fx.experimental.proxy_tensor import make_fx
from torch.func import grad_and_value


def fused_graph(bundle, d: DetailModel, condition: np.ndarray, features: list[np.ndarray], example: dict,
                path: Path) -> tuple[list[str], object]:
    """Trace ``(z, noise..., pixel data...) -> (loss, grad_z, grad_noise..., maps)`` of phase 2
    (condition, features, weights and UV layout constant) to ``path``; returns its input names
    and the torch function it was traced from (autograd: the reference)."""
    g = generator_from_bundle(bundle, "detail")
    mask = torch.from_numpy(d.mask)
    cond = torch.from_numpy(condition)
    feats = [torch.from_numpy(f) for f in features]
    rows = torch.from_numpy(d.layout.texel[:, 0].astype(np.int64))
    cols = torch.from_numpy(d.layout.texel[:, 1].astype(np.int64))
    mean = torch.from_numpy(d.mean_geometry[0].copy())
    scale = d.geometry_scale
    n_noise = len(g.cfg.noise_shapes)
    data_names = list(detail_fit_graph.STAGE.data)

    def loss(z, *noise_and_data):
        noise, data = noise_and_data[:n_noise], noise_and_data[n_noise:]
        maps = g.synthesize_z(z, feats, list(noise), cond, mask)[0]
        positions = (maps[:3] / scale + mean)[:, rows, cols].T
        albedo = ((maps[3:6, rows, cols].T + 1.0) * 0.5).clamp(0.0, 1.0)
        value = detail_fit_graph.detail_render_loss(positions, albedo, *data)[0]
        return value, maps

    def step(z, *noise_and_data):
        grads, (value, maps) = grad_and_value(loss, argnums=tuple(range(1 + n_noise)), has_aux=True)(z, *noise_and_data)
        return (value, *grads, maps)

    latent = d.random_latent("detail", np.random.default_rng(0))
    args = (torch.from_numpy(latent.z), *(torch.from_numpy(n) for n in latent.noise),
            *(torch.from_numpy(np.asarray(example[k])) for k in data_names))
    names = [DetailNames.z("detail"), *(DetailNames.noise(i) for i in range(n_noise)), *data_names]
    outputs = ["loss", "grad_z", *(f"grad_noise_{i}" for i in range(n_noise)), "maps"]
    with quiet_tracing():
        gm = make_fx(step, decomposition_table=gradient_decompositions())(*args)
        program = torch.onnx.export(gm, args, dynamo=True, optimize=False, opset_version=OPSET,
                                    input_names=names, output_names=outputs)
    onnx.save(program.model_proto, str(path))
    return names, step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=None)
    p.add_argument("--pixels", type=int, default=6000, help="pixels per step (the fit's max_pixels)")
    p.add_argument("--repeats", type=int, default=30)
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

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = Path(tmp) / "fused.onnx"
        names, torch_step = fused_graph(bundle, d, condition, features, example, path)
        trace_s = time.perf_counter() - t0
        opts = ort.SessionOptions()
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as fv_runtime.bundle
        fused = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        feeds = {names[0]: latent.z, **{DetailNames.noise(i): n for i, n in enumerate(latent.noise)}, **data}

        def fused_only():
            return fused.run(None, feeds)

        def forward_then_fused():
            d.generate("detail", condition, latent)
            return fused.run(None, feeds)

        def rel(x, y):
            return float(np.abs(x - y).max()) / max(float(np.abs(y).max()), 1e-12)

        ref_loss, ref_gz, ref_gn = chained()
        out = fused_only()
        err = max(rel(x, y) for x, y in zip([out[1], *out[2:-1]], [ref_gz, *ref_gn]))
        loss_err = abs(float(out[0]) - ref_loss) / abs(ref_loss)
        auto = [t.detach().numpy() for t in torch_step(*(torch.from_numpy(np.asarray(feeds[n])) for n in names))]
        auto_err = max(rel(x, y) for x, y in zip([ref_gz, *ref_gn], auto[1:-1]))
        ways = {"chained: forward + fit_detail + vjp (the runtime)": chained,
                "fused, pixels of this step: forward + fused": forward_then_fused,
                "fused, pixels of the step before: fused": fused_only}
        times = {k: [] for k in ways}
        for _ in range(args.repeats):
            for k, fn in ways.items():
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
        size_mb = path.stat().st_size / 1e6
    print(f"machine   {platform.machine()}  {os.cpu_count()} cores, {platform.system()} {platform.release()}")
    print(f"versions  python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, "
          f"torch {torch.__version__}")
    print(f"bundle    {bundle.root}; R = {d.resolution}, {d.layout.n_texels} texels, {args.pixels} pixels, "
          f"{args.repeats} repeats (interleaved); fused graph traced in {trace_s:.0f} s, {size_mb:.1f} MB with its weights")
    print(f"parity    fused against chained: gradients {err:.1e} (largest relative), loss {loss_err:.1e}; "
          f"chained against torch autograd: gradients {auto_err:.1e}")
    print()
    base = float(np.median(times[next(iter(ways))]))
    print("| step | ms (median) | speed-up |")
    print("|---|---:|---:|")
    for k, v in times.items():
        med = float(np.median(v))
        print(f"| {k} | {med * 1000:.1f} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
