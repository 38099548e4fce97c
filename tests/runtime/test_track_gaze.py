"""The gaze in ``fv-runtime track`` (fv_runtime.track_gaze): params.jsonl carries it, arkit.csv's
eye angles and the eyeLook weights come from it, ``--no-gaze`` leaves them as before; the
per-frame gaze tracker (a known gaze recovered, the filter, a closed eye held or sent to rest),
the eyelid opening, and the overlay's eyeballs."""

import csv
import dataclasses
import json
import logging
import shutil

import numpy as np
import pytest

from fv_runtime.camera import model_to_screen
from fv_runtime.cli import main
from fv_runtime.config import ConfigError
from fv_runtime.eyes import eye_model_of
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.gaze import PIXEL_SIGMA_IRIS, eye_look_weights, fit_eye
from fv_runtime.gaze_calibration import CalibrationConfig
from fv_runtime.iris import EyeLandmarks
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_gaze import LID_PAIRS, GazeTracker, eye_openness
from fv_runtime.track_outputs import LIVE_LINK_HEADER, eye_angles_rad, eye_vertex_colours, overlay_frame
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

N_FRAMES, W, H = 8, 400, 300
FAST = ["--frame-iterations", "5", "--keyframes", "1", "--keyframe-window", "2", "--no-overlay"]
EYE_COLUMNS = ("LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")


@pytest.fixture(scope="module")
def fitter():
    return Fitter(config=FitConfig(stages="base"))


