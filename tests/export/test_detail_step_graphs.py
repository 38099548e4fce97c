"""The fused step graphs of fitting phases 2 and 3 (``g_detail_step``, ``g_exp_step``; contract
1.5): against torch autograd on fresh random inputs, their inputs and outputs, the weights
shared with the generators' other graphs, and ``fv-export detail --step-graphs`` refusals."""

import numpy as np
import onnx
import pytest

from fv_export.cli import main
from fv_export.detail_bundle import generator_from_bundle
from fv_export.detail_step_graphs import StepConstants, check_step_graph, random_feeds
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import CONTRACT_VERSION, DetailNames, Names
from fv_runtime.detail_model import DetailModel


@pytest.fixture(scope="module")
def bundle(default_detail_bundle_dir):
    return load_bundle(default_detail_bundle_dir)


def _constants(bundle):
    d = DetailModel(bundle)
    return d, StepConstants(d.layout, bundle.array(DetailNames.MEAN_GEOMETRY), d.geometry_scale)


def _arrays(bundle):
    return bundle.array(Names.MEAN_SHAPE), bundle.array(Names.LM_VERTICES), bundle.array(Names.LM_BARY)


@pytest.mark.parametrize("kind", ["detail", "exp"])
def test_step_graphs_match_torch_autograd_on_fresh_inputs(bundle, kind, rng):
    d, c = _constants(bundle)
    g = generator_from_bundle(bundle, kind)
    spec = bundle.manifest.graphs[DetailNames.graph(kind, "step")]
    errors = check_step_graph(bundle.root / spec.file, g, kind, c, d.layout, _arrays(bundle), rng, n=3)
    assert errors["loss"] <= 1e-4 and errors["maps"] <= 1e-4 and errors["grad"] <= 1e-4, errors


@pytest.mark.parametrize("kind", ["detail", "exp"])
def test_step_graph_is_the_chain_of_forward_fit_detail_and_vjp(bundle, kind, rng):
    """The fused graph's loss and gradients are those of the bundle's chained graphs (forward,
    fit_detail, the map units and the albedo's clip by hand, VJP) at the same pixels."""
    d, c = _constants(bundle)
    g = generator_from_bundle(bundle, kind)
    feeds = random_feeds(g, kind, c, d.layout, _arrays(bundle), rng, 700)
    n_noise = len(g.cfg.noise_shapes)
    latent = type(d.random_latent(kind, rng))(feeds[DetailNames.z(kind)],
                                              tuple(feeds[DetailNames.noise(i)] for i in range(n_noise)))
    feats = [feeds[DetailNames.feature(r)] for _, r, _ in bundle.manifest.model["detail"]["generators"][kind]["feature_shapes"]]
    extra = feeds["offset_map" if kind == "detail" else "texel_albedo"]
    data = {t.name: feeds[t.name] for t in bundle.manifest.graphs["fit_detail"].inputs
            if t.name not in ("texel_positions", "texel_albedo")}
    loss, gz, gn, maps = d.step(kind, feeds["condition"], feats, latent, extra, data)

    chain_maps = d.generate(kind, feeds["condition"], latent)
    rows, cols = d.layout.texel[:, 0], d.layout.texel[:, 1]
    geometry = chain_maps[:, :3] + (extra if kind == "detail" else 0.0)
    albedo = np.clip((chain_maps[0, 3:6, rows, cols] + 1) * 0.5, 0, 1) if kind == "detail" else extra
    out = bundle.session("fit_detail").run(None, {**data, "texel_positions": d.texel_positions(geometry),
                                                  "texel_albedo": albedo.astype(np.float32)})
    grad_maps = np.zeros_like(chain_maps)
    grad_maps[0, :3, rows, cols] = out[1] / d.geometry_scale
    if kind == "detail":
        grad_maps[0, 3:6, rows, cols] = np.where(np.abs(chain_maps[0, 3:6, rows, cols]) < 1.0, out[2] * 0.5, 0.0)
    _, cz, cn = d.vjp(kind, feeds["condition"], feats, latent, grad_maps)
    np.testing.assert_allclose(maps, chain_maps, rtol=0, atol=1e-5 * np.abs(chain_maps).max())
    assert loss == pytest.approx(float(out[0]), rel=1e-5)
    for a, b in zip([gz, *gn], [cz, *cn]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * np.abs(b).max() + 1e-12)


def test_step_graphs_share_the_generators_weights_and_name_their_io(bundle):
    m = bundle.manifest
    assert m.contract_version == CONTRACT_VERSION == "1.5"
    for kind in ("detail", "exp"):
        spec = m.graphs[DetailNames.graph(kind, "step")]
        assert spec.role == "grad"
        ins = [t.name for t in spec.inputs]
        n_noise = len(m.model["detail"]["generators"][kind]["noise_shapes"])
        assert ins[:1 + n_noise + 1] == [DetailNames.z(kind), *(DetailNames.noise(i) for i in range(n_noise)), "condition"]
        assert ("offset_map" if kind == "detail" else "texel_albedo") in ins and "pixel_xy" in ins
        assert [t.name for t in spec.outputs] == ["loss", f"grad_z_{kind}", *(f"grad_noise_{i}" for i in range(n_noise)),
                                                  "maps"]
        model = onnx.load(bundle.root / spec.file, load_external_data=False)
        locations = {e.value for t in model.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL
                     for e in t.external_data if e.key == "location"}
        assert locations == {m.arrays[DetailNames.weights(kind)].file}  # no second copy of the weights
    bundle.check_graphs()


def test_step_graphs_need_a_detail_model(tiny_bundle_dir, detail_bundle_dir, caplog):
    assert main(["detail", "--bundle", str(tiny_bundle_dir), "--step-graphs"]) != 0
    assert "has no detail model" in caplog.text
    assert main(["detail", "--bundle", str(detail_bundle_dir), "--step-graphs"]) != 0
    assert "no landmark embedding" in caplog.text
    assert main(["detail", "--bundle", str(detail_bundle_dir), "--step-graphs", "--remove"]) != 0
