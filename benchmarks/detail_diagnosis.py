"""Why fitting phase 2 does (not) move the detail towards the truth: measurements on detailed
faces rendered as benchmarks/detail_eval.py renders them (by default TRAIN identities, so that
what it shows can choose settings without looking at the held-out faces).

    python benchmarks/detail_diagnosis.py --data build/detail_data [--bundle DIR] [--n 3]
                                          [--expressions 0,9] [--split train] [--steps 200]

Per face, after phase 1 (default :class:`~fv_runtime.FitConfig`):

1. *Does the photo show the detail?* The truth rendered again without its detail (the base
   model's fit of the truth, same pose, light, background): the mean absolute difference of the
   face's pixels at the photo's size and in the fit's crop (``render_size``), in levels of 255,
   beside the mean absolute residual of phase 1's render in the crop.
2. *Does the loss prefer the truth's detail?* Phase 2's loss (``fit_detail``, photometric +
   landmarks, the fit's pose and light, one pixel draw) of the fit's base surface on the UV grid
   with no detail, with the truth's detail height put on it along its normals, and with the
   detail of the generator at the phase's random start, at ``z = 0`` with zero noise and at the
   phase's end (and the end's geometry with the base albedo, the end's albedo on the base
   geometry: which of the two lowers the loss).
3. *The gradients at the start*: the norms of the loss's gradient with respect to ``z`` and to
   the noise maps, the photometric and the landmark terms apart, against the noise
   regulariser's.
4. *What the phase moves*: the distance of ``z`` and of the noise from their start, the detail
   height's RMS change, and the correlation of that change with ``h_true - h_start`` (does the
   phase walk towards the truth's detail?).
5. *Can the generator reach the truth?* (torch) ``z`` and the noise optimised (Adam, ``--steps``)
   against the truth's detail height ``h_true`` on the fit's condition: the best detail height
   RMS error the generator's output can have on this face, beside the generator's at ``z = 0``
   with zero noise and at the phase's result (:mod:`detail_metrics`).
6. *Does phase 2 find the detail when the photo is what its model renders?* The crop's face
   pixels replaced by the ``fit_detail`` graph's own render of the fit's base surface carrying
   the truth's detail (the fit's pose, light and albedo), the landmark targets by that surface's
   landmarks; phase 2 run on it: its detail scores (the base residual removed, only the detail
   is left to explain).

Not a test; needs torch (5) and the ICT prior.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from fv_runtime import Fitter
from fv_runtime.bundle import load_bundle
from fv_runtime.detail_model import Latent
from fv_runtime.image_io import as_rgb_image
from fv_runtime.uv_maps import bundle_layout, normal_map
from fv_training.detail.data import MANIFEST, DetailDataConfig
from fv_training.models.ict_prior import load_face_prior
from fv_training.synth.detailed_scan import expression_surface, synth_person
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES, render_photo_like, sample_pose

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling scripts, however it is run
from detail_eval import DEFAULT_ICT, fit_config, ground_truth, test_identities  # noqa: E402
from detail_metrics import detail_height, detail_scores  # noqa: E402

log = logging.getLogger("detail_diagnosis")


def renders(prior, cfg, data, layout, mean_geometry, name, index, expression, seed, size):
    """The face rendered as detail_eval renders it, with and without its detail (same draws):
    ``(photo [S, S, 3] uint8, photo without detail, truth positions [m, 3], truth base [m, 3])``."""
    out = []
    gt_v, gt_albedo, gt_base = ground_truth(data, name, expression, mean_geometry, layout)
    person = synth_person(prior, index, cfg.detailed)
    smooth, _, _ = expression_surface(prior, person, index, expression, cfg.detailed)
    lm68 = np.array([int(np.argmin(np.linalg.norm(gt_v - smooth[k], axis=1))) for k in prior.landmarks])
    for verts in (gt_v, gt_base):
        rng = np.random.default_rng([seed, index, expression])
        pose, camera = sample_pose(smooth, rng, size)
        image, _ = render_photo_like(verts.astype(np.float32), gt_albedo.astype(np.float32), layout.triangles, lm68,
                                     pose, camera, size, rng)
        out.append(image)
    return out[0], out[1], gt_v, gt_base


def face_pixels(fitter, image: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, float]:
    """The face's crop pixels (the fit's face mask) of two photos: ``(mean |diff| in the crop,
    levels of 255, the view)``."""
    view = fitter.prepare_view(as_rgb_image(image, "a"), fitter.find_faces(as_rgb_image(image, "a"))[0])
    from fv_runtime.crop import make_crop

    crop_b = make_crop(other, view.face.target[:, :2].astype(np.float64) + 0.5, fitter.config.render_size)
    m = view.face_mask
    return view, float(np.abs(view.crop.rgb[m] - crop_b.rgb[m]).mean() * 255.0)


def best_reachable(bundle, details, cond, e_map, base_grid, h_true, layout, region, steps: int, seed: int):
    """(torch) The detail height ``[m]`` of ``G_detail``'s output at its ``z`` and noise optimised
    against ``h_true [m]`` on ``cond``: the best the generator can do on this condition."""
    import torch
    from fv_export.detail_bundle import generator_from_bundle

    g = generator_from_bundle(bundle, "detail")
    torch.manual_seed(seed)
    c = torch.from_numpy(cond)
    mask = torch.from_numpy(details.mask)
    feats = [f.detach() for f in g.encode(c)]
    n = layout.from_map(normal_map(layout.to_map(base_grid.astype(np.float32)), layout.mask)).astype(np.float32)
    rows, cols = torch.from_numpy(layout.texel[:, 0]), torch.from_numpy(layout.texel[:, 1])
    nt, ht = torch.from_numpy(n), torch.from_numpy(h_true.astype(np.float32))
    reg = torch.from_numpy(region)
    base_maps = c[0, :3, rows, cols].T  # [m, 3] network units

    def height(out):
        return ((out[0, :3, rows, cols].T - base_maps) / details.geometry_scale * nt).sum(1) * 10.0

    z = torch.zeros(1, g.cfg.z_dim, requires_grad=True)
    noise = [torch.zeros_like(x).requires_grad_(True) for x in g.random_noise(1)]
    opt = torch.optim.Adam([z, *noise], lr=0.03)
    for _ in range(steps):
        h = height(g.synthesize_z(z, feats, noise, c, mask))
        loss = ((h - ht)[reg] ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return height(g.synthesize_z(z, feats, noise, c, mask)).double().numpy()


def oracle_context(fitter, d, context: dict, surface: np.ndarray, albedo: np.ndarray) -> dict:
    """Phase 2's context with the crop's face pixels (those ``surface [m, 3]`` covers) replaced by
    the ``fit_detail`` graph's own rendering of ``surface`` with ``albedo`` at the context's pose
    and light, and the landmark targets by the surface's projected landmarks."""
    from fv_runtime.camera import model_to_screen
    from fv_runtime.raster import rasterize

    size = fitter.config.render_size
    tri_id = rasterize(model_to_screen(surface.astype(np.float32), context["pose"], context["camera"]),
                       d.grid_triangles, size, size, impl=fitter.config.impl).tri_id
    ii, jj = np.nonzero(tri_id >= 0)
    rgb = np.array(context["rgb"], copy=True)
    feeds = {"texel_positions": surface.astype(np.float32), "texel_albedo": albedo.astype(np.float32),
             **d._fixed_feeds(context), "pixel_xy": np.stack([jj + 0.5, ii + 0.5], 1).astype(np.float32),
             "pixel_tri": tri_id[ii, jj].astype(np.int32), "pixel_rgb": rgb[ii, jj].astype(np.float32),
             "pixel_weight": np.ones(len(ii), np.float32)}
    out = fitter.backend("fit_detail", feeds)
    rgb[ii, jj] = np.clip(out[3], 0.0, 1.0)
    return {"camera": context["camera"], "rgb": rgb, "face_mask": context["face_mask"],
            "target": np.where(d.lm_weight[:, None] > 0, out[4], context["target"]).astype(np.float32),
            "depth": context["depth"]}


