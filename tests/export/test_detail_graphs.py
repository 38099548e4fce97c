"""The detail generators' ONNX graphs: encoder, forward and vector-Jacobian product against torch
(autograd for the VJP) on fresh random inputs, the weights stored once, and fv-export detail on a
bundle."""


import json
import shutil

import numpy as np
import onnx
import pytest
import torch

from fv_export.cli import main
from fv_export.detail_bundle import check_generator_graphs
from fv_export.detail_graphs import trace_generator_graphs, weight_table, weights_to_external
from fv_export.detail_networks import load_generator, save_generator
from fv_export.onnx_graphs import finish_graph
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import CONTRACT_VERSION, DetailNames
from synthetic import DETAIL_R as R
from synthetic import tiny_generator


def _mask():
    m = np.ones((R, R), bool)
    m[:3, :5] = False
    return m

@pytest.fixture(scope="module", params=["detail", "exp"])
def traced(request, tmp_path_factory):
    kind = request.param
    g = tiny_generator(kind)
    root = tmp_path_factory.mktemp(kind)
    (root / "arrays").mkdir()
    flat, table = weight_table(g)
    np.save(root / "arrays" / "w.npy", flat)
    paths = {}
    for name, (proto, _, _) in trace_generator_graphs(g, kind, _mask()).items():
        weights_to_external(proto, table, "arrays/w.npy", root / "arrays" / "w.npy")
        paths[name.rsplit("_", 1)[-1]] = root / f"{name}.onnx"
        finish_graph(proto, name, paths[name.rsplit("_", 1)[-1]])
    return kind, g, paths, flat

def test_graphs_match_torch_and_autograd_on_fresh_inputs(traced, rng):
    kind, g, paths, _ = traced
    mask = torch.from_numpy(_mask().astype(np.float32))[None, None]
    errors = check_generator_graphs(g, kind, mask, paths, rng, n=3)
    assert errors["vjp"] <= 1e-4 and errors["forward"] <= 1e-4 and errors["encoder"] <= 1e-4

def test_graph_inputs_and_weights_stored_once(traced):
    kind, g, paths, flat = traced
    names = {k: [i.name for i in onnx.load(p, load_external_data=False).graph.input] for k, p in paths.items()}
    n_noise = len(g.cfg.noise_shapes)
    assert names["encoder"] == ["condition"]
    assert names["forward"] == [f"z_{kind}", "condition"] + [f"noise_{i}" for i in range(n_noise)]
    assert names["vjp"][:3] == [f"z_{kind}", "condition", "grad_maps"]
    outputs = [o.name for o in onnx.load(paths["vjp"], load_external_data=False).graph.output]
    assert outputs == ["maps", f"grad_z_{kind}"] + [f"grad_noise_{i}" for i in range(n_noise)]
    for p in paths.values():  # every weight is external data in the one flat file, not in the graph
        model = onnx.load(p, load_external_data=False)
        external = [t for t in model.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL]
        assert external and {e.value for t in external for e in t.external_data if e.key == "location"} == {"arrays/w.npy"}
        assert p.stat().st_size < 4 * flat.size * 10

