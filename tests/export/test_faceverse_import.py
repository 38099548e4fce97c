"""Importing FaceVerse model files: every layout, conversion to our units/axes, the MediaPipe
embedding, the 68-point landmarks (or their absence), the bundle, and refusal of malformed or
unsafe files.

The test files are written in each layout's raw units and axes as spelled out below
(:data:`RAW_CM_PER_UNIT`, :data:`RAW_SIGNS`, from the authors' public loaders), not from the
importer's own tables, so that a wrong table in the importer fails here."""

from __future__ import annotations

import dataclasses
import json
import logging
import pickle

import numpy as np
import pytest
from fv_export import cli
from fv_export.base_model_file import BaseModelArrays
from fv_export.bundle_writer import ARRAY_DIR, write_base_bundle
from fv_export.faceverse_import import (
    LICENCE_FILE,
    FaceVerseError,
    convert_faceverse,
    detect_version,
    import_faceverse,
    safe_load_npy_dict,
)
from fv_runtime.contract import BundleError, Names, NoLandmarks68Error
from fv_runtime.model import FaceModel

IMPORTER_LOG = "fv_export.faceverse_import"

# ------------------------------------------------------------------ the raw files' conventions
# Spelled out here, independently of RAW_UNIT_CM and RAW_AXES in fv_export.faceverse_import:
# per layout (1 = v0/v1, 2, 3, 4), centimetres per raw unit, and the sign that takes raw
# (x, y, z) to ours (x to the face's left, y up, z out of the face): cm = raw * sign * unit.
#
# v0/v1: LizhenWangT/FaceVerse, model/FaceVerseModel.py, FaceVerseModel.init_coeff_tensors:
#     self.rot_tensor[:, 0] += torch.pi
#   the fit starts rotated by pi about x (y and z negated) before project_vs's reverse_z and
#   camera at [0.0, 0.0, 10.0] and its `self.img_size - lms_proj[:, :, 1]`: raw y is down and
#   z into the face; x is the face's left (image right). No line rescales the shape, so the
#   unit is not evident from the loader: 10 cm per unit (decimetres) is the importer's stated
#   assumption (module docstring), which its eye-distance check guards.
# v2: YuelangX/Multiview-3DMM-Fitting, lib/face_models/FaceVerseModule.py (faceverse_simple_v2.npy):
#     meanshape[:, 1:] = -meanshape[:, 1:]      (and idBase[:, 1:, :], exBase[:, 1:, :] alike)
#   y and z negated, as for v1; unit as v1 (not evident either).
# v3: LizhenWangT/FaceVerse, faceversev3_jittor/faceverse_cuda/FaceVerseModel.py, __init__:
#     meanshape[:, [1, 2]] *= -1
#     meanshape = meanshape * 0.01              (and idBase, exBase alike)
#   for an OpenCV-style camera (image y down, looking along +z) at [0.0, 0.0, 10.0], focal
#   1315 px on 512: after the flip the file is y up, z out of the face; after * 0.01 a face
#   ~150 raw units wide is 1.5 units at 10 units' distance (~200 px): raw millimetres, 0.1 cm.
# v4: LizhenWangT/FaceVerse_v4, faceversev4/FaceVerseModel_torch.py, init_faceverse:
#     self.meanshape = torch.from_numpy(self.fvd['meanshape']) ... / 100   (idBase, exBase alike)
#   v3's factor 0.01: millimetres; its axis flips are commented out
#   (`# self.fvd['meanshape'][:, [0, 1]] *= -1`): v3's frame, y up, z out of the face.
RAW_CM_PER_UNIT = {1: 10.0, 2: 10.0, 3: 0.1, 4: 0.1}
RAW_SIGNS = {1: (1, -1, -1), 2: (1, -1, -1), 3: (1, 1, 1), 4: (1, 1, 1)}

ROWS, COLS = 5, 6  # 30 vertices
DIMS = {1: (150, 74, 251), 2: (150, 52, 251), 3: (150, 52, 251), 4: (156, 177, 251)}
SMALL = {1: (5, 4, 3), 2: (5, 4, 3), 3: (5, 4, 3), 4: (6, 7, 3)}  # few components keep files small


