"""The landmark refiner's network and its ONNX graph in a bundle.

:class:`LandmarkRefiner` moves MediaPipe's 468 landmarks onto the bundle's landmark embedding
(trained by :mod:`fv_training.refiner.landmark_refiner`; run by :mod:`fv_runtime.refine`). On the
192 x 192 crop of MediaPipe's second landmark pass:

- a convolutional trunk: a 4 x 4 stride-4 stem, then three stages of two 3 x 3 convolutions
  (the first of stride 2); feature maps of 48, 24, 12 and 6 pixels (batch norm, ReLU);
- per landmark, the 24- and 12-pixel maps bilinearly sampled at MediaPipe's point
  (``grid_sample``), a learnt landmark code, the pooled global feature and the point itself go
  through one shared MLP to a 3-d offset (x, y and relative depth, crop pixels);
- plus a linear map from the global feature to all 468 offsets (the pose-dependent part);
- a second, finer stage (a cascade step): at the first stage's points, a 3 x 3 neighbourhood
  of the 48-pixel map (4-pixel spacing) and the 24-pixel map are sampled and, with the first
  stage's hidden features, go through a second shared MLP to a residual offset.

The output is MediaPipe's points plus both offsets. :func:`add_refiner_graph` traces it (batch
1, the runtime's layout), checks onnxruntime against torch, and adds it to an existing bundle
(graph file, manifest entry, sha256), replacing an older refiner.
"""

from __future__ import annotations

import logging
import os
import pickle
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch import nn
from torch.nn import functional as F

from fv_runtime.atomic import write_text_atomic
from fv_runtime.bundle import load_bundle, sha256_file
from fv_runtime.contract import MANIFEST_NAME, GraphSpec, Names, TensorSpec

from .onnx_graphs import ExportError, amend_manifest, export_module, finish_graph

log = logging.getLogger(__name__)