def diagnose(fitter, bundle, face: dict, layout, region, steps: int) -> dict:
    """The measurements 1-5 of the module docstring of one face."""
    cfg = fitter.config
    photo, flat, gt_v, gt_base = face["photo"], face["flat"], face["vertices"], face["base"]
    h_true = detail_height(gt_v, gt_base, layout)
    out = {"detail_rms_mm": float(np.sqrt((h_true[region] ** 2).mean()))}
    face_mask = np.any(photo != flat, axis=2)
    out["photo_pixels_changed"] = int(face_mask.sum())
    # 1. the photo with and without the detail
    view, out["crop_diff_255"] = face_pixels(fitter, photo, flat)
    ph = np.abs(photo.astype(np.float64) - flat.astype(np.float64))
    out["photo_diff_255_changed"] = float(ph[face_mask].mean()) if face_mask.any() else 0.0
    params, _ = fitter.fit_base(view)
    d = fitter._detail_fitter()
    context = {"camera": view.camera, "rgb": view.crop.rgb, "face_mask": view.face_mask, "target": view.target,
               "depth": view.depth, "pose": params["pose"], "light": params["light"]}
    model, dm = fitter.model, d.details
    neutral = model.evaluate(params["shape"], None, params["tex"])
    expressive = model.evaluate(params["shape"], params["exp"])
    base_grid = layout.sample(expressive.vertices)
    e_map = dm.offset_map(expressive.vertices - neutral.vertices)
    cond = dm.detail_condition(neutral.vertices, neutral.colours)
    feats = dm.encode("detail", cond)
    albedo = np.clip(layout.sample(neutral.colours), 0, 1).astype(np.float32)
    n_base = layout.from_map(normal_map(layout.to_map(base_grid.astype(np.float32)), layout.mask)).astype(np.float64)
    # phase 1's render residual in the crop (its loss's photometric term at the fit's pixels)
    rng = np.random.default_rng([cfg.seed, 7])

    def loss_of(positions, alb, w_photo=cfg.w_photo, w_lms=cfg.w_lms_photo):
        state = np.random.default_rng([cfg.seed, 7])  # one pixel draw for every surface
        feeds = {"texel_positions": np.asarray(positions, np.float32), "texel_albedo": np.asarray(alb, np.float32),
                 **d._fixed_feeds(context), **d._pixels(np.asarray(positions, np.float32), context, state)}
        feeds["w_photo"], feeds["w_lms"] = np.array(w_photo, np.float32), np.array(w_lms, np.float32)
        feeds["w_depth"] = np.array(cfg.w_depth * w_lms, np.float32)
        o = fitter.backend("fit_detail", feeds)
        return float(o[0]), o[1], o[2]

    photo_only = loss_of(base_grid, albedo, w_lms=0.0)[0]
    out["base_photo_rmse_255"] = float(np.sqrt(photo_only / cfg.w_photo / 3.0) * 255.0)  # RMS per channel
    # 2. the loss of the fit's base with no detail, the truth's detail, the generator's
    with_true = base_grid + n_base * (h_true / 10.0)[:, None]
    out["loss_no_detail"] = loss_of(base_grid, albedo)[0]
    out["loss_true_detail"] = loss_of(with_true, albedo)[0]
    start = dm.random_latent("detail", np.random.default_rng([cfg.seed, 2]))
    zero = Latent(np.zeros_like(start.z), tuple(np.zeros_like(n) for n in start.noise))
    result = d.fit(params, {k: context[k] for k in ("camera", "rgb", "face_mask", "target", "depth")}, "detail")
    end = result.latents["detail"]
    heights = {}
    for name, lat in (("start", start), ("zero", zero), ("end", end)):
        maps = dm.generate("detail", cond, lat)
        pos = dm.texel_positions(maps[:, :3] + e_map)
        heights[name] = detail_height(pos, base_grid, layout)
        out[f"loss_{name}"] = loss_of(pos, d._albedo(maps))[0]
        out[f"detail_{name}"] = detail_scores(heights[name], h_true, base_grid, layout, region)
        if name == "end":  # where the phase's drop of the loss comes from: the geometry or the texture
            out["loss_end_geometry_base_albedo"] = loss_of(pos, albedo)[0]
            out["loss_end_albedo_base_geometry"] = loss_of(base_grid, d._albedo(maps))[0]
    # 3. the gradients at the start (the chain: render gradients -> VJP), each term apart
    maps = dm.generate("detail", cond, start)
    pos = dm.texel_positions(maps[:, :3] + e_map)
    raw = maps[0, 3:6, d.rows, d.cols]
    for term, (wp, wl) in {"photo": (cfg.w_photo, 0.0), "landmarks": (0.0, cfg.w_lms_photo)}.items():
        _, g_pos, g_alb = loss_of(pos, d._albedo(maps), wp, wl)
        grad_maps = np.zeros_like(maps)
        grad_maps[0, :3, d.rows, d.cols] = g_pos / dm.geometry_scale
        grad_maps[0, 3:6, d.rows, d.cols] = np.where(np.abs(raw) < 1.0, g_alb * 0.5, 0.0)
        _, gz, gn = dm.vjp("detail", cond, feats, start, grad_maps)
        out[f"grad_z_{term}"] = float(np.linalg.norm(gz))
        out[f"grad_noise_{term}"] = float(np.sqrt(sum((g.astype(np.float64) ** 2).sum() for g in gn)))
        out[f"grad_geometry_map_{term}"] = float(np.linalg.norm(grad_maps[0, :3]))
        out[f"grad_texture_map_{term}"] = float(np.linalg.norm(grad_maps[0, 3:]))
    _, g_reg = d._noise_term(start)
    out["grad_noise_regulariser"] = float(np.sqrt(sum((g.astype(np.float64) ** 2).sum() for g in g_reg)))
    # 4. what the phase moved
    out["z_moved"] = float(np.linalg.norm(end.z - start.z))
    out["z_norm_start"] = float(np.linalg.norm(start.z))
    out["noise_moved_rms"] = float(np.sqrt(np.mean(np.concatenate([(a - b).ravel() for a, b in zip(end.noise, start.noise)]) ** 2)))
    change = heights["end"] - heights["start"]
    out["height_change_rms_mm"] = float(np.sqrt((change[region] ** 2).mean()))
    want = (h_true - heights["start"])[region]
    c, w = change[region] - change[region].mean(), want - want.mean()
    out["change_corr_with_wanted"] = float((c * w).sum() / max(np.sqrt((c * c).sum() * (w * w).sum()), 1e-12))
    # 6. the oracle photo: the crop's face pixels replaced by the fit's own render (its pose, light,
    # albedo) of its base surface carrying the truth's detail, the landmark targets by that
    # surface's projected landmarks: a photo that phase 2's model explains exactly at the truth
    oracle = oracle_context(fitter, d, context, with_true, albedo)
    res_o = d.fit(params, oracle, "detail")
    maps = dm.generate("detail", cond, res_o.latents["detail"])
    h_o = detail_height(dm.texel_positions(maps[:, :3] + e_map), base_grid, layout)
    out["detail_oracle_photo"] = detail_scores(h_o, h_true, base_grid, layout, region)
    out["oracle_loss_start"] = res_o.stages[0].loss_start  # at the random start (the truth: ~0)
    # 5. the best the generator reaches on this condition
    if steps:
        h_best = best_reachable(bundle, dm, cond, e_map, base_grid, h_true, layout, region, steps, cfg.seed)
        out["detail_best"] = detail_scores(h_best, h_true, base_grid, layout, region)
    del rng
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--bundle", type=Path, default=None)
    p.add_argument("--n", type=int, default=3)
    p.add_argument("--expressions", default="0,9")
    p.add_argument("--split", choices=("train", "test"), default="train")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--seed", type=int, default=3000)
    p.add_argument("--steps", type=int, default=200, help="Adam steps of the best reachable detail (0: skip)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    cfg = DetailDataConfig(**json.loads((args.data / MANIFEST).read_text())["config"])
    prior = load_face_prior(args.ict)
    bundle = load_bundle(args.bundle)
    fitter = Fitter(bundle, fit_config(args.set))
    layout = bundle_layout(bundle, cfg.resolution)
    region = (layout.corners < NARROW_FACE_VERTICES).all(1)
    mean_geometry = np.load(args.data / "mean_geometry.npy").astype(np.float64)
    records = []
    for name, index in test_identities(cfg, args.n, args.split):
        for e in [int(x) for x in args.expressions.split(",")]:
            photo, flat, gt_v, gt_base = renders(prior, cfg, args.data, layout, mean_geometry, name, index, e,
                                                 args.seed, args.size)
            r = diagnose(fitter, bundle, {"photo": photo, "flat": flat, "vertices": gt_v, "base": gt_base}, layout,
                         region, args.steps)
            r.update(identity=name, expression=e)
            records.append(r)
            print(json.dumps(r), flush=True)
    keys = [k for k, v in records[0].items() if isinstance(v, float)]
    print("\n| measure | mean over faces |\n|---|---:|")
    for k in keys:
        print(f"| {k} | {np.mean([r[k] for r in records]):.4g} |")
    sub = [k for k, v in records[0].items() if isinstance(v, dict)]
    print("\n| detail | rms mm | corr | hp rms mm | hp corr | normal deg | fitted RMS mm |\n|---|---:|---:|---:|---:|---:|---:|")
    for k in sub:
        m = {q: np.mean([r[k][q] for r in records]) for q in records[0][k]}
        print(f"| {k} | {m['rms_mm']:.4f} | {m['corr']:.3f} | {m['hp_rms_mm']:.4f} | {m['hp_corr']:.3f} | "
              f"{m['normal_deg']:.3f} | {m['fit_rms_mm']:.4f} |")
    if args.out:
        args.out.write_text(json.dumps(records, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