@pytest.fixture(scope="module")
def tracks(fitter, tmp_path_factory):
    """A talking head with eyes and a moving gaze, tracked with and without ``--no-gaze``:
    ``{name: (records, csv rows as dicts)}``."""
    assert eye_model_of(fitter.bundle) is not None  # the default bundle has eyes and the iris model
    root = tmp_path_factory.mktemp("track_gaze")
    video = make_talking_video(fitter.model, N_FRAMES, W, H, seed=44, still_from=1.0, eyes=True, noise=2.0)
    write_video(video, root / "clip.mp4")
    out = {}
    for name, extra in (("gaze", []), ("no_gaze", ["--no-gaze"]), ("photometric", ["--gaze-photometric"]),
                        ("iris_only", ["--gaze-refine-every", "0"])):
        assert main(["-q", "track", str(root / "clip.mp4"), "-o", str(root / name), *FAST, *extra]) == 0
        records = [json.loads(line) for line in (root / name / "params.jsonl").read_text().splitlines()]
        with open(root / name / "arkit.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert tuple(rows[0]) == LIVE_LINK_HEADER
        out[name] = records, rows
    return out


def test_params_jsonl_carries_the_gaze_and_arkit_csv_its_angles(tracks):
    records, rows = tracks["gaze"]
    assert len(records) == N_FRAMES and all(r["face"] for r in records)
    moved = []
    for r, row in zip(records, rows):
        g = r["gaze"]
        for name in ("left", "right"):
            assert set(g[name]) == {"yaw", "pitch", "iris_px", "error_px", "open", "openness", "iris_radius_px",
                                    "refined"}
            assert g[name]["open"] == (g[name]["openness"] >= TrackConfig().blink_openness)
            assert abs(g[name]["yaw"]) <= 50 and abs(g[name]["pitch"]) <= 50
        cells = [float(row[c]) for c in EYE_COLUMNS]
        np.testing.assert_allclose(cells, eye_angles_rad(g), atol=2e-6)
        # Live Link Face's LeftEye* cells are the subject's right eye's, yaw < 0 towards its left
        np.testing.assert_allclose(cells[0], -np.radians(g["right"]["yaw"]), atol=2e-6)
        np.testing.assert_allclose(cells[1], -np.radians(g["right"]["pitch"]), atol=2e-6)
        np.testing.assert_allclose(cells[3], -np.radians(g["left"]["yaw"]), atol=2e-6)
        assert cells[2] == cells[5] == 0.0
        moved.append(cells)
        # the eyeLook weights are the gaze's, in params.jsonl and arkit.csv alike
        angles = np.array([[g[n]["yaw"], g[n]["pitch"]] for n in ("left", "right")])
        for k, v in eye_look_weights(angles).items():
            assert r["arkit"][k] == pytest.approx(v, abs=1e-3)
            # both rounded to 4 decimals, v from the 3-decimal angles: they may straddle a rounding step
            assert float(row[k[0].upper() + k[1:]]) == pytest.approx(v, abs=1.5e-4)
    assert np.abs(np.array(moved)).max() > 0  # the eye cells are filled, not left at 0


def test_the_default_refines_on_its_schedule_and_the_options_every_frame_or_none(tracks):
    every = TrackConfig().gaze_refine_every
    assert every > N_FRAMES  # so the default refines the first frame only here
    for name, refined_on in (("gaze", {0}), ("photometric", set(range(N_FRAMES))), ("iris_only", set())):
        records, _ = tracks[name]
        for i, r in enumerate(records):
            for eye in r["gaze"].values():
                if i in refined_on and eye["open"]:
                    assert len(eye["refined"]) == 2, (name, i)
                else:
                    assert eye["refined"] is None, (name, i)
    first = tracks["gaze"][0][0]["gaze"]
    assert all(e["open"] for e in first.values())
    # the refined frame takes the refinement's angles (the filter passes a first frame as it is)
    for n, e in first.items():
        np.testing.assert_allclose([e["yaw"], e["pitch"]], e["refined"], atol=2e-3)
        assert abs(e["yaw"] - tracks["iris_only"][0][0]["gaze"][n]["yaw"]) > 1e-3


def test_gaze_photometric_refines_the_same_frames_gaze(tracks):
    records, rows = tracks["photometric"]
    iris_only, _ = tracks["iris_only"]
    moved = 0.0
    for r, row, q in zip(records, rows, iris_only):
        np.testing.assert_allclose(r["pose"], q["pose"], atol=1e-6)  # the same fit, another gaze
        np.testing.assert_allclose([float(row[c]) for c in EYE_COLUMNS], eye_angles_rad(r["gaze"]), atol=2e-6)
        for n in ("left", "right"):
            assert r["gaze"][n]["iris_px"] == q["gaze"][n]["iris_px"]
            moved = max(moved, abs(r["gaze"][n]["yaw"] - q["gaze"][n]["yaw"]), abs(r["gaze"][n]["pitch"] - q["gaze"][n]["pitch"]))
    assert moved > 0.1


def test_no_gaze_leaves_the_outputs_as_before(tracks):
    records, rows = tracks["no_gaze"]
    with_gaze, _ = tracks["gaze"]
    assert all("gaze" not in r for r in records)
    assert all(row[c] == "0" for row in rows for c in EYE_COLUMNS)
    # the expression readout's eyeLook weights, not the gaze's
    look = [k for k in records[0]["arkit"] if k.startswith("eyeLook")]
    assert len(look) == 8
    assert any(abs(a["arkit"][k] - b["arkit"][k]) > 1e-3 for a, b in zip(records, with_gaze) for k in look)
    # everything else is the same fit
    for a, b in zip(records, with_gaze):
        np.testing.assert_allclose(a["pose"], b["pose"], atol=1e-6)
        np.testing.assert_allclose(a["exp"], b["exp"], atol=1e-5)


def _eye(target_xy: np.ndarray, openness: float, radius: float = 6.0) -> EyeLandmarks:
    """An iris model's output: the iris centre at ``target_xy`` (OpenCV indices) and an eye
    contour 30 px wide whose lid pairs are ``openness * 30`` apart."""
    iris = np.zeros((5, 3), np.float32)
    iris[0, :2] = target_xy
    iris[1:, :2] = target_xy + radius * np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    contour = np.zeros((71, 3), np.float32)
    contour[0, :2], contour[8, :2] = target_xy - [15, 0], target_xy + [15, 0]
    for up, low in LID_PAIRS:
        contour[up, :2] = target_xy + [up - 12, -15 * openness]
        contour[low, :2] = target_xy + [low - 4, 15 * openness]
    return EyeLandmarks(iris=iris, contour=contour, crop_side=60.0)


def test_eye_openness_is_the_lid_gap_over_the_width():
    assert eye_openness(_eye(np.array([50.0, 40.0]), 0.3)) == pytest.approx(0.3, abs=0.02)
    assert eye_openness(_eye(np.array([50.0, 40.0]), 0.02)) == pytest.approx(0.02, abs=0.01)


def test_gaze_tracker_fits_filters_and_holds_or_rests_a_closed_eye(fitter, rng):
    neutral = fitter.model.evaluate(fitter.model.random_coefficients(rng, 0.5)["shape"]).vertices
    pose = np.r_[np.radians(rng.uniform(-15, 15, 3)), 0.0, 0.0, -60.0]
    camera = np.array([800.0, 320.0, 240.0])
    tracker = GazeTracker(fitter.bundle, neutral, min_cutoff=1.0, beta=0.0, blink="hold", smooth=True)
    placed = tracker.placed

    def eyes_at(gaze, openness=0.3):
        iris = model_to_screen(placed.iris_points(gaze), pose, camera)[:, :2] - 0.5  # continuous px -> indices
        return tuple(_eye(iris[e], openness) for e in range(2))

    truth = rng.uniform(-20, 20, (2, 2))
    first, openness = tracker(eyes_at(truth), pose, camera, 0.0)
    np.testing.assert_allclose(openness, 0.3, atol=0.02)
    target = model_to_screen(placed.iris_points(truth), pose, camera)[:, :2]
    for e in range(2):  # the first frame passes the filter unchanged: fit_eye's own answer
        raw = fit_eye(placed.centres[e], placed.scales[e], placed.iris[e], pose, camera, target[e],
                      PIXEL_SIGMA_IRIS * 6.0)
        np.testing.assert_allclose(first.angles[e], raw, atol=1e-6)
        assert np.abs(raw - truth[e]).max() < 1.0  # close to the truth (the weak prior pulls a little)
    # the filter: a jump is followed only part of the way in one frame
    second, _ = tracker(eyes_at(np.zeros((2, 2))), pose, camera, 1 / 30)
    assert np.all(np.abs(second.angles) < np.abs(first.angles) + 1e-9) and np.abs(second.angles).max() > 0.5
    # a closed eye keeps the previous angles
    held, openness = tracker(eyes_at(rng.uniform(-20, 20, (2, 2)), openness=0.02), pose, camera, 2 / 30)
    assert (openness < tracker.blink_openness).all() and tracker.closed_frames.tolist() == [1, 1]
    np.testing.assert_array_equal(held.angles, second.angles)
    # a refinement replaces the open eyes' iris-step angles before the filter, never a closed eye's
    seen = []

    def refine(iris_step):
        seen.append(iris_step.angles.copy())
        return dataclasses.replace(iris_step, angles=iris_step.angles + 3.0)

    plain = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False)
    refined = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False)
    a, _ = plain(eyes_at(truth), pose, camera, 0.0)
    b, _ = refined(eyes_at(truth), pose, camera, 0.0, refine)
    np.testing.assert_allclose(seen[0], a.angles, atol=1e-9)
    np.testing.assert_allclose(b.angles, a.angles + 3.0, atol=1e-9)
    c, _ = refined(eyes_at(truth, openness=0.02), pose, camera, 1 / 30, refine)
    assert len(seen) == 1  # both eyes closed: no refinement
    np.testing.assert_allclose(c.angles, b.angles)
    rest = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, blink="rest")
    rest(eyes_at(truth), pose, camera, 0.0)
    closed, _ = rest(eyes_at(truth, openness=0.02), pose, camera, 1 / 30)
    np.testing.assert_array_equal(closed.angles, 0.0)
    reopened, _ = rest(eyes_at(truth), pose, camera, 2 / 30)  # the filter starts afresh
    np.testing.assert_allclose(reopened.angles, first.angles, atol=1e-6)


