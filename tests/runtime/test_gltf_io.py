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


def read_morphs(data: bytes):
    """Positions, morph targets (sparse accessors decoded), default weights and target names of a
    .glb's one mesh, read with pygltflib's parser and numpy (trimesh ignores morph targets)."""
    import pygltflib

    gltf = pygltflib.GLTF2.load_from_bytes(data)
    blob = gltf.binary_blob()

    def view(index, dtype, count, width):
        v = gltf.bufferViews[index]
        return np.frombuffer(blob, dtype, count * width, v.byteOffset or 0).reshape(count, width)

    def accessor(index):
        a = gltf.accessors[index]
        out = np.zeros((a.count, 3), np.float32) if a.bufferView is None else view(a.bufferView, np.float32, a.count, 3).copy()
        if a.sparse is not None:
            index = {pygltflib.UNSIGNED_SHORT: np.uint16, pygltflib.UNSIGNED_INT: np.uint32}[a.sparse.indices.componentType]
            idx = view(a.sparse.indices.bufferView, index, a.sparse.count, 1)[:, 0]
            assert (np.diff(idx.astype(np.int64)) > 0).all()  # glTF: strictly increasing
            out[idx] = view(a.sparse.values.bufferView, np.float32, a.sparse.count, 3)
        np.testing.assert_array_less(np.array(a.min) - 1e-7, out.min(0) + 1e-12)  # min/max as the spec asks
        np.testing.assert_array_less(out.max(0), np.array(a.max) + 1e-7)
        return out

    (mesh,) = gltf.meshes
    (prim,) = mesh.primitives
    targets = np.stack([accessor(t["POSITION"] if isinstance(t, dict) else t.POSITION) for t in prim.targets])
    return accessor(prim.attributes.POSITION), targets, mesh.weights, (mesh.extras or {}).get("targetNames")


def test_morph_targets_are_sparse_named_and_weighted(rng):
    from fv_runtime.gltf_io import MORPH_EPSILON_M, MorphTargets

    m = FaceModel.load()
    face = m.evaluate(**m.random_coefficients(rng, 0.7))
    png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    n = len(face.vertices)
    offsets = np.zeros((3, n, 3), np.float32)
    offsets[0, : n // 3] = rng.normal(0, 0.3, (n // 3, 3))  # moves a third of the face (cm)
    offsets[1] = rng.normal(0, 0.3, (n, 3)) * (rng.uniform(size=(n, 1)) < 0.05)
    offsets[1, :10] = 1e-2  # 0.1 mm, below MORPH_EPSILON_M: left out
    weights = np.array([0.7, 0.25, 0.5], np.float32)  # offsets[2] is zero: an accessor without data
    normals = vertex_normals(face.vertices, m.triangles)
    data = glb_bytes(face.vertices, m.triangles, m.uv, m.tri_uv, normals, png, 0.01,
                     morphs=MorphTargets(offsets, ("jawOpen", "mouthSmileLeft", "tongueOut"), weights))
    base, targets, got_weights, names = read_morphs(data)
    vertex, _, _ = split_seams(m.triangles, m.tri_uv)
    assert names == ["jawOpen", "mouthSmileLeft", "tongueOut"]
    np.testing.assert_allclose(got_weights, weights, rtol=1e-6)
    np.testing.assert_allclose(base, face.vertices[vertex] * 0.01, atol=1e-6)
    want = offsets[:, vertex] * 0.01
    keep = np.linalg.norm(want, axis=2) > MORPH_EPSILON_M
    np.testing.assert_allclose(targets[keep], want[keep], atol=1e-7)
    assert not targets[~keep].any() and not targets[2].any() and not keep[1, :10].any()
    np.testing.assert_array_equal(read_glb(data).vertices, base)  # a reader without morph targets sees the base
    plain = glb_bytes(face.vertices, m.triangles, m.uv, m.tri_uv, normals, png, 0.01)
    # sparse: the three targets cost 14 bytes per moved vertex (uint16 index, 3 float32), not 12 per vertex each
    assert len(data) - len(plain) <= 14 * int(keep.sum()) + 2000  # + the JSON of 3 accessors and 4 views


def test_fitted_expression_from_arkit_weights_is_rebuilt_by_its_morph_targets(tiny_bundle_dir, rng):
    """A face whose expression is an ARKit combination (on its own identity): the glb's neutral
    face plus its weighted morph targets is the face, to the sparse storage's tolerance."""
    from fv_runtime.arkit import ArkitReadout, read_fit
    from fv_runtime.gltf_io import MORPH_EPSILON_M, MorphTargets

    m = FaceModel.load(tiny_bundle_dir)
    readout = ArkitReadout(m.bundle)
    shape = rng.normal(size=m.dims["shape"]).astype(np.float32) * 0.5
    neutral = m.evaluate(shape=shape, engine="numpy").vertices
    w = np.zeros(52)
    w[[readout.names.index(k) for k in ("jawOpen", "mouthSmileLeft", "browInnerUp")]] = rng.uniform(0.2, 0.9, 3)
    exp = readout.expression(w, neutral)
    face = m.evaluate(shape=shape, exp=exp, engine="numpy").vertices
    fit = read_fit(m.bundle, face, exp)
    png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    data = glb_bytes(fit.neutral, m.triangles, m.uv, m.tri_uv, vertex_normals(fit.neutral, m.triangles), png, 0.01,
                     morphs=MorphTargets(fit.targets(), fit.names, fit.weights))
    base, targets, weights, names = read_morphs(data)
    assert names == list(readout.names) and len(targets) == 52
    vertex, _, _ = split_seams(m.triangles, m.tri_uv)
    rebuilt = base + np.tensordot(np.asarray(weights, np.float32), targets, 1)
    err = np.linalg.norm(rebuilt - face[vertex] * 0.01, axis=1).max()
    assert err <= MORPH_EPSILON_M * float(np.sum(weights)) + 1e-6
    np.testing.assert_allclose(weights, w, atol=1e-3)
