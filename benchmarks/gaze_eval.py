"""Gaze error of the fit on held-out synthetic photos with eyeballs turned by a known gaze.

    python benchmarks/gaze_eval.py [--n 40] [--seed 3000] [--ict DIR] [--bundle DIR] [--size 512]
                                   [--max-gaze 25] [--iris-tint 0] [--impl egl|numpy] [--picture PNG]

Face ``i`` is :func:`fv_training.synth.synthetic_faces.make_test_face` from ``default_rng(seed +
i)`` (seeds training and the other benchmarks do not use) with ICT's two eyeballs added: the true
identity's own eyeballs (ICT's neutral eyeballs plus the identity's modes on them, so not the
bundle's rigid placement), turned about their centres by one gaze ``(yaw, pitch)`` drawn uniformly
in ``+-max-gaze`` degrees for both eyes, textured with the bundle's eyeball texture and drawn where
they are nearer than the face. The photo goes through the whole runtime fit (detector, landmarks,
refiner, phase 1; the iris model and the gaze, :mod:`fv_runtime.gaze`), and per eye the angle
between the true and the fitted gaze directions is scored (degrees; also yaw and pitch apart),
against the rest gaze (predicting 0). The iris model's centre is scored against the projection
of the true iris disc's centre (pixels, and in true iris radii). Eyes the expression closes
(ICT ``eyeBlink`` weight over 0.3) are reported apart.

Each fit's gaze is scored twice, side by side: the iris step alone (``fit_gaze``) and refined
photometrically (:func:`fv_runtime.gaze_photometric.refine_gaze` on the same fit, its time per
fit reported), for three variants of both steps on the same fits: each eye alone on the
identity's eyeball placement (``alone``: before the binocular prior, docs/eyes.md), alone on
the eyeballs anchored to the iris model's eye contour (``anchored``, off by default), and both
eyes jointly under the binocular prior on the default placement (the library's default; its
scales ``--sigma-vergence``/``--sigma-disparity``). The unlabelled rows are the default's. The photos' eyes carry the bundle's own eyeball texture, which flatters the
photometric term; ``--iris-tint T`` recolours each photo's iris by per-channel factors
``exp(N(0, T))`` (drawn apart, so the faces and gazes stay those of the seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BLINK_LIMIT = 0.3


def _truth_eyes(ict_npz: Path, id_coeffs: np.ndarray) -> np.ndarray:
    """``[2, n, 3]`` the identity's own outer eyeball shells (cm)."""
    from fv_export.eye_bundle import ICT_EYE_SHELLS

    with np.load(ict_npz) as npz:
        out = []
        for lo, hi in ICT_EYE_SHELLS:
            out.append(npz["neutral"][lo:hi + 1] + np.einsum("k,kvc->vc", id_coeffs, npz["id_deltas"][:, lo:hi + 1]))
    return np.asarray(out, np.float64)


