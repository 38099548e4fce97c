"""One identity from many photos (fv_runtime.multi_view, multi_view_outputs): the joint gradient
against torch autograd, the joint fit, left-out photos and errors, and ``fit --same-person``."""

import dataclasses
import json
import logging

import cv2
import numpy as np
import pytest
import torch

from fv_export.grad_graphs import GEOMETRY_ARRAYS, LANDMARK_ARRAYS, TEXTURE_ARRAYS, landmarks_loss, photometric_loss
from fv_runtime.camera import model_to_screen
from fv_runtime.cli import main
from fv_runtime.config import ConfigError
from fv_runtime.fit_config import FitConfig
from fv_runtime.fit_result import FitResult
from fv_runtime.fitting import Fitter, OnnxBackend, StageStop
from fv_runtime.image_io import as_rgb_image
from fv_runtime.detect import FACE_OVAL
from fv_runtime.joint_terms import LIGHT_BAND2, debiased_targets, grown_face_mask, joint_gradient, oval_weights, solve_light
from fv_runtime.multi_view import JOINT_STAGE, JointConfig, PhotoFailure, SamePersonError, fit_same_person, joint_stage, phase_one
from fv_training.models.landmark_embedding import render_view

CONFIG = FitConfig(stages="base", landmark_iterations=30, rigid_iterations=10, photo_iterations=4, render_size=64)
POSES = ((-25, 0), (0, -8), (25, 5))  # yaw, pitch in degrees


@pytest.fixture(scope="module")
def fitter():
    return Fitter(None, CONFIG)


@pytest.fixture(scope="module")
def person(fitter):
    """One random face of the default model (neutral) rendered from :data:`POSES` (256 px)."""
    m = fitter.model
    c = m.random_coefficients(np.random.default_rng(11), 0.8)
    face = m.evaluate(c["shape"], None, c["tex"])
    return [as_rgb_image(render_view(face.vertices, face.colours, m.triangles, yaw, pitch, size=256, focal=512)[0],
                         f"yaw{yaw}.png") for yaw, pitch in POSES]


@pytest.fixture(scope="module")
def views(fitter, person):
    return [fitter.prepare_view(img, fitter.find_faces(img)[0]) for img in person]


class Recorder:
    """Runs the bundle's graphs and keeps each call's graph name and feeds."""

    def __init__(self, bundle):
        self.inner, self.calls = OnnxBackend(bundle), []

    def __call__(self, name, feeds):
        self.calls.append((name, {k: np.array(v) for k, v in feeds.items()}))
        return self.inner(name, feeds)


def _random_point(fitter, views, rng):
    """Fresh random parameters around each view's starting pose."""
    d = fitter.model.dims
    shared = {"shape": rng.normal(0, 0.5, d["shape"]).astype(np.float32),
              "tex": rng.normal(0, 0.5, d["tex"]).astype(np.float32)}
    per_view = []
    for view in views:
        light = np.zeros(27, np.float32)
        light[[0, 9, 18]] = rng.uniform(1.5, 2.5)
        light += rng.normal(0, 0.05, 27).astype(np.float32)
        pose = fitter._initial_pose(view.target, view.camera) + np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.2, 3)]
        per_view.append({"exp": rng.normal(0, 0.3, d["exp"]).astype(np.float32), "pose": pose.astype(np.float32),
                         "light": light})
    return shared, per_view


