"""fv_runtime.frame_solver, the per-frame Gauss-Newton solver of ``fv-runtime track``: its loss
and gradient against the bundle's ``fit_landmarks`` graph and against torch autograd of the
graph's own loss (``fv_export.grad_graphs.landmarks_loss``) on fresh random parameters, its
Jacobian against finite differences, the truth recovered from exact landmarks, a frame's fit
against Adam's on the same objective, and the solver's options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fv_export.grad_graphs import GEOMETRY_ARRAYS, LANDMARK_ARRAYS, landmarks_loss
from fv_runtime.camera import model_to_screen
from fv_runtime.config import ConfigError
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.frame_solver import DEFAULT_ITERATIONS, FrameObjective, linear_landmarks, normal_equations, solve_frame
from fv_runtime.track import IdentityLandmarks, fit_frame
from fv_runtime.track_config import TrackConfig
from fv_training.synth.talking_video import make_talking_video

W, H = 320, 240


@pytest.fixture(scope="module")
def fitter():
    return Fitter(config=FitConfig(stages="base"))


def _random_problem(fitter, rng, w_exp=None):
    """A random identity, expression and pose, landmark targets near that face's projection (with
    pixel noise), random relative depths and crop camera: ``(identity, objective, feeds, exp, pose)``."""
    d = fitter.model.dims
    shape = rng.normal(0, 0.7, d["shape"]).astype(np.float32)
    exp = rng.normal(0, 0.7, d["exp"]).astype(np.float32)
    pose = np.r_[rng.uniform(-0.5, 0.5, 3), rng.normal(0, 1, 2), rng.uniform(-70, -40)].astype(np.float32)
    camera = np.array([rng.uniform(250, 450), rng.uniform(60, 100), rng.uniform(60, 100)], np.float32)
    identity = IdentityLandmarks(fitter, shape)
    truth = model_to_screen(identity.points(rng.normal(0, 0.7, d["exp"])), pose + rng.normal(0, 0.05, 6), camera)
    target = (truth[:, :2] + rng.normal(0, 1.5, (len(truth), 2))).astype(np.float32)
    depth = rng.normal(0, 8, len(truth)).astype(np.float32)
    feeds = fitter.landmark_feeds(target, depth, camera)
    if w_exp is not None:
        feeds["w_exp"] = np.array(w_exp, np.float32)
    return identity, FrameObjective(*linear_landmarks(identity), feeds, shape), feeds, exp, pose


def test_linear_landmarks_are_the_identity_landmarks(fitter, rng):
    identity = IdentityLandmarks(fitter, rng.normal(0, 1, fitter.model.dims["shape"]).astype(np.float32))
    neutral, basis = linear_landmarks(identity)
    assert basis.shape == (468, 3, fitter.model.dims["exp"])
    for _ in range(3):
        exp = rng.normal(0, 1, fitter.model.dims["exp"]).astype(np.float32)
        np.testing.assert_allclose(neutral + basis @ exp, identity.points(exp), atol=2e-5)


def test_loss_and_gradient_are_the_graphs(fitter, rng):
    """The onnxruntime graph (float32) the Adam path runs: the same loss and gradient."""
    for _ in range(4):
        identity, objective, feeds, exp, pose = _random_problem(fitter, rng)
        loss, grads, _ = fitter.landmark_gradient(feeds, {"shape": identity.shape, "exp": exp, "pose": pose})
        mine, g_exp, g_pose = objective.loss_and_gradient(exp, pose)
        assert mine == pytest.approx(loss, rel=1e-5)
        for got, want in ((g_exp, grads["exp"]), (g_pose, grads["pose"])):
            np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4 * np.abs(want).max())


def test_loss_and_gradient_match_torch_autograd_of_the_graphs_loss(fitter, rng):
    """The graph's torch definition with autograd, as the graph is traced (float32, the bundle's
    float16 bases cast as the graph casts them)."""
    b = fitter.bundle
    arrays = {k: torch.from_numpy(np.array(b.array(k))) for k in GEOMETRY_ARRAYS + LANDMARK_ARRAYS}
    for _ in range(3):
        identity, objective, feeds, exp, pose = _random_problem(fitter, rng)
        e, p = torch.tensor(exp, requires_grad=True), torch.tensor(pose, requires_grad=True)
        data = {k: torch.from_numpy(np.array(v)) for k, v in feeds.items()}
        loss, _ = landmarks_loss(torch.from_numpy(identity.shape), e, p, **data, **arrays)
        loss.backward()
        mine, g_exp, g_pose = objective.loss_and_gradient(exp, pose)
        assert mine == pytest.approx(loss.item(), rel=1e-5)
        np.testing.assert_allclose(g_exp, e.grad.numpy(), rtol=1e-3, atol=1e-4 * np.abs(g_exp).max())
        np.testing.assert_allclose(g_pose, p.grad.numpy(), rtol=1e-3, atol=1e-4 * np.abs(g_pose).max())


def test_jacobian_matches_finite_differences(fitter, rng):
    for _ in range(3):
        _, objective, _, exp, pose = _random_problem(fitter, rng)
        x = np.concatenate([exp, pose]).astype(np.float64)
        r, j = objective.residuals(x)
        assert j.shape == (len(r), len(x))
        h = 1e-6
        steps = h * np.eye(len(x))
        fd = np.stack([(objective.residuals(x + dx, False)[0] - objective.residuals(x - dx, False)[0]) / (2 * h)
                       for dx in steps], 1)
        np.testing.assert_allclose(j, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_normal_equations_are_the_products(rng):
    j, r = rng.normal(size=(1000, 70)), rng.normal(size=1000)
    h, g = normal_equations(j, r)
    np.testing.assert_allclose(h, j.T @ j, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(g, j.T @ r, rtol=1e-12, atol=1e-10)


def test_exact_landmarks_give_back_the_truth(fitter, rng):
    """Targets and depths made by the true expression and pose, no prior: the solver finds them
    from a start a few degrees and centimetres away, in a few iterations."""
    identity, objective, feeds, exp, pose = _random_problem(fitter, rng, w_exp=0.0)
    screen = model_to_screen(identity.points(exp), pose, feeds["camera"])
    d = screen[:, 2].astype(np.float64)
    w = feeds["lm_weight"].astype(np.float64)
    m = (w * d).sum() / (w.sum() + 1e-8)
    exact = dict(feeds, lm_target=screen[:, :2], lm_depth=(feeds["camera"][0] * (d - m) / m).astype(np.float32))
    objective = FrameObjective(*linear_landmarks(identity), exact, identity.shape)
    start = {"exp": np.zeros_like(exp), "pose": pose + np.r_[0.05, -0.05, 0.03, 0.5, -0.5, 2.0].astype(np.float32)}
    report = solve_frame(objective, start, 10)
    # the held shape's prior stays in the loss
    assert report.loss_end - objective.constant < 1e-8 * (report.loss_start - objective.constant)
    np.testing.assert_allclose(start["pose"], pose, atol=2e-3)
    np.testing.assert_allclose(start["exp"], exp, atol=2e-2)


@pytest.fixture(scope="module")
def clip(fitter):
    video = make_talking_video(fitter.model, 3, W, H, seed=43, still_from=0.0, ease_s=0.01, noise=2.0)
    return video, [fitter.find_faces(frame)[0] for frame in video.frames]


def test_a_frames_gauss_newton_fit_reaches_the_minimum_adam_approaches(fitter, clip):
    video, faces = clip
    points = IdentityLandmarks(fitter, video.shape)
    exp, pose = np.zeros(fitter.model.dims["exp"], np.float32), None
    for face in faces:
        gn, report = fit_frame(fitter, face, (W, H), points, exp, None, pose)
        adam, adam_report = fit_frame(fitter, face, (W, H), points, exp, None, pose, "adam")
        long, long_report = fit_frame(fitter, face, (W, H), points, exp, 200, pose, "adam")
        assert report.iterations == DEFAULT_ITERATIONS["gauss-newton"] + 1 and adam_report.iterations == 10
        assert report.loss_end < adam_report.loss_end and report.loss_end <= long_report.loss_end * (1 + 1e-4)
        # the graph agrees: the returned parameters' loss is the report's, and a minimum
        target, depth, camera = fitter.landmark_targets(face, W, H)
        loss, grads, _ = fitter.landmark_gradient(fitter.landmark_feeds(target, depth, camera), gn)
        assert loss == pytest.approx(report.loss_end, rel=1e-5)
        _, adam_grads, _ = fitter.landmark_gradient(fitter.landmark_feeds(target, depth, camera), adam)
        for k in ("exp", "pose"):
            assert np.abs(grads[k]).max() < 0.05 * np.abs(adam_grads[k]).max()
        np.testing.assert_array_equal(gn["shape"], video.shape)
        exp, pose = gn["exp"], gn["pose"]


def test_the_solver_is_an_option_with_clear_errors(fitter, clip):
    video, faces = clip
    assert TrackConfig().frame_solver == "gauss-newton" and TrackConfig().frame_iterations is None
    assert TrackConfig(frame_solver="adam", frame_iterations=30).frame_solver == "adam"
    for bad in ("newton", "", None, 3):
        with pytest.raises(ConfigError, match="frame-solver"):
            TrackConfig(frame_solver=bad)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ConfigError, match="frame-iterations"):
            TrackConfig(frame_iterations=bad)
    with pytest.raises(ConfigError, match="frame-solver"):
        fit_frame(fitter, faces[0], (W, H), IdentityLandmarks(fitter, video.shape), np.zeros(64, np.float32), 2,
                  solver="lbfgs")


def test_an_unknown_solver_on_the_command_line_is_a_one_line_error(tmp_path, caplog):
    from pathlib import Path

    from fv_runtime.cli import main

    out, clip = tmp_path / "out", Path(__file__).resolve().parents[2] / "examples" / "track.mp4"
    assert main(["track", str(clip), "-o", str(out), "--frame-solver", "newton"]) == 1
    [line] = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert "frame-solver must be one of gauss-newton, adam, got 'newton'" in line
    assert "Traceback" not in caplog.text and not out.exists()
