"""Binary glTF 2.0 (``.glb``) meshes with an embedded texture, written with ``pygltflib``.

glTF's conventions: metres, +Y up, the asset's front towards +Z (the model frame's axes already
are those: y up, z towards the viewer), counter-clockwise front faces, texture coordinates with
v down from the image's top row (OBJ's v is up: ``v_gltf = 1 - v``), one UV per vertex (a vertex
with several UVs, at a seam of the UV layout, is split into one vertex per UV).

Morph targets (:class:`MorphTargets`, the ARKit blendshapes of a fit: docs/arkit.md) are stored as
sparse accessors: per target only the vertices it moves by more than :data:`MORPH_EPSILON_M`
(a target that moves none is an accessor of zeros, no data), float32 offsets in metres and
uint16 indices (uint32 for meshes of 65,536 vertices or more); the mesh's default ``weights`` are the fitted ones and ``extras.targetNames``
names them (read by three.js and Blender's importer). Normals have no morph targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic

#: metres per unit of the bundle's ``model["units"]``
METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001}


#: a morph target keeps the vertices it moves by more than this (metres, at weight 1): 0.2 mm, which
#: keeps a third of the default model's vertex offsets (2.7 MB for 52 targets; all of them: 6 MB)
MORPH_EPSILON_M = 2e-4


@dataclass(frozen=True)
class MorphTargets:
    """Named vertex offsets for a mesh's morph targets.

    Attributes:
        offsets: ``[k, n_vertices, 3]`` offsets at weight 1, model frame and bundle units.
        names: ``k`` target names (``extras.targetNames``).
        weights: ``[k]`` the mesh's default weights.
    """

    offsets: np.ndarray
    names: tuple[str, ...]
    weights: np.ndarray


def split_seams(triangles: np.ndarray, tri_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vertex per distinct (position, UV) corner pair: ``(vertex [k], uv [k], faces [t, 3])``,
    ``vertex`` and ``uv`` the position and UV index of each new vertex, ``faces`` the triangles
    over the new vertices."""
    pairs = np.stack([np.asarray(triangles).reshape(-1), np.asarray(tri_uv).reshape(-1)], 1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return unique[:, 0], unique[:, 1], inverse.reshape(-1, 3).astype(np.uint32)


def glb_bytes(vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
              normals: np.ndarray, texture_png: bytes, metres_per_unit: float = 0.01, name: str = "face",
              morphs: MorphTargets | None = None, parts: list[dict] | None = None) -> bytes:
    """A ``.glb`` of a textured triangle mesh.

    Args:
        vertices: ``[n, 3]`` positions in the model frame (bundle units).
        triangles: ``[t, 3]`` vertex indices, counter-clockwise.
        uv: ``[n_uv, 2]`` texture coordinates (OBJ convention, v up); ``tri_uv [t, 3]`` their
            indices per corner.
        normals: ``[n, 3]`` unit vertex normals.
        texture_png: the base colour texture as PNG bytes (embedded).
        metres_per_unit: the bundle unit in metres (:data:`METRES_PER_UNIT`).
        morphs: morph targets of the mesh (``vertices`` is then their base: the mesh a reader
            without morph targets shows), or ``None``.
        parts: more textured meshes, each a node, mesh, material and texture of its own after
            the first (the eyes, :mod:`fv_runtime.eye_outputs`): dicts of ``name``, ``vertices``,
            ``triangles``, ``uv``, ``tri_uv``, ``normals``, ``texture_png`` as above.
    """
    import pygltflib as g

    vertex, uv_index, faces = split_seams(triangles, tri_uv)
    positions = (np.asarray(vertices, np.float64)[vertex] * metres_per_unit).astype(np.float32)
    n = np.asarray(normals, np.float64)[vertex]
    n = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    texcoords = np.asarray(uv, np.float64)[uv_index]
    texcoords = np.stack([texcoords[:, 0], 1.0 - texcoords[:, 1]], 1).astype(np.float32)

    blob, views = bytearray(), []

    def add(data: bytes, target: int | None) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))  # every view starts 4-byte aligned
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    accessors = []
    for array, kind in ((positions, g.VEC3), (n, g.VEC3), (texcoords, g.VEC2)):
        view = add(array.tobytes(), g.ARRAY_BUFFER)
        accessors.append(g.Accessor(bufferView=view, componentType=g.FLOAT, count=len(array), type=kind,
                                    min=array.min(0).tolist() if array is positions else None,
                                    max=array.max(0).tolist() if array is positions else None))
    view = add(faces.reshape(-1).tobytes(), g.ELEMENT_ARRAY_BUFFER)
    accessors.append(g.Accessor(bufferView=view, componentType=g.UNSIGNED_INT, count=faces.size, type=g.SCALAR))
    image_view = add(bytes(texture_png), None)
    targets = [] if morphs is None else _sparse_targets(g, morphs, vertex, metres_per_unit, add, accessors)
    extra = [_part(g, part, metres_per_unit, add, accessors, k + 1) for k, part in enumerate(parts or ())]
    blob.extend(b"\0" * (-len(blob) % 4))

    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="fv"),
        scene=0, scenes=[g.Scene(nodes=list(range(1 + len(extra))))],
        nodes=[g.Node(mesh=0, name=name)] + [g.Node(mesh=k + 1, name=m.name) for k, (m, _, _) in enumerate(extra)],
        meshes=[g.Mesh(name=name, primitives=[g.Primitive(
            attributes=g.Attributes(POSITION=0, NORMAL=1, TEXCOORD_0=2), indices=3, material=0, mode=g.TRIANGLES,
            targets=targets)],
            **({} if morphs is None else {"weights": [float(w) for w in morphs.weights],
                                          "extras": {"targetNames": list(morphs.names)}}))] + [m for m, _, _ in extra],
        materials=[g.Material(name=name, doubleSided=False, pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=0), metallicFactor=0.0, roughnessFactor=1.0))] + [mat for _, mat, _ in extra],
        textures=[g.Texture(source=k, sampler=0) for k in range(1 + len(extra))],
        samplers=[g.Sampler(magFilter=g.LINEAR, minFilter=g.LINEAR_MIPMAP_LINEAR, wrapS=g.CLAMP_TO_EDGE,
                            wrapT=g.CLAMP_TO_EDGE)],
        images=[g.Image(bufferView=image_view, mimeType="image/png")] + [img for _, _, img in extra],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(bytes(blob))
    return b"".join(gltf.save_to_bytes())