@pytest.mark.parametrize("photometric,weighted", [(True, False), (False, False), (True, True), (False, True)])
def test_joint_gradient_is_the_autograd_of_the_summed_loss_with_each_regulariser_once(fitter, views, rng,
                                                                                      photometric, weighted):
    shared, per_view = _random_point(fitter, views, rng)
    if not photometric:
        del shared["tex"]
        per_view = [{k: v for k, v in p.items() if k != "light"} for p in per_view]
    # the joint stage's weightings: per-view landmark weights, a landmark scale, per-view data weights
    options = {}
    if weighted:
        options = {"lm_weights": [rng.uniform(0, 1, len(fitter.lm_weight)).astype(np.float32) for _ in views],
                   "lms_scale": float(rng.uniform(0.1, 2)), "data_weights": rng.uniform(0.2, 1, len(views)).tolist(),
                   "w_exp": float(rng.uniform(0.1, 1))}
        if photometric:
            options["w_light2"] = float(rng.uniform(0.1, 2))
    recorder = Recorder(fitter.bundle)
    fitter.backend, inner = recorder, fitter.backend
    try:
        loss, g_shared, g_views, losses = joint_gradient(fitter, views, shared, per_view, photometric=photometric,
                                                         **options)
    finally:
        fitter.backend = inner
    assert len(recorder.calls) == len(views) and np.isclose(loss, sum(losses))
    cfg = fitter.config
    for k, (_, feeds) in enumerate(recorder.calls):  # what each view's graph was fed
        dw = options["data_weights"][k] if weighted else 1.0
        w_lms = (cfg.w_lms_photo if photometric else cfg.w_lms) * options.get("lms_scale", 1.0) * dw
        np.testing.assert_allclose(feeds["w_lms"], w_lms, rtol=1e-6)
        np.testing.assert_allclose(feeds["w_depth"], w_lms * cfg.w_depth, rtol=1e-6)
        np.testing.assert_array_equal(feeds["lm_weight"], options["lm_weights"][k] if weighted else fitter.lm_weight)
        np.testing.assert_allclose(feeds["w_exp"], options["w_exp"] if weighted else cfg.w_exp, rtol=1e-6)
        if photometric:
            np.testing.assert_allclose(feeds["w_photo"], cfg.w_photo * dw, rtol=1e-6)

    # the reference: each view's data terms without regularisers, the regularisers added once
    cfg, b = fitter.config, fitter.bundle
    names = GEOMETRY_ARRAYS + LANDMARK_ARRAYS + (TEXTURE_ARRAYS + ("triangles",) if photometric else ())
    arrays = {k: torch.from_numpy(np.array(b.array(k))) for k in names}  # as the graphs hold them
    t = {k: torch.tensor(v, requires_grad=True) for k, v in shared.items()}
    own = [{k: torch.tensor(v, requires_grad=True) for k, v in p.items()} for p in per_view]
    total = cfg.w_shape * (t["shape"] ** 2).sum() + (cfg.w_tex * (t["tex"] ** 2).sum() if photometric else 0)
    for (graph, feeds), p in zip(recorder.calls, own):
        assert graph == ("fit_photo" if photometric else "fit_landmarks")
        assert np.isclose(feeds["w_shape"], cfg.w_shape / len(views))  # the graph's share
        data = {k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items() if k not in shared and k not in p}
        data["w_shape"] = data["w_shape"] * 0
        if photometric:
            data["w_tex"] = data["w_tex"] * 0
            view_loss, _ = photometric_loss(t["shape"], p["exp"], t["tex"], p["pose"], p["light"], **data, **arrays)
        else:
            view_loss, _ = landmarks_loss(t["shape"], p["exp"], p["pose"], **data, **arrays)
        total = total + view_loss
        if "w_light2" in options:  # each view's band-2 light regulariser
            total = total + options["w_light2"] * (p["light"][torch.from_numpy(LIGHT_BAND2)] ** 2).sum()
    total.backward()
    assert np.isclose(loss, total.item(), rtol=1e-4)
    for name, g in g_shared.items():
        want = t[name].grad.numpy()
        np.testing.assert_allclose(g, want, rtol=2e-3, atol=2e-3 * np.abs(want).max(), err_msg=name)
    for got, p in zip(g_views, own):
        for name, g in got.items():
            want = p[name].grad.numpy()
            np.testing.assert_allclose(g, want, rtol=2e-3, atol=2e-3 * np.abs(want).max(), err_msg=name)


def test_pipelined_views_give_the_numbers_of_one_view_after_the_other(fitter, views, rng):
    shared, per_view = _random_point(fitter, views, rng)
    seed = int(rng.integers(1 << 30))
    runs = []
    for pipeline in (True, False, True):  # twice pipelined: the raster thread keeps no state between calls
        rngs = [np.random.default_rng(seed + k) for k in range(len(views))]
        runs.append(joint_gradient(fitter, views, shared, per_view, rngs, pipeline=pipeline))
    for run in runs[1:]:
        assert run[0] == runs[0][0] and run[3] == runs[0][3]
        for name in run[1]:
            np.testing.assert_array_equal(run[1][name], runs[0][1][name])
        for got, want in zip(run[2], runs[0][2]):
            for name in got:
                np.testing.assert_array_equal(got[name], want[name])


