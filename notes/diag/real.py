"""The real scene's error, split where it comes from: occluded vs non-occluded pixels, disparity bands, bias.

    .venv/bin/python notes/diag/real.py [CKPT ...]     # no CKPT: the shipped weights

The scene (Middlebury 2014 Motorcycle via scikit-image) has no occlusion mask, only left-view GT. A
left pixel x counts as occluded when a pixel to its right lands at or left of its own right-view match,
min_{x' > x} (x' - d(x')) <= x - d(x), or when its match x - d(x) leaves the image. That is the
left half of Middlebury's left-right check (it lacks the right GT), so it misses occlusions where the
GT is unknown. Scored as `mafnet eval` scores the scene (metrics.disparity_metrics, holes filled).
"""
import sys

import numpy as np
import torch

from mafnet_ros.data.synthetic import load_real_scene
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.metrics import disparity_metrics, fill_holes_kitti

torch.set_num_threads(1)
s = load_real_scene()
gt, valid = s["disparity"], s["valid"]
xr = np.where(valid, np.arange(gt.shape[1], dtype=np.float32)[None] - gt, np.inf)  # right-view match
nearest_right = np.minimum.accumulate(xr[:, ::-1], axis=1)[:, ::-1]  # min over x' >= x
nearest_right = np.concatenate([nearest_right[:, 1:], np.full((gt.shape[0], 1), np.inf, np.float32)], axis=1)
noc = valid & (nearest_right > xr) & (xr >= 0)
print(f"GT {gt[valid].min():.1f}-{gt[valid].max():.1f} px on {valid.mean():.1%} of pixels; "
      f"occluded by this test: {(valid & ~noc).sum() / valid.sum():.1%} of them")
bands = ((0, 12), (12, 24), (24, 48), (48, 96))
for ck in sys.argv[1:] or [None]:
    pred = StereoEstimator.load(ck, device="cpu").predict(s["left"], s["right"])
    r = disparity_metrics(pred, gt, valid, noc=noc)
    signed = fill_holes_kitti(pred) - gt
    print(f"{ck or 'shipped'}: EPE {r['epe']:.3f}, non-occluded {r['epe_noc']:.3f} (Bad-1 {r['bad1_noc']:.1f}%, "
          f"Bad-3 {r['bad3_noc']:.1f}%)")
    for name, region in (("occluded inside the image", valid & ~noc & (xr >= 0)),
                         ("left border (match outside the right image)", valid & (xr < 0))):
        o = disparity_metrics(pred, gt, region)
        print(f"  {name}: {o['count']} px, EPE {o['epe']:.3f}, Bad-3 {o['bad3']:.1f}%, density {o['density']:.1f}%, "
              f"{o['epe'] * o['count'] / (r['epe'] * r['count']):.0%} of the total error")
    for lo, hi in bands:
        band = noc & (gt >= lo) & (gt < hi)
        b = disparity_metrics(pred, gt, band)
        print(f"  non-occluded {lo:2d}-{hi:2d} px: {b['count']:6d} px, EPE {b['epe']:.3f}, Bad-1 {b['bad1']:.1f}%, "
              f"median signed error {np.nanmedian(signed[band]):+.2f} px")