def _part(g, part: dict, metres_per_unit: float, add, accessors: list, index: int) -> tuple:
    """One extra textured mesh of :func:`glb_bytes` (its data through ``add``, accessors appended):
    ``(Mesh, Material, Image)``, the material using texture ``index``."""
    vertex, uv_index, faces = split_seams(np.asarray(part["triangles"]), np.asarray(part["tri_uv"]))
    positions = (np.asarray(part["vertices"], np.float64)[vertex] * metres_per_unit).astype(np.float32)
    n = np.asarray(part["normals"], np.float64)[vertex]
    n = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    tc = np.asarray(part["uv"], np.float64)[uv_index]
    tc = np.stack([tc[:, 0], 1.0 - tc[:, 1]], 1).astype(np.float32)
    first = len(accessors)
    for array, kind in ((positions, g.VEC3), (n, g.VEC3), (tc, g.VEC2)):
        accessors.append(g.Accessor(bufferView=add(array.tobytes(), g.ARRAY_BUFFER), componentType=g.FLOAT,
                                    count=len(array), type=kind,
                                    min=array.min(0).tolist() if array is positions else None,
                                    max=array.max(0).tolist() if array is positions else None))
    accessors.append(g.Accessor(bufferView=add(faces.reshape(-1).tobytes(), g.ELEMENT_ARRAY_BUFFER),
                                componentType=g.UNSIGNED_INT, count=faces.size, type=g.SCALAR))
    mesh = g.Mesh(name=part["name"], primitives=[g.Primitive(
        attributes=g.Attributes(POSITION=first, NORMAL=first + 1, TEXCOORD_0=first + 2), indices=first + 3,
        material=index, mode=g.TRIANGLES)])
    material = g.Material(name=part["name"], doubleSided=False, pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorTexture=g.TextureInfo(index=index), metallicFactor=0.0, roughnessFactor=1.0))
    return mesh, material, g.Image(bufferView=add(bytes(part["texture_png"]), None), mimeType="image/png")


def _sparse_targets(g, morphs: MorphTargets, vertex: np.ndarray, metres_per_unit: float, add, accessors: list) -> list:
    """One sparse POSITION accessor per morph target (appended to ``accessors``, data through
    ``add``); returns the primitive's ``targets``."""
    offsets = np.asarray(morphs.offsets, np.float64)
    if offsets.ndim != 3 or offsets.shape[2] != 3 or not len(offsets) == len(morphs.names) == len(morphs.weights):
        raise ValueError(f"morph targets: offsets {list(offsets.shape)} for {len(morphs.names)} names and "
                         f"{len(morphs.weights)} weights")
    targets = []
    short = len(vertex) < 65536
    index_dtype, index_type = (np.uint16, g.UNSIGNED_SHORT) if short else (np.uint32, g.UNSIGNED_INT)
    for target in offsets:
        moved = (target[vertex] * metres_per_unit).astype(np.float32)
        keep = np.flatnonzero(np.linalg.norm(moved, axis=1) > MORPH_EPSILON_M).astype(index_dtype)
        lo = moved[keep].min(0).tolist() if len(keep) else [0.0, 0.0, 0.0]
        hi = moved[keep].max(0).tolist() if len(keep) else [0.0, 0.0, 0.0]
        lo, hi = [min(v, 0.0) for v in lo], [max(v, 0.0) for v in hi]  # the vertices left out are at 0
        sparse = None
        if len(keep):
            sparse = g.Sparse(count=len(keep),
                              indices=g.AccessorSparseIndices(bufferView=add(keep.tobytes(), None),
                                                              componentType=index_type),
                              values=g.AccessorSparseValues(bufferView=add(moved[keep].tobytes(), None)))
        accessors.append(g.Accessor(byteOffset=None, componentType=g.FLOAT, count=len(moved), type=g.VEC3, sparse=sparse,
                                    min=lo, max=hi))
        targets.append(g.Attributes(POSITION=len(accessors) - 1))
    return targets


def write_glb(path: Path | str, *args, **kwargs) -> Path:
    """Write :func:`glb_bytes` (same arguments) to ``path`` atomically; returns the path."""
    path = Path(path)
    write_bytes_atomic(path, glb_bytes(*args, **kwargs))
    return path