def _grid():
    """A face-like cap in our frame (cm): x to the face's left, y up, z out; CCW from outside."""
    xs, ys = np.linspace(-7, 7, COLS), np.linspace(-9, 9, ROWS)
    X, Y = np.meshgrid(xs, ys)
    Z = 5.0 * (1 - (X / 8) ** 2 - (Y / 10) ** 2)
    verts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    tri = []
    for r in range(ROWS - 1):
        for c in range(COLS - 1):
            i = r * COLS + c
            tri += [[i, i + 1, i + COLS + 1], [i, i + COLS + 1, i + COLS]]
    return verts, np.array(tri)


def _near(verts, x, y):
    return int(np.argmin((verts[:, 0] - x) ** 2 + (verts[:, 1] - y) ** 2))


def _landmarks(verts, n, probes, rng):
    lm = rng.integers(0, len(verts), n)
    for idx, (x, y) in probes.items():
        lm[idx] = _near(verts, x, y)
    return lm


MP_PROBES = {263: (4.2, 4.5), 33: (-4.2, 4.5), 10: (0, 9), 152: (0, -9), 1: (1.4, 0), 234: (-7, 0), 454: (7, 0)}
P68 = {45: (4.2, 4.5), 36: (-4.2, 4.5), 27: (1.4, 4.5), 8: (1.4, -9), 30: (1.4, 0), 0: (-7, 0), 16: (7, 0)}


def faceverse_dict(version: int, seed: int = 0):
    """A small FaceVerse dictionary of ``version`` with that layout's keys and shapes, and the
    ground truth in our frame: (dict, mean_cm, id_cm, exp_cm) with bases ``[3N, k]``."""
    rng = np.random.default_rng(seed)
    verts, tri = _grid()
    n = len(verts)
    k_id, k_exp, k_tex = SMALL[version]
    id_cm = rng.normal(0, 0.3, (3 * n, k_id))
    exp_cm = rng.normal(0, 0.2, (3 * n, k_exp))
    to_raw = np.array(RAW_SIGNS[version], float) / RAW_CM_PER_UNIT[version]  # per coordinate (signs are +-1)

    def raw_basis(b):
        return (b.reshape(n, 3, -1) * to_raw[None, :, None]).reshape(3 * n, -1).astype(np.float32)

    mean_raw = (verts * to_raw).astype(np.float32)
    meantex = rng.uniform(40, 220, (n, 3)).astype(np.float32)
    d = {
        "meanshape": mean_raw, "meantex": meantex,
        "idBase": raw_basis(id_cm), "texBase": rng.normal(0, 5, (3 * n, k_tex)).astype(np.float32),
        "tri": tri.astype(np.int64), "point_buf": rng.integers(0, len(tri), (n, 8)),
    }
    if version in (1, 2):
        d["meanshape"] = mean_raw.reshape(-1)  # the old files keep it flat
        d["meantex"] = meantex.reshape(-1)
        d["exBase"] = raw_basis(exp_cm)
        d["skinmask"] = np.ones((1, n), np.float32)
        d["keypoints"] = _landmarks(verts, 66, P68, rng)
        d["uv"] = rng.integers(0, 199, (n, 2))
    if version == 2:
        sel = np.arange(0, n, 2)
        d.update(select_id=sel, tri_select=tri[:4], point_buf_select=d["point_buf"][sel],
                 keypoints_select=d["keypoints"], skinmask_select=np.ones(len(sel), np.float32),
                 exp_name_list=np.array([f"bs{i}" for i in range(k_exp)]))
    if version == 3:
        d["exBase_52"] = raw_basis(exp_cm)
        d["tri"] = tri[:, [0, 2, 1]].astype(np.int64)  # stored clockwise: their loader reverses it
        d["mediapipe_keypoints"] = _landmarks(verts, 478, MP_PROBES, rng)
        d.update(ver_inds=np.array([n - 4, n - 2, n]), tri_inds=np.array([len(tri) - 2, len(tri) - 1, len(tri)]),
                 uvtex=rng.uniform(0, 1, (n, 3)).astype(np.float32), parsing=rng.uniform(0, 1, (n, 3)),
                 face_mask=np.ones(n, np.float32), exp_name_list_52=np.array([f"bs{i}" for i in range(k_exp)]))
    if version == 4:
        d["exBase"] = raw_basis(exp_cm)
        d["keypoints_mediapipe"] = _landmarks(verts, 478, MP_PROBES, rng)
        d["keypoints_68"] = _landmarks(verts, 68, P68, rng)
        d["keypoints"] = d["keypoints_68"][:50]
        d["keypoints_name_list"] = np.array([f"kp{i}" for i in range(50)])
        d["parsing"] = {"skin": np.ones(n, np.float32)}
    return d, verts, id_cm, exp_cm


