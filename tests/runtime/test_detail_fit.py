"""Fitting phases 2 and 3 on the default bundle with tiny generators: the landmarks on the
UV-grid mesh, the phases' bookkeeping and what they write, ``--stages``, and bundles without a
detail model."""

import json

import cv2
import numpy as np
import pytest

from fv_runtime.bundle import load_bundle
from fv_runtime.cli import main
from fv_runtime.detail_fit import DetailFitter, LaggedPixels, grid_landmarks
from fv_runtime.detail_model import DetailModel
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.meshio import read_obj
from scenes import exact_scene

FAST = dict(refine_landmarks=False, landmark_iterations=40, rigid_iterations=10, photo_iterations=5,
            detail_iterations=6, exp_iterations=4)


@pytest.fixture(scope="module")
def fitter(default_detail_bundle_dir):
    return Fitter(default_detail_bundle_dir, FitConfig(**FAST))


def test_landmarks_on_the_uv_grid_mesh_are_the_embeddings(fitter):
    details = DetailModel(fitter.bundle)
    m = fitter.model
    corners, bary, found = grid_landmarks(details, m.triangles, m.tri_uv, m.uv, fitter.lm_vertices, fitter.lm_bary)
    assert found.mean() > 0.8  # at 16 x 16 texels some fall between the grid's triangles
    mean = m.evaluate().vertices
    grid = details.layout.sample(mean)
    on_grid = (grid[corners] * bary[..., None]).sum(1)
    on_base = (mean[fitter.lm_vertices] * fitter.lm_bary[..., None]).sum(1)
    spacing = np.median(np.linalg.norm(grid[details.layout.triangles[:, 0]] - grid[details.layout.triangles[:, 1]], axis=1))
    err = np.linalg.norm(on_grid - on_base, axis=1)[found]
    assert np.median(err) < spacing, (np.median(err), spacing)


def test_phases_two_and_three_run_after_the_base_fit(fitter):
    scene = exact_scene(fitter, 31)
    result = fitter.fit_face(scene["image"], scene["face"])
    assert [s.name for s in result.stages] == ["fit_landmarks", "fit_photo", "fit_detail", "fit_exp"]
    for s in result.stages[2:]:
        assert s.iterations == (6 if s.name == "fit_detail" else 4) and not s.stopped
        assert np.isfinite(s.loss_end) and s.loss_end <= s.loss_start and 0 <= s.best_step < s.iterations
    d = result.detail
    details = DetailModel(fitter.bundle)
    assert set(d.latents) == {"detail", "exp"} and d.positions.shape == (details.layout.n_texels, 3)
    assert d.detail_maps.shape == (1, 6, 16, 16) and d.geometry_map.shape == (1, 3, 16, 16)
    # the detailed mesh is where the base face is (within a few cm: tiny, untrained generators)
    base = details.layout.sample(result.vertices)
    assert np.median(np.linalg.norm(d.detailed_positions - base, axis=1)) < 3.0
    assert "fit_detail" in result.timings and "fit_exp" in result.timings


def test_stages_and_iterations_choose_how_far(default_detail_bundle_dir):
    scene = None
    for stages, want in (("base", ["fit_landmarks", "fit_photo"]), ("detail", ["fit_landmarks", "fit_photo", "fit_detail"])):
        f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "stages": stages}))
        scene = scene or exact_scene(f, 32)
        result = f.fit_face(scene["image"], scene["face"])
        assert [s.name for s in result.stages] == want
        assert (result.detail is None) == (stages == "base")
    f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "detail_iterations": 0}))
    assert f.fit_face(scene["image"], scene["face"]).detail is None
    assert "exp" not in Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "stages": "detail"})).fit_face(
        scene["image"], scene["face"]).detail.latents


def test_a_bundle_without_g_exp_stops_after_phase_2_and_says_so(default_detail_bundle_dir, monkeypatch, caplog):
    import logging

    caplog.set_level(logging.INFO, logger="fv_runtime")
    monkeypatch.setattr(DetailModel, "has", lambda self, kind: kind == "detail")  # as if only G_detail were exported
    f = Fitter(default_detail_bundle_dir, FitConfig(**FAST))
    scene = exact_scene(f, 35)
    result = f.fit_face(scene["image"], scene["face"])
    assert [s.name for s in result.stages] == ["fit_landmarks", "fit_photo", "fit_detail"]
    assert "has no G_exp" in caplog.text


