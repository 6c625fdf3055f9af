"""Training loss, Eq. (3)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def downsample_disparity(gt: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """D_gt^{1/4} in 1/4-resolution units, and its validity.

    Paper-silent choices: nearest sampling (the top-left pixel of each 4x4 block, which is the
    block whose D0 value superpixel upsampling places there) rather than averaging, which would
    blend disparities across object boundaries into values no surface has. Units: D0 is regressed
    over the 1/4-resolution candidates 0..D/4-1 (Eq. 2), so it is in 1/4-resolution pixels and the
    target is divided by 4 to match; SmoothL1's quadratic zone (|e| < 1) then spans 4 full-resolution
    px on this term, and lambda0 weighs errors of 1/4-resolution pixels.
    """
    return gt[..., ::4, ::4] / 4, valid[..., ::4, ::4]


def loss_masks(gt: torch.Tensor, valid: torch.Tensor, max_disparity: int):
    """The pixels each term of Eq. (3) scores: (gt^{1/4}, mask^{1/4}, mask) with mask = valid GT and
    0 < gt < max_disparity (Scene Flow's 0 < gt < 192 convention). The largest D1 the network can
    output is 4 (D/4 - 1) = 188 px (Eq. (2)'s top candidate, convexly upsampled), so pixels with 188
    <= gt < 192 always keep a little loss; they stay in, as they stay in the benchmarks' scores."""
    mask = valid & (gt > 0) & (gt < max_disparity)
    gt4, mask4 = downsample_disparity(gt, mask)
    return gt4, mask4, mask


def loss_pixel_counts(gt: torch.Tensor, valid: torch.Tensor, max_disparity: int) -> torch.Tensor:
    """How many pixels each term of Eq. (3) averages over, as a float tensor [n0, n1]: what DDP ranks
    all-reduce so that each term is the mean over the global batch (see :func:`mafnet_loss`)."""
    _, mask4, mask = loss_masks(gt, valid, max_disparity)
    return torch.stack([mask4.sum(), mask.sum()]).float()


def mafnet_loss(out: dict, gt: torch.Tensor, valid: torch.Tensor, max_disparity: int,
                lambda0: float = 0.3, lambda1: float = 1.0,
                pixel_counts: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """L = lambda0 SmoothL1(D0 - D_gt^{1/4}) + lambda1 SmoothL1(D1 - D_gt), Eq. (3).

    SmoothL1 with beta = 1 (PyTorch's default, the usual one in stereo; the paper gives none).

    gt: B x 1 x H x W disparity in pixels; valid: B x 1 x H x W bool. Only pixels with valid
    ground truth and 0 < gt < max_disparity count; each term is the mean over its valid pixels
    (pooled over the batch, as the paper's single-process mean over a batch is).

    pixel_counts: divide each term's sum by these [n0, n1] instead of this batch's own counts.
    DDP passes the global batch's counts divided by the world size, so that DDP's average of
    the ranks' gradients is the gradient of the global batch's pooled mean: with sparse GT
    (KITTI) a rank's own mean would weigh its pixels by how few valid ones it happened to get.
    Returns the loss and a dict of its detached terms.
    """
    gt4, mask4, mask = loss_masks(gt, valid, max_disparity)
    d0, d1 = out["d0"], out["d1"]
    if pixel_counts is None:
        l0 = F.smooth_l1_loss(d0[mask4], gt4[mask4]) if mask4.any() else d0.sum() * 0
        l1 = F.smooth_l1_loss(d1[mask], gt[mask]) if mask.any() else d1.sum() * 0
    else:
        n = pixel_counts.to(d1.device).clamp(min=1)
        l0 = F.smooth_l1_loss(d0[mask4], gt4[mask4], reduction="sum") / n[0]
        l1 = F.smooth_l1_loss(d1[mask], gt[mask], reduction="sum") / n[1]
    loss = lambda0 * l0 + lambda1 * l1
    return loss, {"loss": loss.detach(), "loss_d0": l0.detach(), "loss_d1": l1.detach()}
