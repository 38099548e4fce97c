"""Fitting phases 2 and 3 (paper §4.3): the detail code and noise of ``G_detail``, then of
``G_exp``, optimised by Adam in numpy against the photo, with the pose, the light and the base
expression of phase 1 fixed.

Phase 2 (``fit_detail`` stage): ``G_detail``'s condition is phase 1's neutral face (shape and
albedo, unwrapped); each step generates ``[S_detail, T_detail]`` (``g_detail_forward``), puts
``S_detail + E_base`` (phase 1's expression offset) on the UV-grid mesh, rasterizes it in the
fit's crop, and the ``fit_detail`` graph returns the photometric + landmark loss and its
gradients with respect to the mesh's positions and albedo; those are the gradients of the maps
(linear in them), which ``g_detail_vjp`` takes back to ``z_detail`` and the noise. The L2
regulariser of the noise, ``w_noise * sum over maps of mean(noise^2)``, is added in numpy.
Phase 3 (``fit_exp``): ``G_exp``'s condition is ``[S_detail + E_base, E_base]`` of phase 2's
result; the mesh is its output ``S_refine``, with phase 2's albedo.

Both start from random latents (seeded by the fit's seed; ``FitConfig.detail_start_scale``
scales them, 0 starting at ``z = 0`` with zero noise) and, like phase 1, return the best
step they evaluated (:func:`~fv_runtime.fitting.run_stage`). With
``FitConfig.detail_photo_high_pass`` (pixels) both fit a photo whose residual against phase 1's
render has its low frequencies taken out (:func:`high_pass_target`): what phase 1 left wrong at
the scale of the face (its identity, its light) is then not there for the details to absorb.

With a bundle's fused step graphs (``g_detail_step``, ``g_exp_step``; contract 1.5) and
``FitConfig.fused_detail_steps`` (the default), a step is one graph run (the maps, the loss and
its gradients with respect to ``z`` and the noise) instead of the three above, which run the
generator twice; it renders over the pixel-triangle pairs rasterized from an earlier step's
mesh (:class:`LaggedPixels`: the rasterizer needs maps that the fused graph only returns). By
default each step's mesh is rasterized in a thread of its own while the next step's graph runs,
and the step after that renders over it (a two-step lag, ``FitConfig.detail_raster_thread``);
inline, each step renders over the step before's. ``detail_raster_every`` rasterizes every k-th
step's mesh only. Measured in docs/detail_model.md.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import model_to_screen
from .detail_model import DetailModel, Latent
from .fit_result import StageReport
from .raster import raster_thread, rasterize

GRID_LANDMARK_EPS = 1e-9


def high_pass_target(rgb: np.ndarray, rendered: np.ndarray, covered: np.ndarray, sigma: float) -> np.ndarray:
    """The photo ``rgb [H, W, 3] float32`` with the low frequencies of its residual against a
    render taken out: ``rgb - blur(rgb - rendered)`` at the ``covered [H, W] bool`` pixels (the
    Gaussian blur of ``sigma`` pixels normalised over them, so that the edge of the face does not
    pull it towards 0), ``rgb`` elsewhere; ``rendered [H, W, 3]`` matters only where covered.
    What is left of the residual there is its part at scales under about ``sigma``."""
    w = covered.astype(np.float32)
    res = np.where(covered[..., None], rgb - rendered, 0.0).astype(np.float32)
    low = cv2.GaussianBlur(res, (0, 0), sigma) / np.maximum(cv2.GaussianBlur(w, (0, 0), sigma), 1e-6)[..., None]
    return np.where(covered[..., None], rgb - low, rgb).astype(np.float32)


@dataclass(frozen=True)
class DetailFit:
    """What phases 2 and 3 found.

    Attributes:
        latents: ``{"detail": Latent, "exp": Latent}`` (``exp`` only after phase 3).
        detail_maps: ``[1, 6, R, R] float32`` ``G_detail``'s output (``S_detail``, ``T_detail``),
            network units (:mod:`fv_runtime.detail_model`).
        geometry_map: ``[1, 3, R, R] float32`` the final geometry in network units: ``S_refine``
            after phase 3, else ``S_detail + E_base``.
        positions: ``[m, 3] float32`` the UV-grid mesh of ``geometry_map`` (model frame, cm).
        detailed_positions: ``[m, 3] float32`` phase 2's mesh, ``S_detail + E_base``.
        stages: the reports of the phases run.
    """

    latents: dict[str, Latent]
    detail_maps: np.ndarray
    geometry_map: np.ndarray
    positions: np.ndarray
    detailed_positions: np.ndarray
    stages: tuple[StageReport, ...]


def grid_landmarks(details: DetailModel, triangles: np.ndarray, tri_uv: np.ndarray, uv: np.ndarray,
                   lm_vertices: np.ndarray, lm_bary: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The landmarks of the embedding (``lm_vertices [L, 3]`` corners, ``lm_bary [L, 3]``) on the
    UV-grid mesh: ``(corners [L, 3] int32, bary [L, 3] float32, found [L] bool)``, found through
    their texture coordinates; a landmark whose UV falls in no grid triangle (a seam, outside the
    mask) is not found (its rows are zeros)."""
    layout = details.layout
    key = {tuple(sorted(t)): i for i, t in enumerate(np.asarray(triangles).tolist())}
    tri = np.array([key.get(tuple(sorted(c)), -1) for c in np.asarray(lm_vertices).tolist()])
    corner_uv = np.zeros((len(tri), 3, 2))
    for k in range(len(tri)):
        if tri[k] < 0:
            continue
        order = [list(triangles[tri[k]]).index(v) for v in lm_vertices[k]]
        corner_uv[k] = uv[tri_uv[tri[k]][order]]
    lm_uv = np.einsum("lk,lkc->lc", lm_bary, corner_uv)
    grid_uv = layout.uv()[layout.triangles]  # [f, 3, 2]
    a, b, c = grid_uv[:, 0], grid_uv[:, 1], grid_uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    corners = np.zeros((len(tri), 3), np.int32)
    bary = np.zeros((len(tri), 3), np.float32)
    found = np.zeros(len(tri), bool)
    for k, p in enumerate(lm_uv):
        if tri[k] < 0:
            continue
        l1 = ((p[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (p[1] - a[:, 1]) * (c[:, 0] - a[:, 0])) / area
        l2 = ((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[0] - a[:, 0])) / area
        l0 = 1.0 - l1 - l2
        inside = np.flatnonzero((l0 >= -GRID_LANDMARK_EPS) & (l1 >= -GRID_LANDMARK_EPS) & (l2 >= -GRID_LANDMARK_EPS))
        if len(inside):
            f = inside[0]
            corners[k], bary[k], found[k] = layout.triangles[f], (l0[f], l1[f], l2[f]), True
    return corners, bary, found


class LaggedPixels:
    """The pixel inputs (``pixel_xy``, ``pixel_tri``, ``pixel_rgb``, ``pixel_weight``) that the
    fused steps of one phase render over: rasterized from the mesh of an earlier step's maps,
    since the rasterizer needs maps that the fused graph only returns.

    ``pixels_of(maps) -> dict`` rasterizes the mesh of ``maps [1, C, R, R]`` (raising StageStop
    when it covers too few pixels); ``first_maps`` are the maps of the phase's starting latents.
    Every ``every``-th step's maps are rasterized. Without ``pool``, inline after that step: the
    next step renders over them (a one-step lag). With ``pool`` (a one-thread executor), in its
    thread while the next step's graph runs: the step after that renders over them (a two-step
    lag), and the rasterizing costs no time of its own (docs/detail_model.md). A rasterization
    that would not be used (after the last steps) is not made; one that covered too few pixels
    stops the phase at the step that would use it, as the chain's would. Draws of the fit's rng
    (the pixel sample) stay in order: one rasterization at a time, and :meth:`close` waits for
    the one in flight."""

    def __init__(self, pixels_of: Callable, first_maps: np.ndarray, every: int, iterations: int,
                 pool: ThreadPoolExecutor | None = None):
        self._of, self._every, self._iterations, self._pool = pixels_of, every, iterations, pool
        self._ready = self._guarded(first_maps)
        self._pending: Future | None = None

    def _guarded(self, maps):
        from .fitting import StageStop

        try:
            return self._of(maps)
        except StageStop as exc:  # raised by the step that would use them
            return exc

    def current(self) -> dict[str, np.ndarray]:
        """The pixels this step renders over; raises the StageStop of their rasterization."""
        if isinstance(self._ready, Exception):
            raise self._ready
        return self._ready

    def after_step(self, it: int, maps: np.ndarray) -> None:
        """Step ``it`` has run and made ``maps``: take the rasterization that ran beside it, and
        start (or, inline, make) the one of ``maps`` when it is due and will be used."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            self._ready = pending.result()
        lag = 1 if self._pool is None else 2
        if (it + 1) % self._every or it + lag >= self._iterations:
            return
        if self._pool is None:
            self._ready = self._guarded(maps)
        else:
            self._pending = self._pool.submit(self._guarded, maps)

    def close(self) -> None:
        """Wait for the rasterization in flight (its result unused)."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()


class DetailFitter:
    """Phases 2 and 3 for one bundle: the :class:`~fv_runtime.detail_model.DetailModel`, the
    landmarks on its UV-grid mesh, and the phase-1 fitter's backend, model and config."""

    def __init__(self, fitter):
        self.fitter = fitter
        self.details = DetailModel(fitter.bundle, getattr(fitter, "detail_engine", None))
        m = fitter.model
        self.lm_corners, self.lm_bary, found = grid_landmarks(self.details, m.triangles, m.tri_uv, m.uv,
                                                              fitter.lm_vertices, fitter.lm_bary)
        self.lm_weight = np.where(found, fitter.lm_weight, 0.0).astype(np.float32)
        layout = self.details.layout
        self.rows, self.cols = layout.texel[:, 0], layout.texel[:, 1]
        self.grid_triangles = layout.triangles.astype(np.int32)

    def graphs(self, stages: str = "exp") -> list[str]:
        """The names of the bundle graphs phase 2 (and, ``stages == "exp"``, phase 3) will run, in
        the order they first run them (for :meth:`~fv_runtime.bundle.Bundle.preload`)."""
        from .contract import DetailNames

        if getattr(self.fitter, "detail_engine", None) is not None:
            return []  # the generators run elsewhere (the torch reference)
        cfg, names = self.fitter.config, []
        kinds = ["detail"] + (["exp"] if stages == "exp" and self.details.has("exp") and cfg.exp_iterations else [])
        for kind in kinds:
            steps = ["step"] if self._uses_fused(kind) else ["vjp"]
            names += [DetailNames.graph(kind, "encoder"), DetailNames.graph(kind, "forward")]
            names += [DetailNames.graph(kind, s) for s in steps]
            if not self._uses_fused(kind) or cfg.detail_photo_high_pass:
                names.append("fit_detail")
        return list(dict.fromkeys(names))

    # ------------------------------------------------------------------ pieces
    def _albedo(self, maps: np.ndarray) -> np.ndarray:
        """``[m, 3] float32`` sRGB albedo at the texels of a map's texture channels."""
        return np.clip((maps[0, 3:6, self.rows, self.cols] + 1.0) * 0.5, 0.0, 1.0).astype(np.float32)  # [m, 3]

    def _fixed_feeds(self, context) -> dict[str, np.ndarray]:
        """The ``fit_detail`` inputs that stay the same for a whole phase."""
        cfg = self.fitter.config
        return {"pose": context["pose"], "light": context["light"], "camera": context["camera"],
                "grid_triangles": self.grid_triangles, "lm_target": context["target"], "lm_weight": self.lm_weight,
                "lm_depth": context["depth"], "lm_grid_vertices": self.lm_corners, "lm_grid_bary": self.lm_bary,
                "w_photo": np.array(cfg.w_photo, np.float32), "w_lms": np.array(cfg.w_lms_photo, np.float32),
                "w_depth": np.array(cfg.w_depth * cfg.w_lms_photo, np.float32)}

    def _pixels(self, positions, context, rng) -> dict[str, np.ndarray]:
        """The pixel inputs of ``fit_detail`` (``pixel_xy``, ``pixel_tri``, ``pixel_rgb``,
        ``pixel_weight``) of the UV-grid mesh at ``positions [m, 3]`` rasterized in the fit's crop;
        raises StageStop when too few face pixels are covered."""
        from .fitting import covered_pixels

        cfg = self.fitter.config
        size = cfg.render_size
        tri_id = rasterize(model_to_screen(positions, context["pose"], context["camera"]), self.grid_triangles,
                           size, size, impl=cfg.impl).tri_id
        ii, jj = covered_pixels(tri_id, context["face_mask"], cfg.max_pixels, rng, "the detailed mesh")
        return {"pixel_xy": np.stack([jj + 0.5, ii + 0.5], 1).astype(np.float32),
                "pixel_tri": tri_id[ii, jj].astype(np.int32), "pixel_rgb": context["rgb"][ii, jj],
                "pixel_weight": np.ones(len(ii), np.float32)}

    def _render_step(self, positions, albedo, context, rng) -> tuple[float, np.ndarray, np.ndarray]:
        """``(loss, grad_positions [m, 3], grad_albedo [m, 3])`` of the ``fit_detail`` graph for
        the UV-grid mesh at ``positions`` with ``albedo``; raises StageStop when too few face
        pixels are covered."""
        feeds = {"texel_positions": positions.astype(np.float32), "texel_albedo": albedo.astype(np.float32),
                 **self._fixed_feeds(context), **self._pixels(positions, context, rng)}
        out = self.fitter.backend("fit_detail", feeds)
        return float(out[0]), out[1], out[2]

    def _noise_term(self, latent: Latent) -> tuple[float, list[np.ndarray]]:
        """``w_noise * sum_k mean(noise_k^2)`` and its gradients."""
        w = self.fitter.config.w_noise
        return (float(sum(w * float((n.astype(np.float64) ** 2).mean()) for n in latent.noise)),
                [(w * 2.0 / n.size * n).astype(np.float32) for n in latent.noise])

    def _start(self, kind: str, rng: np.random.Generator) -> Latent:
        """The starting latents of a phase: ``FitConfig.detail_start_scale`` times fresh N(0, 1)
        draws (drawn at any scale, so that the rng's later draws do not depend on it)."""
        s = np.float32(self.fitter.config.detail_start_scale)
        draw = self.details.random_latent(kind, rng)
        return Latent(draw.z * s, tuple(n * s for n in draw.noise))

    @staticmethod
    def _params(latent: Latent) -> dict[str, np.ndarray]:
        return {"z": latent.z.copy(), **{f"noise_{i}": n.copy() for i, n in enumerate(latent.noise)}}

    @staticmethod
    def _latent(p: dict[str, np.ndarray]) -> Latent:
        n = len(p) - 1
        return Latent(p["z"], tuple(p[f"noise_{i}"] for i in range(n)))

    def _lr(self, params) -> dict[str, float]:
        c = self.fitter.config
        return {k: (c.lr_z if k == "z" else c.lr_noise) for k in params}

    def _latent_grads(self, kind, condition, features, latent, grad_maps) -> dict[str, np.ndarray]:
        """The gradients of the render loss (``grad_maps`` its gradient with respect to the maps)
        plus the noise regulariser with respect to ``z`` and the noise maps."""
        _, gz, gn = self.details.vjp(kind, condition, features, latent, grad_maps)
        _, g_reg = self._noise_term(latent)
        return {"z": gz, **{f"noise_{i}": g + r for i, (g, r) in enumerate(zip(gn, g_reg))}}

    def _detail_step(self, cond, feats, e_map, context, rng) -> Callable:
        """Phase 2's ``step(params, it) -> (loss, grads, ())``: ``G_detail``'s maps (plus the base
        expression's offset map ``e_map``) rendered as the UV-grid mesh, the chain rule through
        the map units (``1 / geometry_scale`` cm, texture ``(t + 1) / 2`` clipped to [0, 1])."""
        d = self.details

        def step(p, it):
            latent = self._latent(p)
            maps = d.generate("detail", cond, latent)
            raw = maps[0, 3:6, self.rows, self.cols]  # [m, 3] (advanced indices first)
            loss, g_pos, g_alb = self._render_step(d.texel_positions(maps[:, :3] + e_map), self._albedo(maps),
                                                   context, rng)
            grad_maps = np.zeros_like(maps)
            grad_maps[0, :3, self.rows, self.cols] = g_pos / d.geometry_scale
            grad_maps[0, 3:6, self.rows, self.cols] = np.where(np.abs(raw) < 1.0, g_alb * 0.5, 0.0)  # the clip
            return loss + self._noise_term(latent)[0], self._latent_grads("detail", cond, feats, latent, grad_maps), ()
        return step

    def _exp_step(self, cond_e, feats_e, albedo, context, rng) -> Callable:
        """Phase 3's ``step(params, it) -> (loss, grads, ())``: ``G_exp``'s refined geometry map
        rendered with phase 2's ``albedo [m, 3]``."""
        d = self.details

        def step(p, it):
            latent = self._latent(p)
            maps = d.generate("exp", cond_e, latent)
            loss, g_pos, _ = self._render_step(d.texel_positions(maps), albedo, context, rng)
            grad_maps = np.zeros_like(maps)
            grad_maps[0, :3, self.rows, self.cols] = g_pos / d.geometry_scale
            return loss + self._noise_term(latent)[0], self._latent_grads("exp", cond_e, feats_e, latent, grad_maps), ()
        return step

    def _fused_step(self, kind, cond, feats, extra, mesh_of, start: Latent, context, rng,
                    iterations: int) -> tuple[Callable, LaggedPixels]:
        """``(step, pixels)``: ``step(params, it) -> (loss, grads, ())`` of phase 2 (``kind ==
        "detail"``, ``extra`` the expression's offset map) or 3 (``"exp"``, ``extra`` phase 2's
        albedo) through the fused graph ``g_<kind>_step``: one graph run gives the loss, the
        gradients and the maps. A step renders over the pixel-triangle pairs of ``pixels``
        (:class:`LaggedPixels`: rasterized from the mesh, ``mesh_of(maps) -> positions [m, 3]``,
        of an earlier step's maps), which the caller closes when the phase ends."""
        d, cfg = self.details, self.fitter.config
        fixed = self._fixed_feeds(context)

        def pixels_of(maps):
            return self._pixels(mesh_of(maps), context, rng)

        pixels = LaggedPixels(pixels_of, d.generate(kind, cond, start), cfg.detail_raster_every, iterations,
                              raster_thread() if cfg.detail_raster_thread else None)

        def step(p, it):
            latent = self._latent(p)
            loss, gz, gn, maps = d.step(kind, cond, feats, latent, extra, {**fixed, **pixels.current()})
            pixels.after_step(it, maps)
            noise_loss, g_reg = self._noise_term(latent)
            return loss + noise_loss, {"z": gz, **{f"noise_{i}": g + r for i, (g, r) in enumerate(zip(gn, g_reg))}}, ()
        return step, pixels

    def _uses_fused(self, kind: str) -> bool:
        return self.fitter.config.fused_detail_steps and self.details.has_step(kind)

    def _high_pass_context(self, positions: np.ndarray, albedo: np.ndarray, context: dict) -> dict:
        """``context`` with its photo replaced by :func:`high_pass_target` against the render of the
        UV-grid mesh at ``positions [m, 3]`` with ``albedo [m, 3]`` (phase 1's face) at every pixel
        it covers (``FitConfig.detail_photo_high_pass`` pixels)."""
        cfg = self.fitter.config
        size = cfg.render_size
        tri_id = rasterize(model_to_screen(positions, context["pose"], context["camera"]), self.grid_triangles,
                           size, size, impl=cfg.impl).tri_id
        ii, jj = np.nonzero(tri_id >= 0)
        rgb = np.asarray(context["rgb"], np.float32)
        feeds = {"texel_positions": positions.astype(np.float32), "texel_albedo": albedo.astype(np.float32),
                 **self._fixed_feeds(context), "pixel_xy": np.stack([jj + 0.5, ii + 0.5], 1).astype(np.float32),
                 "pixel_tri": tri_id[ii, jj].astype(np.int32), "pixel_rgb": rgb[ii, jj],
                 "pixel_weight": np.ones(len(ii), np.float32)}
        rendered = np.zeros_like(rgb)
        rendered[ii, jj] = self.fitter.backend("fit_detail", feeds)[3]
        return {**context, "rgb": high_pass_target(rgb, rendered, tri_id >= 0, cfg.detail_photo_high_pass)}

    def _run_phase(self, name: str, step: Callable, pixels: LaggedPixels | None, params: dict, iterations: int,
                   progress: Callable | None) -> StageReport:
        """Adam over ``params`` (:func:`~fv_runtime.fitting.run_stage`), then ``pixels`` closed."""
        from .fitting import run_stage

        try:
            report, _ = run_stage(name, step, params, self._lr(params), iterations, self.fitter.config.divergence_factor,
                                  progress=progress)
        finally:
            if pixels is not None:
                pixels.close()
        return report

    # ------------------------------------------------------------------ phases
    def fit(self, params: dict[str, np.ndarray], context: dict, stages: str = "exp",
            progress: Callable | None = None) -> DetailFit:
        """Phase 2 and (``stages == "exp"``, when the bundle has ``G_exp``) phase 3.

        Args:
            params: phase 1's parameters (``shape``, ``exp``, ``tex``, ``pose``, ``light``).
            context: the crop of phase 1: ``camera`` (crop pinhole), ``rgb [R, R, 3]`` photo,
                ``face_mask [R, R] bool``, ``target [L, 2]``, ``depth [L]``, plus ``pose`` and ``light``.
            stages: ``"detail"`` (phase 2 only) or ``"exp"`` (both).
        """
        cfg, d, model = self.fitter.config, self.details, self.fitter.model
        context = {**context, "pose": np.asarray(params["pose"], np.float32),
                   "light": np.asarray(params["light"], np.float32)}
        neutral = model.evaluate(params["shape"], None, params["tex"])
        expressive = model.evaluate(params["shape"], params["exp"])
        exp_offset = expressive.vertices - neutral.vertices
        e_map = d.offset_map(exp_offset)
        rng = np.random.default_rng([cfg.seed, 2])
        reports = []

        cond = d.detail_condition(neutral.vertices, neutral.colours)
        if cfg.detail_photo_high_pass:
            context = self._high_pass_context(d.texel_positions(cond[:, :3] + e_map), self._albedo(cond), context)
        feats = d.encode("detail", cond)
        start = self._start("detail", rng)
        p2 = self._params(start)
        if self._uses_fused("detail"):
            step, pixels = self._fused_step("detail", cond, feats, e_map,
                                            lambda maps: d.texel_positions(maps[:, :3] + e_map), start, context, rng,
                                            cfg.detail_iterations)
        else:
            step, pixels = self._detail_step(cond, feats, e_map, context, rng), None
        reports.append(self._run_phase("fit_detail", step, pixels, p2, cfg.detail_iterations, progress))
        latents = {"detail": self._latent(p2)}
        detail_maps = d.generate("detail", cond, latents["detail"])
        geometry = (detail_maps[:, :3] + e_map).astype(np.float32)

        if stages == "exp" and d.has("exp") and cfg.exp_iterations:
            cond_e = d.exp_condition(detail_maps[:, :3], exp_offset)
            feats_e = d.encode("exp", cond_e)
            start = self._start("exp", rng)
            p3 = self._params(start)
            albedo = self._albedo(detail_maps)
            if self._uses_fused("exp"):
                step, pixels = self._fused_step("exp", cond_e, feats_e, albedo, d.texel_positions, start, context, rng,
                                                cfg.exp_iterations)
            else:
                step, pixels = self._exp_step(cond_e, feats_e, albedo, context, rng), None
            reports.append(self._run_phase("fit_exp", step, pixels, p3, cfg.exp_iterations, progress))
            latents["exp"] = self._latent(p3)
            geometry = d.generate("exp", cond_e, latents["exp"]).astype(np.float32)
        return DetailFit(latents=latents, detail_maps=detail_maps.astype(np.float32), geometry_map=geometry,
                         positions=d.texel_positions(geometry),
                         detailed_positions=d.texel_positions(detail_maps[:, :3] + e_map), stages=tuple(reports))
