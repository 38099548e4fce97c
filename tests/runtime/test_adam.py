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


def test_matches_torch_adam_with_tiny_gradients(rng):
    # constant gradients of ~1e-7 (a linear loss): sqrt(v) is then ~1e-7, comparable with
    # eps = 1e-8, so where eps is added (to the root, not under it) changes every step
    x0 = rng.normal(size=6)
    slope = 1e-7 * rng.uniform(0.5, 2.0, size=6) * rng.choice([-1.0, 1.0], size=6)
    params = {"x": x0.astype(np.float32).copy()}
    opt = Adam(params, {"x": 0.01})
    tx = torch.tensor(x0, dtype=torch.float32, requires_grad=True)
    topt = torch.optim.Adam([tx], lr=0.01)
    ts = torch.tensor(slope, dtype=torch.float32)
    for _ in range(20):
        opt.step({"x": slope})
        topt.zero_grad()
        (ts * tx).sum().backward()
        topt.step()
    # each step is lr |g| / (|g| + eps), 0.83 to 0.95 of the rate, against the gradient
    moved = (x0 - params["x"]) * np.sign(slope)
    assert moved.min() > 20 * 0.01 * 0.8 and moved.max() < 20 * 0.01
    np.testing.assert_allclose(params["x"], tx.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_one_learning_rate_per_element_as_torch_param_groups(rng):
    # a pose-like parameter: three angles with a small rate, three translations with a large one
    lr = np.array([0.002, 0.003, 0.001, 0.5, 0.2, 0.8])
    x0, target = rng.normal(size=6), rng.normal(size=6) * [0.1, 0.1, 0.1, 10, 10, 10]
    params = {"pose": x0.astype(np.float32).copy()}
    opt = Adam(params, {"pose": lr})
    elems = [torch.tensor([x], dtype=torch.float32, requires_grad=True) for x in x0]
    topt = torch.optim.Adam([{"params": [e], "lr": float(r)} for e, r in zip(elems, lr)])
    tt = torch.tensor(target, dtype=torch.float32)
    for _ in range(30):
        opt.step({"pose": 2 * (params["pose"] - target)})
        topt.zero_grad()
        (((torch.cat(elems) - tt) ** 2).sum()).backward()
        topt.step()
    want = torch.cat(elems).detach().numpy()
    np.testing.assert_allclose(params["pose"], want, rtol=1e-4, atol=1e-5)
    # the first step moves each element by its own rate (Adam's first step is lr * sign(g))
    first = {"p": x0.astype(np.float32).copy()}
    Adam(first, {"p": lr}).step({"p": 2 * (first["p"] - target)})
    np.testing.assert_allclose(np.abs(first["p"] - x0.astype(np.float32)), lr, rtol=0, atol=1e-6)


def test_errors():
    with pytest.raises(ValueError, match="no learning rate for b"):
        Adam({"a": np.zeros(2), "b": np.zeros(2)}, {"a": 0.1})
    opt = Adam({"a": np.zeros(2)}, {"a": 0.1})
    with pytest.raises(ValueError, match="gradient of a has shape"):
        opt.step({"a": np.zeros(3)})
