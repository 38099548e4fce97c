"""ONNX graphs of a detail generator (paper §4.2, §4.3; docs/design.md §4): what fitting
phases 2 and 3 and other apps run.

For a generator of kind ``k`` (``"detail"``: ``G_detail``, latent input ``z_detail``; ``"exp"``:
``G_exp``, ``z_exp``), batch 1, maps ``NCHW``:

- ``g_{k}_encoder`` (role ``forward``): ``condition [1, 6, R, R]`` -> ``feature_4 ... feature_R``
  (``[1, c_r, r, r]``), the encoder's multi-scale features (the encoder does not depend on z or
  the noise: a fit runs it once);
- ``g_{k}_forward`` (``forward``): ``z_k [1, z_dim]``, ``noise_0 ... noise_{L-1}`` (``[1, 1, r,
  r]``) and ``condition`` -> ``maps [1, C, R, R]`` (encoder included: what an app calls to make
  maps);
- ``g_{k}_vjp`` (role ``vjp``): ``z_k``, the noise maps, the features, ``condition`` and
  ``grad_maps [1, C, R, R]`` -> ``maps`` and ``grad_z_k``, ``grad_noise_*``: the maps and the
  vector-Jacobian product ``grad_maps^T d maps / d (z, noise)``, traced with
  ``torch.func.vjp`` under ``make_fx`` and :func:`~fv_export.decompositions.gradient_decompositions`.

The maps are multiplied by the UV mask, a constant of the graphs. The generator's weights are
stored once, as one flat ``float32`` array of the bundle (``g_{kind}_weights``,
:meth:`~fv_runtime.contract.DetailNames.weights`), which the three graphs
reference as external data at each tensor's offset (like the bases of the base model's graphs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from torch.func import vjp
from fv_runtime.contract import DetailNames
from torch.fx.experimental.proxy_tensor import make_fx

from .decompositions import gradient_decompositions
from .detail_networks import ConditionalGenerator
from .onnx_graphs import OPSET, ExportError, npy_data_offset, quiet_tracing

VJP_TOLERANCE = 1e-4
FORWARD_TOLERANCE = 1e-4
# Kinks. A leaky ReLU whose input lies within float32 rounding of 0 may take the other slope in
# onnxruntime than in torch: the gradient of the noise texel below it then differs by up to ~10 %
# of its output's largest, and everything upstream of it by up to about 1e-2. A trained 128 x 128
# generator has about a million activations and such a kink in one random input of six to eight
# (measured on the cpu preset at step 250). So the VJP's error of one input is its worst output's
# error at VJP_QUANTILE of the elements (relative to the output's largest), which passes most
# kinks at the top resolution, and at least half of the inputs (VJP_INPUTS) must be within
# VJP_TOLERANCE: with one input in six at a kink, a correct graph fails about one export in
# 200 (five kinks in eight inputs; --seed draws others); a wrong graph (weights, decomposition) is off by far more on every input.
VJP_QUANTILE = 0.999
VJP_INPUTS = 8


@dataclass(frozen=True)
class GraphNames:
    """The input and output names of one generator's graphs (the rules:
    :class:`fv_runtime.contract.DetailNames`)."""

    kind: str
    n_noise: int
    resolutions: tuple[int, ...]

    @property
    def z(self) -> str:
        return DetailNames.z(self.kind)

    @property
    def noise(self) -> tuple[str, ...]:
        return tuple(DetailNames.noise(i) for i in range(self.n_noise))

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(DetailNames.feature(r) for r in self.resolutions)

    def graph(self, what: str) -> str:
        """``g_{kind}_{what}`` for ``what`` in encoder, forward, vjp."""
        return DetailNames.graph(self.kind, what)


def graph_names(generator: ConditionalGenerator, kind: str) -> GraphNames:
    cfg = generator.cfg
    return GraphNames(kind, len(cfg.noise_shapes), cfg.resolutions)


def weight_table(generator: ConditionalGenerator) -> tuple[np.ndarray, dict[str, tuple[int, tuple[int, ...]]]]:
    """The generator's parameters and buffers as one flat ``float32`` array and ``{name:
    (element offset, shape)}``."""
    parts, table, offset = [], {}, 0
    for name, t in generator.state_dict().items():
        a = t.detach().cpu().numpy().astype(np.float32).ravel()
        table[name] = (offset, tuple(t.shape))
        parts.append(a)
        offset += a.size
    return np.concatenate(parts), table


def _weight_input(name: str) -> str:
    return "w." + name


class _Functional:
    """The generator's pieces as functions of explicit weights (so that tracing makes them graph
    inputs, then external data)."""

    def __init__(self, generator: ConditionalGenerator, mask: torch.Tensor):
        self.g, self.mask = generator, mask
        self.names = list(generator.state_dict())

    def encoder(self, condition, *weights):
        return tuple(_call_method(self.g, dict(zip(self.names, weights)), "encode", condition))

    def forward(self, z, condition, noise, weights):
        params = dict(zip(self.names, weights))
        feats = _call_method(self.g, params, "encode", condition)
        return _call_method(self.g, params, "synthesize_z", z, feats, list(noise), condition, self.mask)

    def synth(self, z, noise, feats, condition, weights):
        return _call_method(self.g, dict(zip(self.names, weights)), "synthesize_z", z, list(feats), list(noise),
                            condition, self.mask)


class _Method(torch.nn.Module):
    """``forward`` is ``module.<method>``: so that :func:`torch.func.functional_call` can call any
    method with replaced weights."""

    def __init__(self, module: torch.nn.Module, method: str):
        super().__init__()
        self.inner, self.method = module, method

    def forward(self, *args):
        return getattr(self.inner, self.method)(*args)


def _call_method(module: torch.nn.Module, params: dict, method: str, *args):
    """``module.<method>(*args)`` with its parameters and buffers replaced by ``params``."""
    from torch.func import functional_call

    return functional_call(_Method(module, method), {f"inner.{k}": v for k, v in params.items()}, args)


def _export(fn, args: tuple, input_names: list[str], output_names: list[str], decompose: bool) -> onnx.ModelProto:
    with quiet_tracing():
        gm = make_fx(fn, decomposition_table=gradient_decompositions() if decompose else None)(*args)
        program = torch.onnx.export(gm, args, dynamo=True, optimize=False, opset_version=OPSET,
                                    input_names=input_names, output_names=output_names)
    proto = program.model_proto
    if [i.name for i in proto.graph.input] != input_names:
        raise ExportError(f"traced inputs {[i.name for i in proto.graph.input][:5]}... differ from the names given")
    return proto


def weights_to_external(model: onnx.ModelProto, table: dict[str, tuple[int, tuple[int, ...]]], location: str,
                        npy_path: Path) -> None:
    """Turn the weight inputs (``w.<name>``) of ``model`` into initializers stored in the flat
    ``.npy`` at ``npy_path`` (``location`` relative to the graph), each at its offset; weights the
    graph does not use are dropped."""
    base = npy_data_offset(npy_path)
    used = {i for node in model.graph.node for i in node.input} | {o.name for o in model.graph.output}
    keep = []
    for inp in model.graph.input:
        name = inp.name.removeprefix("w.")
        if not inp.name.startswith("w.") or name not in table:
            keep.append(inp)
            continue
        if inp.name not in used:  # a weight this graph does not need (the encoder's in the vjp graph)
            continue
        offset, shape = table[name]
        init = onnx.TensorProto(name=inp.name, data_type=onnx.TensorProto.FLOAT, dims=list(shape))
        init.data_location = onnx.TensorProto.EXTERNAL
        size = int(np.prod(shape)) if shape else 1
        for key, value in (("location", location), ("offset", str(base + 4 * offset)), ("length", str(4 * size))):
            entry = init.external_data.add()
            entry.key, entry.value = key, value
        model.graph.initializer.append(init)
    del model.graph.input[:]
    model.graph.input.extend(keep)


def trace_generator_graphs(generator: ConditionalGenerator, kind: str, mask: np.ndarray
                           ) -> dict[str, tuple[onnx.ModelProto, list[str], list[str]]]:
    """Trace the three graphs of the module docstring: ``{graph name: (model with weight inputs
    still inputs, data input names, output names)}``."""
    g = generator.eval()
    names = graph_names(g, kind)
    cfg = g.cfg
    R = cfg.resolution
    m = torch.from_numpy(np.asarray(mask, np.float32)).reshape(1, 1, R, R)
    f = _Functional(g, m)
    weights = [t.detach().clone() for t in g.state_dict().values()]
    w_names = [_weight_input(n) for n in g.state_dict()]
    gen = torch.Generator().manual_seed(0)
    cond = torch.randn(1, cfg.in_channels, R, R, generator=gen) * m
    z = torch.randn(1, cfg.z_dim, generator=gen)
    noise = g.random_noise(1, gen)
    with torch.no_grad():
        feats = list(g.encode(cond))
    cot = torch.randn(1, cfg.out_channels, R, R, generator=gen)
    out = {}

    def enc(condition, *w):
        return f.encoder(condition, *w)

    out[names.graph("encoder")] = (_export(enc, (cond, *weights), ["condition", *w_names], list(names.features), False),
                                   ["condition"], list(names.features))
    n_noise = len(noise)

    def fwd(z, condition, *rest):
        return f.forward(z, condition, rest[:n_noise], rest[n_noise:])

    data = [names.z, "condition", *names.noise]
    out[names.graph("forward")] = (_export(fwd, (z, cond, *noise, *weights), data + w_names, ["maps"], False), data,
                                   ["maps"])
    n_feat = len(feats)

    def grad(z, condition, grad_maps, *rest):
        noise_, feats_, w = rest[:n_noise], rest[n_noise:n_noise + n_feat], rest[n_noise + n_feat:]
        maps, pullback = vjp(lambda zz, *nn: f.synth(zz, nn, feats_, condition, w), z, *noise_)
        return (maps, *pullback(grad_maps))

    data = [names.z, "condition", "grad_maps", *names.noise, *names.features]
    outputs = ["maps", f"grad_{names.z}", *[f"grad_{n}" for n in names.noise]]
    out[names.graph("vjp")] = (_export(grad, (z, cond, cot, *noise, *feats, *weights), data + w_names, outputs, True),
                               data, outputs)
    return out


def torch_vjp(generator: ConditionalGenerator, mask: torch.Tensor, z, condition, grad_maps, noise, features):
    """The reference of the ``vjp`` graph by plain autograd: ``[maps, grad_z, *grad_noise]``."""
    z = z.clone().requires_grad_(True)
    noise = [n.clone().requires_grad_(True) for n in noise]
    maps = generator.synthesize_z(z, list(features), noise, condition, mask)
    grads = torch.autograd.grad(maps, [z, *noise], grad_maps)
    return [maps.detach(), *grads]
