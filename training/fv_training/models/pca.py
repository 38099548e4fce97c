"""Principal component analysis with unit-variance coefficients.

``data ≈ mean + (coeff * std) @ components`` where the rows of ``components`` are
orthonormal and the coefficients of the training samples have unit variance (unit second
moment when ``center=False``). Computed in float64 through the Gram matrix, which is cheaper
than a full SVD when there are fewer samples than dimensions; the sign of every component is
fixed (its largest-magnitude entry is positive) so that builds are reproducible.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PCABasis:
    """Attributes:
    mean: ``[D] float64`` (zeros when fitted with ``center=False``).
    components: ``[k, D] float64`` orthonormal rows.
    std: ``[k] float64`` standard deviation along each component.
    explained: ``[k] float64`` fraction of the total variance each component explains.
    n_samples: number of training samples.
    requested: the number of components asked for (``k`` may be smaller: see :func:`fit_pca`).
    """

    mean: np.ndarray
    components: np.ndarray
    std: np.ndarray
    explained: np.ndarray
    n_samples: int
    requested: int

    def explained_table(self, counts: tuple[int, ...] = (1, 10, 20, 50, 100, 120, 200)) -> list[list]:
        """Cumulative explained variance ``[[count, fraction], ...]`` at the given component
        counts (those below k) and at k."""
        cum = np.cumsum(self.explained)
        k = len(cum)
        return [[c, round(float(cum[c - 1]), 6)] for c in counts if c < k] + [[k, round(float(cum[-1]), 6)]]

    def complete(self, data: np.ndarray, observed: np.ndarray, noise: float) -> np.ndarray:
        """``data [N, D]`` with its missing entries (``observed [N, D] bool`` False) replaced by
        the model's prediction from the observed ones: the MAP coefficients ``argmin |x_o -
        mean_o - c (std * components)_o|^2 / noise^2 + |c|^2`` (``noise``: the expected residual
        of an observed entry, data units). Returns ``[N, D] float64``."""
        x = np.array(data, np.float64)
        obs = np.asarray(observed, bool)
        if obs.shape != x.shape:
            raise ValueError(f"observed {obs.shape} does not match data {x.shape}")
        if not noise > 0:
            raise ValueError(f"noise must be positive, got {noise}")
        scaled = self.components * self.std[:, None]  # [k, D]
        full_gram = scaled @ scaled.T
        eye = noise ** 2 * np.eye(len(scaled))
        for i in np.flatnonzero(~obs.all(axis=1)):
            miss = ~obs[i]
            vm = scaled[:, miss]
            gram = full_gram - vm @ vm.T  # the observed entries' Gram: all minus the missing ones
            coeff = np.linalg.solve(gram + eye, scaled @ np.where(miss, 0.0, x[i] - self.mean))
            x[i, miss] = self.mean[miss] + coeff @ vm
        return x

    def project(self, data: np.ndarray) -> np.ndarray:
        """Unit-variance coefficients of ``data [N, D]``: ``[N, k]``."""
        return ((np.asarray(data, np.float64) - self.mean) @ self.components.T) / self.std


def fit_pca(data: np.ndarray, n_components: int, center: bool = True, min_ratio: float = 1e-9) -> PCABasis:
    """Fit a PCA to ``data [N, D]`` keeping at most ``n_components`` components.

    Components whose explained-variance ratio is below ``min_ratio`` are numerically zero (the
    data span fewer dimensions than asked for) and are dropped with a warning.
    """
    x = np.asarray(data, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"PCA needs data [N >= 2, D], got {x.shape}")
    if n_components < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    n = x.shape[0]
    mean = x.mean(axis=0) if center else np.zeros(x.shape[1])
    x = x - mean
    gram = x @ x.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0.0, None), evecs[:, order]
    total = float(evals.sum())
    if total <= 0:
        raise ValueError("PCA data have no variance")
    ratio = evals / total
    k = min(n_components, int((ratio > min_ratio).sum()))
    if k < n_components:
        log.warning("data span %d dimensions: keeping %d of the %d components asked for", k, k, n_components)
    sing = np.sqrt(evals[:k])
    comps = (evecs[:, :k].T @ x) / sing[:, None]
    comps /= np.linalg.norm(comps, axis=1, keepdims=True)  # re-normalise against round-off
    flip = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
    comps *= flip[:, None]
    dof = n - 1 if center else n
    return PCABasis(
        mean=mean,
        components=comps,
        std=sing / np.sqrt(dof),
        explained=ratio[:k],
        n_samples=n,
        requested=n_components,
    )
