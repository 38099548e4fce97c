"""The detail model's training data from the registered hybrid dataset (``fv-train detail-data
--source registration``): four tiny detailed scans (two identities, train and test, expressions 0
and 1) and one coarse capture, registered here, against the synthesis source of the same people."""

from __future__ import annotations

import json

import numpy as np
import pytest

from synthetic import find_ict_prior_dir

ICT = find_ict_prior_dir()
pytestmark = pytest.mark.skipif(ICT is None, reason="the ICT prior (../shared/data) is not available")

R = 64  # the maps and the registration's up-sampling: the same grid
SCANS = dict(grid_width=128, grid_height=160, texture_size=256, pore_resolution=512)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from fv_runtime.bundle import load_bundle
    from fv_training.detail.data import DetailDataConfig, build_detail_data
    from fv_training.detail.registration_data import RegistrationSourceConfig, build_registration_data
    from fv_training.models.ict_prior import load_face_prior
    from fv_training.registration import RegisterConfig, register_dataset
    from fv_training.synth.coarse_capture import CoarseConfig, synth_coarse
    from fv_training.synth.detailed_scan import DetailedConfig, make_detailed_scan
    from fv_training.synth.hybrid_dataset import DatasetWriter

    root = tmp_path_factory.mktemp("detail_reg")
    prior = load_face_prior(ICT)
    bundle = load_bundle(None)
    detailed = DetailedConfig(n_train=1, n_test=1, **SCANS)
    writer = DatasetWriter(root / "detailed", "detailed", detailed.to_dict())
    for index in (0, 1, 21, 22):  # id0000 (train) and id0001 (test), expressions 0 and 1
        writer.write(make_detailed_scan(prior, index, detailed))
    register_dataset(root / "detailed", root / "reg", RegisterConfig(uv_size=R), bundle)
    synth_coarse(root / "coarse", prior, CoarseConfig(n=1, impl="numpy"))
    register_dataset(root / "coarse", root / "reg_coarse", RegisterConfig(uv_size=0), bundle)
    common = dict(resolution=R, n_train=1, n_test=1, n_coarse=1, texture_size=SCANS["texture_size"],
                  pore_resolution=SCANS["pore_resolution"])
    source = RegistrationSourceConfig(registered=str(root / "reg"), registered_coarse=str(root / "reg_coarse"),
                                      expressions=2)
    data = build_registration_data(root / "data", bundle, DetailDataConfig(source="registration", **common), source)
    synth = build_detail_data(root / "synth", prior, bundle, DetailDataConfig(**{**common, "n_coarse": 0}))
    return {"root": root, "bundle": bundle, "data": data, "synth": synth, "source": source, "common": common}


def _load(folder, name):
    with np.load(folder / "identities" / f"{name}.npz") as z:
        return {k: z[k] for k in z.files}


def test_layout_shapes_masks_and_provenance(world):
    data, mask = world["data"], np.load(world["data"] / "mask.npy")
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["config"]["source"] == "registration" and manifest["registration"]["expressions"] == 2
    assert manifest["registration"]["model"]["sha256"] == world["bundle"].sha256
    assert mask.shape == (R, R) and mask.sum() == manifest["texels"]
    np.testing.assert_array_equal(mask, np.load(world["synth"] / "mask.npy"))  # the same layout as the synthesis's
    assert sorted(p.name for p in (data / "identities").iterdir()) == ["id0000.npz", "id0001.npz"]
    for name, split in (("id0000", "train"), ("id0001", "test")):
        z = _load(data, name)
        assert str(z["split"]) == split
        assert z["geometry"].shape == z["exp_offset"].shape == (2, 3, R, R) and z["geometry"].dtype == np.float16
        assert z["texture"].shape == z["base_texture"].shape == z["base_geometry"].shape == (3, R, R)
        assert z["observed"].shape == (2, R, R) and z["observed"].dtype == bool
        for key in ("geometry", "exp_offset", "texture", "base_texture", "base_geometry"):
            assert np.all(z[key][..., ~mask] == 0), key  # zero outside the UV mask
        # the scan covers the face, not the back of the head: the observed texels are part of the mask
        assert not z["observed"][:, ~mask].any() and 0.2 < z["observed"][0][mask].mean() < 0.95
        # expression 1 moves the face more than what the neutral's fit gives its expression (1 mm here)
        off = z["exp_offset"].astype(np.float64)[:, :, mask]
        assert np.abs(off[1]).mean() > 1.5 * np.abs(off[0]).mean()
        assert 0.05 < z["texture"][:, mask].astype(float).mean() < 0.95
    with np.load(data / "coarse.npz") as z:
        assert z["base_geometry"].shape == z["base_texture"].shape == (1, 3, R, R)
        assert np.abs(z["base_geometry"][0][:, mask].astype(float)).max() > 0.05  # a person, not the mean face


