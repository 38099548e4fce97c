"""The base-model build and the whole chain fv-train base -> fv-export base -> fv-runtime."""

import json

import numpy as np
import pytest

from fv_export.base_model_file import BaseModelArrays
from fv_training.models.base_model import BaseBuildConfig, BuildConfigError, build_base_model
from fv_training.models.ict_prior import load_face_prior
from synthetic import write_synthetic_prior

SMALL = dict(n_identities=30, n_expressions=40, n_expression_identities=5, n_textures=12,
             n_shape=20, n_exp=10, n_tex=8, tex_resolution=32)


@pytest.fixture(scope="module")
def prior_dir(tmp_path_factory):
    return write_synthetic_prior(tmp_path_factory.mktemp("prior"))


@pytest.fixture(scope="module")
def model(prior_dir):
    return build_base_model(load_face_prior(prior_dir), BaseBuildConfig(**SMALL))


def test_dims_capped_at_the_rank_of_the_data(model):
    # 8 identity modes: 20 shape components asked for, 8 kept
    assert model.dims() == {"shape": 8, "exp": 10, "tex": 8}
    assert model.meta["bases"]["shape"] == {"kept": 8, "requested": 20, "samples": 30}
    assert model.meta["explained_variance"]["shape"][-1] == [8, pytest.approx(1.0)]
    assert 0 < model.meta["explained_variance"]["tex"][0][1] < 1


def test_bases_orthonormal_and_colours_in_range(model):
    for b in (model.shape_basis, model.exp_basis, model.tex_basis):
        np.testing.assert_allclose(b @ b.T, np.eye(len(b)), atol=1e-4)
    assert 0.05 < model.mean_tex.min() and model.mean_tex.max() < 0.95
    assert (model.shape_std > 0).all() and (np.diff(model.shape_std) <= 1e-6).all()


def test_expression_rank_exceeds_the_blendshape_count(model):
    # 5 non-zero blendshapes, but transfer to 5 identities makes the offsets identity-dependent
    assert len(model.exp_std) == 10


def test_same_seed_same_model_other_seed_other_model(prior_dir, model):
    prior = load_face_prior(prior_dir)
    again = build_base_model(prior, BaseBuildConfig(**SMALL))
    np.testing.assert_array_equal(again.tex_basis, model.tex_basis)
    np.testing.assert_array_equal(again.exp_basis, model.exp_basis)
    other = build_base_model(prior, BaseBuildConfig(**{**SMALL, "seed": 1}))
    assert not np.allclose(other.mean_tex, model.mean_tex)


def test_config_validation():
    with pytest.raises(BuildConfigError, match="n_tex must be at least 1"):
        BaseBuildConfig(n_tex=0)
    with pytest.raises(BuildConfigError, match="cannot exceed"):
        BaseBuildConfig(n_identities=10, n_expression_identities=20)
    assert BaseBuildConfig.from_options(seed=None, n_tex=5).n_tex == 5


def test_train_export_runtime_chain(prior_dir, tmp_path, capsys):
    from fv_export.cli import main as export_main
    from fv_runtime.cli import main as runtime_main
    from fv_training.cli import main as train_main

    opts = [f"--{k.replace('_', '-')}={v}" for k, v in SMALL.items()]
    assert train_main(["base", "--prior", str(prior_dir), "-o", str(tmp_path / "m.npz"), *opts]) == 0
    assert BaseModelArrays.load(tmp_path / "m.npz").dims() == {"shape": 8, "exp": 10, "tex": 8}
    assert export_main(["base", str(tmp_path / "m.npz"), "-o", str(tmp_path / "bundle")]) == 0
    capsys.readouterr()
    assert runtime_main(["info", "--bundle", str(tmp_path / "bundle"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["dims"]["n_vertices"] == 9409
    assert info["provenance"]["build_config"]["seed"] == 0
    assert info["licences"] == ["LICENSE.ict-facekit.txt"]
    assert train_main(["base", "--prior", str(tmp_path / "none"), "-o", str(tmp_path / "x.npz")]) == 1
    assert export_main(["base", str(tmp_path / "none.npz"), "-o", str(tmp_path / "b2")]) == 1
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "b2").exists()