def test_a_scheduled_refinement_runs_on_its_frames_and_calibrates_the_others(fitter, rng):
    """Refined every 3rd frame with an open eye; the refinement (here: a known gain and offset of
    the iris step) is learnt, so the frames between come out near it too."""
    neutral = fitter.model.evaluate(None).vertices
    pose = np.r_[np.radians(rng.uniform(-10, 10, 3)), 0.0, 0.0, -60.0]
    camera = np.array([800.0, 320.0, 240.0])
    plain = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False)
    tracker = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False, refine_every=3,
                          calibration=CalibrationConfig(sigma_gain=5.0, sigma_offset_deg=20.0))  # a weak prior
    gain, offset = np.array([[2.5, 1.5], [2.2, 1.8]]), np.array([[1.0, -4.0], [-1.0, -3.0]])
    calls, between, steps, wanteds = [], [], [], []
    for i in range(40):
        closed = i in (7, 8)  # a blink: neither refined nor counted by the schedule
        gaze = np.full((2, 2), 9.0) if i == 38 else rng.uniform(-10, 10, (2, 2))
        iris = model_to_screen(tracker.placed.iris_points(gaze), pose, camera)[:, :2] - 0.5
        eyes = tuple(_eye(iris[e], 0.02 if closed else 0.3) for e in range(2))
        step = plain(eyes, pose, camera, i / 30)[0].angles
        wanted = gain * step + offset
        steps.append(step)
        wanteds.append(wanted)

        def refine(start, wanted=wanted, i=i):
            calls.append((i, start.angles.copy()))
            return dataclasses.replace(start, angles=wanted)

        fit, _ = tracker(eyes, pose, camera, i / 30, refine)
        if closed:
            assert not tracker.refined_now.any()
        elif calls and calls[-1][0] == i:
            assert tracker.refined_now.all()
            np.testing.assert_allclose(fit.angles, wanted)  # a refined frame takes the refinement's angles
        elif i > 20:
            between.append(np.abs(fit.angles - wanted).max())
    assert [i for i, _ in calls] == [0, 3, 6, 11, 14, 17, 20, 23, 26, 29, 32, 35, 38]
    assert tracker.refined_frames == 13 and tracker.calibration.pairs.tolist() == [13, 13]
    # the first refinement starts from the iris step as it is, the later ones from the calibrated step
    np.testing.assert_allclose(calls[0][1], steps[0], atol=1e-9)
    assert np.abs(calls[-1][1] - wanteds[38]).max() < 1.5 < np.abs(steps[38] - wanteds[38]).max()
    assert max(between) < 1.0, between  # the calibration learnt the gain and offset
    uncalibrated = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False, refine_every=3)
    fit, _ = uncalibrated(eyes, pose, camera, 0.0)
    np.testing.assert_allclose(fit.angles, step)  # no refine given: the iris step as it is
    # keep_refined=False: a refined frame comes out like the others, its iris step calibrated
    through = GazeTracker(fitter.bundle, neutral, 1.0, 0.0, smooth=False, calibration=CalibrationConfig(),
                          keep_refined=False)
    fit, _ = through(eyes, pose, camera, 0.0, refine)
    assert through.refined_now.all()
    np.testing.assert_allclose(fit.angles, through.calibration.apply(step), atol=1e-9)
    assert np.abs(fit.angles - wanted).max() > 0.1  # one pair against the prior: not the refined angles


