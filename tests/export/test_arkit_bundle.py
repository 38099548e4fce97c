"""fv-export arkit (fv_export.arkit_bundle): ICT names onto ARKit's, the array and manifest part
it adds to a bundle, what it refuses, and what the loader refuses of it."""

import json

import numpy as np
import pytest

from fv_export.arkit_bundle import (
    ARKIT_WITHOUT_ICT, ICT_WITHOUT_ARKIT, add_arkit_mapping, arkit_name, arkit_shapes, project_shapes,
)
from fv_export.bundle_writer import write_base_bundle
from fv_export.cli import main
from fv_export.onnx_graphs import ExportError
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import CONTRACT_VERSION, MANIFEST_NAME, ArkitNames, BundleError
from synthetic import tiny_arkit_shapes, tiny_model


def test_ict_names_map_onto_arkit_names():
    assert arkit_name("browDown_L") == "browDownLeft" and arkit_name("eyeBlink_R") == "eyeBlinkRight"
    assert arkit_name("browInnerUp_L") == arkit_name("browInnerUp_R") == "browInnerUp"
    assert arkit_name("cheekPuff_R") == "cheekPuff" and arkit_name("jawOpen") == "jawOpen"
    assert all(arkit_name(n) is None for n in ICT_WITHOUT_ARKIT) and arkit_name("smile_L") is None
    assert ARKIT_WITHOUT_ICT == ("tongueOut",)


def test_real_prior_covers_every_arkit_name_but_tongue_out():
    from synthetic import find_ict_prior_dir

    prior = find_ict_prior_dir()
    if prior is None:
        pytest.skip("no ICT prior")
    names = [str(n) for n in np.load(prior / "ict_face_model.npz")["exp_names"]]
    mapped = {arkit_name(n) for n in names} - {None}
    assert sorted(set(ArkitNames.ALL) - mapped) == ["tongueOut"]
    assert sorted(n for n in names if arkit_name(n) is None) == sorted(ICT_WITHOUT_ARKIT)


def test_shapes_sum_the_halves_and_project_exactly(rng):
    deltas = rng.normal(size=(3, 5, 3))
    shapes, sources = arkit_shapes(["browInnerUp_L", "browInnerUp_R", "cheekRaiser_L"], deltas)
    assert sources == {"browInnerUp": ["browInnerUp_L", "browInnerUp_R"]}
    np.testing.assert_allclose(shapes[ArkitNames.ALL.index("browInnerUp")], deltas[0] + deltas[1])
    assert np.abs(np.delete(shapes, ArkitNames.ALL.index("browInnerUp"), 0)).max() == 0
    basis, std = rng.normal(size=(4, 15)), rng.uniform(0.5, 2, 4)  # not orthonormal
    c = rng.normal(size=(2, 4))
    np.testing.assert_allclose(project_shapes(((c * std) @ basis).reshape(2, 5, 3), basis, std), c, atol=1e-9)


def test_tiny_bundle_has_the_readout(tiny_bundle_dir):
    b = load_bundle(tiny_bundle_dir)
    m = b.manifest
    assert m.contract_version == CONTRACT_VERSION and m.dims["n_arkit"] == 52
    assert m.model["arkit"]["names"] == list(ArkitNames.ALL)
    assert b.array("arkit_shapes").shape == (52, 3 * m.dims["n_vertices"]) and b.array("arkit_shapes").dtype == np.float16
    prov = m.provenance["arkit"]
    assert prov["ict_sources"]["browInnerUp"] == ["browInnerUp_L", "browInnerUp_R"]
    assert set(prov["kept"].values()) == {1.0}  # the tiny shapes lie in the expression space
    # an app reads the blendshapes from the files alone: the manifest's names, the .npy rows
    text = json.loads((tiny_bundle_dir / MANIFEST_NAME).read_text())
    rows = np.load(tiny_bundle_dir / text["arrays"]["arkit_shapes"]["file"])
    _, deltas = tiny_arkit_shapes(tiny_model())
    np.testing.assert_allclose(rows[text["model"]["arkit"]["names"].index("jawOpen")].astype(np.float32),
                               deltas[0].reshape(-1), atol=2e-3 * np.abs(deltas[0]).max())


