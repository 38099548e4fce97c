"""Speed of evaluating the base model: the ONNX forward graph against the numpy reference and
a plain torch evaluation of the same arrays, interleaved in one run.

    python benchmarks/base_eval_speed.py [--bundle DIR] [--repeats 200]

Prints the machine, the versions, and per implementation the median and 90th-percentile time
per face and the speed-up over the numpy baseline (which casts the float16 bases on every call;
torch gets them cast once). Not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import onnxruntime as ort

from fv_runtime import FaceModel
from fv_runtime.contract import Names


def torch_evaluator(model: FaceModel):
    """A torch evaluation of the same stored arrays (None when torch is absent)."""
    try:
        import torch
    except ImportError:
        return None, None
    a = {n: torch.from_numpy(np.array(model.bundle.array(n))) for n in
         (Names.MEAN_SHAPE, Names.SHAPE_BASIS, Names.SHAPE_STD, Names.EXP_BASIS, Names.EXP_STD,
          Names.MEAN_TEX, Names.TEX_BASIS, Names.TEX_STD)}
    bases = {k: a[k].float() for k in (Names.SHAPE_BASIS, Names.EXP_BASIS, Names.TEX_BASIS)}

    def run(shape, exp, tex):
        with torch.no_grad():
            s, e, t = (torch.from_numpy(x) for x in (shape, exp, tex))
            v = a[Names.MEAN_SHAPE].reshape(-1) + (s * a[Names.SHAPE_STD]) @ bases[Names.SHAPE_BASIS] \
                + (e * a[Names.EXP_STD]) @ bases[Names.EXP_BASIS]
            c = a[Names.MEAN_TEX].reshape(-1) + (t * a[Names.TEX_STD]) @ bases[Names.TEX_BASIS]
            return v.numpy(), c.numpy()

    return run, torch.__version__


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default=None)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args()
    model = FaceModel.load(args.bundle)
    rng = np.random.default_rng(0)
    coeffs = [model.random_coefficients(rng) for _ in range(args.repeats)]
    run_torch, torch_version = torch_evaluator(model)
    impls = {
        "numpy (baseline)": lambda c: model.evaluate(**c, engine="numpy"),
        "onnxruntime": lambda c: model.evaluate(**c, engine="onnx"),
    }
    if run_torch is not None:
        impls["torch"] = lambda c: run_torch(c["shape"], c["exp"], c["tex"])
    times = {k: [] for k in impls}
    for c in coeffs[:5]:  # warm-up (session creation, caches)
        for f in impls.values():
            f(c)
    for c in coeffs:  # interleaved: every implementation sees the same machine state
        for name, f in impls.items():
            t0 = time.perf_counter()
            f(c)
            times[name].append(time.perf_counter() - t0)
    print(f"machine   {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}")
    print(f"versions  python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, "
          f"torch {torch_version or 'absent'}")
    print(f"model     {model.bundle.root} (dims {model.dims}, {model.n_vertices} vertices), {args.repeats} faces")
    base = np.median(times["numpy (baseline)"])
    print(f"\n{'implementation':<18} {'median ms':>10} {'p90 ms':>8} {'x baseline':>11}")
    for name, ts in times.items():
        med = np.median(ts)
        print(f"{name:<18} {1e3 * med:>10.3f} {1e3 * np.percentile(ts, 90):>8.3f} {base / med:>10.2f}x")


if __name__ == "__main__":
    main()
