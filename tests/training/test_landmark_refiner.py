"""The landmark refiner: its training data, training, ONNX graph and use by the runtime."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fv_export.onnx_graphs import ExportError
from fv_export.refiner_graph import LandmarkRefiner, add_refiner_graph, load_refiner, save_refiner
from fv_runtime import FitConfig, Fitter
from fv_runtime.fit_config import ConfigError
from fv_runtime.bundle import default_bundle_path, load_bundle
from fv_runtime.contract import Names
from fv_runtime.detect import crop_to_image_points, image_to_crop_points, warp_crop
from fv_runtime.image_io import read_image
from fv_runtime.refine import refine_landmarks
from fv_training.refiner.landmark_refiner import RefinerTrainConfig, landmark_error, predict, train_refiner
from fv_training.refiner.refiner_data import RefinerDataConfig, build_refiner_data, load_refiner_data
from synthetic import find_ict_prior_dir

ICT = find_ict_prior_dir()
needs_ict = pytest.mark.skipif(ICT is None, reason="the ICT prior (../shared/data) is not available")
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "face.jpg"


@pytest.fixture(scope="module")
def refiner_data(tmp_path_factory):
    if ICT is None:
        pytest.skip("the ICT prior (../shared/data) is not available")
    out = tmp_path_factory.mktemp("refiner") / "data"
    cfg = RefinerDataConfig(identities=3, views=2, shard_identities=2, workers=1, seed=7)
    shards = build_refiner_data(out, ICT, None, cfg)
    return out, cfg, load_refiner_data(shards)


@pytest.fixture
def bundle_with_refiner(tmp_path):
    """A copy of the default bundle and a fresh (untrained) refiner added to it."""
    dst = tmp_path / "bundle"
    shutil.copytree(default_bundle_path(), dst)
    torch.manual_seed(0)
    net = LandmarkRefiner()
    for head in (net.mlp[-1], net.global_head, net.fine_mlp[-1]):  # non-zero output, so the check means something
        torch.nn.init.normal_(head.weight, 0.0, 0.01)
    add_refiner_graph(net, dst)
    return dst, net


def test_crop_points_round_trip():
    from fv_runtime.detect import roi_to_crop

    crop = roi_to_crop(np.array([300.0, 210.0]), 240.0, 0.3)
    pts = np.random.default_rng(0).uniform(100, 400, (468, 3))
    back = crop_to_image_points(image_to_crop_points(pts, crop), crop)
    assert np.abs(back - pts).max() < 1e-9


@needs_ict
def test_refiner_data_shards(refiner_data):
    out, cfg, data = refiner_data
    n = len(data["identity"])
    assert 4 <= n <= cfg.identities * cfg.views  # a view may have no detected face
    assert data["patch"].shape == (n, 192, 192, 3) and data["patch"].dtype == np.uint8
    assert data["detected"].shape == data["truth"].shape == (n, 468, 3)
    # MediaPipe's points are near the truth (a few % of the inter-ocular distance), inside the crop
    err = landmark_error(data["detected"], data["truth"])
    assert np.all(err > 0.5) and np.all(err < 12.0), err
    assert data["truth"][..., :2].min() > 0 and data["truth"][..., :2].max() < 192
    # resuming with other settings is refused; with the same, nothing is redone
    with pytest.raises(ValueError, match="views"):
        build_refiner_data(out, ICT, None, RefinerDataConfig(identities=3, views=3, shard_identities=2, seed=7))
    before = {p: p.stat().st_mtime_ns for p in out.glob("shard_*.npz")}
    build_refiner_data(out, ICT, None, cfg)
    assert {p: p.stat().st_mtime_ns for p in out.glob("shard_*.npz")} == before


@needs_ict
def test_training_fits_the_training_samples(refiner_data, tmp_path):
    _, _, data = refiner_data
    weight = np.ones(468, np.float32)
    cfg = RefinerTrainConfig(epochs=40, batch=4, lr=3e-3, val_fraction=0.34, seed=1)
    model, report = train_refiner(data, weight, cfg, log_every=0)
    assert len(report["epochs"]) == 40 and report["n_train"] + report["n_val"] == len(data["identity"])
    refined = predict(model, data["patch"], data["detected"])
    first = predict(model, data["patch"], data["detected"], stage=1)
    assert np.abs(refined - first).max() > 1e-3  # the second stage moves the points too
    assert np.isfinite(report["epochs"][-1]["val_first_stage_weighted"])
    before = landmark_error(data["detected"], data["truth"]).mean()
    after = landmark_error(refined, data["truth"]).mean()
    assert after < 0.8 * before, (before, after)  # it learns (mostly the training identities here)
    save_refiner(model, tmp_path / "r.pt", report)
    again, rep = load_refiner(tmp_path / "r.pt")
    assert rep["n_train"] == report["n_train"]
    assert np.abs(predict(again, data["patch"][:2], data["detected"][:2]) - refined[:2]).max() < 1e-4


def test_load_refiner_rejects_other_files(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ExportError, match="not a landmark refiner"):
        load_refiner(bad)
    with pytest.raises(ExportError, match="does not exist"):
        load_refiner(tmp_path / "missing.pt")


def test_refiner_graph_matches_torch_and_the_runtime_uses_it(bundle_with_refiner):
    root, net = bundle_with_refiner
    bundle = load_bundle(root)  # the manifest lists the graph with its sha256, and it loads
    assert Names.LANDMARK_REFINER in bundle.manifest.graphs
    assert json.loads((root / "manifest.json").read_text())["files"]["landmark_refiner.onnx"]
    image = read_image(EXAMPLE)
    plain, refining = Fitter(bundle, FitConfig(refine_landmarks=False)), Fitter(bundle)
    assert refining.refines_landmarks and not plain.refines_landmarks
    assert not Fitter(None).refines_landmarks or Names.LANDMARK_REFINER in load_bundle(None).manifest.graphs
    face, moved = plain.find_faces(image)[0], refining.find_faces(image)[0]
    # crop, graph and back-projection give what torch gives on the same crop
    want = predict(net, warp_crop(image.rgb, face.crop)[None],
                   image_to_crop_points(face.landmarks, face.crop)[None].astype(np.float32))[0]
    got = image_to_crop_points(moved.refined, moved.crop)
    np.testing.assert_array_equal(moved.landmarks, face.landmarks)  # MediaPipe's points are kept
    assert np.abs(got - want).max() < 1e-3
    shift = np.linalg.norm(moved.target[:, :2] - face.target[:, :2], axis=1).mean()
    assert shift > 0.05, shift
    with pytest.raises(ValueError, match="crop"):
        refine_landmarks(image.rgb, dataclasses.replace(face, crop=None), bundle.session(Names.LANDMARK_REFINER))


def test_fit_config_refine_flag():
    with pytest.raises(ConfigError, match="refine-landmarks"):
        FitConfig(refine_landmarks="yes")


@needs_ict
def test_train_and_export_commands(tmp_path):
    from fv_export.cli import main as export_main
    from fv_training.cli import main as train_main

    out, bundle = tmp_path / "refiner", tmp_path / "bundle"
    shutil.copytree(default_bundle_path(), bundle)
    assert train_main(["refiner", "-o", str(out), "--prior", str(ICT), "--identities", "2", "--views", "2",
                       "--shard-identities", "1", "--workers", "1", "--epochs", "1", "--batch", "2",
                       "--val-fraction", "0.5"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n_train"] > 0 and report["data"]["identities"] == 2 and len(report["epochs"]) == 1
    assert export_main(["refiner", str(out / "refiner.pt"), "--bundle", str(bundle)]) == 0
    m = load_bundle(bundle).manifest
    assert m.graphs[Names.LANDMARK_REFINER].role == "forward"
    assert m.provenance["landmark_refiner"]["n_train"] == report["n_train"]
    assert export_main(["refiner", str(tmp_path / "nothing.pt"), "--bundle", str(bundle)]) == 1
