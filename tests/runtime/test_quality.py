"""Pose and quality warnings: the ``quality`` block of a fit, and the warning a turned face gets."""

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from fv_runtime.cli import main
from fv_runtime.model import FaceModel
from fv_runtime.quality import MIN_SHARPNESS, assess_quality, sharpness
from fv_training.models.landmark_embedding import render_view


def stand_in(yaw=0.0, pitch=0.0, width=200, presence=1.0):
    """A fit result with the given pose and MediaPipe landmarks spanning ``width`` pixels."""
    rng = np.random.default_rng(0)
    points = 100 + rng.uniform(0, width, (468, 2))
    points[0], points[1] = 100, 100 + width
    return SimpleNamespace(params={"pose": np.radians([pitch, yaw, 0, 0, 0, 0])}, landmarks_mediapipe=points,
                           presence=presence)


@pytest.fixture(scope="module")
def textured():
    """A sharp 512 x 512 photo: random texture."""
    rng = np.random.default_rng(1)
    return cv2.resize(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8), (512, 512), interpolation=cv2.INTER_NEAREST)


def test_each_limit_gives_its_warning(textured):
    assert assess_quality(stand_in(), textured)["warnings"] == []
    cases = {"yaw 78°": stand_in(yaw=78), "pitch -40°": stand_in(pitch=-40), "80 px wide": stand_in(width=80),
             "face presence is 0.20": stand_in(presence=0.2)}
    for text, result in cases.items():
        q = assess_quality(result, textured)
        assert len(q["warnings"]) == 1 and text in q["warnings"][0], (text, q)
    blurred = cv2.GaussianBlur(textured, (0, 0), 6)
    assert sharpness(blurred, (100, 100, 300, 300)) < MIN_SHARPNESS < sharpness(textured, (100, 100, 300, 300))
    assert "blurred" in assess_quality(stand_in(), blurred)["warnings"][0]


def test_a_turned_face_is_fitted_with_a_yaw_warning(tmp_path, caplog, capsys):
    m = FaceModel.load()
    face = m.evaluate()
    for yaw in (0, 70):
        img, *_ = render_view(face.vertices, face.colours, m.triangles, yaw, 0, size=384, focal=768)
        cv2.imwrite(str(tmp_path / f"yaw{yaw}.png"), img[..., ::-1])
    caplog.set_level(logging.WARNING, logger="fv_runtime")
    options = ["--landmark-iterations", "30", "--photo-iterations", "2", "--stages", "base", "--json"]
    assert main(["fit", str(tmp_path / "yaw0.png"), str(tmp_path / "yaw70.png"), "-o", str(tmp_path / "out"),
                 *options]) == 0
    summaries = {s["image"]: s for s in map(json.loads, capsys.readouterr().out.strip().splitlines())}
    frontal, turned = summaries["yaw0.png"]["quality"], summaries["yaw70.png"]["quality"]
    assert frontal["warnings"] == [] and abs(frontal["yaw_deg"]) < 5
    assert turned["yaw_deg"] > 50 and "landmark model is unreliable" in turned["warnings"][0]
    assert "yaw70.png: yaw" in caplog.text and "yaw0.png: yaw" not in caplog.text
    params = json.loads((tmp_path / "out" / "yaw70" / "params.json").read_text())
    assert params["quality"]["warnings"] == turned["warnings"]


def test_a_real_profile_photo_gets_the_yaw_warning_and_a_frontal_one_none():
    """The CC0 cameraman photo (in profile, greyscale) and the public-domain Grace Hopper portrait
    (frontal) of examples/photos, fitted with the default bundle's base model."""
    from fv_runtime import FitConfig, Fitter, read_image
    photos = Path(__file__).resolve().parents[2] / "examples" / "photos"
    fitter = Fitter(config=FitConfig.from_options(stages="base", landmark_iterations=40, photo_iterations=2))
    quality = {}
    for name in ("cameraman.png", "grace_hopper.jpg"):
        image = read_image(photos / name)
        (r,) = fitter.fit_image(image)
        quality[name] = assess_quality(r, image.rgb)
    profile, frontal = quality["cameraman.png"], quality["grace_hopper.jpg"]
    assert profile["yaw_deg"] > 45 and any("landmark model is unreliable" in w for w in profile["warnings"])
    assert frontal["warnings"] == [] and abs(frontal["yaw_deg"]) < 10
