"""One identity from N photos: the neutral face's 3-D error for N = 1, 2, 4, 8, 16 (issue 18).

    python benchmarks/identity_views.py [--people 4] [--photos 1,2,4,8,16] [--seed 7000] [--ict DIR]
                                        [--bundle DIR] [--size 512] [--impl egl|numpy]
                                        [--variant NAME=KEY:VALUE,...]... [--out results.json]

Held-out synthetic people: person ``p`` is drawn from ``default_rng(seed + p)`` (the default seeds
7000-7003 are used by no tuning, training or other benchmark) by benchmarks/multi_view.py's
generator (``make_person``: a random ICT identity, procedural albedo, and per photo its own
moderate expression, pose, SH light and background, :mod:`fv_training.synth.synthetic_faces`).
Each person gets ``max(N)`` photos; the fit from N photos uses the first N of them.

Phase 1 runs once per photo (:func:`fv_runtime.multi_view.phase_one`, ``stages="base"``); then,
for every N and every variant, the joint stage (:func:`~fv_runtime.multi_view.joint_stage`) on
the first N views. The error is the 3-D error of docs/design.md §7 of the neutral face against the
person's true neutral (the narrow face, as benchmarks/multi_view.py scores it), reported against
the bundle's mean face and against the single-photo fit (phase 1 of each photo alone, the mean
over all the person's photos). Also: the mean of the first N per-photo shapes.

A variant is a :class:`~fv_runtime.multi_view.JointConfig`: ``--variant joint`` (the default)
is the default config; ``--variant "lms0.3=lms_scale:0.3,iterations:100"`` changes fields. Not a
test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from fv_runtime import FitConfig, Fitter
from fv_runtime.config import ConfigError
from fv_runtime.detect import NoFaceError
from fv_runtime.image_io import as_rgb_image
from fv_runtime.multi_view import JointConfig, joint_stage, phase_one
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from multi_view import DEFAULT_ICT, machine_info, machine_line, make_person, prior_or_exit, score  # noqa: E402

log = logging.getLogger("identity_views")


def parse_variant(text: str) -> tuple[str, JointConfig]:
    """``NAME`` or ``NAME=KEY:VALUE,...`` -> (name, :class:`JointConfig`); values are cast to the
    field's type (``none`` for ``None``)."""
    name, _, spec = text.partition("=")
    types = {f.name: type(f.default) for f in dataclasses.fields(JointConfig)}
    types.update(w_shape=float, w_tex=float, w_exp=float, lms_final=float, render_size=int, max_pixels=int)
    changes = {}
    for item in filter(None, spec.split(",")):
        key, sep, value = item.partition(":")
        if not sep or key not in types:
            raise ConfigError(f"variant {name}: {item!r} is not KEY:VALUE with a JointConfig field "
                              f"({', '.join(types)})")
        if value.lower() == "none":
            changes[key] = None
        elif types[key] is bool:
            changes[key] = value.lower() in ("1", "true", "yes")
        else:
            changes[key] = types[key](value)
    return name, JointConfig(**changes)


