"""Where the joint stage's minimum lies: started from the phase-1 mean and from the true identity.

    python benchmarks/joint_from_truth.py [--seed 9107] [--people 1] [--photos 8] [--ict DIR]
                                          [--no-expression] [--basis-albedo] [--start mean,truth]
                                          [--variant NAME=KEY:VALUE,...]... [--out results.json]

A diagnostic for docs/multi_view.md ("Why the two sets of people differ"), not a test. Person
``p`` is benchmarks/multi_view.py's ``make_person`` from ``default_rng(seed + p)`` (default
tuning seeds, which no benchmark scores). Per person:

- ``floor``: the bundle's shape basis fitted to the true neutral by least squares (the narrow
  face, after a similarity alignment), the best any fit of ``shape`` can score;
- for each variant (:class:`~fv_runtime.multi_view.JointConfig`, as identity_views.py's
  ``--variant``) and each start: the joint stage on the person's photos from the phase-1 mean
  (``mean``, as :func:`~fv_runtime.multi_view.fit_same_person` starts) or with ``shape`` set to
  the floor's coefficients (``truth``; the rest from phase 1).

If a start at the truth ends as far from it as a start at the mean, the joint loss's minimum,
not the optimiser, sets the error. ``--no-expression`` renders the same draws with every
expression weight 0; ``--basis-albedo`` replaces the procedural albedo by one from the bundle's
own texture basis (coefficients ``0.7 N(0, 1)`` from the albedo's seed), so that the model can
represent it. All errors: the 3-D error of docs/design.md §7 of the neutral face (mm).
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
from fv_runtime.contract import Names
from fv_runtime.image_io import as_rgb_image
from fv_runtime.multi_view import joint_stage, phase_one
from fv_training.evaluation.face_metric import umeyama
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES

sys.path.insert(0, str(Path(__file__).resolve().parent))
import multi_view as person_maker  # noqa: E402
from identity_views import parse_variant  # noqa: E402
from multi_view import DEFAULT_ICT, make_person, prior_or_exit, score  # noqa: E402

log = logging.getLogger("joint_from_truth")


def basis_projection(model, identity: np.ndarray, region: np.ndarray, rounds: int = 3) -> np.ndarray:
    """``[n_shape] float32``: the shape coefficients whose neutral face best fits ``identity
    [n, 3]`` (same topology) on ``region [n] bool``, alternating a similarity alignment of the
    identity onto the current fit and a least-squares solve."""
    a = model.bundle.array
    basis_name, std_name, _ = Names.COEFFICIENTS["shape"]
    basis = a(basis_name).astype(np.float64) * a(std_name).astype(np.float64)[:, None]  # [k, 3n]
    mean = a(Names.MEAN_SHAPE).reshape(-1).astype(np.float64)
    rows = np.repeat(region, 3)
    target = np.asarray(identity, np.float64)
    coeffs = np.zeros(len(basis))
    for _ in range(rounds):
        current = (mean + coeffs @ basis).reshape(-1, 3)
        s, rot, t = umeyama(target[region], current[region], True)
        aligned = (s * target @ rot.T + t).reshape(-1)
        coeffs = np.linalg.lstsq(basis[:, rows].T, (aligned - mean)[rows], rcond=None)[0]
    return coeffs.astype(np.float32)


def basis_albedo(model):
    """A stand-in for :func:`fv_training.synth.albedo.generate_vertex_albedo`: ``[1, n, 3]`` the
    bundle's albedo at coefficients ``0.7 N(0, 1)`` drawn from ``seed``."""
    def albedo(vertex_uv, landmark_uv, count, seed):
        tex = np.random.default_rng(seed).standard_normal(model.dims["tex"]).astype(np.float32) * 0.7
        return np.clip(model.evaluate(None, None, tex).colours, 0.0, 1.0)[None]
    return albedo


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=9107, help="person p uses default_rng(seed + p) (default 9107)")
    p.add_argument("--people", type=int, default=1, help="synthetic people (default 1)")
    p.add_argument("--photos", type=int, default=8, help="photos per person (default 8)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light directory (default {DEFAULT_ICT})")
    p.add_argument("--no-expression", action="store_true", help="render every photo with expression weights 0")
    p.add_argument("--basis-albedo", action="store_true", help="an albedo from the bundle's texture basis")
    p.add_argument("--start", default="mean,truth", help="starts, comma-separated: mean, truth (default both)")
    p.add_argument("--variant", action="append", default=None,
                   help="NAME or NAME=KEY:VALUE,... a JointConfig (repeatable; default: joint)")
    p.add_argument("--out", type=Path, default=None, help="write the per-person records as JSON")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    starts = [s.strip() for s in args.start.split(",") if s.strip()]
    try:
        variants = dict(parse_variant(v) for v in (args.variant or ["joint"]))
    except (ValueError, ConfigError) as exc:
        sys.exit(f"bad --variant: {exc}")
    if not starts or set(starts) - {"mean", "truth"}:
        sys.exit(f"--start takes mean and/or truth, got {args.start!r}")
    if args.people < 1 or args.photos < 1:
        sys.exit("--people and --photos must be at least 1")
    prior = prior_or_exit(args.ict)
    fitter = Fitter(None, FitConfig(stages="base"))
    model = fitter.model
    if len(model.evaluate().vertices) != prior.n_vertices:
        sys.exit("the bundle's mesh does not share the ICT prior's topology (the floor needs it)")
    if args.no_expression:  # the same draws (rng.uniform still runs), every weight times 0
        person_maker.EXPRESSION_SCALE = (0.0, 0.0)
    if args.basis_albedo:
        person_maker.generate_vertex_albedo = basis_albedo(model)
    region = np.zeros(prior.n_vertices, bool)
    region[:NARROW_FACE_VERTICES] = True
    records = []
    for index in range(args.people):
        t0 = time.perf_counter()
        person = make_person(prior, np.random.default_rng(args.seed + index), args.photos, 512, "egl")

        def scorer(shape):
            return score(person, prior, model, region, model.evaluate(shape).vertices, True)

        images = [as_rgb_image(img, f"photo{k}") for k, img in enumerate(person["images"])]
        views, bases, _ = phase_one(fitter, [(img, fitter.find_faces(img)[0]) for img in images])
        truth = basis_projection(model, person["neutral"], region)
        record = {"seed": args.seed + index, "mean face": scorer(None), "floor": scorer(truth),
                  "single photo": float(np.mean([scorer(b["shape"]) for b in bases]))}
        for start in starts:
            start_bases = bases if start == "mean" else [{**b, "shape": truth} for b in bases]
            for name, config in variants.items():
                params, report, _ = joint_stage(fitter, views, start_bases, config)
                record[f"{start}/{name}"] = scorer(params["shape"])
                record[f"{start}/{name} loss"] = [report.loss_start, report.loss_end]
        records.append(record)
        print(f"seed {record['seed']}: " + ", ".join(f"{k} {v:.3f}" for k, v in record.items()
                                                    if isinstance(v, float)) + f" mm ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"options": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                        "variants": {v: c.to_dict() for v, c in variants.items()},
                                        "people": records}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