def test_a_view_covering_too_few_pixels_stops_the_pipelined_gradient_in_the_views_order(fitter, views, rng):
    shared, per_view = _random_point(fitter, views, rng)
    tiny = [dataclasses.replace(view, face_mask=np.zeros_like(view.face_mask)) if k == 1 else view for k, view in enumerate(views)]
    with pytest.raises(StageStop, match=tiny[1].image.name):
        joint_gradient(fitter, tiny, shared, per_view)


def test_the_joint_fit_lowers_the_summed_loss_and_leaves_out_a_photo_without_a_face(fitter, person, views):
    blank = np.full((200, 200, 3), 128, np.uint8)
    joint = JointConfig(iterations=12)
    result = fit_same_person(fitter, [person[0], blank, *person[1:]], config=joint)
    assert [type(r) for r in result.per_photo] == [FitResult, PhotoFailure, FitResult, FitResult]
    failure = result.per_photo[1]
    assert failure.image_name == "image2" and "no face found" in failure.message
    assert result.failures == [failure] and result.report.left_out == ("image2",) and result.images[1] is None
    assert result.report.used == ("yaw-25.png", "yaw0.png", "yaw25.png")
    # the shared identity: the same shape and tex in every photo's fit, the neutral mesh of it
    for fit in result.fitted:
        np.testing.assert_array_equal(fit.params["shape"], result.shape)
        np.testing.assert_array_equal(fit.params["tex"], result.tex)
        assert fit.stages[-1].name == JOINT_STAGE
    np.testing.assert_allclose(result.identity_vertices, fitter.model.evaluate(result.shape).vertices, atol=1e-5)
    # the summed loss, evaluated afresh: the per-photo fits with a shared (their mean) identity
    # against the joint fit's
    bases = result.report.base_params
    start_shared = {k: np.mean([b[k] for b in bases], 0).astype(np.float32) for k in ("shape", "tex")}
    grown = [dataclasses.replace(v, face_mask=grown_face_mask(v, joint.mask_grow)) for v in views]
    start = joint_gradient(fitter, grown, start_shared, [{k: b[k] for k in ("exp", "pose", "light")} for b in bases],
                           w_shape=joint.w_shape, w_tex=joint.w_tex, lms_scale=joint.lms_scale,
                           depth_scale=joint.depth_scale)[0]
    end = joint_gradient(fitter, grown, {"shape": result.shape, "tex": result.tex},
                         [{k: f.params[k] for k in ("exp", "pose", "light")} for f in result.fitted],
                         w_shape=joint.w_shape, w_tex=joint.w_tex, lms_scale=joint.lms_scale,
                         depth_scale=joint.depth_scale)[0]
    assert np.isclose(start, result.report.joint.loss_start, rtol=1e-4)
    assert end < 0.9 * start, (start, end)
    assert np.isclose(end, result.report.joint.loss_end, rtol=1e-4)


def test_no_usable_photo_is_an_error(fitter):
    blank = np.full((120, 120, 3), 200, np.uint8)
    with pytest.raises(SamePersonError, match=r"no usable photo of the person \(grey: no face found"):
        fit_same_person(fitter, [blank], names=["grey"])
    with pytest.raises(SamePersonError, match="no photos given"):
        fit_same_person(fitter, [])
    with pytest.raises(ConfigError, match="names: 2 given for 1 photos"):
        fit_same_person(fitter, [blank], names=["a", "b"])
    with pytest.raises(ConfigError, match="joint iterations must be"):
        JointConfig(iterations=-1)


FAST_CLI = ["--stages", "base", "--landmark-iterations", "20", "--photo-iterations", "2", "--render-size", "64",
            "--texture-size", "64", "--joint-iterations", "3"]