def test_a_bundle_without_generators_fits_as_before_and_says_so(base_only_bundle_dir, caplog):
    import logging

    caplog.set_level(logging.INFO, logger="fv_runtime")  # a -q command earlier may have raised it
    f = Fitter(base_only_bundle_dir, FitConfig(**FAST))
    scene = exact_scene(f, 33)
    result = f.fit_face(scene["image"], scene["face"])
    assert result.detail is None and [s.name for s in result.stages] == ["fit_landmarks", "fit_photo"]
    assert "has no detail model" in caplog.text


def test_fit_writes_the_detailed_outputs(default_detail_bundle_dir, tmp_path):
    scene = exact_scene(Fitter(default_detail_bundle_dir, FitConfig(**FAST)), 34)
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), scene["image"].rgb[..., ::-1])
    out = tmp_path / "out"
    options = ["--landmark-iterations", "40", "--photo-iterations", "5", "--detail-iterations", "4",
               "--exp-iterations", "3"]
    assert main(["-q", "fit", str(photo), "-o", str(out), "--bundle", str(default_detail_bundle_dir), *options]) == 0
    folder = out / "photo"
    for name in ("mesh_detail.obj", "mesh_detail.mtl", "mesh_detail_texture.png", "geometry_detail.png",
                 "normal_detail.png", "mesh.obj", "preview.png"):
        assert (folder / name).is_file(), name
    params = json.loads((folder / "params.json").read_text())
    detail = params["detail"]
    assert detail["phases"] == ["fit_detail", "fit_exp"] and detail["resolution"] == 16
    details = DetailModel(load_bundle(default_detail_bundle_dir))
    assert len(detail["latents"]["detail"]["z"]) == details.generators["detail"]["z_dim"]
    assert [np.shape(n) for n in detail["latents"]["exp"]["noise"]] == [tuple(s[1:]) for s in
                                                                        details.generators["exp"]["noise_shapes"]]
    mesh = read_obj(folder / "mesh_detail.obj")
    assert mesh["vertices"].shape == (details.layout.n_texels, 3)
    geometry = cv2.imread(str(folder / "geometry_detail.png"), cv2.IMREAD_UNCHANGED)
    assert geometry.dtype == np.uint16 and geometry.shape == (16, 16, 3)
    # the 16-bit map decodes back to the mesh (to the PNG's precision)
    lo, hi = np.array(detail["geometry_png"]["min"]), np.array(detail["geometry_png"]["max"])
    decoded = lo + geometry[..., ::-1].astype(np.float64) / 65535 * (hi - lo)
    np.testing.assert_allclose(details.layout.from_map(decoded), mesh["vertices"], atol=1e-3 * np.abs(hi - lo).max())
    preview = cv2.imread(str(folder / "preview.png"))
    assert preview.shape[0] * 2 == preview.shape[1]  # two rows of four panels
    base_only = tmp_path / "base"
    assert main(["-q", "fit", str(photo), "-o", str(base_only), "--bundle", str(default_detail_bundle_dir),
                 "--stages", "base", *options]) == 0
    assert not (base_only / "photo" / "mesh_detail.obj").exists()
    assert "detail" not in json.loads((base_only / "photo" / "params.json").read_text())


def test_detail_fitter_needs_a_detail_model(base_only_bundle_dir):
    from fv_runtime.contract import BundleError

    with pytest.raises(BundleError, match="has no detail model"):
        DetailFitter(Fitter(base_only_bundle_dir, FitConfig(**FAST)))


def _record_graphs(monkeypatch, details_cls=DetailModel):
    """The names and feeds of the detail graphs a fit runs (the bundle's sessions still run them)."""
    calls = []
    init = details_cls.__init__

    def wrapped_init(self, bundle, engine=None):
        init(self, bundle, engine)
        inner = self.engine

        def engine_(name, feeds):
            out = inner(name, feeds)
            calls.append((name, dict(feeds), out))
            return out
        self.engine = engine_
    monkeypatch.setattr(details_cls, "__init__", wrapped_init)
    return calls


