"""One identity from many photos: the neutral face of a joint fit against one photo and averaging.

    python benchmarks/multi_view.py [--people 6] [--photos 8] [--seed 5000] [--ict DIR]
                                    [--bundle DIR] [--size 512] [--iterations N] [--lr-scale S]
                                    [--w-shape W] [--w-tex W] [--out results.json]

Person ``p`` is drawn from ``default_rng(seed + p)`` (seeds training and fit_accuracy.py never
use): a random ICT identity and a procedural albedo, then ``--photos`` photos, each with its own
moderate expression (moved onto the identity by deformation transfer, as
:func:`fv_training.synth.synthetic_faces.sample_geometry` does), pose (yaw ±40°, pitch ±20°,
roll ±10°), SH light and background (:func:`~fv_training.synth.synthetic_faces.render_photo_like`).

Each row scores a neutral face (expression 0) against the person's true neutral identity with
the 3-D error of docs/design.md §7 (``face_error_mm``, the narrow face, as
benchmarks/fit_accuracy.py does); the baseline is the bundle's mean face:

- one photo alone: the phase-1 fit of each photo alone (the mean over the photos);
- mean of the per-photo shapes: the coefficient average of those fits;
- joint, landmarks only: :func:`fv_runtime.multi_view.fit_same_person` with ``photometric=False``;
- joint, landmarks + photometric: the default :func:`~fv_runtime.multi_view.fit_same_person`.

The fits are phase 1 (``stages="base"``, the rest of :class:`~fv_runtime.FitConfig` default).
Also timed: the joint stage's per-view step (rasterize + ``fit_photo``), split into the graph
call and the rest, and a step over all the views with and without rasterizing each beside the
graph of the one before. Not a test.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from fv_runtime import FitConfig, Fitter
from fv_runtime.config import ConfigError
from fv_runtime.image_io import as_rgb_image
from fv_runtime.joint_terms import joint_gradient
from fv_runtime.multi_view import JointConfig, SamePersonError, fit_same_person
from fv_training.evaluation.face_metric import face_error_mm
from fv_training.models.sampling import deformation_jacobians, expression_weights
from fv_training.synth.albedo import generate_vertex_albedo
from fv_training.synth.synthetic_faces import (EXPRESSION_SCALE, NARROW_FACE_VERTICES, render_photo_like,
                                               sample_pose)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_accuracy import DEFAULT_ICT, machine_info, prior_or_exit  # noqa: E402  (one place for each)

ROWS = ("one photo alone", "mean of the per-photo shapes", "joint, landmarks only", "joint, landmarks + photometric",
        "mean face")


def make_person(prior, rng: np.random.Generator, photos: int, size: int, impl: str) -> dict:
    """One synthetic person: ``neutral [n, 3]`` (the identity) and ``photos`` renders ``[size,
    size, 3] uint8`` with their poses (degrees)."""
    coeffs = rng.standard_normal(prior.id_deltas.shape[0]).astype(np.float32)
    identity = (prior.neutral + np.einsum("k,kvc->vc", coeffs, prior.id_deltas)).astype(np.float32)
    jac = deformation_jacobians(prior.neutral, identity, prior.triangles).astype(np.float32)
    vuv = prior.vertex_uv()
    albedo = generate_vertex_albedo(vuv, vuv[prior.landmarks], 1, int(rng.integers(0, 2**31 - 1)))[0]
    images, poses = [], []
    for _ in range(photos):
        weights = expression_weights(prior, 1, rng, max_active=4)[0] * np.float32(rng.uniform(*EXPRESSION_SCALE))
        vertices = identity + np.einsum("vab,vb->va", jac, np.einsum("k,kvc->vc", weights, prior.exp_deltas))
        pose, camera = sample_pose(vertices, rng, size)
        image, _ = render_photo_like(vertices, albedo, prior.triangles, prior.landmarks, pose, camera, size, rng,
                                     impl=impl)
        images.append(image)
        poses.append(np.degrees(pose[:3]).round(1).tolist())
    return {"neutral": identity, "images": images, "poses_deg": poses}


def score(person: dict, prior, model, region, vertices: np.ndarray, same_topology: bool) -> float:
    """Mean 3-D error (mm) of the neutral ``vertices`` against the person's true neutral."""
    return float(face_error_mm(person["neutral"], prior.triangles, vertices, model.triangles, region=region,
                               correspondence=same_topology)["mean_mm"])


