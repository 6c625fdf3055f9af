"""MAFNet: Multi-frequency Adaptive Fusion Network (paper Fig. 2), and its Table I variants."""
from __future__ import annotations

import torch
from torch import nn

from .aahf import AAHF
from .affa import AFFA
from .aggregation import CostAggregation
from .backbone import FeatureExtractor
from .config import MAFNetConfig
from .cost_volume import groupwise_correlation_volume
from .upsample import SuperpixelUpsampling, disparity_regression, regression_confidence


class MAFNet(nn.Module):
    """Stereo network made only of 2D convolutions.

    ``model(left, right)``: B x 3 x H x W float RGB in [0, 255], H and W multiples of 32.
    - eval: D1, B x 1 x H x W disparity in pixels;
    - eval with ``aux=True``: dict d0 (1/4 units, B x 1 x H/4 x W/4), d1, confidence
      (B x 1 x H x W, see :func:`regression_confidence`), a_high (None for the baseline);
    - train: dict d0, d1 (what :func:`mafnet_ros.model.loss.mafnet_loss` needs).

    Variants (Table I): baseline aggregates C once; affa aggregates CV_high and CV_low with the
    shared aggregation and fuses them as A_high * agg(CV_high) + A_low * agg(CV_low) (a choice:
    Table I's AFFA-only row does not say how the two volumes combine without AAHF; A weighs the
    branches again after aggregation); mafnet fuses them with AAHF. CV_high and CV_low pass the
    shared aggregation as one batch of 2B, so its BatchNorm statistics pool both volumes (a choice,
    the paper is silent; training and inference agree).

    Choice where the paper is silent: where the 2D aggregation sits. Sec. 2 says AFFA builds
    CV_high and CV_low (Eq. (15)) and AAHF then gives the aggregated volume, without placing the
    aggregation (the hourglass of 2D convolutions the baseline of Table I has). We aggregate
    CV_high and CV_low with that shared aggregation first and fuse the two aggregated volumes
    with AAHF, so that all three variants keep the same aggregation and differ only in what Table I
    adds (AFFA, then AAHF), and so that AAHF's tokens are candidate scores: its output, like the
    other variants' aggregated volume, is the D/4-candidate input of Eq. (2)'s softmax. (Sec. 2.3's
    "D" channels can only mean the candidates there; with N_g = 4 the raw group-wise volume also
    has 4 x D/4 = D channels, so the channel count alone decides nothing.)

    Not built: Table II's "w/o AFFA" row (AAHF on a standard cost volume, l. 352); with one volume
    there are no high/low branches for AAHF's Eq. (16) to concatenate, and the paper does not say
    what it fed instead. The three variants are Table I's.
    """

    def __init__(self, config: MAFNetConfig | None = None):
        super().__init__()
        self.config = config = config or MAFNetConfig()
        d4 = config.num_candidates
        pp = config.preprocess
        self.register_buffer("mean", torch.tensor(pp.mean).view(1, 3, 1, 1) * pp.input_range, persistent=False)
        self.register_buffer("std", torch.tensor(pp.std).view(1, 3, 1, 1) * pp.input_range, persistent=False)
        self.features = FeatureExtractor(config.feature_channels)
        self.aggregation = CostAggregation(
            config.num_groups * d4, d4, config.aggregation_channels, config.feature_channels, config.aggregation_expansion
        )
        self.affa = (
            AFFA(config.feature_channels, config.affa_channels, config.affa_tau_low, config.affa_tau_high, config.affa_gamma)
            if config.variant in ("affa", "mafnet")
            else None
        )
        self.aahf = AAHF(2 * d4, d4, config.aahf_dim, config.aahf_tokens) if config.variant == "mafnet" else None
        self.upsampling = SuperpixelUpsampling(config.feature_channels[0])

    def check_input(self, left: torch.Tensor, right: torch.Tensor) -> None:
        div = self.config.preprocess.pad_divisor
        if left.dim() != 4 or left.shape[1] != 3:
            raise ValueError(f"expected B x 3 x H x W RGB tensors, got left of shape {tuple(left.shape)}")
        if left.shape != right.shape:
            raise ValueError(f"left and right differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
        h, w = left.shape[-2:]
        if h % div or w % div:
            raise ValueError(
                f"height and width must be multiples of {div}, got {h}x{w}: pad the images "
                f"(StereoEstimator does this) or crop them"
            )

    def forward(self, left: torch.Tensor, right: torch.Tensor, aux: bool = False):
        self.check_input(left, right)
        b = left.shape[0]
        x = (torch.cat([left, right], 0) - self.mean) / self.std  # one pass: weight sharing
        x2, feats = self.features(x)
        feats_l = [f[:b] for f in feats]
        f4_r = feats[0][b:]
        cost = groupwise_correlation_volume(feats_l[0], f4_r, self.config.num_groups, self.config.num_candidates)
        a_high = None
        if self.affa is None:
            fused = self.aggregation(cost, feats_l)
        else:
            a_high = self.affa(feats_l)
            a_low = 1 - a_high
            # Eq. (15), both volumes through the shared aggregation as one batch.
            volumes = torch.cat([a_high * cost, a_low * cost], 0)  # [CV_high; CV_low], one batch
            agg = self.aggregation(volumes, feats_l)
            cv_high, cv_low = agg[:b], agg[b:]
            fused = self.aahf(cv_high, cv_low) if self.aahf is not None else a_high * cv_high + a_low * cv_low
        logits = self.upsampling.logits(feats_l[0], x2[:b])
        # Eq. (2) and the upsampling in float32 even under autocast: in bf16 a disparity near 100 px
        # can only be a multiple of 0.5 px (fp16: 0.06 px), which would quantise D0/D1 and their loss.
        with torch.autocast(left.device.type, enabled=False):
            d0, prob = disparity_regression(fused.float())
            weights = torch.softmax(logits.float(), 1)
            d1 = self.upsampling.upsample(d0 * 4, weights)
            if self.training:  # the cost too: the logits of P, for the optional unimodal term (loss.py)
                return {"d0": d0, "d1": d1, "cost": fused}
            if not aux:
                return d1
            confidence = self.upsampling.upsample(regression_confidence(prob), weights)
        return {"d0": d0, "d1": d1, "confidence": confidence, "a_high": a_high}

    def set_exportable(self, flag: bool = True) -> "MAFNet":
        """Use the matrix-product DFT in AFFA (same values) so the graph exports to ONNX."""
        if self.affa is not None:
            self.affa.exportable = flag
        return self
