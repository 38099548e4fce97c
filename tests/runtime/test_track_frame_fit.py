"""The per-frame pass of ``fv-runtime track`` done the fast way (docs/tracking.md "Speed"): the
landmark targets without resampling the frame, the landmark points without the whole mesh, the
pose start chosen between solvePnP and the previous frame's fit, and the overlay rendered in the
mesh's bounding box at a lower resolution; each against the way it was done before."""

import numpy as np
import pytest

from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.config import ConfigError
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.render import render_colours, vertex_normals
from fv_runtime.track import IdentityLandmarks, fit_frame
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_outputs import OVERLAY_OPACITY, overlay_frame
from fv_training.synth.talking_video import make_talking_video

W, H = 320, 240


@pytest.fixture(scope="module")
def fitter():
    return Fitter(config=FitConfig(stages="base"))


@pytest.fixture(scope="module")
def clip(fitter):
    """Four frames of a talking head: the first turned away, the others still, and their faces."""
    video = make_talking_video(fitter.model, 4, W, H, seed=41, still_from=0.0, ease_s=0.01, noise=2.0)
    assert not video.still[0] and video.still[1:].all()
    faces = [fitter.find_faces(frame)[0] for frame in video.frames]
    return video, faces


def test_landmark_targets_are_prepare_views_without_the_resampled_frame(fitter, clip):
    video, faces = clip
    view = fitter.prepare_view(video.frames[0], faces[0])
    target, depth, camera = fitter.landmark_targets(faces[0], W, H)
    np.testing.assert_array_equal(target, view.target)
    np.testing.assert_array_equal(depth, view.depth)
    np.testing.assert_array_equal(camera, view.camera)


def test_identity_landmarks_are_the_meshes_landmark_points(fitter, rng):
    shape = rng.standard_normal(fitter.model.dims["shape"]).astype(np.float32)
    exp = rng.standard_normal(fitter.model.dims["exp"]).astype(np.float32)
    points = IdentityLandmarks(fitter, shape)
    full = fitter._landmark_points(fitter.model.evaluate(shape, exp).vertices)
    np.testing.assert_allclose(points.points(exp), full, atol=1e-4)
    np.testing.assert_array_equal(points.shape, shape)
    assert np.abs(points.points(exp) - points.points(np.zeros_like(exp))).max() > 0.1  # the expression moves them


def test_the_frame_fit_starts_from_the_better_of_solvepnp_and_the_previous_pose(fitter, clip):
    video, faces = clip
    points = IdentityLandmarks(fitter, video.shape)
    exp = video.exps[2]
    first, _ = fit_frame(fitter, faces[2], (W, H), points, exp, 30)
    # a previous pose that is far off is not taken: the solvePnP start wins and the fit matches
    far = first["pose"] + np.array([0.3, -0.3, 0.2, 3.0, -3.0, 10.0], np.float32)
    from_far, report_far = fit_frame(fitter, faces[3], (W, H), points, exp, 10, far)
    from_pnp, report_pnp = fit_frame(fitter, faces[3], (W, H), points, exp, 10)
    np.testing.assert_allclose(from_far["pose"], from_pnp["pose"], atol=1e-6)
    # a previous pose better than solvePnP's (here the frame's own converged fit) is the start
    best, report_best = fit_frame(fitter, faces[3], (W, H), points, exp, 60)
    held, report_held = fit_frame(fitter, faces[3], (W, H), points, best["exp"], 10, best["pose"])
    _, report_pnp = fit_frame(fitter, faces[3], (W, H), points, best["exp"], 10)
    assert report_held.loss_start < report_pnp.loss_start
    assert report_held.loss_start == pytest.approx(report_best.loss_end, rel=1e-4)
    assert report_held.loss_end <= report_held.loss_start
    # the identity is held
    np.testing.assert_array_equal(held["shape"], video.shape)


def _full_frame_overlay(rgb, vertices, pose, camera, triangles):
    """The first version's overlay: the whole frame rendered, blended where covered."""
    screen = model_to_screen(vertices, pose, camera)
    normals = (vertex_normals(vertices, triangles) @ euler_to_matrix(pose[:3]).T).astype(np.float32)
    grey = render_colours(screen, triangles, rgb.shape[1], rgb.shape[0], normals=normals, light_dir=(0.3, 0.4, 1.0))
    out = rgb.copy()
    on = grey[..., 3] > 0
    out[on] = np.round(OVERLAY_OPACITY * grey[on, :3] + (1 - OVERLAY_OPACITY) * rgb[on]).astype(np.uint8)
    return out, on


def test_the_bounding_box_overlay_matches_the_full_frame_render(fitter, clip):
    video, _ = clip
    vertices = fitter.model.evaluate(video.shape, video.exps[0]).vertices
    args = (video.frames[0], vertices, video.poses[0], video.camera, fitter.model.triangles)
    before, on = _full_frame_overlay(*args)
    assert on.mean() > 0.1  # the face covers a real part of the frame
    exact = overlay_frame(*args, scale=1.0)
    assert np.abs(exact.astype(int) - before).max() <= 1  # the same render, only cropped
    half = overlay_frame(*args, scale=0.5)
    diff = np.abs(half.astype(int) - before).max(axis=2)
    np.testing.assert_array_equal(half[~_grown(on)], video.frames[0][~_grown(on)])  # nothing drawn off the mesh
    assert np.median(diff[on]) <= 2 and (diff[on] > 20).mean() < 0.03  # only the edges and creases differ


def _grown(mask, r=2):
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def test_an_overlay_of_a_mesh_off_the_frame_or_behind_the_camera_is_the_frame(fitter, clip):
    video, _ = clip
    vertices = fitter.model.evaluate(video.shape).vertices
    frame = video.frames[0]
    for shift in ([500.0, 0, 0], [0, 0, 200.0]):  # far to the side; behind the camera
        pose = video.poses[0] + np.r_[0, 0, 0, shift]
        np.testing.assert_array_equal(overlay_frame(frame, vertices, pose, video.camera, fitter.model.triangles), frame)
    with pytest.raises(ValueError, match="scale"):
        overlay_frame(frame, vertices, video.poses[0], video.camera, fitter.model.triangles, scale=0.0)


def test_the_expression_cutoff_is_its_own_option():
    assert TrackConfig().exp_min_cutoff is not None and TrackConfig().exp_min_cutoff > 0
    assert TrackConfig(exp_min_cutoff=None).exp_min_cutoff is None
    for bad in (0.0, -1.0, float("nan"), True, "1"):
        with pytest.raises(ConfigError, match="exp-min-cutoff"):
            TrackConfig(exp_min_cutoff=bad)