def test_the_target_is_the_registrations_upsampling(world):
    """At R = the registration's --uv-size the target is step 5's dense mesh (grid.displace)."""
    from fv_runtime.uv_maps import bundle_layout
    from fv_training.detail.registration_data import detailed_target, resample_displacement
    from fv_training.registration import Template
    from fv_training.synth.hybrid_dataset import open_dataset

    reg = open_dataset(world["root"] / "reg").load("id0000_exp00")
    grid = Template(world["bundle"].root).uv_grid(R)
    layout = bundle_layout(world["bundle"], R)
    target, has = detailed_target(layout, reg)
    dense = grid.displace(reg.vertices, reg.displacement)
    index = {tuple(t): i for i, t in enumerate(layout.texel.tolist())}
    rows = np.array([index[tuple(t)] for t in grid.texel.tolist()])
    d = 10 * np.linalg.norm(target[rows] - dense, axis=1)
    # equal but for the normals along the face area's border (the grid's mesh ends there, the layout's does not)
    assert np.median(d) < 1e-6 and np.percentile(d, 95) < 1e-3 and has.mean() > 0.3
    # the displacement map read back at its own texel centres, and between them the mean of its neighbours
    np.testing.assert_allclose(resample_displacement(reg.displacement, grid.uv()), grid.from_map(reg.displacement).astype(float),
                               atol=1e-9)
    m = np.array([[1.0, 3.0], [np.nan, 5.0]])
    assert resample_displacement(m, np.array([[0.5, 0.5]]))[0] == pytest.approx(3.0)  # NaN left out


def _aligned_surface_mm(points, surface, triangles, rounds=4):
    """Distance (mm) of ``points [k, 3]`` to the mesh (``surface [m, 3]``, ``triangles``) after the
    best rigid motion (ICP on closest points): the data's frame is the base fit's, not the truth's."""
    from fv_training.evaluation.face_metric import umeyama
    from fv_training.evaluation.surface_query import SurfaceQuery

    query = SurfaceQuery(triangles, len(surface))
    x = points
    for _ in range(rounds):
        _, tri, bary = query.query(x, surface)
        closest = np.einsum("kc,kcd->kd", bary, surface[triangles[tri]])
        _, r, t = umeyama(x, closest, with_scale=False)
        x = x @ r.T + t
    return 10 * query.query(x, surface)[0]


def _errors_mm(world, name):
    """Over the observed texels of the neutral: the registration-sourced target's distance to the
    synthesis's true detailed surface, its condition's (the base fit with its expression) to the
    target, and both textures."""
    from fv_runtime.uv_maps import bundle_layout

    layout = bundle_layout(world["bundle"], R)
    reg, syn = _load(world["data"], name), _load(world["synth"], name)
    mean = np.load(world["data"] / "mean_geometry.npy").astype(np.float64)
    texels = lambda a: layout.from_map(np.moveaxis(a.astype(np.float64) + mean, 0, -1))  # noqa: E731
    seen = layout.from_map(reg["observed"][0])
    truth, target = texels(syn["geometry"][0]), texels(reg["geometry"][0])
    condition = texels(reg["base_geometry"] + reg["exp_offset"][0])
    tex = lambda z: layout.from_map(np.moveaxis(z["texture"].astype(np.float64), 0, -1))[seen]  # noqa: E731
    return (_aligned_surface_mm(target[seen], truth, layout.triangles),
            _aligned_surface_mm(condition[seen], target, layout.triangles), tex(reg), tex(syn))


@pytest.mark.parametrize("name", ["id0000", "id0001"])
def test_close_to_the_synthesis_target_of_the_same_person(world, name):
    target, condition, tex, true_tex = _errors_mm(world, name)
    print(f"{name}: target to the truth {np.mean(target):.3f} mm (median {np.median(target):.3f}), condition to the "
          f"target {np.mean(condition):.3f} mm, texture {255 * np.abs(tex - true_tex).mean():.2f} / 255")
    # measured (2026-12-17): target 0.33-0.35 mm mean (the registration's surface error), condition 0.5-0.7 mm
    assert np.median(target) < 0.6 and np.mean(target) < 0.8
    assert np.mean(condition) > np.mean(target)  # the condition is the base fit, the target the scan
    assert np.abs(tex - true_tex).mean() < 8 / 255


