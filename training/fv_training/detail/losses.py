"""The detail model's training losses (paper §4.2, eq. ``L_detail`` and ``L_exp``) and
StyleGAN2's regularisers (Karras et al. 2020).

- ``G_detail``: ``lambda_s |S_base - S_detail|^2 + lambda_t |T_base - T_detail|^2`` plus the
  non-saturating GAN losses of ``D_detail`` (on ``[C_detail, output]``, 12 channels) and
  ``Dn_detail`` (on the output geometry's UV normal map, 3 channels) and the path-length
  regulariser;
- ``G_exp``: ``lambda_e |S_detail + E_base - S_refine|^2`` plus the GAN losses of ``D_exp``
  (``[C_exp, output]``, 9 channels) and ``Dn_exp`` (``[normal map, E_base]``, 6 channels);
- discriminators: the non-saturating loss ``softplus(D(fake)) + softplus(-D(real))`` and the R1
  penalty ``gamma / 2 |grad_x D(real)|^2``.

Squared errors are means over the UV mask's texels and the channels. The lazy regularisation
(R1 every ``r1_interval`` steps, path length every ``pl_interval``) multiplies each penalty by its
interval, so its strength does not depend on how often it runs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def masked_mse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the texels of ``mask [1 or B, 1, R, R]`` and the channels of ``(a - b)^2``
    (``[B, C, R, R]``): a scalar."""
    per_texel = ((a - b) ** 2).mean(dim=1, keepdim=True) * mask
    return per_texel.sum() / (mask.expand_as(per_texel).sum() + 1e-12)


def generator_gan_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """Non-saturating generator loss ``mean softplus(-D(G(z)))``."""
    return F.softplus(-fake_logits).mean()


def discriminator_gan_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """``mean softplus(D(fake)) + mean softplus(-D(real))``."""
    return F.softplus(fake_logits).mean() + F.softplus(-real_logits).mean()


def r1_penalty(real_logits: torch.Tensor, real_inputs: torch.Tensor) -> torch.Tensor:
    """``mean over the batch of |d D(x) / d x|^2`` at the real inputs (which must require
    gradients), differentiable (``create_graph``) so that the discriminator can minimise it."""
    (grad,) = torch.autograd.grad(real_logits.sum(), real_inputs, create_graph=True)
    return grad.pow(2).flatten(1).sum(1).mean()


class PathLength:
    """StyleGAN2's path-length regulariser: for random images ``y`` (N(0, 1) / sqrt(R^2)), the
    length ``a = |J_w^T y|`` of the gradient of ``sum(G(w) * y)`` with respect to the style, kept
    near its running mean ``mean_path`` (decay ``decay``): penalty ``mean (a - mean_path)^2``."""

    def __init__(self, decay: float = 0.01):
        self.decay = decay
        self.mean_path = torch.zeros(())

    def penalty(self, maps: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``maps [B, C, R, R]`` generated from styles ``w [B, w_dim]`` (in the graph); updates the
        running mean and returns the differentiable penalty."""
        y = torch.randn_like(maps) / math.sqrt(maps.shape[2] * maps.shape[3])
        (grad,) = torch.autograd.grad((maps * y).sum(), w, create_graph=True)
        lengths = grad.pow(2).sum(1).sqrt()
        self.mean_path = (self.mean_path + self.decay * (lengths.mean().detach() - self.mean_path)).detach()
        return (lengths - self.mean_path).pow(2).mean()

    def state_dict(self) -> dict:
        return {"mean_path": self.mean_path.clone(), "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        self.mean_path = state["mean_path"].clone()
        self.decay = float(state["decay"])