@pytest.mark.parametrize("thread", [False, True])
def test_fused_steps_run_one_graph_a_step_over_the_pixels_of_an_earlier_step(default_detail_bundle_dir, monkeypatch,
                                                                            thread):
    """Rasterized inline, a step renders over the pixels of the step before; in the raster
    thread, over those of the step before that (the first two over the start's)."""
    calls = _record_graphs(monkeypatch)
    # every covered pixel: the rasterization decides them alone
    config = FitConfig(**{**FAST, "max_pixels": 10**7, "detail_raster_thread": thread})
    f = Fitter(default_detail_bundle_dir, config)
    scene = exact_scene(f, 36)
    result = f.fit_face(scene["image"], scene["face"])
    assert [s.name for s in result.stages][2:] == ["fit_detail", "fit_exp"]
    names = [c[0] for c in calls]
    assert not any(n.endswith("_vjp") for n in names)
    assert names.count("g_detail_step") == 6 and names.count("g_exp_step") == 4
    df = DetailFitter(f)
    d = df.details
    steps = [c for c in calls if c[0] == "g_detail_step"]
    e_map = steps[0][1]["offset_map"]
    context = {"pose": steps[0][1]["pose"], "camera": steps[0][1]["camera"], "rgb": None}
    lag = 2 if thread else 1
    np.testing.assert_array_equal(steps[0][1]["pixel_xy"], steps[lag - 1][1]["pixel_xy"])
    for before, now in zip(steps, steps[lag:]):  # a step's pixels are the rasterization of the maps before
        maps = before[2][-1]
        positions = d.texel_positions(maps[:, :3] + e_map)
        from fv_runtime.camera import model_to_screen
        from fv_runtime.raster import rasterize

        tri_id = rasterize(model_to_screen(positions, context["pose"], context["camera"]), df.grid_triangles,
                           config.render_size, config.render_size, impl=config.impl).tri_id
        xy = now[1]["pixel_xy"]
        np.testing.assert_array_equal(tri_id[(xy[:, 1] - 0.5).astype(int), (xy[:, 0] - 0.5).astype(int)],
                                      now[1]["pixel_tri"])
        assert not np.array_equal(maps, now[2][-1])  # and the latents moved
    for s in result.stages[2:]:
        assert np.isfinite(s.loss_end) and s.loss_end <= s.loss_start


def test_chained_steps_without_step_graphs_or_when_asked(default_detail_bundle_dir, monkeypatch):
    calls = _record_graphs(monkeypatch)
    f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "fused_detail_steps": False}))
    scene = exact_scene(f, 37)
    chained = f.fit_face(scene["image"], scene["face"])
    names = [c[0] for c in calls]
    assert names.count("g_detail_vjp") == 6 and names.count("g_exp_vjp") == 4 and not any("step" in n for n in names)
    calls.clear()
    monkeypatch.setattr(DetailModel, "has_step", lambda self, kind: False)  # as a bundle of contract 1.4
    again = Fitter(default_detail_bundle_dir, FitConfig(**FAST)).fit_face(scene["image"], scene["face"])
    assert [s.history for s in again.stages] == [s.history for s in chained.stages]
    assert not any("step" in c[0] for c in calls)


@pytest.mark.parametrize("thread", [False, True])
def test_rasterizing_every_k_steps_reuses_the_pixels(default_detail_bundle_dir, monkeypatch, thread):
    import fv_runtime.detail_fit as detail_fit

    calls = _record_graphs(monkeypatch)
    rasterized, real = [], detail_fit.rasterize
    monkeypatch.setattr(detail_fit, "rasterize", lambda *a, **k: (rasterized.append(1), real(*a, **k))[1])
    f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "detail_raster_every": 3, "detail_raster_thread": thread}))
    scene = exact_scene(f, 38)
    f.fit_face(scene["image"], scene["face"])
    pixels = [c[1]["pixel_xy"] for c in calls if c[0] == "g_detail_step"]
    # 6 phase-2 steps: the start's maps rasterized, then the 3rd step's, used from the 4th step
    # (inline) or the 5th (the thread); none after the 6th, which no step would use
    new = 4 if thread else 3
    same = [np.array_equal(pixels[i], pixels[i + 1]) for i in range(5)]
    assert same == [i + 1 != new for i in range(5)], same
    # phase 3's 4 steps: the start's, and inline the 3rd step's (used by the 4th)
    assert len(rasterized) == (3 if thread else 4)