def test_cli_same_person_writes_the_identity_and_each_photo(tmp_path, fitter, person, capsys, caplog):
    for img in person:
        cv2.imwrite(str(tmp_path / img.name), img.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "identity.png"), np.full((100, 100, 3), 90, np.uint8))  # no face, a clashing name
    out = tmp_path / "out"
    photos = [str(tmp_path / img.name) for img in person] + [str(tmp_path / "identity.png")]
    caplog.set_level(logging.INFO, logger="fv_runtime")
    assert main(["fit", "--same-person", *photos, "-o", str(out), *FAST_CLI]) == 1  # one photo left out
    err = capsys.readouterr().err + caplog.text
    assert "identity.png: left out: no face found" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["identity", "yaw-25", "yaw0", "yaw25"]
    identity = out / "identity"
    assert {"mesh.obj", "mesh.mtl", "mesh.glb", "texture.png", "params.json"} <= {p.name for p in identity.iterdir()}
    params = json.loads((identity / "params.json").read_text())
    assert [p["image"] for p in params["photos"]] == ["yaw-25.png", "yaw0.png", "yaw25.png"]
    assert params["left_out"][0]["image"] == "identity.png" and "no face" in params["left_out"][0]["error"]
    assert params["same_person"]["joint"]["iterations"] == 3
    assert cv2.imread(str(identity / "texture.png")).shape == (64, 64, 3)
    n_v = sum(1 for line in (identity / "mesh.obj").read_text().splitlines() if line.startswith("v "))
    assert n_v == len(fitter.model.evaluate().vertices)
    for stem in ("yaw-25", "yaw0", "yaw25"):
        photo = json.loads((out / stem / "params.json").read_text())
        np.testing.assert_allclose(photo["params"]["shape"], params["shape"], rtol=1e-6)
        assert photo["stages"][-1]["name"] == JOINT_STAGE and (out / stem / "preview.png").is_file()


def test_cli_same_person_user_mistakes_give_one_line_errors(tmp_path, capsys, caplog):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((100, 100, 3), 90, np.uint8))
    out = tmp_path / "out"
    caplog.set_level(logging.INFO, logger="fv_runtime")
    assert main(["fit", "--same-person", str(grey), "-o", str(out), *FAST_CLI]) == 1
    err = capsys.readouterr().err + caplog.text
    assert "no usable photo of the person (grey.png: no face found" in err and "Traceback" not in err
    assert not out.exists()
    for bad, message in ((["--joint-iterations", "-2"], "joint iterations must be"),
                         (["--all-faces"], "--all-faces does not apply")):
        caplog.clear()
        assert main(["fit", "--same-person", str(grey), "-o", str(out), *bad]) == 1
        err = capsys.readouterr().err + caplog.text
        assert message in err and "Traceback" not in err and not out.exists()


def test_oval_weights_lower_the_far_side_of_a_turned_face_only(fitter, rng):
    shape = rng.normal(0, 0.5, fitter.model.dims["shape"]).astype(np.float32)
    pose = np.array([0, 0, 0, 0, 0, -60], np.float32)
    np.testing.assert_allclose(oval_weights(fitter, shape, pose, 2.0), fitter.lm_weight, rtol=1e-6)  # unturned
    np.testing.assert_array_equal(oval_weights(fitter, shape, pose, 0.0), fitter.lm_weight)
    yaw = float(rng.uniform(0.5, 0.8))  # radians: turned to the subject's left (+x away from the camera)
    turned = oval_weights(fitter, shape, np.array([0, yaw, 0, 0, 0, -60], np.float32), 2.0)
    oval = np.zeros(len(turned), bool)
    oval[list(FACE_OVAL)] = True
    np.testing.assert_array_equal(turned[~oval], fitter.lm_weight[~oval])  # only the oval changes
    assert (turned <= fitter.lm_weight + 1e-7).all()
    points = (fitter.model.evaluate(shape).vertices[fitter.lm_vertices] * fitter.lm_bary[..., None]).sum(1)
    ratio = turned[oval] / fitter.lm_weight[oval]
    x = points[oval, 0]
    # a rotation about y by +yaw turns +x away from the camera: that side loses weight
    assert ratio[x > 4].mean() < 0.6 < 0.9 < ratio[x < -4].mean(), (ratio[x > 4], ratio[x < -4])