def add_eyes_to_photo(face, eyes_rest: np.ndarray, gaze: np.ndarray, eye_model, impl: str,
                      tint: np.ndarray | None = None):
    """The test photo with the eyeballs ``eyes_rest [2, n, 3]`` turned by ``gaze [2]`` drawn in
    (the iris's colour multiplied by ``tint [3]`` where given):
    ``(image, true iris centres [2, 2] continuous px, true iris radii [2] px)``."""
    from fv_export.eye_bundle import IRIS_ANGLE_DEG, eyeball_frame
    from fv_runtime.camera import model_to_screen
    from fv_runtime.eyes import gaze_rotation
    from fv_runtime.raster import rasterize
    from fv_runtime.render import render_colours, render_texture

    size = face.image.shape[0]
    face_depth = rasterize(model_to_screen(face.vertices, face.pose, face.camera), face.triangles, size, size,
                           impl=impl).depth
    image = face.image.copy()
    r = gaze_rotation(*gaze)
    iris, radius = [], []
    for e in range(2):
        centre, axis, apex = eyeball_frame(eyes_rest[e])
        turned = centre + (eyes_rest[e] - centre) @ r.T
        tri_uv = eye_model.tri_uv if e == 0 else eye_model.tri_uv[:, ::-1]
        screen = model_to_screen(turned, face.pose, face.camera)
        rgba = render_texture(screen, eye_model.triangles[e], size, size, eye_model.texture, eye_model.uv, tri_uv,
                              impl=impl)
        depth = rasterize(screen, eye_model.triangles[e], size, size, impl=impl).depth
        on = (rgba[..., 3] > 0) & (depth < face_depth)
        colour = rgba[on, :3] * 0.85  # a little darker than the texture: shade
        if tint is not None:  # the iris (within IRIS_ANGLE_DEG of the axis, a 2-degree soft edge) recoloured
            d = eyes_rest[e] - centre
            ang = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
            m = np.clip((IRIS_ANGLE_DEG - ang) / 2.0 + 0.5, 0, 1)
            mask = render_colours(screen, eye_model.triangles[e], size, size, np.repeat(m[:, None], 3, 1),
                                  impl=impl)[..., 0].astype(np.float64) / 255.0
            colour = colour * (1 + mask[on, None] * (np.asarray(tint) - 1))
        image[on] = np.clip(np.round(colour), 0, 255).astype(np.uint8)
        disc = centre + r @ (apex - centre)  # eyeball_frame's iris point: the iris disc's centre
        iris.append(model_to_screen(disc[None], face.pose, face.camera)[0, :2])
        # a point of the iris's edge: IRIS_ANGLE_DEG off the axis, in the disc's plane
        ortho = np.cross(axis, [1.0, 0, 0])
        ortho /= np.linalg.norm(ortho)
        depth = np.linalg.norm(apex - centre)
        edge = centre + r @ (depth * axis + depth * np.tan(np.radians(IRIS_ANGLE_DEG)) * ortho)
        radius.append(float(np.linalg.norm(model_to_screen(edge[None], face.pose, face.camera)[0, :2] - iris[-1])))
    return image, np.asarray(iris), np.asarray(radius)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between the gaze directions of angles ``a [2]`` and ``b [2]``."""
    from fv_runtime.eyes import gaze_rotation

    u, v = gaze_rotation(*a)[:, 2], gaze_rotation(*b)[:, 2]
    return float(np.degrees(np.arccos(np.clip(u @ v, -1, 1))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--seed", type=int, default=3000)
    p.add_argument("--ict", type=Path, default=ROOT.parent / "shared/data/ict-facekit-light")
    p.add_argument("--bundle", type=Path, default=None)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--max-gaze", type=float, default=25.0)
    p.add_argument("--iris-tint", type=float, default=0.0, help="recolour the photos' irises (log-normal sigma)")
    p.add_argument("--impl", default="egl", choices=("egl", "numpy"))
    p.add_argument("--picture", type=Path, default=None, help="write the first 4 faces' eye regions and fits here")
    p.add_argument("--sigma-vergence", type=float, default=None,
                   help="the binocular prior's in both steps (default: each step's own)")
    p.add_argument("--sigma-disparity", type=float, default=None,
                   help="the binocular prior's in both steps (default: each step's own)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from fv_runtime.bundle import load_bundle
    from fv_runtime.eyes import eye_model_of
    from fv_runtime.fit_config import FitConfig
    from fv_runtime.fitting import Fitter
    from fv_runtime.gaze import (PIXEL_SIGMA_IRIS, SIGMA_DISPARITY_DEG, SIGMA_VERGENCE_DEG, fit_eyes, fit_gaze,
                                 fixation_angles, iris_residuals)
    from fv_runtime.gaze_photometric import PhotoGazeConfig, refine_gaze
    from fv_training.models.ict_prior import load_face_prior
    from fv_training.synth.synthetic_faces import make_test_face

    prior = load_face_prior(args.ict)
    blink = [prior.exp_names.index(n) for n in ("eyeBlink_L", "eyeBlink_R")]
    bundle = load_bundle(args.bundle)
    eye_model = eye_model_of(bundle)
    if eye_model is None:
        sys.exit(f"bundle {bundle.root} has no eyes (fv-export eyes)")
    fitter = Fitter(bundle, FitConfig(stages="base", gaze_photometric=False))
    sv = SIGMA_VERGENCE_DEG if args.sigma_vergence is None else args.sigma_vergence
    sd = SIGMA_DISPARITY_DEG if args.sigma_disparity is None else args.sigma_disparity
    joint_photo = PhotoGazeConfig() if args.sigma_vergence is None and args.sigma_disparity is None else (
        PhotoGazeConfig(sigma_vergence=sv, sigma_disparity=sd))
    photo_config = {False: PhotoGazeConfig(binocular=False), True: joint_photo}
    rows, failures, pictures, refine_s, pairs = [], [], [], [], []
    t0 = time.perf_counter()
    for i in range(args.n):
        rng = np.random.default_rng(args.seed + i)
        face = make_test_face(prior, rng, size=args.size, impl=args.impl)
        gaze = rng.uniform(-args.max_gaze, args.max_gaze, 2)
        tint = (np.exp(np.random.default_rng([args.seed + i, 1]).normal(0, args.iris_tint, 3))
                if args.iris_tint > 0 else None)
        image, iris_true, iris_radius = add_eyes_to_photo(face, _truth_eyes(args.ict / "ict_face_model.npz",
                                                                            face.id_coeffs), gaze, eye_model, args.impl,
                                                          tint)
        try:
            result = fitter.fit_image(image)[0]
        except Exception as exc:  # noqa: BLE001 (a failed face is counted and listed)
            failures.append((i, str(exc)[:80]))
            continue
        pose, cam = np.asarray(result.params["pose"], np.float64), np.asarray(result.camera, np.float64)
        neutral = fitter.model.evaluate(result.params["shape"]).vertices
        lms = result.landmarks_mediapipe - np.float32(0.5)  # the landmarks the fit's gaze had (pixel indices)
        g_alone = fit_gaze(bundle, image, lms, neutral, pose, cam, binocular=False, anchor=False)
        g_anchored = fit_gaze(bundle, image, lms, neutral, pose, cam, binocular=False, face_vertices=result.vertices,
                              anchor=True)
        g_default = fit_gaze(bundle, image, lms, neutral, pose, cam, binocular=False, face_vertices=result.vertices)
        both = fit_eyes(g_default.placed, pose, cam, g_default.iris_target,
                        PIXEL_SIGMA_IRIS * g_default.iris_radius, sigma_vergence=sv, sigma_disparity=sd)
        g_both = dataclasses.replace(g_default, angles=both, iris_fitted=g_default.iris_target + np.array([
            iris_residuals(both[e], g_default.placed.centres[e], g_default.placed.scales[e],
                           g_default.placed.iris[e], pose, cam, g_default.iris_target[e])[0] for e in range(2)]))
        steps = {"alone": g_alone, "anchored": g_anchored, "joint": g_both}
        refined = {}
        for k, g in steps.items():
            t1 = time.perf_counter()
            refined[k] = refine_gaze(bundle, image, g, result.vertices, fitter.model.triangles, pose, cam,
                                     result.params["light"], config=photo_config[k == "joint"], impl=args.impl)
            if k == "joint":
                refine_s.append(time.perf_counter() - t1)
        pairs.append({"fixation": np.r_[np.subtract(*fixation_angles(g_both.placed.centres, pose))],
                      **{k: np.subtract(*g.angles) for k, g in steps.items()},
                      **{f"{k}_photo": np.subtract(*g.angles) for k, g in refined.items()}})
        g = g_both
        for e in range(2):
            closed = float(face.exp_weights[blink[e]]) > BLINK_LIMIT
            rows.append({"face": i, "eye": e, "closed": closed, "error": angle_between(g.angles[e], gaze),
                         "photo": angle_between(refined["joint"].angles[e], gaze),
                         "alone": angle_between(g_alone.angles[e], gaze),
                         "alone_photo": angle_between(refined["alone"].angles[e], gaze),
                         "anchored": angle_between(g_anchored.angles[e], gaze),
                         "anchored_photo": angle_between(refined["anchored"].angles[e], gaze),
                         "photo_yaw": abs(refined["joint"].angles[e, 0] - gaze[0]),
                         "photo_pitch": abs(refined["joint"].angles[e, 1] - gaze[1]),
                         "rest": angle_between(np.zeros(2), gaze), "yaw": abs(g.angles[e, 0] - gaze[0]),
                         "pitch": abs(g.angles[e, 1] - gaze[1]),
                         "iris_px": float(np.linalg.norm(g.iris_target[e] - iris_true[e])),
                         "iris_rel": float(np.linalg.norm(g.iris_target[e] - iris_true[e]) / iris_radius[e]),
                         "head_yaw": float(np.degrees(face.pose[1]))})
        if args.picture is not None and len(pictures) < 4:
            pictures.append((image, dataclasses.replace(result, gaze=refined["joint"]), iris_true))
    wall = time.perf_counter() - t0

    def table(sel, what):
        if not sel:
            print(f"{what}: none")
            return
        col = lambda k: np.array([r[k] for r in sel])  # noqa: E731
        print(f"{what}: {len(sel)} eyes")
        print("| quantity | median | mean | 90th pct | 95th pct |\n|---|---|---|---|---|")
        for k, name in (("alone", "gaze error, iris step, eyes alone (deg)"),
                        ("alone_photo", "gaze error, photometric, eyes alone (deg)"),
                        ("anchored", "gaze error, iris step, anchored, eyes alone (deg)"),
                        ("anchored_photo", "gaze error, photometric, anchored, eyes alone (deg)"),
                        ("error", "gaze error, iris step (deg)"), ("photo", "gaze error, photometric (deg)"),
                        ("rest", "gaze error, rest gaze (deg)"),
                        ("yaw", "yaw error, iris step (deg)"), ("photo_yaw", "yaw error, photometric (deg)"),
                        ("pitch", "pitch error, iris step (deg)"), ("photo_pitch", "pitch error, photometric (deg)"),
                        ("iris_px", "iris centre error (px)"), ("iris_rel", "iris centre error (iris radii)")):
            v = col(k)
            print(f"| {name} | {np.median(v):.2f} | {v.mean():.2f} | {np.percentile(v, 90):.2f} "
                  f"| {np.percentile(v, 95):.2f} |")

    print(f"{args.n} faces ({args.size} px, gaze uniform in +-{args.max_gaze:g} deg, seeds {args.seed}..."
          f"{args.seed + args.n - 1}, iris tint {args.iris_tint:g}), {len(failures)} failed, {wall:.0f} s; "
          f"photometric refinement {1000 * np.mean(refine_s) if refine_s else float('nan'):.0f} ms per fit "
          f"(median {1000 * np.median(refine_s) if refine_s else float('nan'):.0f}); binocular prior sigmas "
          f"(vergence, disparity) {sv:g}, {sd:g} deg (iris step), {joint_photo.sigma_vergence:g}, "
          f"{joint_photo.sigma_disparity:g} deg (photometric)")
    table([r for r in rows if not r["closed"]], "open eyes")
    table([r for r in rows if r["closed"]], f"closed eyes (eyeBlink > {BLINK_LIMIT})")
    if pairs:  # the truth turns both eyes alike: vergence and disparity 0
        print("left less right eye (deg; truth 0): median |yaw diff|, |pitch diff|; mean yaw diff")
        for k in ("fixation", "alone", "alone_photo", "anchored", "anchored_photo", "joint", "joint_photo"):
            d = np.array([p[k] for p in pairs])
            print(f"| {k} | {np.median(np.abs(d[:, 0])):.2f} | {np.median(np.abs(d[:, 1])):.2f} | {d[:, 0].mean():.2f} |")
    for i, msg in failures:
        print(f"face {i} failed: {msg}")
    if pictures:
        write_picture(args.picture, pictures, bundle)
    return 0


def write_picture(path: Path, pictures, bundle) -> None:
    """Per face: the photo's eye region, and the fitted eyes (the photometric refinement's gaze)
    rendered over it (the preview's textured panel cropped the same way); the iris model's centres
    (red) and the truth (green)."""
    import cv2

    from fv_runtime.fit_outputs import make_preview, unwrap_texture
    from fv_runtime.eye_outputs import eye_meshes
    from fv_runtime.model import FaceModel

    model = FaceModel(bundle)
    rows = []
    for image, result, truth in pictures:
        texture, vis = unwrap_texture(result, image, model.triangles, model.uv, model.tri_uv, size=512)
        prev = make_preview(result, image, model.triangles, model.uv, model.tri_uv, texture, panel=384,
                            visibility=vis, eyes=eye_meshes(bundle, result))
        panels = [prev[:, :384], prev[:, 3 * 384:]]
        marks = panels[0].copy()
        from fv_runtime.fit_outputs import preview_box

        x0, y0, side = preview_box(np.asarray(result.landmarks_target, np.float64), *result.image_size)
        s = 384 / side
        for pts, colour in ((truth, (0, 255, 0)), (result.gaze.iris_target, (255, 0, 0))):
            for x, y in (np.asarray(pts) - [x0, y0]) * s:
                cv2.circle(marks, (int(round(x)), int(round(y))), 2, colour, -1, cv2.LINE_AA)
        band = slice(384 * 25 // 100, 384 * 55 // 100)
        rows.append(np.concatenate([marks[band], panels[1][band]], 1))
    out = np.concatenate(rows, 0)
    cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR))
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
