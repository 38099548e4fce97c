"""Speed of a whole fit: the runtime (onnxruntime gradient graphs) against the torch reference
fitter (autograd over the same losses, and with a detail model its generators rebuilt in torch),
the same image and iterations, interleaved.

    python benchmarks/fit_speed.py [IMAGE] [--repeats 5] [--bundle DIR]

With a bundle that has a detail model (``fv-export detail``) the fit runs phases 2 and 3 too, and
a second table gives each stage's seconds for both fitters. Both run the same algorithm: with
the bundle's fused step graphs (contract 1.5) the one-step-lagged fused steps
(``FitConfig.fused_detail_steps``), the reference's step being autograd of the same torch
function, each rasterizing in a thread beside the next step's graph (``detail_raster_thread``);
``--inline`` adds both fitters rasterizing inline instead (the one-step lag), ``--chain`` both
with the chained phases 2-3 (``fused_detail_steps`` false), to the same interleaved run, and
``--raster-every K`` sets ``detail_raster_every``.

Per fitter: wall time of the fit (landmark + photometric stages, after detection), Adam
iterations per second, and the peak resident memory during the fit (Linux: VmHWM after resetting
it through /proc/self/clear_refs; both fitters live in one process, so the growth during the fit
is the telling column). For the runtime also the whole ``fv-runtime fit`` path:
reading the image, detection, fit and writing every output. The default image is the
repository's example (examples/face.jpg). Not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import torch

import fv_runtime
from fv_runtime.bundle import load_bundle
from fv_runtime.fit_config import FitConfig
from fv_runtime.fit_outputs import write_fit_outputs
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import read_image
from fv_training.evaluation.reference_fit import reference_fitter

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "face.jpg"


def reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def rss_mb(key: str = "VmHWM") -> float:
    """``VmHWM`` (peak resident set since the last reset) or ``VmRSS`` (now), in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("image", nargs="?", default=str(EXAMPLE))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--bundle", default=None)
    p.add_argument("--inline", action="store_true", help="also both fitters rasterizing phases 2-3 inline")
    p.add_argument("--chain", action="store_true", help="also both fitters with the chained phases 2-3")
    p.add_argument("--raster-every", type=int, default=1, help="FitConfig.detail_raster_every (default 1)")
    args = p.parse_args()
    bundle = load_bundle(args.bundle)
    image = read_image(args.image)
    fused = FitConfig(detail_raster_every=args.raster_every)
    fitters = {"fv runtime (onnxruntime)": Fitter(bundle, fused),
               "torch reference (autograd)": reference_fitter(bundle, fused)}
    pairs = [("fv runtime (onnxruntime)", "torch reference (autograd)")]
    if args.inline:
        inline = FitConfig(detail_raster_every=args.raster_every, detail_raster_thread=False)
        fitters.update({"fv runtime, inline raster": Fitter(bundle, inline),
                        "torch reference, inline raster": reference_fitter(bundle, inline)})
        pairs.append(("fv runtime, inline raster", "torch reference, inline raster"))
    if args.chain:
        chain = FitConfig(fused_detail_steps=False)
        fitters.update({"fv runtime, chained": Fitter(bundle, chain), "torch reference, chained": reference_fitter(bundle, chain)})
        pairs.append(("fv runtime, chained", "torch reference, chained"))
    face = fitters["fv runtime (onnxruntime)"].find_faces(image)[0]
    stats = {k: {"fit": [], "iters": [], "rss": [], "stages": []} for k in fitters}
    whole = []
    can_reset = reset_peak()
    with tempfile.TemporaryDirectory() as tmp:
        for f in fitters.values():  # warm-up: sessions, EGL context, caches
            f.fit_face(image, face)
        for r in range(args.repeats):
            for name, f in fitters.items():
                reset_peak()
                before = rss_mb("VmRSS")
                t0 = time.perf_counter()
                result = f.fit_face(image, face)
                stats[name]["fit"].append(time.perf_counter() - t0)
                stats[name]["iters"].append(sum(s.iterations for s in result.stages))
                stats[name]["stages"].append({s.name: s.seconds for s in result.stages})
                stats[name]["rss"].append((rss_mb(), rss_mb() - before))
            runtime = fitters["fv runtime (onnxruntime)"]
            t0 = time.perf_counter()
            loaded = read_image(args.image)
            res = runtime.fit_image(loaded)[0]
            write_fit_outputs(Path(tmp) / f"out{r}", res, loaded.rgb, runtime.model, runtime.config.impl,
                              runtime.config.texture_size)
            whole.append(time.perf_counter() - t0)
    cfg = fitters["fv runtime (onnxruntime)"].config
    print(f"machine   {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}")
    print(f"versions  python {platform.python_version()}, fv {fv_runtime.__version__}, numpy {np.__version__}, "
          f"onnxruntime {ort.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
          f"opencv {cv2.__version__}")
    print(f"image     {args.image} {image.size[0]}x{image.size[1]}; {cfg.landmark_iterations} landmark + "
          f"{cfg.photo_iterations} photometric iterations, render {cfg.render_size}px, {args.repeats} repeats "
          f"(interleaved)")
    base = np.median(stats["torch reference (autograd)"]["fit"])
    print("\n| fitter | fit s (median) | iterations/s | peak RSS MB (process) | peak growth in the fit MB | speed-up |")
    print("|---|---|---|---|---|---|")
    for name, s in stats.items():
        med = float(np.median(s["fit"]))
        peak = f"{max(r[0] for r in s['rss']):.0f}" if can_reset else "n/a"
        growth = f"{max(r[1] for r in s['rss']):.0f}" if can_reset else "n/a"
        print(f"| {name} | {med:.3f} | {np.median(s['iters']) / med:.0f} | {peak} | {growth} | {base / med:.2f}x |")
    print(f"\nwhole fv-runtime fit path (read, detect, fit, write outputs): median {np.median(whole):.3f} s, "
          f"min {np.min(whole):.3f} s (goal < 1.5 s for the base fit, < 15 s with phases 2 and 3)")
    names = list(stats["fv runtime (onnxruntime)"]["stages"][0])
    for pair in pairs:
        print("\n| stage | " + " | ".join(f"{k} s (median)" for k in pair) + " | speed-up |")
        print("|---|---|---|---|")
        for stage in names + ["all stages"]:
            med = [float(np.median([sum(r.values()) if stage == "all stages" else r[stage] for r in stats[k]["stages"]]))
                   for k in pair]
            print(f"| {stage} | " + " | ".join(f"{m:.3f}" for m in med) + f" | {med[1] / med[0]:.2f}x |")


if __name__ == "__main__":
    main()