def test_grown_face_mask_contains_the_outline_and_grows_with_the_factor(views):
    view = views[1]
    np.testing.assert_array_equal(grown_face_mask(view, 0.0), view.face_mask)
    small, large = grown_face_mask(view, 0.1), grown_face_mask(view, 0.3)
    assert (small >= view.face_mask).all() and (large >= small).all()
    assert view.face_mask.sum() < small.sum() < large.sum()
    assert not (large & ~view.crop.valid).any()


def test_joint_stage_options_run_and_lower_the_loss(fitter, person):
    photos = [(img, fitter.find_faces(img)[0]) for img in person]
    views, bases, _ = phase_one(fitter, photos)
    config = JointConfig(iterations=12, lms_scale=0.5, oval_falloff=2.0, robust_views=True, mask_grow=0.15,
                         render_size=96, max_pixels=3000, w_contour=0.1)
    params, report, losses = joint_stage(fitter, views, bases, config)
    assert report.iterations == 12 and not report.stopped and report.loss_end < report.loss_start
    assert len(losses["start"]) == len(losses["end"]) == len(views)
    assert {f"pose/{k}" for k in range(len(views))} <= set(params) and np.isfinite(params["shape"]).all()
    assert not np.array_equal(params["shape"], np.mean([b["shape"] for b in bases], 0))


def test_joint_stage_hold_keeps_the_held_groups_at_their_start(fitter, person):
    photos = [(img, fitter.find_faces(img)[0]) for img in person[:2]]
    views, bases, _ = phase_one(fitter, photos)
    params, report, _ = joint_stage(fitter, views, bases, JointConfig(iterations=6), hold=("pose", "tex"))
    assert report.iterations == 6 and report.loss_end < report.loss_start
    for k, b in enumerate(bases):
        assert np.array_equal(params[f"pose/{k}"], b["pose"])
        assert not np.array_equal(params[f"light/{k}"], b["light"])
    assert np.array_equal(params["tex"], np.mean([b["tex"] for b in bases], 0).astype(np.float32))
    assert not np.array_equal(params["shape"], np.mean([b["shape"] for b in bases], 0))
    with pytest.raises(ConfigError, match="cannot hold"):
        joint_stage(fitter, views, bases, JointConfig(iterations=2), hold=("lms",))
    # light_warmup: the shared identity waits while the lights (and poses, expressions) move
    params, report, _ = joint_stage(fitter, views, bases, JointConfig(iterations=5, light_warmup=5))
    assert report.iterations == 5 and report.loss_end < report.loss_start
    assert np.array_equal(params["shape"], np.mean([b["shape"] for b in bases], 0).astype(np.float32))
    assert np.array_equal(params["tex"], np.mean([b["tex"] for b in bases], 0).astype(np.float32))
    assert all(not np.array_equal(params[f"light/{k}"], b["light"]) for k, b in enumerate(bases))
    with pytest.raises(ConfigError, match="joint light-warmup must be"):
        JointConfig(light_warmup=-1)


def test_refit_rounds_refit_each_photo_under_the_joint_identity_then_run_the_stage_again(fitter, person):
    photos = [(img, fitter.find_faces(img)[0]) for img in person[:2]]
    views, bases, _ = phase_one(fitter, photos)
    once, _, _ = joint_stage(fitter, views, bases, JointConfig(iterations=4))
    identity = {"shape": once["shape"], "tex": once["tex"]}
    refit, stages = fitter.fit_base(views[0], identity=identity)  # phase 1 with the identity held
    assert np.array_equal(refit["shape"], once["shape"]) and np.array_equal(refit["tex"], once["tex"])
    assert stages[-1].loss_end < stages[-1].loss_start and not np.array_equal(refit["light"], bases[0]["light"])
    params, report, _ = joint_stage(fitter, views, bases, JointConfig(iterations=4, refit_rounds=1))
    assert report.iterations == 8 and len(report.history) == 8 and 0 <= report.best_step < 8
    assert np.isfinite(params["shape"]).all() and not np.array_equal(params["shape"], once["shape"])
    with pytest.raises(ConfigError, match="hold nothing"):
        joint_stage(fitter, views, bases, JointConfig(iterations=2, refit_rounds=1), hold=("pose",))