def test_the_overlay_draws_the_eyeballs_in_their_texture(fitter, rng):
    model = eye_model_of(fitter.bundle)
    neutral = fitter.model.evaluate(None).vertices
    placed = model.place(neutral)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -50.0])
    camera = np.array([900.0, 200.0, 150.0])
    rgb = np.full((300, 400, 3), 40, np.uint8)
    colours = eye_vertex_colours(model)
    assert colours.shape == (model.vertices.shape[1], 3) and colours.min() >= 0 and colours.max() <= 1
    eyes = (placed.vertices(np.zeros((2, 2))), model.triangles, colours)
    with_eyes = overlay_frame(rgb, neutral, pose, camera, fitter.model.triangles, fitter.config.impl, eyes=eyes)
    without = overlay_frame(rgb, neutral, pose, camera, fitter.model.triangles, fitter.config.impl)
    changed = np.abs(with_eyes.astype(int) - without).sum(2) > 0
    pupils = model_to_screen(placed.iris_points(), pose, camera)[:, :2]
    for x, y in pupils:  # where the eyes are, and darker there (the pupil and iris) than the grey face
        xi, yi = int(x), int(y)
        assert changed[yi - 2:yi + 3, xi - 2:xi + 3].all()
        assert with_eyes[yi, xi].mean() < without[yi, xi].mean()
    assert changed.mean() < 0.05  # only the eyes changed


def test_gaze_settings_are_validated():
    assert TrackConfig().gaze and TrackConfig(gaze=False).blink == "hold"
    for bad in ({"blink": "close"}, {"gaze_min_cutoff": 0}, {"gaze_beta": -1}, {"gaze": "yes"},
                {"blink_openness": float("nan")}, {"gaze_refine_every": -1}, {"gaze_refine_every": 2.5}):
        with pytest.raises(ConfigError):
            TrackConfig(**bad)


