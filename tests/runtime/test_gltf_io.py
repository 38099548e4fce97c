"""``mesh.glb``: binary glTF 2.0 written with pygltflib, read back by an independent reader
(trimesh, Pillow decoding the embedded texture)."""

import io

import cv2
import numpy as np
import pytest

from fv_runtime.gltf_io import glb_bytes, split_seams
from fv_runtime.model import FaceModel
from fv_runtime.render import vertex_normals

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("PIL")


def read_glb(data: bytes):
    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False)
    (mesh,) = scene.geometry.values()
    return mesh


def test_split_seams_gives_one_vertex_per_position_and_uv():
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    tri_uv = np.array([[0, 1, 2], [4, 2, 3]])  # vertex 0 has two UVs (a seam)
    vertex, uv, faces = split_seams(triangles, tri_uv)
    assert len(vertex) == 5 and sorted(zip(vertex, uv)) == [(0, 0), (0, 4), (1, 1), (2, 2), (3, 3)]
    np.testing.assert_array_equal(vertex[faces], triangles)
    np.testing.assert_array_equal(uv[faces], tri_uv)


def test_a_face_round_trips_through_an_independent_reader(rng):
    m = FaceModel.load()
    face = m.evaluate(**m.random_coefficients(rng, 0.7))
    texture = rng.integers(0, 256, (64, 48, 3), dtype=np.uint8)
    png = cv2.imencode(".png", texture[..., ::-1])[1].tobytes()
    normals = vertex_normals(face.vertices, m.triangles)
    mesh = read_glb(glb_bytes(face.vertices, m.triangles, m.uv, m.tri_uv, normals, png, metres_per_unit=0.01))
    vertex, uv_index, _ = split_seams(m.triangles, m.tri_uv)
    # every triangle comes back over the same points, in metres, with the same winding
    np.testing.assert_allclose(mesh.vertices[mesh.faces], face.vertices[m.triangles] * 0.01, atol=1e-6)
    np.testing.assert_allclose(mesh.vertices, face.vertices[vertex] * 0.01, atol=1e-6)
    # trimesh turns glTF's v-down texture coordinates back into OBJ's v-up ones
    np.testing.assert_allclose(mesh.visual.uv, m.uv[uv_index], atol=1e-6)
    np.testing.assert_allclose(mesh.vertex_normals, normals[vertex], atol=1e-5)
    image = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"))
    np.testing.assert_array_equal(image, texture)  # embedded losslessly, RGB
