"""fv-runtime track on a synthetic video of one face turning and changing expression, with frames
without the face: the pose followed, when the detector runs, the outputs and the errors."""

import csv
import dataclasses
import json
import logging

import cv2
import numpy as np
import pytest

from fv_runtime import multi_view
from fv_runtime.cli import main
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_outputs import LIVE_LINK_HEADER, timecode
from fv_runtime.video_io import VideoError, open_frames
from fv_training.synth.synthetic_video import make_video, write_video

N_FRAMES, SIZE, BLANK = 36, 288, (18, 19, 20)
FAST = ["--frame-iterations", "8", "--keyframe-window", "12"]


@pytest.fixture(scope="module")
def fitter():
    return Fitter(config=FitConfig(stages="base", landmark_iterations=30, photo_iterations=3))


@pytest.fixture(scope="module")
def video(fitter):
    return make_video(fitter.model, N_FRAMES, SIZE, seed=3, blank=BLANK, yaw_amplitude=30)


JOINT_CONFIGS = []  # the joint stages' configs of the tracked fixture's keyframe identity


@pytest.fixture(scope="module")
def tracked(video, tmp_path_factory):
    """The video as an mp4, tracked by the command line with the default smoothing."""
    root = tmp_path_factory.mktemp("track")
    write_video(video, root / "clip.mp4")
    real = multi_view.fit_same_person

    def recording(*args, **kwargs):
        JOINT_CONFIGS.append(kwargs.get("config"))
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(multi_view, "fit_same_person", recording)
        assert main(["track", str(root / "clip.mp4"), "-o", str(root / "out"), *FAST]) == 0
    records = [json.loads(line) for line in (root / "out" / "params.jsonl").read_text().splitlines()]
    return root / "out", records


def test_the_keyframe_identity_keeps_its_own_joint_steps_and_shape_prior(tracked):
    # the keyframes were fitted jointly, with the tracker's setting, not the --same-person default
    assert len(JOINT_CONFIGS) == 1
    config = JOINT_CONFIGS[0]
    assert (config.iterations, config.w_shape) == (60, 0.003)
    assert (multi_view.JointConfig().iterations, multi_view.JointConfig().w_shape) == (200, 0.001)
    assert dataclasses.replace(config, iterations=200, w_shape=0.001) == multi_view.JointConfig()


def test_the_fitted_yaw_follows_the_truth(video, tracked):
    _, records = tracked
    faces = [r for r in records if r["face"]]
    err = np.array([r["euler_deg"][1] - np.degrees(video.poses[r["frame"], 1]) for r in faces])
    assert len(faces) == N_FRAMES - len(BLANK)
    assert np.abs(err).mean() < 3.0 and np.abs(err).max() < 8.0, err.round(1)
    # the pitch too, and a real range of yaw was covered
    pitch = np.array([r["euler_deg"][0] - np.degrees(video.poses[r["frame"], 0]) for r in faces])
    assert np.abs(pitch).mean() < 4.0
    assert np.ptp([r["euler_deg"][1] for r in faces]) > 40


def test_the_detector_runs_on_the_first_frame_and_after_the_face_was_lost(tracked):
    _, records = tracked
    assert [r["frame"] for r in records] == list(range(N_FRAMES))
    how = {r["frame"]: r["landmarks"] for r in records}
    assert [k for k, v in how.items() if v == "detector"] == [0, BLANK[-1] + 1]
    assert [k for k, v in how.items() if v == "none"] == list(BLANK)
    for r in records:
        assert r["time"] == pytest.approx(r["frame"] / 30.0, abs=1e-6)
        assert r["face"] == (r["frame"] not in BLANK)
        if r["face"]:
            assert len(r["pose"]) == 6 and len(r["exp"]) == 64 and r["quality"]["presence"] > 0.5
            assert r["landmark_error_px"] < 5
        else:
            assert "pose" not in r


