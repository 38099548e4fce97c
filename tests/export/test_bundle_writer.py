"""The base bundle writer: bases stored once, metadata, determinism, nothing left on failure."""

import dataclasses
import json

import numpy as np
import onnx
import pytest

from fv_export.base_model_file import BaseModelArrays, ModelFileError
from fv_export.bundle_writer import check_parity, relative_error, write_base_bundle
from fv_export.onnx_graphs import ExportError
from fv_runtime.contract import CONTRACT_VERSION, META_CONTRACT_VERSION, META_GRAPH_NAME
from synthetic import tiny_model


def test_bases_are_stored_once_as_external_data(tiny_bundle_dir):
    graph = tiny_bundle_dir / "base_forward.onnx"
    proto = onnx.load(str(graph), load_external_data=False)
    external = {}
    for init in proto.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            external[init.name] = {e.key: e.value for e in init.external_data}
    assert set(external) == {"mean_shape", "shape_basis", "shape_std", "exp_basis", "exp_std",
                             "mean_tex", "tex_basis", "tex_std"}
    for name, ref in external.items():
        assert ref["location"] == f"arrays/{name}.npy"
        stored = np.load(tiny_bundle_dir / ref["location"])
        raw = (tiny_bundle_dir / ref["location"]).read_bytes()
        start = int(ref["offset"])
        assert raw[start:start + int(ref["length"])] == stored.tobytes()
    # the graph file itself holds no basis: it is smaller than the smallest basis
    assert graph.stat().st_size < np.load(tiny_bundle_dir / "arrays/shape_basis.npy").nbytes + 30_000
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta == {META_GRAPH_NAME: "base_forward", META_CONTRACT_VERSION: CONTRACT_VERSION}


def test_manifest_records_licences_and_storage(tiny_bundle_dir):
    m = json.loads((tiny_bundle_dir / "manifest.json").read_text())
    assert m["licences"] == ["LICENSE.test.txt"]
    assert (tiny_bundle_dir / "LICENSE.test.txt").read_text() == "test data\n"
    assert m["provenance"]["storage"]["bases_dtype"] == "float16"
    assert 0 < m["provenance"]["storage"]["max_abs_error"]["shape"] < 0.01


def test_export_is_deterministic(tmp_path, tiny_bundle_dir):
    from fv_export.arkit_bundle import add_arkit_mapping
    from synthetic import tiny_arkit_shapes

    again = write_base_bundle(tiny_model(), tmp_path / "again")
    add_arkit_mapping(again, *tiny_arkit_shapes(tiny_model()))  # as the fixture's
    for f in ("manifest.json", "base_forward.onnx", "arrays/tex_basis.npy", "arrays/arkit_shapes.npy"):
        assert (again / f).read_bytes() == (tiny_bundle_dir / f).read_bytes(), f


def test_failed_export_leaves_nothing(tmp_path):
    model = dataclasses.replace(tiny_model(), meta={"name": "x"})
    with pytest.raises(ExportError, match="licence"):
        write_base_bundle(model, tmp_path / "b")
    assert not (tmp_path / "b").exists()
    bad = dataclasses.replace(tiny_model(), meta=tiny_model().meta,
                              mean_shape=np.full((40, 3), np.inf, np.float32))
    with pytest.raises(ExportError, match="non-finite"):
        write_base_bundle(bad, tmp_path / "b")
    assert list(tmp_path.iterdir()) == []


def test_existing_bundle_is_replaced_only_when_complete(tmp_path):
    out = write_base_bundle(tiny_model(seed=1), tmp_path / "b")
    before = (out / "manifest.json").read_text()
    with pytest.raises(ExportError):
        write_base_bundle(dataclasses.replace(tiny_model(), meta={}), out)
    assert (out / "manifest.json").read_text() == before
    write_base_bundle(tiny_model(seed=2), out)
    assert (out / "manifest.json").read_text() != before


def test_parity_check_catches_a_wrong_graph(bundle_copy):
    """Scale the graph's vertices by 1.001: the parity check must refuse the bundle."""
    from fv_runtime.bundle import sha256_file

    path = bundle_copy / "base_forward.onnx"
    proto = onnx.load(str(path), load_external_data=False)
    for node in proto.graph.node:
        node.output[:] = ["vertices_raw" if o == "vertices" else o for o in node.output]
    proto.graph.initializer.append(onnx.numpy_helper.from_array(np.array(1.001, np.float32), "wrong_scale"))
    proto.graph.node.append(onnx.helper.make_node("Mul", ["vertices_raw", "wrong_scale"], ["vertices"]))
    path.write_bytes(proto.SerializeToString())
    m = json.loads((bundle_copy / "manifest.json").read_text())
    m["files"]["base_forward.onnx"] = sha256_file(path)
    (bundle_copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ExportError, match="ONNX forward differs from the numpy model"):
        check_parity(bundle_copy, tiny_model(), np.random.default_rng(0))
    assert relative_error(np.ones(3), np.ones(3) * 1.5) == pytest.approx(1 / 3)


def test_model_file_round_trip_and_errors(tmp_path):
    m = tiny_model()
    m.save(tmp_path / "m.npz")
    back = BaseModelArrays.load(tmp_path / "m.npz")
    assert back.meta == m.meta
    np.testing.assert_array_equal(back.tex_basis, m.tex_basis)
    with pytest.raises(ModelFileError, match="does not exist"):
        BaseModelArrays.load(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelFileError, match="not a base model file"):
        BaseModelArrays.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "partial.npz", mean_shape=m.mean_shape)
    with pytest.raises(ModelFileError, match="lacks"):
        BaseModelArrays.load(tmp_path / "partial.npz")
    with pytest.raises(ModelFileError, match="inconsistent shape: shape_basis"):
        dataclasses.replace(m, shape_basis=m.shape_basis[:, :-3])
    with pytest.raises(ModelFileError, match="triangles refer"):
        dataclasses.replace(m, triangles=m.triangles + 100)