@pytest.mark.parametrize("thread", [False, True])
def test_lagged_pixels_order_and_a_stop_at_the_step_that_would_use_them(thread):
    """:class:`LaggedPixels` with a rasterizer that records the maps it gets and covers too few
    pixels for the maps of step 3: each step's pixels, one rasterization at a time, in order."""
    from concurrent.futures import ThreadPoolExecutor

    from fv_runtime.fitting import StageStop

    seen, running = [], []

    def pixels_of(maps):
        assert not running, "two rasterizations at once"
        running.append(1)
        seen.append(int(maps))
        running.pop()
        if int(maps) == 3:
            raise StageStop("too few pixels")
        return {"of": int(maps)}

    with ThreadPoolExecutor(1) as pool:
        lagged = LaggedPixels(pixels_of, -1, 1, 8, pool if thread else None)
        used = []
        with pytest.raises(StageStop, match="too few"):
            for it in range(8):
                used.append(lagged.current()["of"])
                lagged.after_step(it, it)
        lagged.close()
    lag = 2 if thread else 1
    assert used == [-1] * lag + list(range(3))  # the step that would use step 3's raises
    assert seen == [-1, *range(4 + (lag - 1))]  # in order; in the thread one more ran beside


def _submit_in_child(queue):
    from fv_runtime.raster import raster_thread

    queue.put(raster_thread().submit(lambda: 7).result(timeout=20))


def test_the_raster_thread_is_one_per_process_and_works_in_a_forked_child():
    import multiprocessing

    from fv_runtime.raster import raster_thread

    assert raster_thread() is raster_thread() and raster_thread().submit(lambda: 5).result() == 5
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_submit_in_child, args=(queue,))
    child.start()
    child.join(60)
    assert child.exitcode == 0 and queue.get(timeout=5) == 7  # the parent's thread is not the child's


def test_a_fit_with_the_raster_thread_is_the_same_each_time(default_detail_bundle_dir):
    """The thread draws the pixel sample from the fit's rng: in the same order every run."""
    f = Fitter(default_detail_bundle_dir, FitConfig(**FAST))
    scene = exact_scene(f, 39)
    a, b = (f.fit_face(scene["image"], scene["face"]) for _ in range(2))
    for kind in ("detail", "exp"):
        np.testing.assert_array_equal(a.detail.latents[kind].z, b.detail.latents[kind].z)
    assert [s.loss_end for s in a.stages] == [s.loss_end for s in b.stages]


def test_fused_step_settings_are_checked():
    from fv_runtime.fit_config import ConfigError

    with pytest.raises(ConfigError, match="detail-raster-every"):
        FitConfig(detail_raster_every=0)
    with pytest.raises(ConfigError, match="fused-detail-steps"):
        FitConfig(fused_detail_steps="yes")
    with pytest.raises(ConfigError, match="detail-raster-thread"):
        FitConfig(detail_raster_thread=1)


def test_detail_start_scale_scales_the_starting_latents_of_both_phases(default_detail_bundle_dir, monkeypatch):
    step, seen = DetailModel.step, {}

    def recording_step(self, kind, condition, features, latent, extra, data):
        seen.setdefault(kind, [latent.z.copy(), *(n.copy() for n in latent.noise)])  # the phase's first step
        return step(self, kind, condition, features, latent, extra, data)
    monkeypatch.setattr(DetailModel, "step", recording_step)
    scene, starts = None, {}
    for scale in (1.0, 0.5, 0.0):
        seen.clear()
        f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "detail_start_scale": scale, "detail_iterations": 2,
                                                           "exp_iterations": 2}))
        scene = scene or exact_scene(f, 39)
        result = f.fit_face(scene["image"], scene["face"])
        assert [s.name for s in result.stages][2:] == ["fit_detail", "fit_exp"]
        starts[scale] = dict(seen)
    for kind in ("detail", "exp"):
        assert np.abs(starts[1.0][kind][0]).max() > 0.5  # a random N(0, 1) start
        for a, b, c in zip(starts[1.0][kind], starts[0.5][kind], starts[0.0][kind]):
            if kind == "detail":  # phase 3's draws follow phase 2's pixel draws, which its mesh decides
                np.testing.assert_allclose(b, 0.5 * a, rtol=1e-6)  # the same draws, halved
            assert not c.any()  # z = 0 and zero noise
    with pytest.raises(Exception, match="detail-start-scale"):
        FitConfig(detail_start_scale=1.5)
    with pytest.raises(Exception, match="detail-start-scale"):
        FitConfig(detail_start_scale=float("nan"))


