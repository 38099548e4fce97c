"""What the detail model's fitting phases add, on held-out detailed faces rendered as photos.

    python benchmarks/detail_eval.py --data build/detail_data [--bundle DIR] [--ablation DIR]
                                     [--n 6] [--expressions 0,4,9] [--size 512] [--seed 3000]
                                     [--ict DIR] [--out results.json] [--split test|train]
                                     [--set NAME=VALUE ...] [--variant NAME=VALUE,... ...]
                                     [--same-person K]

The faces are the test identities of a detail data folder (``fv-train detail-data``: the
detailed set's people beyond the training ones), in the chosen expressions, with their ground
truth: the true detailed surface (smooth expression surface plus pores and wrinkles) and albedo
on the UV grid of the data's resolution. Each is rendered as the fitting benchmarks' photos are
(:func:`fv_training.synth.synthetic_faces.render_photo_like`: random pose, SH light, background,
painted eyes and mouth), fitted with the runtime (default :class:`~fv_runtime.FitConfig`, all the
phases the bundle has) and scored after each phase:

- 3-D error (docs/design.md §7, :func:`fv_training.evaluation.face_metric.face_error_mm`) against
  the true detailed surface over the narrow face (ICT vertices 0..6705), 200 mm scale, ICP with
  one global scale; the base row scores the base mesh, the others the UV-grid meshes;
- normal-map error: the mean angle (degrees) between the UV normal map of the fitted geometry and
  of the true detailed geometry, over the narrow face's texels, after rotating the fit onto the
  truth (Umeyama on the texels' positions).

- the detail alone (:mod:`detail_metrics`, a second table): the fitted detail height (the
  phase's UV-grid mesh minus the fit's own base mesh, along the base's normals) against the
  truth's (the true surface minus the base model's fit of it), texel by texel: RMS error and
  correlation, the same of their high-passes, the angle between the normal maps of the fit's
  base carrying either, and the fitted detail's own RMS. The base row has no detail: its errors
  are the truth's detail's size.

``--same-person K``: also fit each face with K - 1 more renders of the same person and expression
(other poses, lights and backgrounds) through :func:`fv_runtime.multi_view.fit_same_person`, and
score the first photo's fit (rows ``K photos: ``): the phases over an identity from K photos.

``--ablation DIR``: a bundle whose detail model was trained without the normal discriminator
(``fv-train detail --normal-discriminator no``); its phase-2 and phase-3 rows are added.
``--split train`` fits training identities instead (for choosing settings without the held-out
faces), ``--set NAME=VALUE`` changes a :class:`~fv_runtime.FitConfig` setting of every fit,
``--variant NAME=VALUE,...`` adds the rows of the main bundle fitted with other settings (with
its own base row where they change phase 1).
Not a test.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

import fv_runtime
from fv_runtime import FitConfig, Fitter, multi_view
from fv_runtime.bundle import load_bundle
from fv_runtime.config import ConfigError
from fv_runtime.detail_model import DetailModel
from fv_runtime.image_io import as_rgb_image
from fv_runtime.uv_maps import bundle_layout, normal_map
from fv_training.detail.data import MANIFEST, DetailDataConfig
from fv_training.evaluation.face_metric import face_error_mm, umeyama
from fv_training.models.ict_prior import load_face_prior
from fv_training.synth.detailed_scan import expression_surface, synth_person
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES, render_photo_like, sample_pose

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling module, however it is run
from detail_metrics import detail_height, detail_scores  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ICT = REPO.parent / "shared" / "data" / "ict-facekit-light"


def ground_truth(data: Path, name: str, expression: int, mean_geometry: np.ndarray, layout):
    """(texel positions [m, 3] cm, texel albedo [m, 3], the base model's fit of the truth: texel
    positions [m, 3] cm) of one test face (the base: the data's ``base_geometry + exp_offset``,
    the detail training pairs' condition)."""
    with np.load(data / "identities" / f"{name}.npz") as z:
        g = z["geometry"][expression].astype(np.float64) + mean_geometry
        b = z["base_geometry"].astype(np.float64) + z["exp_offset"][expression].astype(np.float64) + mean_geometry
        t = z["texture"].astype(np.float64)
    return (layout.from_map(np.moveaxis(g, 0, -1)), np.clip(layout.from_map(np.moveaxis(t, 0, -1)), 0, 1),
            layout.from_map(np.moveaxis(b, 0, -1)))


def test_identities(cfg: DetailDataConfig, n: int, split: str = "test") -> list[tuple[str, int]]:
    """The first ``n`` identities of ``split`` (``"test"`` or ``"train"``) of the data: ``(name,
    index in the detailed set)``."""
    return [(name, i) for i, (name, s) in enumerate(cfg.identity_names()) if s == split][:n]


def held_out_face(prior, cfg: DetailDataConfig, data: Path, layout, mean_geometry: np.ndarray, name: str, index: int,
                  expression: int, seed: int, size: int = 512) -> dict:
    """One held-out detailed face rendered as a photo: ``{"image": LoadedImage, "vertices": [m, 3]
    the true detailed surface on the UV grid (cm), "albedo": [m, 3], "base": [m, 3] the base
    model's fit of the truth, "height": [m] mm the true detail (:mod:`detail_metrics`)}``."""
    rng = np.random.default_rng([seed, index, expression])
    person = synth_person(prior, index, cfg.detailed)
    smooth, _, _ = expression_surface(prior, person, index, expression, cfg.detailed)
    gt_v, gt_albedo, gt_base = ground_truth(data, name, expression, mean_geometry, layout)
    pose, camera = sample_pose(smooth, rng, size)
    lm68 = np.array([int(np.argmin(np.linalg.norm(gt_v - smooth[k], axis=1))) for k in prior.landmarks])
    image, _ = render_photo_like(gt_v.astype(np.float32), gt_albedo.astype(np.float32), layout.triangles, lm68, pose,
                                 camera, size, rng)
    return {"image": as_rgb_image(image, f"{name}_exp{expression}"), "vertices": gt_v, "albedo": gt_albedo,
            "base": gt_base, "height": detail_height(gt_v, gt_base, layout)}


def normal_error_deg(pred: np.ndarray, truth: np.ndarray, layout, region: np.ndarray) -> float:
    """Mean angle between the normal maps of two texel-position sets ``[m, 3]`` over ``region``
    texels, after the rigid rotation that takes ``pred`` onto ``truth``."""
    _, rot, _ = umeyama(pred[region], truth[region], with_scale=True)
    n_pred = layout.from_map(normal_map(layout.to_map(pred @ rot.T), layout.mask)).astype(np.float64)
    n_true = layout.from_map(normal_map(layout.to_map(truth), layout.mask)).astype(np.float64)
    cos = np.clip((n_pred * n_true).sum(1), -1.0, 1.0)
    ok = region & (np.linalg.norm(n_pred, axis=1) > 0.5) & (np.linalg.norm(n_true, axis=1) > 0.5)
    return float(np.degrees(np.arccos(cos[ok])).mean())


def rows_of(result, layout, base_triangles) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The meshes to score per phase: name -> (vertices, triangles)."""
    out = {"base fit": (result.vertices, base_triangles)}
    if result.detail is not None:
        out["+ phase 2 (G_detail)"] = (result.detail.detailed_positions, layout.triangles)
        if "fit_exp" in [s.name for s in result.detail.stages]:
            out["+ phase 3 (G_exp)"] = (result.detail.positions, layout.triangles)
    return out


def score(result, face: dict, layout, region: np.ndarray, base_triangles: np.ndarray, skip_base: bool = False) -> dict:
    """``{row: {"mean_mm", "median_mm", "normal_deg", "fit_s", "detail": detail_scores}}`` of one
    fit of ``face`` (:func:`held_out_face`) after each phase."""
    gt_v, rows = face["vertices"], {}
    base_grid = layout.sample(result.vertices)  # the fit's base surface on the UV grid
    for row, (verts, tris) in rows_of(result, layout, base_triangles).items():
        if skip_base and row == "base fit":
            continue
        err = face_error_mm(gt_v, layout.triangles, verts, tris, region=region)
        grid_pred = base_grid if row == "base fit" else np.asarray(verts, np.float64)
        h_fit = detail_height(grid_pred, base_grid, layout)
        rows[row] = {"mean_mm": err["mean_mm"], "median_mm": err["median_mm"],
                     "normal_deg": normal_error_deg(grid_pred, gt_v, layout, region),
                     "fit_s": round(sum(result.timings.values()), 2),
                     "detail": detail_scores(h_fit, face["height"], base_grid, layout, region)}
    return rows


def print_tables(records: list[dict]) -> None:
    """The issue's table and the detail-alone table (means over the faces)."""
    order = ["base fit", "+ phase 2 (G_detail)", "+ phase 3 (G_exp)"]
    names = [k for r in records for k, v in r["rows"].items() if isinstance(v, dict)]
    prefixes = list(dict.fromkeys(k.rpartition(": ")[0] for k in names))
    names = sorted(set(names), key=lambda k: (prefixes.index(k.rpartition(": ")[0]), order.index(k.rpartition(": ")[2])))
    vals = {k: [r["rows"][k] for r in records if isinstance(r["rows"].get(k), dict)] for k in names}
    print("| method | 3-D error mean mm | median mm | normal-map error deg | fit s |")
    print("|---|---:|---:|---:|---:|")
    for k in names:
        v = vals[k]
        print(f"| {k} | {np.mean([x['mean_mm'] for x in v]):.3f} | {np.mean([x['median_mm'] for x in v]):.3f} | "
              f"{np.mean([x['normal_deg'] for x in v]):.2f} | {np.median([x['fit_s'] for x in v]):.1f} |")
    print("\nThe detail alone (benchmarks/detail_metrics.py):\n")
    print("| method | detail height RMS error mm | corr | high-pass RMS error mm | high-pass corr | "
          "detail normal error deg | fitted detail RMS mm |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for k in names:
        d = [x["detail"] for x in vals[k]]

        def m(key, d=d):
            return np.mean([x[key] for x in d])
        print(f"| {k} | {m('rms_mm'):.4f} | {m('corr'):.3f} | {m('hp_rms_mm'):.4f} | {m('hp_corr'):.3f} | "
              f"{m('normal_deg'):.3f} | {m('fit_rms_mm'):.4f} |")


def fit_config(settings: list[str]) -> FitConfig:
    """The default :class:`FitConfig` with ``NAME=VALUE`` settings (values as Python literals or
    strings)."""
    import ast

    options = {}
    for item in settings:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set takes NAME=VALUE, got {item!r}")
        try:
            options[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            options[name] = value
    try:
        return FitConfig.from_options(**options)
    except ConfigError as exc:
        raise SystemExit(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="detail data folder (fv-train detail-data)")
    parser.add_argument("--bundle", type=Path, default=None, help="bundle with a detail model (default: embedded)")
    parser.add_argument("--ablation", type=Path, default=None,
                        help="bundle whose detail model was trained without the normal discriminator")
    parser.add_argument("--n", type=int, default=6, help="test identities (default 6)")
    parser.add_argument("--expressions", default="0,4,9", help="expression indices (default 0,4,9)")
    parser.add_argument("--size", type=int, default=512, help="photo side (default 512)")
    parser.add_argument("--seed", type=int, default=3000, help="seed of the poses, lights, backgrounds")
    parser.add_argument("--ict", type=Path, default=DEFAULT_ICT, help="ICT FaceKit Light folder")
    parser.add_argument("--out", type=Path, default=None, help="write every record as JSON")
    parser.add_argument("--split", choices=("test", "train"), default="test",
                        help="the identities: test (held out; the default) or train (for choosing settings)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a FitConfig setting for every bundle's fits (repeatable)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                        help="also fit with the main bundle and these settings; its phase rows are added (repeatable)")
    parser.add_argument("--same-person", type=int, default=1, metavar="K",
                        help="also fit K renders of each face's person together and score the first (default 1: no)")
    args = parser.parse_args(argv)
    if args.same_person < 1:
        parser.error("--same-person must be at least 1")
    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    manifest = json.loads((args.data / MANIFEST).read_text())
    cfg = DetailDataConfig(**manifest["config"])
    prior = load_face_prior(args.ict)
    bundles = {"": load_bundle(args.bundle)}
    if args.ablation:
        bundles["w/o normal D: "] = load_bundle(args.ablation)
    for b in bundles.values():
        if not DetailModel.available(b):
            raise SystemExit(f"{b.root} has no detail model")
    config = fit_config(args.set)
    fitters = {k: Fitter(b, config) for k, b in bundles.items()}
    for v in args.variant:  # the main bundle again, with other settings
        fitters[f"{v}: "] = Fitter(bundles[""], fit_config(args.set + v.split(",")))
    base = fitters[""]
    for b in bundles.values():
        if DetailModel(b).resolution != cfg.resolution:
            raise SystemExit(f"{b.root}'s detail model works at R = {DetailModel(b).resolution}, the data at "
                             f"R = {cfg.resolution}: build the data at the model's resolution")
    layout = bundle_layout(base.bundle, cfg.resolution)
    region = (layout.corners < NARROW_FACE_VERTICES).all(1)
    mean_geometry = np.load(args.data / "mean_geometry.npy").astype(np.float64)
    tests = test_identities(cfg, args.n, args.split)
    expressions = [int(e) for e in args.expressions.split(",")]
    records, t_start = [], time.perf_counter()
    for name, index in tests:
        for e in expressions:
            face = held_out_face(prior, cfg, args.data, layout, mean_geometry, name, index, e, args.seed, args.size)
            record, main_base = {"identity": name, "expression": e, "rows": {}}, None
            for prefix, fitter in fitters.items():
                try:
                    result = fitter.fit_image(face["image"])[0]
                except Exception as exc:  # noqa: BLE001 - report each failure and go on
                    record["rows"][prefix + "failure"] = f"{type(exc).__name__}: {exc}"
                    continue
                # a variant's or the ablation's base row only where its phase 1 differs from the main one's
                same_base = main_base is not None and np.array_equal(result.vertices, main_base)
                main_base = result.vertices if not prefix else main_base
                rows = score(result, face, layout, region, fitter.model.triangles, skip_base=same_base)
                record["rows"].update({prefix + k: v for k, v in rows.items()})
            if args.same_person > 1:
                prefix = f"{args.same_person} photos: "
                others = [held_out_face(prior, cfg, args.data, layout, mean_geometry, name, index, e, args.seed + k,
                                        args.size)["image"] for k in range(1, args.same_person)]
                try:
                    first = multi_view.fit_same_person(base, [face["image"]] + others).per_photo[0]
                except Exception as exc:  # noqa: BLE001 - report each failure and go on
                    first = multi_view.PhotoFailure(face["image"].name, f"{type(exc).__name__}: {exc}")
                if isinstance(first, multi_view.PhotoFailure):
                    record["rows"][prefix + "failure"] = first.message
                else:
                    rows = score(first, face, layout, region, base.model.triangles)
                    record["rows"].update({prefix + k: v for k, v in rows.items()})
            records.append(record)
            print(f"{name} exp {e}: " + ", ".join(f"{k} {v['mean_mm']:.3f} mm {v['normal_deg']:.2f} deg"
                                                 for k, v in record["rows"].items() if isinstance(v, dict)), flush=True)
    print()
    print(f"machine: {platform.platform()} ({platform.machine()}), {os.cpu_count()} CPUs; python "
          f"{platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, fv {fv_runtime.__version__}")
    print(f"faces: {len(records)} ({len(tests)} {args.split} identities x expressions {expressions}), R = {cfg.resolution}, "
          f"bundle {base.bundle.root}, settings {args.set or 'default'}, {time.perf_counter() - t_start:.0f} s")
    print()
    print_tables(records)
    failures = [(r["identity"], r["expression"], v) for r in records for k, v in r["rows"].items() if k.endswith("failure")]
    print(f"\nfailures: {len(failures)}" + "".join(f"\n  {a} exp {b}: {c}" for a, b, c in failures))
    if args.out:
        args.out.write_text(json.dumps(records, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
