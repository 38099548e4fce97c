"""The decompositions of backward ops against torch's own kernels, on fresh random inputs."""

import pytest
import torch

from fv_export.decompositions import convolution_backward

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