def test_arkit_csv_has_live_link_faces_layout(tracked):
    out, records = tracked
    with open(out / "arkit.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == LIVE_LINK_HEADER and len(rows[0]) == 63
    assert rows[0][:3] == ["Timecode", "BlendShapeCount", "EyeBlinkLeft"] and rows[0][54:57] == [
        "HeadYaw", "HeadPitch", "HeadRoll"]
    assert len(rows) == N_FRAMES + 1
    for r, row in zip(records, rows[1:]):
        assert row[0] == timecode(r["time"], 30.0) and row[1] == "61"
        if r["face"]:
            head = [float(v) for v in row[54:57]]
            assert head == pytest.approx([-r["pose"][1], r["pose"][0], -r["pose"][2]], abs=1e-5)
            if r["arkit"] is not None:
                weights = np.array(row[2:54], float)
                assert weights.min() >= 0 and weights.max() <= 1
        else:
            assert set(row[2:]) == {""}
    assert timecode(61.5, 30) == "00:01:01:15.000" and timecode(1 / 60, 30) == "00:00:00:00.500"


def test_overlay_has_every_frame_and_the_mesh_only_where_a_face_is(video, tracked):
    out, records = tracked
    frames = [rgb.astype(np.float32) for _, rgb in open_frames(out / "overlay.mp4")]
    assert len(frames) == N_FRAMES and frames[0].shape == (SIZE, SIZE, 3)
    # the mesh is drawn where the face is: the overlay moves away from the video there only
    diff = [np.abs(f - video.frames[k]).mean() for k, f in enumerate(frames)]
    assert min(diff[k] for k in range(N_FRAMES) if k not in BLANK) > 2 * max(diff[k] for k in BLANK)
    identity = out / "identity"
    assert {"mesh.obj", "mesh.glb", "params.json", "texture.png", "preview.png"} <= {p.name for p in identity.iterdir()}
    params = json.loads((identity / "params.json").read_text())
    assert not np.any(params["params"]["exp"]) and len(params["params"]["shape"]) == 100


def test_a_folder_of_frames_with_a_detection_schedule(fitter, video, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(24):  # frame2 before frame10: numbers in names are ordered as numbers
        cv2.imwrite(str(frames / f"frame{k}.png"), video.frames[k][..., ::-1])
    source = open_frames(frames, fps=25)
    assert source.fps == 25 and [p.name for p in source.files[:3]] == ["frame0.png", "frame1.png", "frame2.png"]
    config = TrackConfig(detect_every=7, frame_iterations=5, keyframe_window=8, keyframes=3, overlay=False)
    summary = Tracker(fitter, config).run(source, tmp_path / "out")
    records = [json.loads(line) for line in (tmp_path / "out" / "params.jsonl").read_text().splitlines()]
    detected = [r["frame"] for r in records if r["landmarks"] != "tracked"]
    assert detected == [0, 7, 14, 18, 19, 20, 21]  # every 7 frames, and every frame while lost
    assert summary.detector_runs == len(detected) and summary.frames == 24 and summary.faces == 21
    # the identity is fitted jointly on the 3 keyframes
    assert len(summary.keyframes) == 3 and not (tmp_path / "out" / "overlay.mp4").exists()
    assert records[1]["time"] == pytest.approx(1 / 25, abs=1e-6)


def test_bad_inputs_are_one_line_errors_and_leave_nothing(tmp_path, caplog):
    caplog.set_level(logging.ERROR, logger="fv_runtime")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    empty = tmp_path / "empty"
    empty.mkdir()
    grey = tmp_path / "grey.mp4"
    writer = cv2.VideoWriter(str(grey), cv2.VideoWriter_fourcc(*"mp4v"), 30, (128, 128))
    for _ in range(4):
        writer.write(np.full((128, 128, 3), 110, np.uint8))
    writer.release()
    cases = {tmp_path / "missing.mp4": "does not exist", text: "not a video", empty: "holds no frames",
             grey: "no face found in any frame"}
    for path, message in cases.items():
        caplog.clear()
        assert main(["track", str(path), "-o", str(tmp_path / "out")]) == 1
        (line,) = [r.getMessage() for r in caplog.records]
        assert message in line and "Traceback" not in line and line.startswith("fv-runtime track: error:")
        assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))
    assert main(["track", str(grey), "-o", str(tmp_path / "out"), "--fps", "-3"]) == 1
    assert "fps" in caplog.records[-1].getMessage()
    for extra, message in ((["--no-gaze"], "which --no-gaze turns off"), (["--gaze-refine-every", "5"], "does not apply")):
        assert main(["track", str(grey), "-o", str(tmp_path / "out"), "--gaze-photometric", *extra]) == 1
        assert message in caplog.records[-1].getMessage()  # an option that would be ignored is refused
    assert not (tmp_path / "out").exists()


def test_a_frame_that_fails_midway_leaves_no_output(fitter, video, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(4):
        cv2.imwrite(str(frames / f"{k:03d}.png"), video.frames[k][..., ::-1])
    cv2.imwrite(str(frames / "004.png"), video.frames[4][:200, :, ::-1])  # another size
    with pytest.raises(VideoError, match="004.png is 288 x 200"):
        Tracker(fitter, TrackConfig(keyframe_window=2, keyframes=1)).run(open_frames(frames), tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_overlay_writer_encodes_in_its_thread_every_frame_in_order_and_passes_on_an_error(tmp_path):
    from fv_runtime.video_io import OverlayWriter

    frames = [np.full((48, 64, 3), 20 * k, np.uint8) for k in range(10)]
    with OverlayWriter(tmp_path / "a.mp4", 10.0, (64, 48)) as writer:
        for f in frames:
            writer.write(f)
            f[:] = 255  # the caller's array may be reused at once
    cap = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    got = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        got.append(float(bgr.mean()))
    cap.release()
    assert len(got) == 10 and np.allclose(got, [20 * k for k in range(10)], atol=6)  # all of them (mp4v is lossy)
    assert np.all(np.diff(got) > 10)  # in order
    writer = OverlayWriter(tmp_path / "b.mp4", 10.0, (64, 48))

    writer._writer.release()

    class Full:
        def write(self, frame):
            raise OSError("disk full")

        def release(self):
            pass
    writer._writer = Full()
    writer.write(frames[0])
    with pytest.raises(OSError, match="disk full"):  # the encoder's error, from close (or the next write)
        writer.close()
    writer = OverlayWriter(tmp_path / "c.mp4", 10.0, (64, 48))
    writer._writer.release()
    writer._writer = Full()
    with pytest.raises(KeyboardInterrupt):  # an interrupt on its way is not replaced by the encoder's error
        with writer:
            writer.write(frames[0])
            raise KeyboardInterrupt