def test_solve_light_is_the_photometric_optimum_of_the_graph(fitter, person):
    photos = [(img, fitter.find_faces(img)[0]) for img in person[:1]]
    views, bases, _ = phase_one(fitter, photos)
    view, base = views[0], bases[0]
    light = solve_light(fitter, view, base["shape"], base["exp"], base["tex"], base["pose"])
    const = fitter.photo_feeds(view.target, view.depth, view.camera)
    for name in ("w_lms", "w_depth", "w_shape", "w_tex", "w_exp"):  # the photometric term alone
        const[name] = np.zeros((), np.float32)
    got = {}
    for name, value in (("phase 1", base["light"]), ("solved", light)):
        p = {**base, "light": value}
        pixels = fitter.photo_pixels(view.camera, view.crop, view.face_mask, p, np.random.default_rng(0))
        got[name] = fitter.photo_run(const, pixels, p)
    assert got["solved"][0] < got["phase 1"][0]
    assert np.abs(got["solved"][1]["light"]).max() < 0.05 * np.abs(got["phase 1"][1]["light"]).max()
    empty = dataclasses.replace(view, face_mask=np.zeros_like(view.face_mask))
    assert solve_light(fitter, empty, base["shape"], base["exp"], base["tex"], base["pose"]) is None
    params, report, _ = joint_stage(fitter, views, bases, JointConfig(iterations=3, light_solve_every=2))
    assert report.iterations == 3 and np.isfinite(params["light/0"]).all()


def _recorded_joint_stage(fitter, views, config):
    """The joint stage of ``views`` from the mean face at each view's starting pose and an ambient
    light, its graph calls recorded (:class:`Recorder`)."""
    d = fitter.model.dims
    bases = [{"shape": np.zeros(d["shape"], np.float32), "tex": np.zeros(d["tex"], np.float32),
              "exp": np.zeros(d["exp"], np.float32), "pose": fitter._initial_pose(v.target, v.camera),
              "light": np.tile(np.float32([1.13] + [0] * 8), 3)} for v in views]
    recorder = Recorder(fitter.bundle)
    fitter.backend, inner = recorder, fitter.backend
    try:
        joint_stage(fitter, views, bases, config)
    finally:
        fitter.backend = inner
    return recorder


def test_oval_scale_weighs_the_face_oval_landmarks_of_every_view(fitter, views):
    recorder = _recorded_joint_stage(fitter, views[:2], JointConfig(iterations=1, oval_scale=0.25, mask_grow=0.0))
    oval = np.zeros(len(fitter.lm_weight), bool)
    oval[list(FACE_OVAL)] = True
    assert len(recorder.calls) == 2
    for _, feeds in recorder.calls:
        np.testing.assert_allclose(feeds["lm_weight"][oval], 0.25 * np.asarray(fitter.lm_weight)[oval], rtol=1e-6)
        np.testing.assert_array_equal(feeds["lm_weight"][~oval], np.asarray(fitter.lm_weight)[~oval])


def test_lms_final_moves_the_landmark_scale_linearly_over_the_stage(fitter, views):
    recorder = _recorded_joint_stage(fitter, views[:2], JointConfig(iterations=3, lms_scale=0.3, lms_final=0.05,
                                                                    mask_grow=0.0))
    w = [float(feeds["w_lms"]) for name, feeds in recorder.calls]
    assert len(w) == 6 and w[0] == w[1] and w[4] == w[5]
    assert np.allclose([w[0], w[2], w[4]], np.array([0.3, 0.175, 0.05]) * CONFIG.w_lms_photo, rtol=1e-5)
    with pytest.raises(ConfigError, match="joint lms-final must be"):
        JointConfig(lms_final=-0.1)