def _save(path, d):
    np.save(path, d, allow_pickle=True)
    return path


def _importer_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == IMPORTER_LOG and r.levelno >= logging.WARNING]


@pytest.mark.parametrize("version", [1, 2, 3, 4])
def test_import_reproduces_their_linear_model(tmp_path, version, caplog):
    d, verts, id_cm, exp_cm = faceverse_dict(version)
    path = _save(tmp_path / f"faceverse_v{version}.npy", d)
    assert detect_version(safe_load_npy_dict(path)) == version
    caplog.set_level(logging.INFO, logger=IMPORTER_LOG)
    model = import_faceverse(path)
    # the assumed conventions fit the file as written: no axis had to be corrected from the
    # landmarks (which would hide a wrong RAW_AXES), and the recorded ones are the loaders'
    assert _importer_warnings(caplog) == []
    assert model.meta["source"]["raw_unit_cm"] == RAW_CM_PER_UNIT[version]
    assert model.meta["source"]["axis_signs_raw_to_ours"] == list(RAW_SIGNS[version])
    n = len(verts)
    assert model.n_vertices == n
    assert model.dims() == dict(zip(("shape", "exp", "tex"), SMALL[version]))
    assert model.meta["name"] == f"faceverse-v{version}" and model.meta["units"] == "cm"
    assert LICENCE_FILE in model.meta["licence_files"]
    assert "non-commercial" in model.meta["licence_files"][LICENCE_FILE]
    np.testing.assert_allclose(model.mean_shape, verts, atol=1e-4)
    # a coefficient vector of their code gives the same face (after unit/axis conversion)
    rng = np.random.default_rng(1)
    a_id, a_exp = rng.normal(size=id_cm.shape[1]), rng.normal(size=exp_cm.shape[1])
    theirs = (verts.reshape(-1) + id_cm @ a_id + exp_cm @ a_exp).reshape(n, 3)
    offsets = (a_id * model.shape_std) @ model.shape_basis + (a_exp * model.exp_std) @ model.exp_basis
    ours = model.mean_shape + offsets.reshape(n, 3)
    np.testing.assert_allclose(ours, theirs, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(model.shape_basis, axis=1), 1.0, atol=1e-5)
    # texture: 0..255 -> [0, 1], and the tex basis in the same scale
    tex = np.asarray(d["meantex"], float).reshape(n, 3) / 255
    np.testing.assert_allclose(model.mean_tex, tex, atol=1e-6)
    a_tex = rng.normal(size=model.tex_std.shape[0])
    their_tex = (d["texBase"] @ a_tex).reshape(n, 3) / 255
    np.testing.assert_allclose((a_tex * model.tex_std) @ model.tex_basis, their_tex.reshape(-1), atol=1e-5)
    # triangles counter-clockwise seen from outside (+z for this cap), whatever the file's winding
    v = model.mean_shape
    t = model.triangles
    normals = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert (normals[:, 2] > 0).all()
    assert model.uv.min() >= 0 and model.uv.max() <= 1 and (model.tri_uv == model.triangles).all()
    if version == 3:  # MediaPipe keypoints only: no 68 points, rather than 68 copies of vertex 0
        assert model.landmarks_68 is None and not model.has_landmarks_68
    else:
        assert model.landmarks_68.shape == (68,) and model.landmarks_68.dtype == np.int32
        assert len(set(model.landmarks_68.tolist())) > 1


