"""Speed of one step of each gradient graph, and of the broadcast layouts behind it.

    python benchmarks/grad_graph_speed.py [--bundle DIR] [--baseline DIR] [--pixels 6000] [--repeats 7]

Part 1 times onnxruntime on single elementwise ops over 9,409 rows (the default model's vertex
count): a row-major ``[n, k]`` operand broadcast against ``[n, 1]``, ``[1, k]`` or a scalar next to
the same work coordinate-major, ``[k, n]``. Part 2 runs each gradient graph of ``--bundle`` (the
embedded default unless given) at realistic inputs (``fv_export.fit_bundle.realistic_inputs``:
a random face, ``--pixels`` pixels for ``fit_photo``) and, with ``--baseline``, the same graphs of
another bundle of the same model, interleaved (median of ``--repeats`` rounds of 10 steps). The
bundle of an earlier commit, for example the one before the coordinate-major losses::

    git archive 5efe0f8 runtime/fv_runtime/data/default_bundle | tar -x -C /tmp/old
    python benchmarks/grad_graph_speed.py --baseline /tmp/old/runtime/fv_runtime/data/default_bundle

Not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

import fv_runtime
from fv_export.fit_bundle import realistic_inputs
from fv_export.grad_graphs import STAGES
from fv_runtime.bundle import load_bundle

ROWS = 9409
#: (label, operand shape, other operand shape); the pairs are row-major, then coordinate-major
LAYOUTS = [
    ("[n,1] * scalar", (ROWS, 1), ()), ("[1,n] * scalar", (1, ROWS), ()),
    ("[n,3] * [n,1]", (ROWS, 3), (ROWS, 1)), ("[3,n] * [1,n]", (3, ROWS), (1, ROWS)),
    ("[n,2] * [1,2]", (ROWS, 2), (1, 2)), ("[2,n] * [2,1]", (2, ROWS), (2, 1)),
    ("[n,3] * [n,3]", (ROWS, 3), (ROWS, 3)), ("[3,n] * [3,n]", (3, ROWS), (3, ROWS)),
]


def op_time_us(shape: tuple, other: tuple, chain: int = 50, rounds: int = 20) -> float:
    """Microseconds per ``Mul`` of ``shape`` by a constant of shape ``other`` (a chain of ``chain`` ops, 1 thread)."""
    c = helper.make_tensor("c", TensorProto.FLOAT, other, np.full(int(np.prod(other)), 1.0001, np.float32))
    nodes = [helper.make_node("Mul", ["x" if i == 0 else f"t{i - 1}", "c"], [f"t{i}" if i < chain - 1 else "y"])
             for i in range(chain)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [c])
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString(),
                                opts, providers=["CPUExecutionProvider"])
    feed = {"x": np.ones(shape, np.float32)}
    sess.run(None, feed)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(rounds):
            sess.run(None, feed)
        times.append((time.perf_counter() - t0) / rounds / chain * 1e6)
    return float(np.median(times))


def graph_step_ms(bundles: dict, pixels: int, repeats: int) -> dict[str, dict[str, float]]:
    """Median ms per step of each gradient graph of each bundle (label -> bundle), interleaved."""
    first = next(iter(bundles.values()))
    arrays = {n: np.array(first.array(n)) for n in first.manifest.arrays}
    out = {}
    for name, stage in STAGES.items():
        feeds = realistic_inputs(stage, arrays, np.random.default_rng(0), n_pixels=pixels)
        sessions = {label: b.session(name) for label, b in bundles.items()}
        for s in sessions.values():
            for _ in range(3):
                s.run(None, feeds)
        times = {label: [] for label in bundles}
        for _ in range(repeats):
            for label, s in sessions.items():
                t0 = time.perf_counter()
                for _ in range(10):
                    s.run(None, feeds)
                times[label].append((time.perf_counter() - t0) / 10 * 1000)
        out[name] = {label: float(np.median(t)) for label, t in times.items()}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default=None, help="bundle to time (default: the embedded one)")
    p.add_argument("--baseline", default=None, help="a bundle of the same model to time side by side")
    p.add_argument("--pixels", type=int, default=6000, help="pixels per fit_photo step (the fit's max_pixels)")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    print(f"machine   {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}")
    print(f"versions  python {platform.python_version()}, fv {fv_runtime.__version__}, numpy {np.__version__}, "
          f"onnxruntime {ort.__version__}")

    print(f"\nonnxruntime elementwise Mul, n = {ROWS}, 1 thread (median of 5 x 20 runs of 50 chained ops)\n")
    print("| layout | µs per op | row-major / coordinate-major |")
    print("|---|---:|---:|")
    for i in range(0, len(LAYOUTS), 2):
        (la, sa, oa), (lb, sb, ob) = LAYOUTS[i], LAYOUTS[i + 1]
        ta, tb = op_time_us(sa, oa), op_time_us(sb, ob)
        print(f"| {la} | {ta:.1f} | {ta / tb:.1f}x |")
        print(f"| {lb} | {tb:.1f} | |")

    bundles = {"bundle": load_bundle(args.bundle)}
    if args.baseline:
        bundles = {"baseline": load_bundle(args.baseline), **bundles}
    times = graph_step_ms(bundles, args.pixels, args.repeats)
    print(f"\ngradient graph steps, ms (median of {args.repeats} x 10; fit_photo at {args.pixels} pixels)\n")
    labels = list(bundles)
    head = " | ".join(f"{lab} ({bundles[lab].root.name})" for lab in labels)
    print(f"| graph | {head} |" + (" speed-up |" if args.baseline else ""))
    print("|---|" + "---:|" * len(labels) + ("---:|" if args.baseline else ""))
    for name, t in times.items():
        row = " | ".join(f"{t[lab]:.2f}" for lab in labels)
        ratio = f" {t['baseline'] / t['bundle']:.2f}x |" if args.baseline else ""
        print(f"| {name} | {row} |{ratio}")


if __name__ == "__main__":
    main()