def test_adding_it_again_replaces_it_and_bad_inputs_leave_the_bundle(bundle_copy):
    before = (bundle_copy / MANIFEST_NAME).read_text()
    names, deltas = tiny_arkit_shapes(tiny_model())
    for bad, message in (((names, deltas[:, :10]), "do not fit"), ((names[:2], deltas), "do not fit"),
                         ((["smile", "frown"], deltas[:2]), "has an ARKit name"),
                         ((names, deltas, deltas[0] + 3.0), "another model")):
        with pytest.raises(ExportError, match=message):
            add_arkit_mapping(bundle_copy, *bad)
        assert (bundle_copy / MANIFEST_NAME).read_text() == before
    add_arkit_mapping(bundle_copy, names, deltas * 2)
    b = load_bundle(bundle_copy)
    assert sorted(p.name for p in (bundle_copy / "arrays").iterdir() if "arkit" in p.name) == ["arkit_shapes.npy"]
    np.testing.assert_allclose(b.array("arkit_shapes")[ArkitNames.ALL.index("jawOpen")].astype(np.float32),
                               2 * deltas[0].reshape(-1), atol=4e-3 * np.abs(deltas[0]).max())


def test_loader_refuses_a_damaged_readout(bundle_copy):
    path = bundle_copy / "arrays" / "arkit_shapes.npy"
    arr = np.load(path)
    np.save(path, arr[:, :-3])  # wrong shape (and sha256)
    with pytest.raises(BundleError, match="sha256 of arrays/arkit_shapes.npy"):
        load_bundle(bundle_copy)
    d = json.loads((bundle_copy / MANIFEST_NAME).read_text())
    from fv_runtime.bundle import sha256_file

    d["files"]["arrays/arkit_shapes.npy"] = sha256_file(path)
    (bundle_copy / MANIFEST_NAME).write_text(json.dumps(d))
    with pytest.raises(BundleError, match="arkit_shapes.npy holds float16"):
        load_bundle(bundle_copy)


def test_cli_adds_it_from_a_prior_folder(tmp_path, caplog):
    from synthetic import write_synthetic_prior

    prior = write_synthetic_prior(tmp_path / "prior")
    bundle = tmp_path / "bundle"
    write_base_bundle(tiny_model(), bundle)
    assert main(["arkit", "--bundle", str(bundle), "--prior", str(prior)]) == 1  # another face: refused
    assert "from the bundle's mean face" in caplog.text and "another model" in caplog.text
    assert main(["arkit", "--bundle", str(bundle), "--prior", str(tmp_path)]) == 1
    assert "no ict_face_model.npz" in caplog.text
    assert "arkit" not in load_bundle(bundle).manifest.model


def test_cli_adds_it_to_a_grid_bundle(tmp_path):
    """A bundle on the synthetic prior's 9,409-vertex grid gets the prior's ARKit-named shapes."""
    from synthetic import EXP_NAMES, write_synthetic_prior

    prior = write_synthetic_prior(tmp_path / "prior")
    z = np.load(prior / "ict_face_model.npz")
    n = 9409
    grid = tiny_model(n_vertices=n, dims=(3, len(EXP_NAMES), 2))
    basis, _ = np.linalg.qr(z["exp_deltas"][:, :n].reshape(len(EXP_NAMES), -1).T[:, 1:])
    grid = grid.__class__(**{**grid.__dict__, "mean_shape": z["neutral"][:n].astype(np.float32),
                             "exp_basis": basis.T.astype(np.float32), "exp_std": np.ones(basis.shape[1], np.float32)})
    write_base_bundle(grid, tmp_path / "bundle")
    assert main(["arkit", "--bundle", str(tmp_path / "bundle"), "--prior", str(prior)]) == 0
    prov = load_bundle(tmp_path / "bundle").manifest.provenance["arkit"]
    assert prov["kept"]["jawOpen"] == pytest.approx(1.0, abs=1e-3) and prov["arkit_without_ict"][0] == "eyeBlinkLeft"