def test_v1_uv_pixels_are_normalised_with_v_up(tmp_path):
    d, *_ = faceverse_dict(1)
    d["uv"][:] = [[0, 0]] + [[198, 198]] * (len(d["uv"]) - 1)
    model = convert_faceverse(d)
    np.testing.assert_allclose(model.uv[0], [0.5 / 199, 1 - 0.5 / 199], atol=1e-6)
    np.testing.assert_allclose(model.uv[1], [198.5 / 199, 1 - 198.5 / 199], atol=1e-6)


def test_66_openseeface_points_become_68(tmp_path):
    d, *_ = faceverse_dict(2)
    model = convert_faceverse(d)
    kp = d["keypoints"]
    np.testing.assert_array_equal(model.landmarks_68[:60], kp[:60])
    np.testing.assert_array_equal(model.landmarks_68[61:64], kp[60:63])
    np.testing.assert_array_equal(model.landmarks_68[65:], kp[63:])


@pytest.mark.parametrize("version", [3, 4])
def test_mediapipe_keypoints_become_the_embedding(version):
    d, *_ = faceverse_dict(version)
    key = "mediapipe_keypoints" if version == 3 else "keypoints_mediapipe"
    model = convert_faceverse(d)
    assert model.has_embedding
    assert model.lm_vertices.shape == (468, 3) and model.lm_vertices.dtype == np.int32
    np.testing.assert_array_equal(model.lm_vertices, np.repeat(d[key][:468, None], 3, 1))
    np.testing.assert_array_equal(model.lm_bary, np.tile([1, 0, 0], (468, 1)))
    assert (model.lm_weight == 1).all() and (model.lm_depth_offset == 0).all()
    if version == 4:
        np.testing.assert_array_equal(model.landmarks_68, d["keypoints_68"])


def test_v3_has_no_68_point_landmarks_and_its_bundle_says_so(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger=IMPORTER_LOG)
    model = import_faceverse(_save(tmp_path / "faceverse_v3.npy", faceverse_dict(3)[0]))
    assert model.landmarks_68 is None and not model.has_landmarks_68
    assert any("has no 68-point landmarks" in r.getMessage() for r in caplog.records if r.name == IMPORTER_LOG)
    # the base-model file keeps the absence (no array, None again on loading)
    model.save(tmp_path / "base.npz")
    with np.load(tmp_path / "base.npz") as npz:
        assert "landmarks_68" not in npz.files and "mean_shape" in npz.files
    back = BaseModelArrays.load(tmp_path / "base.npz")
    assert back.landmarks_68 is None and back.has_embedding
    np.testing.assert_array_equal(back.mean_shape, model.mean_shape)
    # its bundle has no landmarks_68 array, loads, evaluates, and names what it lacks (without
    # the embedding, whose gradient graphs take long to export and do not read landmarks_68)
    bare = dataclasses.replace(back, lm_vertices=None, lm_bary=None, lm_weight=None, lm_depth_offset=None)
    out = write_base_bundle(bare, tmp_path / "bundle")
    manifest = json.loads((out / "manifest.json").read_text())
    assert Names.LANDMARKS_68 not in manifest["arrays"] and Names.TRIANGLES in manifest["arrays"]
    assert "landmarks_68" not in manifest["model"]
    assert not (out / ARRAY_DIR / f"{Names.LANDMARKS_68}.npy").exists()
    face_model = FaceModel.load(out)
    assert not face_model.has_landmarks_68
    np.testing.assert_allclose(face_model.evaluate().vertices, model.mean_shape, atol=1e-5)
    with pytest.raises(NoLandmarks68Error, match=r"has no 68-point landmarks \(its source model had none\)") as err:
        face_model.landmarks_68
    assert isinstance(err.value, BundleError) and str(out) in str(err.value)


def test_68_keypoints_are_kept_through_file_and_bundle(tmp_path):
    d, verts, *_ = faceverse_dict(1)
    d["keypoints"] = _landmarks(verts, 68, P68, np.random.default_rng(5))  # a file with all 68 points
    model = convert_faceverse(d)
    np.testing.assert_array_equal(model.landmarks_68, d["keypoints"])
    model.save(tmp_path / "base.npz")
    back = BaseModelArrays.load(tmp_path / "base.npz")
    assert back.has_landmarks_68 and back.landmarks_68.dtype == np.int32
    np.testing.assert_array_equal(back.landmarks_68, d["keypoints"])
    face_model = FaceModel.load(write_base_bundle(back, tmp_path / "bundle"))
    assert face_model.has_landmarks_68
    np.testing.assert_array_equal(face_model.landmarks_68, d["keypoints"])