def test_rerun_skips_and_other_settings_are_refused(world):
    from fv_training.detail.data import DetailDataConfig, DetailDataError
    from fv_training.detail.registration_data import build_registration_data

    data, config = world["data"], DetailDataConfig(source="registration", **world["common"])
    stamp = (data / "identities" / "id0000.npz").stat().st_mtime_ns
    build_registration_data(data, world["bundle"], config, world["source"])
    assert (data / "identities" / "id0000.npz").stat().st_mtime_ns == stamp
    from dataclasses import replace

    with pytest.raises(DetailDataError, match="other settings"):
        build_registration_data(data, world["bundle"], config, replace(world["source"], expressions=1))


def test_clear_errors(world, tmp_path):
    from fv_training.detail.data import DetailDataConfig, DetailDataError
    from fv_training.detail.registration_data import RegistrationSourceConfig, build_registration_data
    from fv_training.synth.hybrid_dataset import DatasetWriter, Registration, open_dataset

    config = DetailDataConfig(source="registration", **world["common"])

    def build(**source):
        build_registration_data(tmp_path / "out", world["bundle"], config, RegistrationSourceConfig(**source))

    with pytest.raises(DetailDataError, match="is not a registration output"):
        build(registered=str(world["root"] / "detailed"))  # the scans, not their registration
    with pytest.raises(DetailDataError, match="the coarse set; --registered takes those of the detailed"):
        build(registered=str(world["root"] / "reg_coarse"))
    with pytest.raises(DetailDataError, match="needs --registered"):
        build()
    info = open_dataset(world["root"] / "reg")
    reg = info.load("id0000_exp00")
    flat = DatasetWriter(tmp_path / "flat", "registered", {**info.config, "register": {**info.config["register"],
                                                                                          "uv_size": 0}})
    flat.write(Registration(**{**reg.__dict__, "displacement": np.zeros((0, 0), np.float16)}))
    with pytest.raises(DetailDataError, match="--uv-size 0.*rerun fv-train register"):
        build(registered=str(tmp_path / "flat"))
    other = DatasetWriter(tmp_path / "other", "registered", info.config)
    for e in (0, 1):
        r = info.load(f"id0000_exp0{e}")
        other.write(Registration(**{**r.__dict__, "vertices": r.vertices[:-5]}))
    with pytest.raises(DetailDataError, match="another topology"):
        build(registered=str(tmp_path / "other"), expressions=2)
    with pytest.raises(DetailDataError, match="give --scans"):
        build(registered=str(world["root"] / "reg"), scans=str(tmp_path / "nothing"))
    assert not (tmp_path / "out" / "identities").exists() or not any((tmp_path / "out" / "identities").iterdir())


def test_commands_train_on_registration_data(world, tmp_path, caplog):
    from fv_training.cli import main

    data = tmp_path / "data"
    args = ["detail-data", "-o", str(data), "--source", "registration", "--registered", str(world["root"] / "reg"),
            "--expressions", "2", "--resolution", "32", "--n-train", "1", "--n-test", "0", "--n-coarse", "0"]
    assert main(args) == 0
    assert sorted(p.name for p in (data / "identities").iterdir()) == ["id0000.npz"]
    run = tmp_path / "detail"
    assert main(["detail", str(data), "-o", str(run), "--config", "tiny", "--iterations", "2", "--batch", "2"]) == 0
    meta = json.loads((run / "config.json").read_text())
    assert meta["kind"] == "detail"
    from fv_export.detail_networks import load_generator

    _, info = load_generator(run / "generator.pt")  # the source reaches the generator's provenance
    assert info["meta"]["data"]["config"]["source"] == "registration"
    assert info["meta"]["data"]["registration"]["registered"] == str((world["root"] / "reg").resolve())
    assert main(["exp", str(data), "-o", str(tmp_path / "exp"), "--config", "tiny", "--iterations", "2"]) == 0
    assert main(["detail-data", "-o", str(tmp_path / "x"), "--registered", str(world["root"] / "reg")]) == 1
    assert "go(es) with --source registration" in caplog.text
