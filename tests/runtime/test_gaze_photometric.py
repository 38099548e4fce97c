"""fv_runtime.gaze_photometric: the residuals' Jacobian (one eye's, and both eyes' with the
binocular prior, one eye open or two) against central finite differences on fresh random eyes,
poses and cameras; a known gaze recovered from a render of the default
bundle's eyeballs seen through eyelid openings when the iris target misleads; the settings'
validation; the fit path with the refinement on; and the preview's detail row showing the eyes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fv_runtime.bundle import load_bundle
from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.config import ConfigError
from fv_runtime.contract import Names
from fv_runtime.eyes import eye_model_of
from fv_runtime.fit_config import FitConfig
from fv_runtime.gaze import GazeFit, iris_residuals
from fv_runtime.gaze import fixation_angles
from fv_runtime.gaze_photometric import (EyeObservation, PhotoGazeConfig, eye_geometry, eye_residuals, joint_residuals,
                                         rasterize_eye, refine_gaze)
from fv_runtime.render import render_texture

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "face.jpg"


@pytest.fixture(scope="module")
def eyes():
    """The default bundle, its eye model and its eyeballs placed on the mean face."""
    bundle = load_bundle(None)
    model = eye_model_of(bundle)
    return bundle, model, model.place(bundle.array(Names.MEAN_SHAPE).astype(np.float64))


def _view(placed, rng, f=700.0, size=(160, 120)):
    """A head pose putting the eyes ~50 cm in front of a camera centred on them."""
    pose = np.r_[rng.uniform(-0.15, 0.15, 3), 0.0, 0.0, 0.0]
    mid = placed.centres.mean(0)
    pose[3:] = -euler_to_matrix(pose[:3]) @ mid + [rng.normal(0, 0.3), rng.normal(0, 0.3), -50.0 + rng.normal(0, 2)]
    return pose, np.array([f, size[0] / 2, size[1] / 2])


def test_residual_jacobian_matches_finite_differences(eyes, rng):
    bundle, model, placed = eyes
    for _ in range(3):
        e = int(rng.integers(2))
        pose, camera = _view(placed, rng, f=rng.uniform(600, 1200))
        geom = eye_geometry(placed, e, model, pose, camera)
        x = np.r_[rng.uniform(-25, 25, 2), rng.uniform(0.6, 1.2, 6)]
        tri_img = rasterize_eye(geom, x[:2], 160, 120, impl="numpy")
        ii, jj = np.nonzero(tri_img >= 0)
        assert len(ii) > 100
        xy = np.stack([jj + 0.5, ii + 0.5], 1)
        obs = EyeObservation(xy=xy, rgb=rng.uniform(0, 1, (len(xy), 3)),
                             shade=rng.uniform(0.7, 1.3, (len(xy), 3)), iris_target=rng.normal(80, 10, 2),
                             sigma_px=rng.uniform(0.5, 2), window_size=(160, 120))
        tri = tri_img[ii, jj]
        config = PhotoGazeConfig()
        r, j = eye_residuals(x, geom, obs, tri, config)
        h = 1e-5
        res = lambda y: eye_residuals(y, geom, obs, tri, config)[0]  # noqa: E731
        fd = np.stack([(res(x + h * np.eye(8)[k]) - res(x - h * np.eye(8)[k])) / (2 * h) for k in range(8)], 1)
        assert np.abs(j[:, :2]).max() > 1e-2  # the angles move the colours
        # a pixel whose texture lookup crosses a texel centre within +-h has a kink: allow a handful
        bad = (np.abs(fd - j) > 1e-5 * np.abs(j).max() + 1e-4 * np.abs(fd)).any(1)
        assert bad.sum() <= 3, (bad.sum(), np.abs(fd - j).max())


def _random_observation(geom, x, rng, size=(160, 120)):
    tri_img = rasterize_eye(geom, x[:2], *size, impl="numpy")
    ii, jj = np.nonzero(tri_img >= 0)
    assert len(ii) > 100
    xy = np.stack([jj + 0.5, ii + 0.5], 1)
    obs = EyeObservation(xy=xy, rgb=rng.uniform(0, 1, (len(xy), 3)), shade=rng.uniform(0.7, 1.3, (len(xy), 3)),
                         iris_target=rng.normal(80, 10, 2), sigma_px=rng.uniform(0.5, 2), window_size=size)
    return obs, tri_img[ii, jj]


def test_joint_residual_jacobian_matches_finite_differences(eyes, rng):
    bundle, model, placed = eyes
    config = PhotoGazeConfig(sigma_vergence=rng.uniform(1, 4), sigma_disparity=rng.uniform(0.3, 2))
    for open_eyes in ((0, 1), (int(rng.integers(2)),)):
        pose, camera = _view(placed, rng, f=rng.uniform(600, 1200))
        held = rng.uniform(-25, 25, (2, 2))
        geoms, obss, tris, xs = [None, None], [None, None], [None, None], []
        for e in open_eyes:
            geoms[e] = eye_geometry(placed, e, model, pose, camera)
            xs.append(np.r_[rng.uniform(-25, 25, 2), rng.uniform(0.6, 1.2, 6)])
            obss[e], tris[e] = _random_observation(geoms[e], xs[-1], rng)
        x = np.concatenate(xs)
        fixation = fixation_angles(placed.centres, pose)
        r, j = joint_residuals(x, geoms, obss, tris, config, fixation, held)
        assert j.shape == (len(r), 8 * len(open_eyes))
        h = 1e-5
        res = lambda y: joint_residuals(y, geoms, obss, tris, config, fixation, held)[0]  # noqa: E731
        fd = np.stack([(res(x + h * np.eye(len(x))[k]) - res(x - h * np.eye(len(x))[k])) / (2 * h)
                       for k in range(len(x))], 1)
        assert np.abs(j[-2:]).max() > 0.2  # the prior's rows
        bad = (np.abs(fd - j) > 1e-5 * np.abs(j).max() + 1e-4 * np.abs(fd)).any(1)
        assert bad.sum() <= 3 * len(open_eyes), (bad.sum(), np.abs(fd - j).max())
        np.testing.assert_allclose(j[-2:], fd[-2:], atol=1e-8)


def _occluder(placed, hole=(1.3, 0.55), outer=3.0, depth=2.0, n=32):
    """A flat "face" with an elliptical eyelid opening in front of each eyeball (in front of its cornea
    too): ``(vertices, triangles)``."""
    verts, tris = [], []
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    for c in placed.centres:
        base = len(verts)
        for a, b in ((hole[0], hole[1]), (outer, outer)):
            verts += list(np.stack([c[0] + a * np.cos(t), c[1] + b * np.sin(t), np.full(n, c[2] + depth)], 1))
        for k in range(n):
            i0, i1, o0, o1 = base + k, base + (k + 1) % n, base + n + k, base + n + (k + 1) % n
            tris += [[i0, o0, o1], [i0, o1, i1]]
    return np.asarray(verts), np.asarray(tris, np.int32)


def _photo(placed, model, truth, pose, camera, face_v, face_t, size=(160, 120)):
    """Skin-coloured occluder with the eyeballs at ``truth [2, 2]`` seen through its openings."""
    from fv_runtime.raster import rasterize

    w, h = size
    image = np.full((h, w, 3), (200, 150, 130), np.uint8)
    face_depth = rasterize(model_to_screen(face_v, pose, camera), face_t, w, h, impl="numpy").depth
    vertices = placed.vertices(truth)
    for e in range(2):
        screen = model_to_screen(vertices[e], pose, camera)
        tri_uv = model.tri_uv if e == 0 else model.tri_uv[:, ::-1]
        rgba = render_texture(screen, model.triangles[e], w, h, model.texture, model.uv, tri_uv, impl="numpy")
        depth = rasterize(screen, model.triangles[e], w, h, impl="numpy").depth
        on = (rgba[..., 3] > 0) & (depth < face_depth)
        image[on] = np.round(rgba[on, :3] * 0.8).astype(np.uint8)
    return image


def test_a_known_gaze_is_recovered_where_the_iris_target_misleads(eyes, rng):
    bundle, model, placed = eyes
    pose, camera = _view(placed, rng)
    truth = np.array([[12.0, -8.0], [9.0, -6.0]])
    start = truth + [[7.0, 6.0], [-6.0, 5.0]]
    face_v, face_t = _occluder(placed)
    image = _photo(placed, model, truth, pose, camera, face_v, face_t)
    # the iris step's gaze and targets: the start, as if the iris model had been wrong by 6-7 degrees
    target = np.array([iris_residuals(start[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera,
                                      np.zeros(2))[0] for e in range(2)])
    corners = SimpleNamespace(crop_side=2.3 * 3.0 * camera[0] / 50.0)  # the eye corners ~3 cm apart
    gaze = GazeFit(angles=start, iris_target=target, iris_fitted=target, iris_radius=np.full(2, 8.0),
                   eyes=(corners, corners), placed=placed)
    refined = refine_gaze(bundle, image, gaze, face_v, face_t, pose, camera, None,
                          PhotoGazeConfig(w_iris=0.0, binocular=False), impl="numpy")
    np.testing.assert_allclose(refined.angles, truth, atol=1.0)
    assert np.abs(start - truth).max() > 5
    np.testing.assert_allclose(refined.iris_fitted, [
        iris_residuals(refined.angles[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera,
                       np.zeros(2))[0] for e in range(2)], atol=1e-9)
    # jointly with the binocular prior: a gaze fixating a point at the camera's distance is recovered
    # (the prior's own vergence), from starts that disagree by 13 degrees in yaw and 1 in pitch
    fixation = fixation_angles(placed.centres, pose)
    truth_b = fixation + [8.0, -6.0]
    image_b = _photo(placed, model, truth_b, pose, camera, face_v, face_t)
    start_b = truth_b + [[7.0, 6.0], [-6.0, 5.0]]
    target_b = np.array([iris_residuals(start_b[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera,
                                        np.zeros(2))[0] for e in range(2)])
    gaze_b = replace(gaze, angles=start_b, iris_target=target_b, iris_fitted=target_b)
    joint = refine_gaze(bundle, image_b, gaze_b, face_v, face_t, pose, camera, None, PhotoGazeConfig(w_iris=0.0),
                        impl="numpy")
    np.testing.assert_allclose(joint.angles, truth_b, atol=1.0)
    # a closed eye (the occluder without openings) keeps the iris step's angles
    shut_v, shut_t = _occluder(placed, hole=(0.01, 0.01))
    kept = refine_gaze(bundle, image, gaze, shut_v, shut_t, pose, camera, None, impl="numpy")
    np.testing.assert_array_equal(kept.angles, start)
    # a replayed track's fit has no eye points (GazeTracker.update): the eye's size from the iris radius
    replayed = refine_gaze(bundle, image, replace(gaze, eyes=None), face_v, face_t, pose, camera, None,
                           PhotoGazeConfig(w_iris=0.0, binocular=False), impl="numpy")
    assert np.abs(replayed.angles - truth).max() < np.abs(start - truth).max()


@pytest.mark.parametrize("bad", [{"iterations": 0}, {"w_photo": -1.0}, {"sigma_photo": 0.0}, {"window": float("nan")},
                                 {"erode": True}, {"shading": "yes"}, {"coarse_blur": [1.5]}, {"coarse_blur": (-1.0,)},
                                 {"binocular": 1}, {"sigma_vergence": 0.0}, {"sigma_disparity": -1.0}])
def test_settings_are_validated(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        PhotoGazeConfig(**bad)


def test_fit_config_gaze_photometric_is_validated():
    assert FitConfig(gaze_photometric=True).gaze_photometric is True
    with pytest.raises(ConfigError, match="gaze-photometric"):
        FitConfig(gaze_photometric="yes")


@pytest.fixture(scope="module")
def example_fits():
    """Base fits of the example photo with the default bundle, without and with the refinement."""
    from fv_runtime import Fitter, read_image

    image = read_image(EXAMPLE)
    out = {}
    for on in (False, True):
        fitter = Fitter(config=FitConfig.from_options(stages="base", landmark_iterations=20, photo_iterations=2,
                                                      gaze_photometric=on))
        (out[on],) = fitter.fit_image(image)
    return fitter, image, out


def test_the_fit_refines_the_gaze_when_asked(example_fits):
    _, _, fits = example_fits
    off, on = fits[False], fits[True]
    np.testing.assert_array_equal(on.params["pose"], off.params["pose"])  # the same fit up to the gaze
    assert "gaze_iris" in on.timings and "gaze_iris" not in off.timings
    moved = np.abs(on.gaze.angles - off.gaze.angles)
    assert moved.max() > 0.05 and moved.max() < 25, moved
    assert on.arkit["eyeLookUpLeft"] == pytest.approx(float(np.clip(on.gaze.angles[0, 1] / 30, 0, 1)), abs=1e-4)


def test_the_detail_row_shows_the_eyes(example_fits):
    """The preview's second row (base / detailed / refined / close-up) draws the eyeballs where they
    are nearer than each panel's mesh: with the eyes every panel changes, only inside the openings."""
    from fv_runtime.eye_outputs import eye_meshes
    from fv_runtime.fit_outputs import make_preview, unwrap_texture
    from fv_runtime.uv_maps import bundle_layout

    fitter, image, fits = example_fits
    r, m = fits[True], fitter.model
    layout = bundle_layout(fitter.bundle, 64)
    positions = layout.sample(r.vertices)  # the base mesh on the UV grid stands in for phases 2 and 3
    fit = SimpleNamespace(detailed_positions=positions, positions=positions, stages=(SimpleNamespace(name="fit_exp"),))
    r = replace(r, detail=fit)
    texture, visibility = unwrap_texture(r, image.rgb, m.triangles, m.uv, m.tri_uv, 128)
    args = (r, image.rgb, m.triangles, m.uv, m.tri_uv, texture)
    details = SimpleNamespace(layout=layout)
    eyes = eye_meshes(fitter.bundle, r)
    with_eyes = make_preview(*args, panel=128, visibility=visibility, details=details, eyes=eyes).astype(int)
    without = make_preview(*args, panel=128, visibility=visibility, details=details).astype(int)
    assert with_eyes.shape == (256, 512, 3)
    changed = np.abs(with_eyes - without).max(axis=2) > 0
    row = [changed[128:, k * 128:(k + 1) * 128].sum() for k in range(4)]
    assert min(row) > 20, row
    assert all(c < 0.05 * 128 * 128 for c in row), row  # the openings only, not the face