def test_a_bundle_without_the_iris_model_tracks_without_gaze_and_says_so_once(fitter, tmp_path, caplog):
    """The default bundle less its iris model (the manifest rewritten without the graph, as
    ``fv-export detail --remove`` does for the detail model)."""
    from fv_runtime import default_bundle_path
    from fv_runtime.bundle import load_bundle
    from fv_runtime.contract import MANIFEST_NAME, Manifest, Names
    from fv_runtime.track import Tracker
    from fv_runtime.video_io import open_frames

    root = tmp_path / "bundle"
    shutil.copytree(default_bundle_path(), root)
    m = load_bundle(root).manifest
    gone = m.graphs[Names.IRIS_LANDMARKS].file
    (root / MANIFEST_NAME).write_text(Manifest(
        m.contract_version, m.model, m.dims, m.arrays, {n: g for n, g in m.graphs.items() if n != Names.IRIS_LANDMARKS},
        {f: h for f, h in m.files.items() if f != gone}, m.licences, m.provenance).to_json())
    (root / gone).unlink()
    no_iris = Fitter(root, FitConfig(stages="base"))
    assert eye_model_of(no_iris.bundle) is not None  # eyes, but no iris model
    video = make_talking_video(no_iris.model, 4, W, H, seed=45, still_from=1.0, eyes=True, noise=2.0)
    write_video(video, tmp_path / "clip.mp4")
    with caplog.at_level(logging.WARNING, logger="fv_runtime.track"):
        Tracker(no_iris, TrackConfig(frame_iterations=3, keyframes=1, keyframe_window=1, overlay=False)).run(
            open_frames(tmp_path / "clip.mp4"), tmp_path / "out")
    said = [r for r in caplog.records if "no iris model" in r.getMessage()]
    assert len(said) == 1
    records = [json.loads(line) for line in (tmp_path / "out" / "params.jsonl").read_text().splitlines()]
    assert len(records) == 4 and all(r["face"] and "gaze" not in r for r in records)
    with open(tmp_path / "out" / "arkit.csv", newline="") as f:
        assert all(row[c] == "0" for row in csv.DictReader(f) for c in EYE_COLUMNS)


#: Live Link Face recordings (iPhone, public LiveLinkFace CSV files): each row's eyeLook weights
#: and eye angles, ``(EyeLookInLeft, EyeLookOutLeft, EyeLookInRight, EyeLookOutRight,
#: EyeLookDownRight, EyeLookUpRight, LeftEyeYaw, LeftEyePitch, RightEyeYaw)``: both eyes turned
#: towards the subject's right (converging, the first), towards its left and up (the second)
LIVE_LINK_ROWS = ((0.0557, 0.0, 0.0519, 0.0, 0.2803, 0.0, -0.0313, 0.1713, 0.0335),
                  (0.0, 0.4657, 0.5624, 0.0, 0.0, 0.3529, -0.3393, -0.1634, -0.2809))


@pytest.mark.parametrize("recorded", LIVE_LINK_ROWS)
def test_eye_cells_relate_to_the_eye_look_weights_as_in_live_link_face_recordings(recorded):
    """The gaze that gives a recorded row's eyeLook weights (fv's 1.0 at EYE_LOOK_FULL_DEG) is
    written with that row's eye-angle signs, each eye in the app's column, in radians (the
    recordings put about 0.029 weight per degree of eye rotation, fv 1/30)."""
    from fv_runtime.gaze import EYE_LOOK_FULL_DEG

    in_l, out_l, in_r, out_r, down_r, up_r, left_yaw, left_pitch, right_yaw = recorded
    full = EYE_LOOK_FULL_DEG
    # fv's yaw > 0 towards the subject's left: the left eye looks out, the right eye in
    yaw_left, yaw_right = (out_l - in_l) * full, (in_r - out_r) * full
    pitch = (up_r - down_r) * full
    gaze = {"left": {"yaw": yaw_left, "pitch": pitch}, "right": {"yaw": yaw_right, "pitch": pitch}}
    angles = np.array([[yaw_left, pitch], [yaw_right, pitch]])
    weights = eye_look_weights(angles)
    assert weights["eyeLookInRight"] == pytest.approx(in_r, abs=1e-3)
    assert weights["eyeLookOutLeft"] == pytest.approx(out_l, abs=1e-3)
    cells = eye_angles_rad(gaze)
    assert np.sign(cells[0]) == np.sign(left_yaw) and np.sign(cells[3]) == np.sign(right_yaw)
    assert np.sign(cells[1]) == np.sign(left_pitch)
    # the app's LeftEyeYaw goes with the *Right weights: in proportion to them, not to the *Left
    ratio = abs(left_yaw) / max(in_r, out_r)
    assert abs(right_yaw) / max(in_l, out_l) == pytest.approx(ratio, rel=0.15)
    assert abs(cells[0]) / max(in_r, out_r) == pytest.approx(np.radians(full), rel=1e-3)
    assert np.degrees(ratio) == pytest.approx(full, rel=0.25)  # radians, not degrees / 180