def test_depth_scale_weighs_the_depth_term_of_every_view_alone(fitter, views):
    assert JointConfig().depth_scale == 0.0  # the default leaves MediaPipe's depths out
    plain = _recorded_joint_stage(fitter, views[:2], JointConfig(iterations=1, mask_grow=0.0, depth_scale=1.0))
    scaled = _recorded_joint_stage(fitter, views[:2], JointConfig(iterations=1, mask_grow=0.0, depth_scale=0.25))
    assert len(plain.calls) == len(scaled.calls) == 2
    for (_, a), (_, b) in zip(plain.calls, scaled.calls):
        np.testing.assert_allclose(b["w_depth"], 0.25 * a["w_depth"], rtol=1e-6)
        np.testing.assert_array_equal(b["w_lms"], a["w_lms"])
        assert float(a["w_depth"]) > 0


def test_debiased_targets_undo_a_lean_toward_the_mean_face(fitter, views, rng):
    view = views[0]
    exp = (0.3 * rng.standard_normal(fitter.model.dims["exp"])).astype(np.float32)
    pose = fitter._initial_pose(view.target, view.camera)
    screen = model_to_screen(fitter._landmark_points(fitter.model.evaluate(None, exp).vertices), pose, view.camera)
    z = screen[:, 2].astype(np.float64)
    mean_2d, mean_depth = screen[:, :2], view.camera[0] * (z - z.mean()) / z.mean()
    true_2d = mean_2d + rng.normal(0, 3, mean_2d.shape)  # another face's landmarks
    true_depth = mean_depth + rng.normal(0, 3, mean_depth.shape)
    leaning = dataclasses.replace(view, target=(true_2d - 0.3 * (true_2d - mean_2d)).astype(np.float32),
                                  depth=(true_depth - 0.6 * (true_depth - mean_depth)).astype(np.float32))
    target, depth = debiased_targets(fitter, leaning, exp, pose, 0.3, 0.6)
    np.testing.assert_allclose(target, true_2d, atol=2e-3)
    np.testing.assert_allclose(depth, true_depth, atol=2e-3)
    same = debiased_targets(fitter, view, exp, pose, 0.0, 0.0)
    np.testing.assert_allclose(same[0], view.target, atol=1e-5)
    np.testing.assert_allclose(same[1], view.depth, atol=1e-5)


def test_lm_lean_corrects_every_views_targets_at_its_start(fitter, views):
    recorder = _recorded_joint_stage(fitter, views[:2], JointConfig(iterations=1, lm_lean=0.25, depth_lean=0.1,
                                                                    mask_grow=0.0))
    assert len(recorder.calls) == 2
    for view, (_, feeds) in zip(views, recorder.calls):
        exp = np.zeros(fitter.model.dims["exp"], np.float32)
        target, depth = debiased_targets(fitter, view, exp, fitter._initial_pose(view.target, view.camera), 0.25, 0.1)
        np.testing.assert_allclose(feeds["lm_target"], target, rtol=1e-6)
        np.testing.assert_allclose(feeds["lm_depth"], depth, rtol=1e-6)
        assert not np.allclose(feeds["lm_target"], view.target, atol=0.05)


@pytest.mark.parametrize("field,value,message", [
    ("lm_lean", 1.0, "joint lm-lean must be below 1"), ("depth_lean", -0.1, "joint depth-lean must be"),
    ("depth_scale", -1.0, "joint depth-scale must be"),
    ("lms_scale", -1.0, "joint lms-scale must be"), ("w_exp", -0.5, "joint w-exp must be"), ("w_contour", -0.1, "joint w-contour must be"), ("oval_falloff", float("nan"), "joint oval-falloff must be"),
    ("robust_views", 1, "joint robust-views must be true or false"), ("mask_grow", "x", "joint mask-grow must be"),
    ("render_size", 16, r"joint render-size must be an integer in \[32, 2048\]"),
    ("max_pixels", 10.5, "joint max-pixels must be an integer"),
    ("refit_rounds", 11, r"joint refit-rounds must be an integer in \[0, 10\]"),
    ("light_solve_every", -1, "joint light-solve-every must be an integer"),
    ("oval_scale", -0.5, "joint oval-scale must be")])
def test_joint_config_rejects_bad_options(field, value, message):
    with pytest.raises(ConfigError, match=message):
        JointConfig(**{field: value})