def test_fit_cli_turns_the_refinement_off():
    from fv_runtime.cli import build_parser, fit_options

    parser = build_parser()
    assert fit_options(parser.parse_args(["fit", "x.jpg"]))[0].gaze_photometric is True
    assert fit_options(parser.parse_args(["fit", "x.jpg", "--no-gaze-photometric"]))[0].gaze_photometric is False


def test_the_iris_models_contour_matches_the_face_landmarks(example_fits):
    """The 16 eye-contour points the gaze's anchoring uses stand for CONTOUR_LANDMARKS of the 468, in
    order: on the example photo each lies near its landmark, far nearer than the contour turned by 4."""
    from fv_runtime.iris import CONTOUR_LANDMARKS

    _, _, fits = example_fits
    r = fits[True]
    for e in range(2):
        contour = r.gaze.eyes[e].contour[:16, :2] + 0.5
        lms = r.landmarks_mediapipe[list(CONTOUR_LANDMARKS[e])]
        width = np.linalg.norm(lms[0] - lms[8])
        rms = lambda a, b: float(np.sqrt(((a - b) ** 2).sum(1).mean()))  # noqa: E731
        assert rms(contour, lms) < 0.2 * width
        assert rms(contour, lms) < 0.5 * rms(np.roll(contour, 4, axis=0), lms)
