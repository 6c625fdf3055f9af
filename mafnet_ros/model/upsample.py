"""Disparity regression (Eq. (2)), confidence, and superpixel upsampling D0 -> D1."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import ConvBNAct, DeconvUp


def disparity_regression(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (2): D0 = sum_d d * Softmax(C)(d) over d = 0..D/4-1. Returns (D0 B x 1 x h x w, P)."""
    prob = torch.softmax(cost, 1)
    d = torch.arange(cost.shape[1], device=cost.device, dtype=cost.dtype).view(1, -1, 1, 1)
    return (prob * d).sum(1, keepdim=True), prob


def regression_confidence(prob: torch.Tensor) -> torch.Tensor:
    """Confidence of Eq. (2)'s regression: exp(-H(P)), P the softmax over the D/4 candidates.

    The reciprocal of P's effective number of candidates (its perplexity): 1 for a one-hot P, 1/2 for
    two equal candidates, 1/(D/4) for a uniform P; B x 1 x h x w. The paper defines no confidence
    (DESIGN.md asks for one from the probability volume). Our choice, and why: Eq. (3) supervises only
    the mean of P, so the network is free to encode a disparity as two non-adjacent candidates (v1.7:
    candidates 4 and 7 with 0.54 / 0.43 where the truth is 5.45; 43-45% of pixels, as accurate as the
    rest). The mass within +-1 candidate of D0, shipped before 2026-12-22, reads such pixels as unsure:
    ranking pixels by correctness (D0 within 3 px) its AUC was 0.72 on the real scene and 0.77 on 10
    photo pairs, the entropy's 0.87 and 0.91; masses within +-2 / +-3 and the peak probability lie
    between (notes/diag/confidence.py).
    """
    plogp = prob * torch.log(prob.clamp_min(1e-30))  # 0 log 0 = 0
    return torch.exp(plogp.sum(1, keepdim=True)).clamp(0, 1)


class SuperpixelUpsampling(nn.Module):
    """9 weights per full-resolution pixel from left features, applied to D0's 3x3 neighbourhood.

    The weights come from the 1/4 features, upsampled with the 1/2 backbone features, to full
    resolution, softmax-normalised over the 9 neighbours (CoEx's superpixel upsampling). Each
    full-resolution pixel combines the 3x3 neighbourhood of its 1/4 parent (replicate padding at
    the borders). ``upsample`` is linear in its input and convex, so it also carries confidence.
    """

    def __init__(self, feat_channels: int, stem_channels: int = 16, hidden: int = 32):
        super().__init__()
        self.spx4 = ConvBNAct(feat_channels, hidden, 3)
        self.spx2 = DeconvUp(hidden, stem_channels, stem_channels)
        self.spx = nn.ConvTranspose2d(2 * stem_channels, 9, 4, 2, 1)
        # One-hot 3x3 kernels: a convolution that gathers the 9 neighbours (exportable unfold).
        eye = torch.eye(9).view(9, 1, 3, 3)
        self.register_buffer("neighbours", eye, persistent=False)

    def logits(self, f4: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """B x 9 x H x W logits of the weights: their softmax over dim 1 (in float32, see MAFNet.forward)."""
        return self.spx(self.spx2(self.spx4(f4), x2))

    def upsample(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Combine the 3x3 neighbourhood of each 1/4 pixel of x (B x 1 x h x w) at full resolution."""
        patches = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), self.neighbours.to(x.dtype))
        patches = F.interpolate(patches, size=weights.shape[-2:], mode="nearest")
        return (patches * weights).sum(1, keepdim=True)
