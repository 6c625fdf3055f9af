"""What the network predicts where `mafnet eval`'s photo set reaches 144-192 px (issue 3's weak band).

    .venv/bin/python notes/diag/top_band.py [CKPT]

One line per scene with at least 50 such pixels (only scene 37 of the 50): their ground-truth range and median, and the
median / max of the prediction there (the estimator's output, holes not filled).
"""
import sys

import numpy as np
import torch

from mafnet_ros.data import build_dataset
from mafnet_ros.inference import StereoEstimator

torch.set_num_threads(1)
est = StereoEstimator.load(sys.argv[1] if len(sys.argv) > 1 else None, device="cpu")
ds = build_dataset("synthetic-photo", root=None, split="test", length=50)
for i in range(len(ds)):
    s = ds[i]
    gt = s["disparity"]
    band = (gt >= 144) & (gt < 192) & np.isfinite(gt)
    if band.sum() < 50:
        continue
    pred = est.predict(s["left"], s["right"])
    print(f"scene {i}: {int(band.sum())} px, gt {gt[band].min():.0f}-{gt[band].max():.0f}, "
          f"gt median {np.median(gt[band]):.1f}, prediction median {np.nanmedian(pred[band]):.1f} max {np.nanmax(pred[band]):.1f}")
