"""The landmark refiner: a small CNN that moves MediaPipe's 468 landmarks onto the embedding.

MediaPipe's mesh points are not where the bundle's landmark embedding puts them on a given face:
they carry the pose well but little of the identity (on our renders they are 3.6 % of the
inter-ocular distance from the embedding's points on the true surface, more than the mean face
projected with the true pose). The refiner learns the correction from synthetic photos with
known geometry (:mod:`fv_training.refiner.refiner_data`).

The network is :class:`fv_export.refiner_graph.LandmarkRefiner` (the exporter owns the graph).
:func:`train_refiner` fits it with a weighted smooth-L1 loss on the truth, in % of the
inter-ocular distance, on both of its stages' points (deep supervision of the cascade), with
photometric augmentation (gain, gamma, offset, noise, blur); validation is on held-out
identities. ``save_refiner`` / ``load_refiner`` keep the weights (:mod:`fv_export.refiner_graph`);
``fv-export refiner`` adds the graph to a bundle.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from fv_runtime.detect import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
from fv_export.refiner_graph import N_LANDMARKS, LandmarkRefiner
from torch.nn import functional as F

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefinerTrainConfig:
    """Options of :func:`train_refiner`.

    Attributes:
        epochs: passes over the training samples.
        batch: samples per step.
        lr: AdamW peak step size (one-cycle schedule).
        weight_decay: AdamW weight decay.
        w_depth: weight of the relative-depth coordinate in the loss.
        w_first: weight of the first stage's points in the loss (the final points weigh 1).
        val_fraction: share of the identities held out for validation.
        seed: torch and shuffling seed.
        threads: torch CPU threads.
    """

    epochs: int = 8
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    w_depth: float = 0.3
    w_first: float = 0.5
    val_fraction: float = 0.1
    seed: int = 0
    threads: int = 2


def augment(image: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric augmentation of ``[B, H, W, 3]`` images in [0, 1]: per-channel gain and
    offset, gamma, Gaussian noise, and a 3 x 3 blur for a third of the batch."""
    b = image.shape[0]
    r = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    gain = 0.75 + 0.5 * r(b, 1, 1, 3)
    offset = 0.1 * (r(b, 1, 1, 3) - 0.5)
    gamma = torch.exp(0.4 * (r(b, 1, 1, 1) - 0.5))
    x = (image.clamp(1e-4, 1.0) ** gamma) * gain + offset
    x = x + (0.03 * r(b, 1, 1, 1)) * torch.randn(x.shape, generator=gen)
    blur = r(b) < 1 / 3
    if blur.any():
        y = x[blur].permute(0, 3, 1, 2)
        y = F.avg_pool2d(F.pad(y, (1, 1, 1, 1), mode="replicate"), 3, 1)
        x[blur] = y.permute(0, 2, 3, 1)
    return x.clamp(0.0, 1.0)


def iod_px(points: np.ndarray | torch.Tensor):
    """Inter-ocular distance (outer eye corners, MediaPipe 33 and 263) of ``[..., 468, >=2]`` points."""
    d = points[..., LEFT_EYE_OUTER, :2] - points[..., RIGHT_EYE_OUTER, :2]
    return (d ** 2).sum(-1) ** 0.5


