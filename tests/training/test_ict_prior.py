"""Loading a prior in the ICT FaceKit Light layout (here a synthetic one of the same counts)."""

import json

import numpy as np
import pytest

from fv_training.models.ict_prior import PriorError, load_face_prior, polygons_to_triangles
from synthetic import write_synthetic_prior


@pytest.fixture(scope="module")
def prior_dir(tmp_path_factory):
    return write_synthetic_prior(tmp_path_factory.mktemp("prior"))


def test_face_area_is_kept_and_head_dropped(prior_dir):
    p = load_face_prior(prior_dir)
    assert p.neutral.shape == (9409, 3)
    assert p.triangles.shape == (2 * (9216 - 14) + 28, 3)
    assert p.triangles.max() == 9408
    assert p.tri_uv.max() == len(p.uv) - 1 and len(p.uv) == 9409
    assert p.id_deltas.shape == (8, 9409, 3) and p.exp_deltas.shape[1:] == (9409, 3)
    assert p.landmarks.shape == (68,)
    assert p.exp_names[0] == "PupilDilate_L"
    assert "Synthetic" in p.licence
    vuv = p.vertex_uv()
    assert vuv.shape == (9409, 2)
    np.testing.assert_allclose(vuv[p.triangles[:, 0]], p.uv[p.tri_uv[:, 0]])


def test_quads_are_split_into_two_triangles():
    np.testing.assert_array_equal(polygons_to_triangles([[0, 1, 2, 3], [4, 5, 6]]), [[0, 1, 2], [0, 2, 3], [4, 5, 6]])


def test_missing_files_and_bad_layout(prior_dir, tmp_path):
    with pytest.raises(PriorError, match="lacks neutral.obj"):
        load_face_prior(tmp_path)
    bad = write_synthetic_prior(tmp_path / "bad")
    (bad / "vertex_indices.json").write_text(json.dumps({"idx_to_landmark_verts": [1, 2, 3]}))
    with pytest.raises(PriorError, match="68 landmark vertices"):
        load_face_prior(bad)
    with pytest.raises(PriorError, match="too few polygons"):
        load_face_prior(prior_dir, n_polygons=10**6)
