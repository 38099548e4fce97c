"""The decompositions of backward ops against torch's own kernels, on fresh random inputs."""

import pytest
import torch

from fv_export.decompositions import channel_sum, convolution_backward, gradient_decompositions, leaky_relu_backward
from torch.fx.experimental.proxy_tensor import make_fx

aten = torch.ops.aten
CASES = [  # (transposed, stride, padding, dilation, groups, kernel, in, out)
    (False, 1, 1, 1, 1, 3, 4, 6), (False, 2, 1, 1, 1, 3, 4, 6), (False, 1, 0, 1, 1, 1, 5, 3),
    (False, 2, 0, 1, 3, 4, 3, 3), (False, 1, 2, 2, 1, 3, 2, 2), (True, 2, 0, 1, 1, 3, 4, 6),
    (True, 1, 1, 1, 1, 3, 3, 5), (False, 1, 3, 1, 1, 3, 3, 4), (False, 1, 1, 1, 2, 3, 4, 6),
    (False, 1, 1, 1, 4, 4, 4, 4), (False, 1, 2, 1, 3, 4, 6, 9),
]


@pytest.mark.parametrize("case", CASES)
def test_convolution_backward_matches_torch(case, rng):
    transposed, stride, padding, dilation, groups, k, cin, cout = case
    x = torch.from_numpy(rng.normal(size=(2, cin, 9, 9))).float()
    if transposed:
        w = torch.from_numpy(rng.normal(size=(cin, cout // groups, k, k))).float()
        y = torch.nn.functional.conv_transpose2d(x, w, None, stride, padding, 0, groups, dilation)
    else:
        w = torch.from_numpy(rng.normal(size=(cout, cin // groups, k, k))).float()
        y = torch.nn.functional.conv2d(x, w, None, stride, padding, dilation, groups)
    g = torch.from_numpy(rng.normal(size=y.shape)).float()
    args = (g, x, w, [cout], [stride] * 2, [padding] * 2, [dilation] * 2, transposed, [0, 0], groups)
    weight_grad = not transposed and groups == 1
    mask = [True, weight_grad, True]
    want = aten.convolution_backward.default(*args, mask)
    got = convolution_backward(*args, mask)
    for name, asked, a, b in zip(("input", "weight", "bias"), mask, got, want):
        if asked:
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4, msg=name)
        else:
            assert a is None


@pytest.mark.parametrize("slope", [0.2, 0.01])
@pytest.mark.parametrize("self_is_result", [False, True])
def test_leaky_relu_backward_matches_torch(slope, self_is_result, rng):
    x = torch.from_numpy(rng.normal(size=(2, 5, 7, 7))).float()
    x[0, 0, 0, :3] = 0.0  # the kink: the core op's slope there, not 1
    g = torch.from_numpy(rng.normal(size=x.shape)).float()
    at = torch.nn.functional.leaky_relu(x, slope) if self_is_result else x
    want = aten.leaky_relu_backward.default(g, at, slope, self_is_result)
    torch.testing.assert_close(leaky_relu_backward(g, at, slope, self_is_result), want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("dim, keepdim", [([1], True), ([1], False), ([-3], True), ([2, 3], False), ([0], True)])
def test_channel_sum_matches_torch_sum(dim, keepdim, rng):
    x = torch.from_numpy(rng.normal(size=(1, 6, 5, 4))).float()
    got = channel_sum(x, dim, keepdim)
    if dim in ([1], [-3]):
        torch.testing.assert_close(got, x.sum(dim=dim, keepdim=keepdim), rtol=1e-5, atol=1e-5)
    else:
        assert got is NotImplemented  # the core op


def test_traced_gradient_of_a_modulated_layer_matches_autograd(rng):
    """Both decompositions in a traced gradient: noise added over the channels, a leaky ReLU."""
    x = torch.from_numpy(rng.normal(size=(1, 4, 6, 6))).float()
    noise = torch.from_numpy(rng.normal(size=(1, 1, 6, 6))).float()

    def loss(x, noise):
        return (torch.nn.functional.leaky_relu(x * 1.5 + 0.3 * noise, 0.2) ** 2).sum()

    def grads(x, noise):
        return torch.func.grad(loss, argnums=(0, 1))(x, noise)

    gm = make_fx(grads, decomposition_table=gradient_decompositions())(x, noise)
    ops = {str(n.target) for n in gm.graph.nodes if n.op == "call_function"}
    assert not any("leaky_relu_backward" in o or "where" in o for o in ops)
    for a, b in zip(gm(x, noise), grads(x, noise)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
