"""OBJ writing and reading."""

import numpy as np
import pytest

from fv_runtime.meshio import obj_text, read_obj, write_obj


def test_round_trip_with_uv_and_colours(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 3)).astype(np.float32)
    tris = np.array([[0, 1, 2], [2, 3, 4]])
    uv = rng.uniform(size=(6, 2))
    tri_uv = np.array([[0, 1, 2], [3, 4, 5]])
    col = np.array([[1.5, 0.5, -0.2]] * 5)
    write_obj(tmp_path / "m.obj", v, tris, uv=uv, tri_uv=tri_uv, colours=col, header="hello\nworld")
    text = (tmp_path / "m.obj").read_text()
    assert text.startswith("# hello\n# world\n")
    back = read_obj(tmp_path / "m.obj")
    np.testing.assert_allclose(back["vertices"], v, atol=1e-6)
    np.testing.assert_allclose(back["colours"], [[1.0, 0.5, 0.0]] * 5)  # clipped to [0, 1]
    np.testing.assert_allclose(back["uv"], uv, atol=1e-6)
    np.testing.assert_array_equal(back["triangles"], tris)
    np.testing.assert_array_equal(back["tri_uv"], tri_uv)
    assert not list(tmp_path.glob(".m.obj*"))  # no temporary left behind


def test_plain_mesh_and_material():
    text = obj_text(np.zeros((3, 3)), np.array([[0, 1, 2]]), uv=np.zeros((3, 2)), tri_uv=np.array([[0, 1, 2]]),
                    mtl=("mesh.mtl", "skin"))
    assert "mtllib mesh.mtl\n" in text and "usemtl skin\n" in text and "f 1/1 2/2 3/3" in text
    assert "f 1 2 3" in obj_text(np.zeros((3, 3)), np.array([[0, 1, 2]]))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"vertices": np.zeros((3, 2)), "triangles": np.array([[0, 1, 2]])},
        {"vertices": np.zeros((3, 3)), "triangles": np.array([0, 1, 2])},
        {"vertices": np.zeros((3, 3)), "triangles": np.array([[0, 1, 2]]), "uv": np.zeros((3, 2))},
        {"vertices": np.zeros((3, 3)), "triangles": np.array([[0, 1, 2]]), "colours": np.zeros((2, 3))},
    ],
)
def test_bad_shapes(kwargs):
    with pytest.raises(ValueError):
        obj_text(**kwargs)
