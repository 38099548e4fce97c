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

from fv_export.grad_graphs import STAGES
from fv_runtime.bundle import Bundle, load_bundle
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
        stage = STAGES[name]
        params = [torch.from_numpy(np.array(feeds[p], np.float32)).requires_grad_(True) for p in stage.params]
        data = [torch.from_numpy(np.array(feeds[d])) for d in stage.data]
        loss, aux = stage.loss(*params, *data, *(self.arrays[a] for a in stage.arrays))
        grads = torch.autograd.grad(loss, params)
        aux = aux if isinstance(aux, tuple) else (aux,)
        return [loss.detach().numpy()] + [g.numpy() for g in grads] + [a.detach().numpy() for a in aux]


def reference_fitter(bundle=None, config: FitConfig | None = None, threads: int | None = None) -> Fitter:
    """A :class:`~fv_runtime.fitting.Fitter` whose gradient steps run in torch."""
    bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    return Fitter(bundle, config, backend=TorchBackend(bundle, threads))