def test_keypoints_of_neither_66_nor_68_points_give_no_landmarks(caplog):
    d, *_ = faceverse_dict(2)
    d["keypoints"] = d["keypoints_select"] = d["keypoints"][:50]
    model = convert_faceverse(d)
    assert model.landmarks_68 is None
    assert any("neither 66 nor 68" in m for m in _importer_warnings(caplog))
    # nothing to infer the unit from: the layout's, said so
    assert model.meta["source"]["raw_unit_from"].startswith("the layout's default")
    assert any("no landmarks to check the unit" in m for m in _importer_warnings(caplog))


@pytest.mark.parametrize("version", [1, 2])
def test_no_mediapipe_keypoints_no_embedding(version):
    assert not convert_faceverse(faceverse_dict(version)[0]).has_embedding


def test_wrong_axes_are_corrected_from_the_landmarks(caplog):
    d, verts, *_ = faceverse_dict(3)
    d["meanshape"] = d["meanshape"] * np.array([1, -1, -1], np.float32)  # a file in the v1 convention
    model = convert_faceverse(d)
    np.testing.assert_allclose(model.mean_shape, verts, atol=1e-4)
    assert "flipping yz" in caplog.text


@pytest.mark.parametrize("factor, unit", [(0.1, 1.0), (10.0, 0.01), (0.01, 10.0)])
def test_a_file_in_other_units_is_read_in_the_power_of_ten_its_eye_corners_give(factor, unit, caplog):
    import logging

    caplog.set_level(logging.INFO, logger="fv_export")
    d, verts, *_ = faceverse_dict(3)
    d["meanshape"] = d["meanshape"] * factor  # e.g. 0.1: centimetres, not millimetres
    for key in ("idBase", "exBase_52"):
        d[key] = d[key] * factor
    model = convert_faceverse(d)
    np.testing.assert_allclose(model.mean_shape, verts, atol=1e-4)
    assert model.meta["source"]["raw_unit_cm"] == pytest.approx(unit)
    assert model.meta["source"]["raw_unit_from"] == "inferred from the outer eye corners"
    assert f"{unit:g} cm per raw unit, inferred from the outer eye corners" in caplog.text


def test_a_scale_no_power_of_ten_fits_is_refused_and_a_wrong_given_unit_gets_a_suggestion():
    d, verts, *_ = faceverse_dict(3)
    d["meanshape"] = d["meanshape"] * 0.2  # eyes ~17 raw units apart: 1.7 cm at 0.1 cm a unit, 17 cm at 1
    with pytest.raises(FaceVerseError, match="no power of ten"):
        convert_faceverse(d)
    with pytest.raises(FaceVerseError, match=r"try unit_cm=0\.5"):
        convert_faceverse(d, unit_cm=0.1)
    model = convert_faceverse(d, unit_cm=0.5)
    np.testing.assert_allclose(model.mean_shape, verts, atol=1e-3)
    assert model.meta["source"]["raw_unit_from"] == "given"


def test_power_of_ten_unit():
    from fv_export.faceverse_import import power_of_ten_unit

    assert power_of_ten_unit(95.0) == pytest.approx(0.1) and power_of_ten_unit(0.95) == pytest.approx(10.0)
    assert power_of_ten_unit(6.0) == pytest.approx(1.0) and power_of_ten_unit(140.0) == pytest.approx(0.1)
    assert power_of_ten_unit(19.0) is None and power_of_ten_unit(0.0) is None and power_of_ten_unit(np.nan) is None