def fit_person(fitter: Fitter, person: dict, counts: list[int], variants: dict[str, JointConfig],
               scorer) -> dict:
    """Phase 1 on every photo, then every variant's joint stage on the first N views."""
    model = fitter.model
    photos = []
    for k, img in enumerate(person["images"]):
        image = as_rgb_image(img, f"photo{k}")
        try:
            photos.append((image, fitter.find_faces(image)[0]))
        except NoFaceError as exc:
            log.warning("photo %d: left out (%s)", k, exc)
    t0 = time.perf_counter()
    views, bases, _ = phase_one(fitter, photos)
    record = {"left_out": len(person["images"]) - len(photos), "phase1_s": time.perf_counter() - t0}
    singles = [scorer(model.evaluate(b["shape"]).vertices) for b in bases]
    record["single photo (each)"] = singles
    record["single photo"] = float(np.mean(singles))
    record["mean face"] = scorer(model.evaluate().vertices)
    for n in counts:
        n_used = min(n, len(views))
        row = {"photos": n_used,
               "mean of shapes": scorer(model.evaluate(np.mean([b["shape"] for b in bases[:n_used]], 0)).vertices)}
        for name, config in variants.items():
            t = time.perf_counter()
            params, report, _ = joint_stage(fitter, views[:n_used], bases[:n_used], config)
            row[name] = scorer(model.evaluate(params["shape"]).vertices)
            row[f"{name} s"] = time.perf_counter() - t
            row[f"{name} stopped"] = report.stopped
        record[f"N={n}"] = row
    return record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--people", type=int, default=4, help="synthetic people (default 4)")
    p.add_argument("--photos", default="1,2,4,8,16", help="photo counts N, comma-separated (default 1,2,4,8,16)")
    p.add_argument("--seed", type=int, default=7000, help="person p uses default_rng(seed + p) (default 7000)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light directory (default {DEFAULT_ICT})")
    p.add_argument("--bundle", default=None, help="bundle directory (default: the embedded one)")
    p.add_argument("--size", type=int, default=512, help="photo side in pixels (default 512)")
    p.add_argument("--impl", choices=("egl", "numpy"), default="egl", help="renderer of the photos")
    p.add_argument("--variant", action="append", default=None,
                   help="NAME or NAME=KEY:VALUE,... a JointConfig to score (repeatable; default: joint)")
    p.add_argument("--out", type=Path, default=None, help="write per-person records and the summary as JSON")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        counts = sorted({int(c) for c in args.photos.split(",") if c.strip()})
        variants = dict(parse_variant(v) for v in (args.variant or ["joint"]))
    except (ValueError, ConfigError) as exc:
        sys.exit(f"bad --photos or --variant: {exc}")
    if args.people < 1 or not counts or counts[0] < 1:
        sys.exit("--people and every --photos count must be at least 1")
    prior = prior_or_exit(args.ict)
    fitter = Fitter(args.bundle, FitConfig(stages="base"))
    same_topology = len(fitter.model.evaluate().vertices) == prior.n_vertices
    region = np.ones(prior.n_vertices, bool)
    region[NARROW_FACE_VERTICES:] = False
    records = []
    t_all = time.perf_counter()
    for person_index in range(args.people):
        t0 = time.perf_counter()
        person = make_person(prior, np.random.default_rng(args.seed + person_index), counts[-1], args.size, args.impl)
        record = fit_person(fitter, person, counts, variants,
                            lambda v: score(person, prior, fitter.model, region, v, same_topology))
        record.update(person=person_index, seed=args.seed + person_index, poses_deg=person["poses_deg"])
        records.append(record)
        print(f"person {person_index}: single {record['single photo']:.3f}, mean face {record['mean face']:.3f}; "
              + "; ".join(f"N={n} " + " ".join(f"{v} {record[f'N={n}'][v]:.3f}" for v in variants) for n in counts)
              + f" mm ({time.perf_counter() - t0:.0f} s)", flush=True)

    mean = {key: float(np.mean([r[key] for r in records])) for key in ("single photo", "mean face")}
    table = {}
    for n in counts:
        rows = [r[f"N={n}"] for r in records]
        table[n] = {key: float(np.mean([row[key] for row in rows])) for key in ["mean of shapes", *variants]}
        table[n].update({f"{v} s": float(np.median([row[f"{v} s"] for row in rows])) for v in variants})
    info = machine_info()
    print("\n" + machine_line(info))
    print(f"{len(records)} people x {counts[-1]} photos (seeds {args.seed}..{args.seed + len(records) - 1}), "
          f"{args.size} px, bundle {args.bundle or 'default'}, {time.perf_counter() - t_all:.0f} s in all; "
          f"photos left out: {sum(r['left_out'] for r in records)}")
    for v, config in variants.items():
        print(f"variant {v}: {config}")
    print(f"\nsingle-photo fit: {mean['single photo']:.3f} mm ({mean['single photo'] / mean['mean face']:.2f}x the "
          f"mean face's {mean['mean face']:.3f} mm)\n")
    head = "| N | mean of shapes, / mean face |" + "".join(f" {v} mm | / mean face | / single photo | {v} s |"
                                                   for v in variants)
    print(head)
    print("|---:|---:|" + "---:|---:|---:|---:|" * len(variants))
    for n in counts:
        t = table[n]
        print(f"| {n} | {t['mean of shapes'] / mean['mean face']:.2f}x |" + "".join(
            f" {t[v]:.3f} | {t[v] / mean['mean face']:.2f}x | {t[v] / mean['single photo']:.2f}x | {t[f'{v} s']:.1f} |"
            for v in variants))
    if args.out is not None:
        payload = {"machine": info, "options": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "variants": {v: c.to_dict() for v, c in variants.items()}, "mean": mean,
                   "table": {str(n): t for n, t in table.items()}, "people": records}
        args.out.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
