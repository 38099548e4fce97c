"""numpy Adam against torch.optim.Adam."""

import numpy as np
import pytest
import torch

from fv_runtime.adam import Adam


def test_matches_torch_adam_on_a_quadratic(rng):
    a = rng.normal(size=(5, 5))
    target = rng.normal(size=5)
    x0, y0 = rng.normal(size=5), rng.normal(size=3)
    params = {"x": x0.astype(np.float32).copy(), "y": y0.astype(np.float32).copy()}
    opt = Adam(params, {"x": 0.05, "y": 0.01})
    tx = torch.tensor(x0, dtype=torch.float32, requires_grad=True)
    ty = torch.tensor(y0, dtype=torch.float32, requires_grad=True)
    topt = torch.optim.Adam([{"params": [tx], "lr": 0.05}, {"params": [ty], "lr": 0.01}])
    ta, tt = torch.tensor(a, dtype=torch.float32), torch.tensor(target, dtype=torch.float32)
    for _ in range(50):
        gx = 2 * a.T @ (a @ params["x"] - target)
        gy = 4 * params["y"] ** 3
        opt.step({"x": gx, "y": gy})
        topt.zero_grad()
        (((ta @ tx - tt) ** 2).sum() + (ty ** 4).sum()).backward()
        topt.step()
    np.testing.assert_allclose(params["x"], tx.detach().numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(params["y"], ty.detach().numpy(), rtol=1e-4, atol=1e-5)


def test_errors():
    with pytest.raises(ValueError, match="no learning rate for b"):
        Adam({"a": np.zeros(2), "b": np.zeros(2)}, {"a": 0.1})
    opt = Adam({"a": np.zeros(2)}, {"a": 0.1})
    with pytest.raises(ValueError, match="gradient of a has shape"):
        opt.step({"a": np.zeros(3)})
