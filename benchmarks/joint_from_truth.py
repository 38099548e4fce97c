"""Where the joint stage's minimum lies: started from the phase-1 mean and from the true identity.

    python benchmarks/joint_from_truth.py [--seed 9107] [--people 1] [--photos 8] [--ict DIR]
                                          [--no-expression] [--basis-albedo] [--no-clip] [--start mean,truth]
                                          [--hold FACTOR,...]... [--variant NAME=KEY:VALUE,...]...
                                          [--out results.json]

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
not the optimiser, sets the error. ``--hold`` (with the truth start) also starts and holds other
factors at their truth, where the model can represent it: ``pose`` and ``light`` each photo's own
(the renderer's SH light is the fitter's: :func:`fv_runtime.sh.shade`), ``exp`` each photo's
expression offsets and ``tex`` the albedo projected onto the bundle's bases by least squares,
``lms`` the embedding's surface points of the true mesh projected as the 2-D and depth targets
(the photometric mask still from the detected outline), ``mask`` the photometric mask from that
true outline; each ``--hold`` is one more run. Each person's line also gives the projections'
residuals, the detector's landmark error against the true ones, and the share of clipped face
vertices and saturated mask pixels. ``--no-expression`` renders the same draws with every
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
from dataclasses import replace

from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.joint_terms import grown_face_mask
from fv_runtime.multi_view import joint_stage, phase_one
from fv_runtime.render import render_colours, vertex_normals
from fv_runtime.sh import shade
from fv_training.evaluation.face_metric import umeyama
from fv_training.synth import synthetic_faces
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES, sample_background, sample_light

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


HOLDABLE = ("pose", "light", "exp", "tex", "lms", "mask")
SATURATED = 254.5 / 255.0  # a crop pixel with a channel above this is taken as clipped


def capturing_renderer(truths: list, clip: bool = True):
    """A stand-in for :func:`~fv_training.synth.synthetic_faces.render_photo_like` that draws the
    same random numbers in the same order (so the same photos) and appends each photo's truth to
    ``truths``: ``vertices [n, 3]`` (expression included), ``pose [6]``, ``camera [3]``, ``light
    [27]``. ``clip=False`` scales the photo's light down until no shaded vertex exceeds 1 (the
    rest of the draw unchanged; the recorded light is the scaled one)."""
    def render(vertices, albedo, triangles, landmarks_68, pose, camera, size, rng, impl="egl", background=None):
        rotation = euler_to_matrix(pose[:3])
        screen = model_to_screen(vertices, pose, camera)
        normals = vertex_normals(vertices, triangles) @ rotation.T.astype(np.float32)
        light = sample_light(rng)
        shaded = shade(albedo, normals, light)
        if not clip:
            light = light / max(1.0, float(shaded[:NARROW_FACE_VERTICES].max()) / 0.999)
            shaded = shade(albedo, normals, light)
        colours = np.clip(shaded, 0.0, 1.0).astype(np.float32)
        if background is None:
            background = sample_background(rng, size)
        background = synthetic_faces._paint_holes(background, screen[landmarks_68, :2], rng)
        rgba = render_colours(screen, triangles, size, size, colours, background=background, impl=impl)
        truths.append({"vertices": np.asarray(vertices, np.float32), "pose": np.asarray(pose, np.float32),
                       "camera": np.asarray(camera, np.float32), "light": np.asarray(light, np.float32),
                       "clipped": float(np.mean((shaded[:NARROW_FACE_VERTICES] > 1.0).any(1)))})
        return np.ascontiguousarray(rgba[..., :3]), screen
    return render


def linear_projection(model, kind: str, target_offset: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """``[n_kind] float32`` least-squares coefficients of the bundle's ``kind`` basis (``exp`` or
    ``tex``; std folded in) for the per-vertex offset ``target_offset [n, 3]`` from the mean,
    on the vertices ``rows [n] bool`` (default all)."""
    a = model.bundle.array
    basis_name, std_name, _ = Names.COEFFICIENTS[kind]
    basis = a(basis_name).astype(np.float64) * a(std_name).astype(np.float64)[:, None]  # [k, 3n]
    use = np.repeat(np.ones(len(target_offset), bool) if rows is None else rows, 3)
    return np.linalg.lstsq(basis[:, use].T, np.asarray(target_offset, np.float64).reshape(-1)[use],
                           rcond=None)[0].astype(np.float32)


def true_landmarks(fitter, view, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """The landmark targets of ``view`` from the truth: the embedding's surface points of the
    true mesh projected with the true pose, ``(target [468, 2]`` crop pixels, ``depth [468]``
    crop pixels, relative as the landmark term reads it)."""
    verts = truth["vertices"].astype(np.float64)
    points = (verts[fitter.lm_vertices] * fitter.lm_bary[..., None]).sum(1)
    screen = model_to_screen(points, truth["pose"], truth["camera"])
    target = view.crop.image_to_crop(screen[:, :2]).astype(np.float32)
    d = screen[:, 2].astype(np.float64)
    depth = (view.camera[0] * (d - d.mean()) / d.mean()).astype(np.float32)
    return target, depth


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
    p.add_argument("--hold", action="append", default=None,
                   help="with the truth start: factors started AND held at their truth, comma-separated from "
                        f"{', '.join(HOLDABLE)} (lms: the true 2-D landmarks and depth instead of the detector's, the photometric "
                        "mask still from the detected outline; mask: the mask from the true landmarks' outline), "
                        "or none (repeatable: one run each; default none)")
    p.add_argument("--start-true", default="",
                   help="with the truth start: factors (pose, light, exp, tex) started at their truth but left free")
    p.add_argument("--no-clip", action="store_true",
                   help="scale each photo's light so that no shaded face vertex is clipped at 1")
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
    holds = []
    for spec in args.hold or ["none"]:
        names = tuple(h.strip() for h in spec.split(",") if h.strip() and h.strip() != "none")
        if set(names) - set(HOLDABLE):
            sys.exit(f"--hold takes none or {', '.join(HOLDABLE)}, got {spec!r}")
        holds.append(names)
    start_true = tuple(h.strip() for h in args.start_true.split(",") if h.strip())
    if set(start_true) - {"pose", "light", "exp", "tex"}:
        sys.exit(f"--start-true takes pose, light, exp, tex, got {args.start_true!r}")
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
    truths: list = []
    person_maker.render_photo_like = capturing_renderer(truths, clip=not args.no_clip)
    mean_tex = model.bundle.array(Names.MEAN_TEX).astype(np.float64)
    for index in range(args.people):
        t0 = time.perf_counter()
        truths.clear()
        albedos: list = []
        draw_albedo = person_maker.generate_vertex_albedo
        person_maker.generate_vertex_albedo = lambda *a, **k: albedos.append(draw_albedo(*a, **k)) or albedos[-1]
        try:
            person = make_person(prior, np.random.default_rng(args.seed + index), args.photos, 512, "egl")
        finally:
            person_maker.generate_vertex_albedo = draw_albedo

        def scorer(shape):
            return score(person, prior, model, region, model.evaluate(shape).vertices, True)

        images = [as_rgb_image(img, f"photo{k}") for k, img in enumerate(person["images"])]
        views, bases, _ = phase_one(fitter, [(img, fitter.find_faces(img)[0]) for img in images])
        truth = basis_projection(model, person["neutral"], region)
        record = {"seed": args.seed + index, "mean face": scorer(None), "floor": scorer(truth),
                  "single photo": float(np.mean([scorer(b["shape"]) for b in bases]))}
        # each factor's truth where the model can represent it
        true_tex = linear_projection(model, "tex", albedos[0][0] - mean_tex)
        true_exp = [linear_projection(model, "exp", t["vertices"] - person["neutral"], region) for t in truths]
        true_lms = [true_landmarks(fitter, view, t) for view, t in zip(views, truths)]
        exp_fit = [t["vertices"][region] - person["neutral"][region] - model.evaluate(None, e).vertices[region]
                   + model.evaluate().vertices[region] for t, e in zip(truths, true_exp)]
        record["exp projection residual mm"] = float(np.mean([np.linalg.norm(r, axis=1).mean() * 10 for r in exp_fit]))
        record["tex projection residual"] = float(np.abs(model.evaluate(None, None, true_tex).colours
                                                         - albedos[0][0]).mean())
        record["detector landmark error px"] = float(np.mean([np.linalg.norm(v.target - t, axis=1).mean()
                                                              for v, (t, _) in zip(views, true_lms)]))
        record["clipped face vertices"] = float(np.mean([t["clipped"] for t in truths]))
        record["saturated mask pixels"] = float(np.mean([
            (v.crop.rgb[grown_face_mask(v, 0.15)] > SATURATED).any(1).mean() for v in views]))
        for start in starts:
            for hold in (holds if start == "truth" else [()]):
                start_bases, start_views = bases, views
                if start == "truth":
                    start_bases = [{**b, "shape": truth} for b in bases]
                    for k, (b, t) in enumerate(zip(start_bases, truths)):
                        b.update({"pose": t["pose"].copy()} if "pose" in hold else {})
                        b.update({"light": t["light"].copy()} if "light" in hold else {})
                        b.update({"exp": true_exp[k].copy()} if "exp" in hold else {})
                        b.update({"tex": true_tex.copy()} if "tex" in hold else {})
                        b.update({"pose": t["pose"].copy()} if "pose" in start_true else {})
                        b.update({"light": t["light"].copy()} if "light" in start_true else {})
                        b.update({"exp": true_exp[k].copy()} if "exp" in start_true else {})
                        b.update({"tex": true_tex.copy()} if "tex" in start_true else {})
                label = start + ("+" + "+".join(hold) if hold else "") + (
                    f" (from true {'+'.join(start_true)})" if start == "truth" and start_true else "")
                for name, config in variants.items():
                    if "lms" in hold or "mask" in hold:  # the mask from one outline, the targets from either
                        outline = [replace(v, target=t) for v, (t, _) in zip(views, true_lms)] if "mask" in hold else views
                        start_views = [replace(v, face_mask=grown_face_mask(o, config.mask_grow) if config.mask_grow
                                               else fitter._photo_mask(o.crop, o.target))
                                       for v, o in zip(views, outline)]
                        if "lms" in hold:
                            start_views = [replace(v, target=t, depth=d) for v, (t, d) in zip(start_views, true_lms)]
                        config = replace(config, mask_grow=0.0)
                    params, report, _ = joint_stage(fitter, start_views, start_bases, config,
                                                    hold=tuple(h for h in hold if h not in ("lms", "mask")))
                    record[f"{label}/{name}"] = scorer(params["shape"])
                    record[f"{label}/{name} loss"] = [report.loss_start, report.loss_end]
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
