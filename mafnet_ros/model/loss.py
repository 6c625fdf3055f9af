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


def two_hot_cross_entropy(cost: torch.Tensor, gt4: torch.Tensor, mask4: torch.Tensor) -> torch.Tensor:
    """-sum_d T(d) log P(d) at each pixel of ``mask4`` (1-D), P = Softmax(cost) (Eq. (2)), T the two-hot
    target: 1 - f on floor(D_gt^{1/4}), f on the next candidate (f the fraction; all on the top candidate past it).

    T is the distribution on the two candidates nearest D_gt^{1/4} whose mean is D_gt^{1/4}, so the
    term agrees with Eq. (3)'s D0 term at its optimum. Not in the paper; see :func:`mafnet_loss`.
    cost: B x D/4 x h x w; gt4, mask4: B x 1 x h x w.
    """
    log_p = torch.log_softmax(cost.float(), 1)
    top = cost.shape[1] - 1
    g = gt4.clamp(0, top)
    lo = g.floor().long().clamp(max=top)
    hi = (lo + 1).clamp(max=top)
    frac = g - lo.to(g.dtype)
    return -((1 - frac) * log_p.gather(1, lo) + frac * log_p.gather(1, hi))[mask4]


def mafnet_loss(out: dict, gt: torch.Tensor, valid: torch.Tensor, max_disparity: int,
                lambda0: float = 0.3, lambda1: float = 1.0,
                pixel_counts: torch.Tensor | None = None,
                unimodal_weight: float = 0.0) -> tuple[torch.Tensor, dict]:
    """L = lambda0 SmoothL1(D0 - D_gt^{1/4}) + lambda1 SmoothL1(D1 - D_gt), Eq. (3).

    SmoothL1 with beta = 1 (PyTorch's default, the usual one in stereo; the paper gives none).

    unimodal_weight > 0 adds unimodal_weight x :func:`two_hot_cross_entropy` over the D0 term's
    pixels (needs ``out["cost"]``). Not in the paper, default off. Why it exists: Eq. (3) supervises
    only the mean of P, and the shipped weights use that freedom (2026-12-22, v1.7: fewer than half
    of the 48 candidates are ever the most probable, and its two top candidates are not adjacent on
    43-45% of pixels; pixels whose truth lies at an unused candidate are 5 points less often within
    1 px: notes/diag/confidence.py). The term asks P to put its mass where the matching cost of
    Eq. (1) puts the evidence, as distribution losses in stereo do (e.g. AcfNet's unimodal target).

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
    terms = {"loss_d0": l0.detach(), "loss_d1": l1.detach()}
    if unimodal_weight > 0:
        nll = two_hot_cross_entropy(out["cost"], gt4, mask4)  # each pixel's; pooled as the D0 term is
        lu = nll.sum() / (n[0] if pixel_counts is not None else max(nll.numel(), 1))
        loss = loss + unimodal_weight * lu
        terms["loss_unimodal"] = lu.detach()
    return loss, {"loss": loss.detach(), **terms}