def landmark_error(pred: np.ndarray, truth: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """Per-sample mean 2-D distance of ``[N, 468, >=2]`` points in % of the truth's
    inter-ocular distance, weighted by ``weight [468]`` (uniform when ``None``)."""
    d = np.linalg.norm(pred[..., :2] - truth[..., :2], axis=-1)
    w = np.ones(d.shape[-1]) if weight is None else np.asarray(weight, np.float64)
    return 100.0 * (d * w).sum(-1) / w.sum() / iod_px(truth)


def _loss(pred: torch.Tensor, truth: torch.Tensor, weight: torch.Tensor, w_depth: float) -> torch.Tensor:
    scale = (100.0 / iod_px(truth)).view(-1, 1, 1)     # in % of the inter-ocular distance
    err = F.smooth_l1_loss(pred * scale, truth * scale, reduction="none", beta=0.5)
    err = err[..., 0] + err[..., 1] + w_depth * err[..., 2]
    return (err * weight).sum(1).mean() / weight.sum()


def split_identities(identity: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(train, val)`` with no identity on both sides."""
    ids = np.unique(identity)
    rng = np.random.default_rng(seed)
    val_ids = rng.choice(ids, max(1, int(round(val_fraction * len(ids)))), replace=False)
    is_val = np.isin(identity, val_ids)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def predict_stages(model: LandmarkRefiner, patch: np.ndarray, detected: np.ndarray,
                   batch: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Both stages' points, ``(first [N, 468, 3], final [N, 468, 3])``, for
    ``patch [N, 192, 192, 3] uint8`` and ``detected [N, 468, 3]`` (one pass)."""
    model.eval()
    first, final = [], []
    with torch.no_grad():
        for i in range(0, len(patch), batch):
            img = torch.from_numpy(patch[i:i + batch]).float() / 255.0
            a, b = model.stages(img, torch.from_numpy(detected[i:i + batch]).float())
            first.append(a.numpy())
            final.append(b.numpy())
    empty = np.zeros((0, N_LANDMARKS, 3), np.float32)
    return (np.concatenate(first) if first else empty), (np.concatenate(final) if final else empty)


def predict(model: LandmarkRefiner, patch: np.ndarray, detected: np.ndarray, batch: int = 128,
            stage: int = 2) -> np.ndarray:
    """Refined ``[N, 468, 3]``: the final points (``stage`` 2) or the first stage's (1)
    (see :func:`predict_stages`)."""
    return predict_stages(model, patch, detected, batch)[stage - 1]


def train_refiner(data: dict[str, np.ndarray], weight: np.ndarray, config: RefinerTrainConfig | None = None,
                  log_every: int = 50) -> tuple[LandmarkRefiner, dict]:
    """Train a :class:`LandmarkRefiner` on :func:`fv_training.refiner.refiner_data.load_refiner_data`'s
    arrays; ``weight [468]`` the loss weight per landmark (the bundle's ``lm_weight``).

    Returns (the model in eval mode, a report: validation errors before and after, in % IOD,
    uniform and weighted, per epoch, sample counts, seconds)."""
    cfg = config or RefinerTrainConfig()
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    gen = torch.Generator().manual_seed(cfg.seed)
    train_idx, val_idx = split_identities(data["identity"], cfg.val_fraction, cfg.seed)
    patch, det, truth = data["patch"], data["detected"].astype(np.float32), data["truth"].astype(np.float32)
    w = torch.tensor(np.asarray(weight, np.float32))
    model = LandmarkRefiner()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, len(train_idx) // cfg.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.epochs * steps_per_epoch, pct_start=0.15)
    rng = np.random.default_rng(cfg.seed)
    report = {"n_train": int(len(train_idx)), "n_val": int(len(val_idx)), "epochs": []}
    val_before = landmark_error(det[val_idx], truth[val_idx], weight)
    report["val_detected_weighted"] = float(val_before.mean())
    report["val_detected"] = float(landmark_error(det[val_idx], truth[val_idx]).mean())
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        model.train()
        order = rng.permutation(train_idx)
        total = 0.0
        for step in range(steps_per_epoch):
            idx = np.sort(order[step * cfg.batch:(step + 1) * cfg.batch])
            img = augment(torch.from_numpy(patch[idx]).float() / 255.0, gen)
            first, final = model.stages(img, torch.from_numpy(det[idx]))
            target = torch.from_numpy(truth[idx])
            loss = cfg.w_first * _loss(first, target, w, cfg.w_depth) + _loss(final, target, w, cfg.w_depth)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item()
            if log_every and (step + 1) % log_every == 0:
                LOG.info("epoch %d step %d/%d loss %.4f (%.0f s)", epoch + 1, step + 1, steps_per_epoch,
                         total / (step + 1), time.perf_counter() - t0)
        first, refined = predict_stages(model, patch[val_idx], det[val_idx])
        e = {"epoch": epoch + 1, "train_loss": total / steps_per_epoch,
             "val_refined_weighted": float(landmark_error(refined, truth[val_idx], weight).mean()),
             "val_refined": float(landmark_error(refined, truth[val_idx]).mean()),
             "val_first_stage_weighted": float(landmark_error(first, truth[val_idx], weight).mean()),
             "seconds": time.perf_counter() - t0}
        report["epochs"].append(e)
        LOG.info("epoch %d: train loss %.4f, validation %.2f %% IOD weighted (first stage %.2f %%, MediaPipe %.2f %%), "
                 "%.0f s", e["epoch"], e["train_loss"], e["val_refined_weighted"], e["val_first_stage_weighted"],
                 report["val_detected_weighted"], e["seconds"])
    model.eval()
    report["seconds"] = time.perf_counter() - t0
    return model, report


def n_parameters(model: nn.Module) -> int:
    return int(sum(math.prod(p.shape) for p in model.parameters()))


__all__ = ["RefinerTrainConfig", "augment", "landmark_error", "predict", "predict_stages", "split_identities",
           "train_refiner"]