def test_bundle_export_and_cli(tmp_path):
    path = _save(tmp_path / "faceverse_v2.npy", faceverse_dict(2)[0])
    out = write_base_bundle(import_faceverse(path), tmp_path / "bundle")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["model"]["name"] == "faceverse-v2"
    assert LICENCE_FILE in manifest["licences"] and (out / LICENCE_FILE).is_file()
    assert cli.main(["faceverse", str(path), "-o", str(tmp_path / "b2")]) == 0
    assert (tmp_path / "b2" / "manifest.json").is_file()
    # --mediapipe with a file that has no MediaPipe keypoints: a one-line error
    assert cli.main(["faceverse", str(path), "-o", str(tmp_path / "b3"), "--mediapipe", str(tmp_path)]) == 1
    assert cli.main(["faceverse", str(tmp_path / "missing.npy"), "-o", str(tmp_path / "b4")]) == 1


# ------------------------------------------------------------------------- malformed files

def test_missing_key_is_named():
    d, *_ = faceverse_dict(3)
    del d["idBase"]
    with pytest.raises(FaceVerseError, match="lacks key 'idBase'"):
        convert_faceverse(d)


def test_wrong_shape_is_refused():
    d, *_ = faceverse_dict(4)
    d["idBase"] = d["idBase"][:-3]
    with pytest.raises(FaceVerseError, match=r"'idBase' has shape \(87, 6\)"):
        convert_faceverse(d)
    d, *_ = faceverse_dict(3)
    d["mediapipe_keypoints"] = d["mediapipe_keypoints"][:100]
    with pytest.raises(FaceVerseError, match="expected 468 or 478"):
        convert_faceverse(d)
    d, *_ = faceverse_dict(1)
    d["tri"] = d["tri"] + 1000
    with pytest.raises(FaceVerseError, match="'tri' refers to vertices"):
        convert_faceverse(d)


def test_unknown_layout_lists_the_keys(tmp_path):
    path = _save(tmp_path / "other.npy", {"vertices": np.zeros((3, 3)), "faces": np.zeros((1, 3), int)})
    with pytest.raises(FaceVerseError, match="unknown FaceVerse layout: found keys faces, vertices"):
        import_faceverse(path)


def test_not_a_pickled_dict(tmp_path):
    with pytest.raises(FaceVerseError, match="does not exist"):
        safe_load_npy_dict(tmp_path / "nothing.npy")
    (tmp_path / "text.npy").write_text("hello")
    with pytest.raises(FaceVerseError, match="not a .npy"):
        safe_load_npy_dict(tmp_path / "text.npy")
    np.save(tmp_path / "plain.npy", np.zeros((2, 3)))
    with pytest.raises(FaceVerseError, match="not a pickled dictionary"):
        safe_load_npy_dict(tmp_path / "plain.npy")
    np.save(tmp_path / "list.npy", np.array([1, "a", None], dtype=object), allow_pickle=True)
    with pytest.raises(FaceVerseError, match="not a pickled dictionary"):
        safe_load_npy_dict(tmp_path / "list.npy")
    arr = np.empty((), dtype=object)
    arr[()] = [1, 2]
    np.save(tmp_path / "0dlist.npy", arr, allow_pickle=True)
    with pytest.raises(FaceVerseError, match="not hold a dictionary but a list"):
        safe_load_npy_dict(tmp_path / "0dlist.npy")


class Canary:
    """Unpickling this creates the file ``path``: proof that code ran."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_pickle_with_code_is_refused_without_running_it(tmp_path):
    canary = tmp_path / "canary"
    # the canary works: an ordinary unpickler creates the file
    pickle.loads(pickle.dumps(Canary(canary))).close()
    assert canary.exists()
    canary.unlink()
    d, *_ = faceverse_dict(3)
    d["extra"] = Canary(canary)
    path = _save(tmp_path / "evil.npy", d)
    with pytest.raises(FaceVerseError, match=r"refuses to unpickle io\.open: only numpy arrays"):
        import_faceverse(path)
    assert not canary.exists()


def test_crafted_os_system_pickle_is_refused(tmp_path):
    canary = tmp_path / "canary2"
    payload = b"\x80\x03cos\nsystem\nq\x00X" + len(f"touch {canary}").to_bytes(4, "little") \
        + f"touch {canary}".encode() + b"\x85R."
    header = np.lib.format.header_data_from_array_1_0(np.empty((), dtype=object))
    path = tmp_path / "crafted.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(payload)
    with pytest.raises(FaceVerseError, match=r"refuses to unpickle os\.system"):
        safe_load_npy_dict(path)
    assert not canary.exists()