def test_high_pass_target_takes_out_the_residuals_low_frequencies():
    from fv_runtime.detail_fit import high_pass_target

    rng = np.random.default_rng(0)
    size = 64
    yy, xx = np.mgrid[:size, :size]
    covered = (yy - 32) ** 2 + (xx - 32) ** 2 < 25**2
    rendered = rng.uniform(0.2, 0.8, (size, size, 3)).astype(np.float32)
    fine = (0.05 * ((yy + xx) % 2 * 2 - 1))[..., None].astype(np.float32)  # a 2-pixel checkerboard
    smooth = (0.1 + 0.002 * xx)[..., None].astype(np.float32)  # an offset and a slow ramp
    rgb = rendered + smooth + fine
    out = high_pass_target(rgb, rendered, covered, sigma=3.0)
    inner = (yy - 32) ** 2 + (xx - 32) ** 2 < 15**2
    # inside: the render plus the fine part of the residual (the checkerboard blurs to ~0 at sigma 3)
    np.testing.assert_allclose(out[inner], (rendered + fine)[inner], atol=2e-3)
    assert np.abs((rgb - rendered - fine)[inner]).min() > 0.09  # what was taken out
    np.testing.assert_array_equal(out[~covered], rgb[~covered])  # the rest of the photo as it was


def test_detail_photo_high_pass_feeds_the_phases_the_high_passed_photo(default_detail_bundle_dir, monkeypatch):
    seen, real = {}, DetailFitter._high_pass_context

    def spy(self, positions, albedo, context):
        out = real(self, positions, albedo, context)
        seen["photo"], seen["target"] = context["rgb"], out["rgb"]
        return out
    monkeypatch.setattr(DetailFitter, "_high_pass_context", spy)
    step, fed = DetailModel.step, {}

    def recording_step(self, kind, condition, features, latent, extra, data):
        fed.setdefault(kind, data["pixel_rgb"].copy())
        return step(self, kind, condition, features, latent, extra, data)
    monkeypatch.setattr(DetailModel, "step", recording_step)
    f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "detail_photo_high_pass": 4.0, "detail_iterations": 2,
                                                       "exp_iterations": 2}))
    scene = exact_scene(f, 40)
    result = f.fit_face(scene["image"], scene["face"])
    assert [s.name for s in result.stages][2:] == ["fit_detail", "fit_exp"]
    changed = np.abs(seen["target"] - seen["photo"]).max(axis=2) > 1e-4
    assert changed.mean() > 0.05  # the face's pixels got new targets
    targets = {tuple(np.round(c, 5)) for c in seen["target"][changed]}
    for kind in ("detail", "exp"):  # both phases fit them (the ones the face covers)
        assert sum(tuple(np.round(c, 5)) in targets for c in fed[kind]) > 0.5 * len(fed[kind])
    with pytest.raises(Exception, match="detail-photo-high-pass"):
        FitConfig(detail_photo_high_pass=-1.0)


@pytest.mark.parametrize("fused,stages", [(True, "exp"), (False, "exp"), (True, "detail")])
def test_the_graphs_preloaded_for_phases_2_and_3_are_those_they_run(default_detail_bundle_dir, monkeypatch, fused, stages):
    calls = _record_graphs(monkeypatch)
    preloaded = []
    monkeypatch.setattr(type(load_bundle(default_detail_bundle_dir)), "preload",
                        lambda self, names: preloaded.append(list(names)))
    f = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "fused_detail_steps": fused, "stages": stages}))
    scene = exact_scene(f, 38)
    f.fit_face(scene["image"], scene["face"])
    ran = list(dict.fromkeys(c[0] for c in calls))  # in the order they first ran
    assert len(preloaded) == 1
    assert [n for n in preloaded[0] if n != "fit_detail"] == ran
    assert ("fit_detail" in preloaded[0]) == (not fused)  # the chain's render loss
    assert all(n.startswith("g_detail_") for n in ran) == (stages == "detail")
