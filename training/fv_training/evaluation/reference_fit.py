"""The torch reference fitter: the runtime's fitting loop with every gradient-graph step
computed by torch autograd over the same loss functions (:mod:`fv_export.grad_graphs`)
instead of onnxruntime. Used by the gradient tests and ``benchmarks/fit_speed.py``.

Everything else (detection, crop, initial pose, rasterization, pixel sampling, Adam) is the
runtime's own code, so the two fitters differ only in how the loss and its gradients are
evaluated, and a fit through both gives the same result up to float rounding.
"""

from __future__ import annotations

import numpy as np
import torch

from fv_export import detail_fit_graph
from fv_export.grad_graphs import STAGES
from fv_runtime.bundle import Bundle, load_bundle
from fv_runtime.contract import DetailNames
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter


class TorchBackend:
    """``backend(graph_name, feeds) -> [loss, *grads, *aux]`` through torch autograd.

    Args:
        bundle: the bundle whose arrays the losses use (bases kept in their stored dtype).
        threads: torch intra-op threads (``None`` leaves torch's default).
    """

    def __init__(self, bundle: Bundle, threads: int | None = None):
        names = {a for stage in STAGES.values() for a in stage.arrays}
        self.arrays = {a: torch.from_numpy(np.array(bundle.array(a))) for a in names}
        if threads:
            torch.set_num_threads(threads)

    def __call__(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        stage = detail_fit_graph.STAGE if name == detail_fit_graph.NAME else STAGES[name]
        params = [torch.from_numpy(np.array(feeds[p], np.float32)).requires_grad_(True) for p in stage.params]
        data = [torch.from_numpy(np.array(feeds[d])) for d in stage.data]
        loss, aux = stage.loss(*params, *data, *(self.arrays[a] for a in stage.arrays))
        grads = torch.autograd.grad(loss, params)
        aux = aux if isinstance(aux, tuple) else (aux,)
        return [loss.detach().numpy()] + [g.numpy() for g in grads] + [a.detach().numpy() for a in aux]


class TorchDetailEngine:
    """``engine(graph_name, feeds) -> outputs`` of the detail generators' graphs (``g_<kind>_encoder``,
    ``_forward``, ``_vjp``, ``_step``) in torch: the bundle's generators rebuilt as modules
    (:func:`fv_export.detail_bundle.generator_from_bundle`), the VJP by autograd."""

    def __init__(self, bundle: Bundle):
        from fv_export.detail_bundle import generator_from_bundle

        detail = bundle.manifest.model.get("detail", {})
        self.generators = {k: generator_from_bundle(bundle, k) for k in detail.get("generators", {})}
        self.mask = torch.from_numpy(np.asarray(bundle.array(DetailNames.MASK), np.float32))[None, None]
        self.constants = None
        if self.generators:  # the fused step graphs' constants (fv_export.detail_step_graphs)
            from fv_export.detail_step_graphs import StepConstants
            from fv_runtime.uv_maps import bundle_layout

            self.constants = StepConstants(bundle_layout(bundle, int(detail["resolution"])),
                                           bundle.array(DetailNames.MEAN_GEOMETRY),
                                           float(detail["map_units"]["geometry_scale"]))

    def __call__(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        _, kind, what = name.split("_", 2)
        g = self.generators[kind]
        if what == "step":  # the fused step: the same torch function the graph was traced from, by autograd
            from fv_export.detail_step_graphs import torch_step

            return torch_step(g, kind, self.constants, feeds)
        t = {k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items()}
        noise = [t[DetailNames.noise(i)] for i in range(len(g.cfg.noise_shapes))] if DetailNames.noise(0) in t else []
        if what == "encoder":
            with torch.no_grad():
                return [f.numpy() for f in g.encode(t["condition"])]
        if what == "forward":
            with torch.no_grad():
                return [g.synthesize_z(t[DetailNames.z(kind)], g.encode(t["condition"]), noise, t["condition"], self.mask).numpy()]
        z = t[DetailNames.z(kind)].clone().requires_grad_(True)
        noise = [n.clone().requires_grad_(True) for n in noise]
        feats = [t[DetailNames.feature(r)] for r in g.cfg.resolutions]
        maps = g.synthesize_z(z, feats, noise, t["condition"], self.mask)
        grads = torch.autograd.grad(maps, [z, *noise], t["grad_maps"])
        return [maps.detach().numpy(), *(x.numpy() for x in grads)]


def reference_fitter(bundle=None, config: FitConfig | None = None, threads: int | None = None) -> Fitter:
    """A :class:`~fv_runtime.fitting.Fitter` whose gradient steps (and, with a detail model, the
    generators' graphs) run in torch."""
    bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    engine = TorchDetailEngine(bundle) if bundle.manifest.model.get("detail") else None
    return Fitter(bundle, config, backend=TorchBackend(bundle, threads), detail_engine=engine)