def test_generator_file_round_trip(tmp_path):
    g = tiny_generator("exp", seed=3)
    save_generator(tmp_path / "g.pt", g, "exp", {"geometry_scale": 0.5}, {"step": 7})
    back, info = load_generator(tmp_path / "g.pt")
    assert info["kind"] == "exp" and info["meta"]["step"] == 7 and back.cfg == g.cfg
    for a, b in zip(g.state_dict().values(), back.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    (tmp_path / "bad.pt").write_bytes(b"not a generator")
    from fv_export.detail_networks import NetConfigError

    with pytest.raises(NetConfigError, match="not a detail generator file"):
        load_generator(tmp_path / "bad.pt")

def test_fv_export_detail_adds_both_generators(detail_bundle_dir, tiny_bundle_dir, tmp_path, caplog):
    """``detail_bundle_dir`` is the tiny bundle after ``fv-export detail --detail --exp`` with
    these generators (conftest runs the command once a session, asserting it exits 0)."""
    base_manifest = json.loads((tiny_bundle_dir / "manifest.json").read_text())
    base_files = sorted(p.relative_to(tiny_bundle_dir) for p in tiny_bundle_dir.rglob("*"))
    bundle_copy = tmp_path / "bundle"
    shutil.copytree(detail_bundle_dir, bundle_copy)
    files = {}
    for kind in ("detail", "exp"):
        files[kind] = tmp_path / f"{kind}.pt"
        save_generator(files[kind], tiny_generator(kind), kind, {"geometry_scale": 0.5, "texture": "2t-1"}, {})
    bundle = load_bundle(bundle_copy)
    bundle.check_graphs()
    m = bundle.manifest
    assert m.contract_version == CONTRACT_VERSION and m.dims[DetailNames.UV_SIZE] == R
    assert m.graphs[DetailNames.graph("detail", "vjp")].role == "vjp"
    assert m.graphs[DetailNames.graph("exp", "forward")].role == "forward"
    detail = m.model["detail"]
    assert detail["resolution"] == R and set(detail["generators"]) == {"detail", "exp"}
    assert detail["generators"]["exp"]["out_channels"] == 3 and detail["map_units"]["geometry_scale"] == 0.5
    mask = bundle.array(DetailNames.MASK)
    assert mask.shape == (R, R) and mask.dtype == np.uint8 and 0 < mask.sum() < R * R
    assert bundle.array(DetailNames.MEAN_GEOMETRY).shape == (3, R, R)
    # a wrong kind is refused, the bundle untouched
    before = (bundle_copy / "manifest.json").read_text()
    assert main(["detail", "--bundle", str(bundle_copy), "--exp", str(files["detail"])]) == 1
    assert "holds a detail generator, not exp" in caplog.text
    assert (bundle_copy / "manifest.json").read_text() == before
    assert main(["detail", "--bundle", str(bundle_copy)]) == 1
    # --remove gives back the base bundle: the same manifest, the same files
    assert main(["detail", "--bundle", str(bundle_copy), "--remove"]) == 0
    assert json.loads((bundle_copy / "manifest.json").read_text()) == base_manifest
    assert sorted(p.relative_to(bundle_copy) for p in bundle_copy.rglob("*")) == base_files
    load_bundle(bundle_copy).check_graphs()
    assert main(["detail", "--bundle", str(bundle_copy), "--remove"]) == 0  # nothing to remove: a no-op
    assert main(["detail", "--bundle", str(bundle_copy), "--remove", "--exp", str(files["exp"])]) == 1


def test_fv_export_detail_refusals_leave_the_bundle_as_it_was(bundle_copy, tmp_path, caplog, monkeypatch):
    import fv_export.detail_bundle as detail_bundle
    from fv_export.onnx_graphs import ExportError

    units = {"geometry_scale": 0.5, "texture": "2t-1"}
    files = {kind: tmp_path / f"{kind}.pt" for kind in ("detail", "exp")}
    for kind, path in files.items():
        save_generator(path, tiny_generator(kind), kind, units, {})
    before = {p.relative_to(bundle_copy): p.read_bytes() for p in bundle_copy.rglob("*") if p.is_file()}

    def unchanged():
        after = {p.relative_to(bundle_copy): p.read_bytes() for p in bundle_copy.rglob("*") if p.is_file()}
        assert after == before
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no scratch left
        load_bundle(bundle_copy).check_graphs()

    assert main(["detail", "--bundle", str(bundle_copy), "--exp", str(files["exp"])]) == 1
    assert "G_exp needs G_detail" in caplog.text
    unchanged()
    other = tmp_path / "other_units.pt"
    save_generator(other, tiny_generator("exp"), "exp", {**units, "geometry_scale": 1.0}, {})
    assert main(["detail", "--bundle", str(bundle_copy), "--detail", str(files["detail"]), "--exp", str(other)]) == 1
    assert "different map units" in caplog.text
    unchanged()

    def broken(*args, **kwargs):  # a graph that differs from torch, found after files were written
        raise ExportError("graph detail_vjp: differs from torch autograd")

    monkeypatch.setattr(detail_bundle, "check_generator_graphs", broken)
    assert main(["detail", "--bundle", str(bundle_copy), "--detail", str(files["detail"])]) == 1
    assert "differs from torch autograd" in caplog.text
    unchanged()


def test_a_vjp_graph_of_other_weights_is_refused(traced, rng, tmp_path):
    from fv_export.onnx_graphs import ExportError

    kind, g, paths, _ = traced
    other = tiny_generator(kind, seed=7)  # same shapes, other weights: every gradient differs
    # the traced graphs take the weights as inputs made external data (weights_to_external), so
    # the VJP graph traced from ``other`` is this one reading ``other``'s flat weights
    (tmp_path / "arrays").mkdir()
    flat, table = weight_table(other)
    assert table == weight_table(g)[1]
    np.save(tmp_path / "arrays" / "w.npy", flat)
    shutil.copyfile(paths["vjp"], tmp_path / "vjp.onnx")
    mask = torch.from_numpy(_mask().astype(np.float32))[None, None]
    with pytest.raises(ExportError, match=f"graph g_{kind}_vjp differs from torch"):
        check_generator_graphs(g, kind, mask, {**paths, "vjp": tmp_path / "vjp.onnx"}, rng, n=1)
