"""Adam (Kingma & Ba 2015) in numpy over named parameter vectors, for the fitting loop."""

from __future__ import annotations

import numpy as np


class Adam:
    """Adam with one learning rate per named parameter.

    Args:
        params: name -> float32 array; updated in place by :meth:`step`.
        lr: name -> learning rate (every parameter needs one): a number, or an array that
            broadcasts against the parameter (one rate per element, e.g. for a pose whose
            angles and translation have different units).
        betas, eps: as in the paper (and ``torch.optim.Adam``).
    """

    def __init__(self, params: dict[str, np.ndarray], lr: dict[str, float],
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        missing = sorted(set(params) - set(lr))
        if missing:
            raise ValueError(f"no learning rate for {', '.join(missing)}")
        self.params = params
        self.lr = {k: np.asarray(v, np.float64) for k, v in lr.items()}
        self.b1, self.b2 = betas
        self.eps = eps
        self.t = 0
        self.m = {k: np.zeros_like(v, dtype=np.float64) for k, v in params.items()}
        self.v = {k: np.zeros_like(v, dtype=np.float64) for k, v in params.items()}

    def step(self, grads: dict[str, np.ndarray]) -> None:
        """One update from ``grads`` (name -> array shaped like the parameter)."""
        self.t += 1
        c1 = 1.0 - self.b1 ** self.t
        c2 = 1.0 - self.b2 ** self.t
        for name, p in self.params.items():
            g = np.asarray(grads[name], np.float64)
            if g.shape != p.shape:
                raise ValueError(f"gradient of {name} has shape {g.shape}, the parameter {p.shape}")
            self.m[name] = self.b1 * self.m[name] + (1 - self.b1) * g
            self.v[name] = self.b2 * self.v[name] + (1 - self.b2) * g * g
            update = self.lr[name] * (self.m[name] / c1) / (np.sqrt(self.v[name] / c2) + self.eps)
            p -= update.astype(p.dtype)