CROP = 192  # MediaPipe's landmark crop side
N_LANDMARKS = 468
OFFSET_UNIT = 4.0  # crop pixels per unit of the first stage's output
FINE_OFFSET_UNIT = 1.0  # crop pixels per unit of the second stage's output
FINE_TAPS = tuple((dx, dy) for dy in (-4.0, 0.0, 4.0) for dx in (-4.0, 0.0, 4.0))  # crop pixels
PARITY_TOLERANCE_PX = 1e-3
GRAPH_SPEC = GraphSpec(
    file=f"{Names.LANDMARK_REFINER}.onnx", role="forward",
    inputs=(TensorSpec("image", "float32", (1, CROP, CROP, 3)), TensorSpec("landmarks", "float32", (N_LANDMARKS, 3))),
    outputs=(TensorSpec("refined", "float32", (N_LANDMARKS, 3)),),
)


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, (k - 1) // 2 if k % 2 else 0, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class LandmarkRefiner(nn.Module):
    """``(image [B, 192, 192, 3] float32 in [0, 1], landmarks [B, 468, 3] crop pixels) ->
    refined [B, 468, 3]``; NHWC like MediaPipe's input, points as OpenCV pixel indices."""

    def __init__(self, width: tuple[int, int, int, int] = (24, 48, 96, 128), code: int = 32, hidden: int = 96):
        super().__init__()
        w1, w2, w3, w4 = width
        self.stem = _conv(3, w1, 4, 4)                                               # 48
        self.stage2 = nn.Sequential(_conv(w1, w2, 3, 2), _conv(w2, w2))              # 24
        self.stage3 = nn.Sequential(_conv(w2, w3, 3, 2), _conv(w3, w3))              # 12
        self.stage4 = nn.Sequential(_conv(w3, w4, 3, 2), _conv(w4, w4))              # 6
        # the shared MLP's first layer, split by input so that per-face and per-landmark terms
        # are computed once and broadcast: local features, global feature, landmark code, point
        self.in_local = nn.Linear(w2 + w3, hidden)
        self.in_global = nn.Sequential(nn.Linear(w4, 64), nn.ReLU(inplace=True), nn.Linear(64, hidden, bias=False))
        self.codes = nn.Parameter(torch.randn(N_LANDMARKS, code) * 0.1)
        self.in_code = nn.Linear(code, hidden, bias=False)
        self.in_point = nn.Linear(3, hidden, bias=False)
        self.mlp = nn.Sequential(nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(inplace=True),  # h is reused
                                 nn.Linear(hidden, 3))
        self.global_head = nn.Linear(w4, N_LANDMARKS * 3)
        # the second stage: fine local features at the first stage's points, its hidden state
        self.fine_local = nn.Linear(len(FINE_TAPS) * w1 + w2, hidden)
        self.fine_state = nn.Linear(hidden, hidden, bias=False)
        self.fine_code = nn.Linear(code, hidden, bias=False)
        self.fine_mlp = nn.Sequential(nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                                      nn.Linear(hidden, 3))
        for head in (self.mlp[-1], self.global_head, self.fine_mlp[-1]):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self.register_buffer("mean_rgb", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1))
        self.register_buffer("taps", torch.tensor(FINE_TAPS, dtype=torch.float32) * (2.0 / CROP))

    @staticmethod
    def _sample(feature: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """``feature [B, C, h, w]`` at ``grid [B, 468, k, 2]`` (normalised) -> ``[B, 468, k * C]``."""
        s = F.grid_sample(feature, grid, mode="bilinear", padding_mode="border", align_corners=False)  # [B,C,468,k]
        return s.permute(0, 2, 3, 1).reshape(grid.shape[0], grid.shape[1], -1)

    @staticmethod
    def _grid(points: torch.Tensor) -> torch.Tensor:
        """``[B, 468, >=2]`` crop pixels (OpenCV indices) -> ``[B, 468, 1, 2]`` ``grid_sample`` coordinates."""
        return ((points[:, :, :2] + 0.5) * (2.0 / CROP) - 1.0).unsqueeze(2)

    def stages(self, image: torch.Tensor, landmarks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both stages' points: (first ``[B, 468, 3]``, final ``[B, 468, 3]``)."""
        x = image.permute(0, 3, 1, 2) - self.mean_rgb
        f1 = self.stem(x)
        f2 = self.stage2(f1)
        f3 = self.stage3(f2)
        f4 = self.stage4(f3)
        g = f4.mean(dim=(2, 3))                                    # [B, w4]
        b = landmarks.shape[0]
        grid = self._grid(landmarks)
        local = torch.cat([self._sample(f2, grid), self._sample(f3, grid)], 2)   # [B, 468, w2 + w3]
        point = landmarks * (2.0 / CROP) - torch.tensor([1.0, 1.0, 0.0])
        h = (self.in_local(local) + self.in_global(g).unsqueeze(1) + self.in_code(self.codes).unsqueeze(0)
             + self.in_point(point))
        first = landmarks + OFFSET_UNIT * (self.mlp(h) + self.global_head(g).view(b, N_LANDMARKS, 3))
        centre = self._grid(first.detach())
        fine = torch.cat([self._sample(f1, centre + self.taps), self._sample(f2, centre)], 2)
        h2 = self.fine_local(fine) + self.fine_state(torch.relu(h)) + self.fine_code(self.codes).unsqueeze(0)
        return first, first + FINE_OFFSET_UNIT * self.fine_mlp(h2)

    def forward(self, image: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
        return self.stages(image, landmarks)[1]


class _OneFace(nn.Module):
    """The runtime's layout: ``(image [1, 192, 192, 3], landmarks [468, 3]) -> [468, 3]``."""

    def __init__(self, net: LandmarkRefiner):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
        return self.net(image, landmarks.unsqueeze(0))[0]


def save_refiner(model: LandmarkRefiner, path: Path | str, report: dict) -> None:
    """Write the weights and the training report (``torch.save``; written via a temporary file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"state_dict": model.state_dict(), "report": report}, tmp)
    tmp.replace(path)


def load_refiner(path: Path | str) -> tuple[LandmarkRefiner, dict]:
    """``(model in eval mode, report)`` from :func:`save_refiner`'s file."""
    model = LandmarkRefiner()
    try:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
        model.load_state_dict(blob["state_dict"])
        report = dict(blob["report"])
    except FileNotFoundError:
        raise ExportError(f"{path} does not exist") from None
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, pickle.UnpicklingError) as exc:
        raise ExportError(f"{path} is not a landmark refiner file (fv-train refiner): {exc}") from None
    return model.eval(), report


def add_refiner_graph(net: LandmarkRefiner, bundle_dir: Path | str, seed: int = 0, provenance: dict | None = None) -> float:
    """Trace ``net`` into ``bundle_dir`` as the ``landmark_refiner`` graph.

    The graph is checked against torch on 4 random inputs (landmarks of a face-sized layout,
    random images) before the manifest names it; the bundle stays valid at every step (the
    graph file is new, the manifest is replaced atomically).

    Returns the largest onnxruntime - torch difference in crop pixels.

    Raises:
        ExportError: the traced graph differs from torch by more than 1e-3 pixels.
    """
    bundle = load_bundle(bundle_dir)
    root = bundle.root
    module = _OneFace(net.eval())
    rng = np.random.default_rng(seed)

    def inputs():
        pts = np.c_[rng.uniform(40, 150, (N_LANDMARKS, 2)), rng.normal(0, 10, N_LANDMARKS)].astype(np.float32)
        return rng.random((1, CROP, CROP, 3), np.float32), pts

    image, pts = inputs()
    with torch.no_grad():
        proto = export_module(module, (torch.from_numpy(image), torch.from_numpy(pts)), ["image", "landmarks"], ["refined"])
    path = root / GRAPH_SPEC.file
    tmp = root / f".{GRAPH_SPEC.file}.tmp"
    finish_graph(proto, Names.LANDMARK_REFINER, tmp)
    session = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    worst = 0.0
    for _ in range(4):
        image, pts = inputs()
        with torch.no_grad():
            want = module(torch.from_numpy(image), torch.from_numpy(pts)).numpy()
        (got,) = session.run(["refined"], {"image": image, "landmarks": pts})
        worst = max(worst, float(np.abs(got - want).max()))
    if not worst <= PARITY_TOLERANCE_PX:
        tmp.unlink()
        raise ExportError(f"landmark refiner: onnxruntime differs from torch by {worst:.3g} px (> {PARITY_TOLERANCE_PX})")
    os.replace(tmp, path)
    manifest = amend_manifest(bundle.manifest, {Names.LANDMARK_REFINER: GRAPH_SPEC}, {GRAPH_SPEC.file: sha256_file(path)},
                              {"landmark_refiner": provenance or {}})
    write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    load_bundle(root).check_graphs()
    log.info("added %s to %s (%d bytes, parity %.2g px)", GRAPH_SPEC.file, root, path.stat().st_size, worst)
    return worst


__all__ = ["CROP", "GRAPH_SPEC", "LandmarkRefiner", "N_LANDMARKS", "add_refiner_graph", "load_refiner", "save_refiner"]