def machine_line(info: dict) -> str:
    return (f"machine: {info['platform']} ({info['machine']}), {info['cpu_count']} CPUs; python {info['python']}, "
            f"numpy {info['numpy']}, onnxruntime {info['onnxruntime']}, fv {info['fv']}")


def time_view_step(fitter: Fitter, result, repeats: int = 5) -> dict:
    """Seconds of one view's joint step: the whole (rasterize, sample, graph) and the
    ``fit_photo`` call alone, at the joint solution of ``result``'s first photo; and of a joint
    step over all its photos, each rasterized in the raster thread beside the graph of the one
    before (``joint_gradient``'s ``pipeline``, the default) and one after the other, interleaved."""
    from fv_runtime.contract import Names

    images = [result.images[result.per_photo.index(fit)] for fit in result.fitted]
    views = [fitter.prepare_view(img, fitter.find_faces(img)[0]) for img in images]
    owns = [{k: fit.params[k] for k in ("exp", "pose", "light")} for fit in result.fitted]
    shared = {"shape": result.shape, "tex": result.tex}
    steps = {True: [], False: []}
    for _ in range(2 * repeats):
        for pipeline in steps:
            t = time.perf_counter()
            joint_gradient(fitter, views, shared, owns, pipeline=pipeline)
            steps[pipeline].append(time.perf_counter() - t)
    view, own = views[0], owns[0]
    graph_s = []
    inner = fitter.backend

    def timed(name, feeds):
        t = time.perf_counter()
        out = inner(name, feeds)
        if name == Names.FIT_PHOTO:
            graph_s.append(time.perf_counter() - t)
        return out

    fitter.backend = timed
    try:
        t = time.perf_counter()
        for _ in range(repeats):
            joint_gradient(fitter, [view], shared, [own])
        whole = (time.perf_counter() - t) / repeats
    finally:
        fitter.backend = inner
    return {"view_step_s": whole, "fit_photo_call_s": float(np.median(graph_s)), "views": len(views),
            "all_views_step_s": float(np.median(steps[True])), "all_views_step_sequential_s": float(np.median(steps[False]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--people", type=int, default=6, help="synthetic people (default 6)")
    p.add_argument("--photos", type=int, default=8, help="photos per person (default 8)")
    p.add_argument("--seed", type=int, default=5000, help="person p uses default_rng(seed + p) (default 5000)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light directory (default {DEFAULT_ICT})")
    p.add_argument("--bundle", default=None, help="bundle directory (default: the embedded one)")
    p.add_argument("--size", type=int, default=512, help="photo side in pixels (default 512)")
    p.add_argument("--impl", choices=("egl", "numpy"), default="egl", help="renderer of the photos")
    p.add_argument("--iterations", type=int, default=None, help="joint-stage steps (default JointConfig's)")
    p.add_argument("--lr-scale", type=float, default=None, help="joint-stage step-size factor (default JointConfig's)")
    p.add_argument("--w-shape", type=float, default=None, help="joint-stage shape regulariser (default JointConfig's)")
    p.add_argument("--w-tex", type=float, default=None, help="joint-stage albedo regulariser (default JointConfig's)")
    p.add_argument("--out", type=Path, default=None, help="write per-person records and the summary as JSON")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.people < 1 or args.photos < 1:
        sys.exit("--people and --photos must be at least 1")
    prior = prior_or_exit(args.ict)
    fitter = Fitter(args.bundle, FitConfig(stages="base"))
    model = fitter.model
    joint_options = {k: v for k, v in (("iterations", args.iterations), ("lr_scale", args.lr_scale),
                                       ("w_shape", args.w_shape), ("w_tex", args.w_tex)) if v is not None}
    try:
        configs = {"joint, landmarks only": JointConfig(photometric=False, **joint_options),
                   "joint, landmarks + photometric": JointConfig(**joint_options)}
    except ConfigError as exc:
        sys.exit(f"bad joint-stage option: {exc}")
    mean_face = model.evaluate().vertices
    same_topology = len(mean_face) == prior.n_vertices
    region = np.ones(prior.n_vertices, bool)
    region[NARROW_FACE_VERTICES:] = False
    records, timing = [], None
    for person_index in range(args.people):
        t0 = time.perf_counter()
        person = make_person(prior, np.random.default_rng(args.seed + person_index), args.photos, args.size, args.impl)
        images = [as_rgb_image(img, f"p{person_index}_{k}") for k, img in enumerate(person["images"])]
        record = {"person": person_index, "seed": args.seed + person_index, "poses_deg": person["poses_deg"]}
        try:
            results = {name: fit_same_person(fitter, images, config=config) for name, config in configs.items()}
        except SamePersonError as exc:
            record["failure"] = str(exc)
            records.append(record)
            print(f"person {person_index}: FAILED ({exc})", flush=True)
            continue
        joint = results["joint, landmarks + photometric"]
        shapes = [b["shape"] for b in joint.report.base_params]
        record["left_out"] = list(joint.report.left_out)
        record["one photo alone (each)"] = [score(person, prior, model, region, model.evaluate(s).vertices, same_topology)
                                            for s in shapes]
        record["one photo alone"] = float(np.mean(record["one photo alone (each)"]))
        record["mean of the per-photo shapes"] = score(person, prior, model, region,
                                                       model.evaluate(np.mean(shapes, 0)).vertices, same_topology)
        for name, result in results.items():
            record[name] = score(person, prior, model, region, result.identity_vertices, same_topology)
            record[f"{name} seconds"] = result.report.timings
        record["mean face"] = score(person, prior, model, region, mean_face, same_topology)
        if timing is None:
            timing = time_view_step(fitter, joint)
        records.append(record)
        print(f"person {person_index}: " + ", ".join(f"{name} {record[name]:.3f}" for name in ROWS)
              + f" mm ({time.perf_counter() - t0:.0f} s)", flush=True)

    ok = [r for r in records if "failure" not in r]
    summary = {name: float(np.mean([r[name] for r in ok])) if ok else float("nan") for name in ROWS}
    ratios = {name: summary[name] / summary["mean face"] for name in ROWS}
    seconds = {name: float(np.median([r[f"{name} seconds"]["joint"] for r in ok])) if ok else float("nan")
               for name in configs}
    info = machine_info()
    print("\n" + machine_line(info))
    print(f"{len(records)} people x {args.photos} photos (seeds {args.seed}..{args.seed + len(records) - 1}), "
          f"{args.size} px, bundle {args.bundle or 'default'}, joint {configs['joint, landmarks + photometric']}\n")
    print("| neutral identity from | mean mm | / mean face |")
    print("|---|---:|---:|")
    for name in ROWS:
        print(f"| {name} | {summary[name]:.3f} | {ratios[name]:.2f}x |")
    print(f"\nfailures: {len(records) - len(ok)} of {len(records)}; photos left out: "
          f"{sum(len(r['left_out']) for r in ok)}")
    for name, s in seconds.items():
        print(f"median joint-stage time, {name}: {s:.1f} s")
    if timing:
        print(f"one view's joint step: {timing['view_step_s'] * 1000:.1f} ms, of which the fit_photo graph call "
              f"{timing['fit_photo_call_s'] * 1000:.1f} ms")
        print(f"a joint step of all {timing['views']} views: {timing['all_views_step_s'] * 1000:.1f} ms (each view "
              f"rasterized beside the graph before it), {timing['all_views_step_sequential_s'] * 1000:.1f} ms one after "
              f"the other ({timing['all_views_step_sequential_s'] / timing['all_views_step_s']:.2f}x)")
    if args.out is not None:
        payload = {"machine": info, "options": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "summary": summary, "ratios": ratios, "timing": timing, "people": records}
        args.out.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
