"""The example video: small, readable by OpenCV, and tracked by ``fv-runtime track`` (its first
frames as a folder, the identity from one keyframe, no overlay: a few seconds)."""

import json
from pathlib import Path

import cv2
import numpy as np

from fv_runtime.cli import main
from fv_runtime.video_io import open_frames

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "track.mp4"
CLIP = 16


def test_the_example_video_is_small_and_readable():
    assert EXAMPLE.stat().st_size < 400 * 1024
    frames = [rgb for _, rgb in open_frames(EXAMPLE)]
    assert len(frames) == 90 and frames[0].shape == (288, 384, 3)
    assert open_frames(EXAMPLE).fps == 30


def test_track_follows_the_example_head(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for index, rgb in open_frames(EXAMPLE):
        if index >= CLIP:
            break
        assert cv2.imwrite(str(folder / f"{index:03d}.png"), rgb[..., ::-1])
    out = tmp_path / "out"
    args = ["track", str(folder), "-o", str(out), "--no-overlay", "--keyframes", "1", "--keyframe-window", "4"]
    assert main(args) == 0
    records = [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in records] == list(range(CLIP)) and all(r["face"] for r in records)
    yaw = np.array([r["euler_deg"][1] for r in records])
    # the example's head starts turned 40 degrees to one side and turns back
    assert yaw[0] < -28 and yaw[-1] - yaw[0] > 12, yaw.round(1)
    assert all(r["landmarks"] == "tracked" for r in records[1:])
    assert not (out / "overlay.mp4").exists() and (out / "identity" / "mesh.obj").exists()
