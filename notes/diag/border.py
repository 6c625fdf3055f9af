"""The left border (pixels whose true match x - d lies outside the right image): what a checkpoint keeps there.

    .venv/bin/python notes/diag/border.py [CKPT ...]     # no CKPT: the shipped weights

Such pixels cannot be matched; the estimator marks a pixel invalid when its estimate points past the
border (x - d < 0), so an estimate kept there is a guess, and the KITTI fill that `mafnet eval` applies
spreads it. Prints, per checkpoint:
- the photo set (`mafnet eval`'s 50 pairs, 0 < gt < 192): the share of its border pixels kept as estimates,
  and the EPE / Bad-3 of the estimates outside the border;
- the real scene: the same share, and where the kept pixels are (columns, rows);
- a uniqueness check on the one network run, as an alternative to a left-right check: D_L forward-warped to
  the right view with a z-buffer (the largest disparity landing on round(x - d) wins); a pixel becomes
  invalid when a pixel with a disparity larger by more than t px lands on its match. Scored with holes
  filled (metrics.disparity_metrics) on the real scene and on photo pairs 0, 5, ..., 45;
- the real scene with the estimator's confidence_threshold at 0.2 and 0.3.
"""
import sys

import numpy as np
import torch

from mafnet_ros.data import build_dataset
from mafnet_ros.data.synthetic import load_real_scene
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.metrics import aggregate, disparity_metrics

TOLERANCES = (1, 2)
torch.set_num_threads(1)


def left_border(gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return valid & (np.arange(gt.shape[1])[None] - gt < 0)


def uniqueness_checked(d: np.ndarray, t: float) -> np.ndarray:
    """d with the pixels whose right-view match is taken by a nearer pixel (by > t px) made NaN."""
    h, w = d.shape
    ok = np.isfinite(d)
    xr = np.round(np.arange(w)[None] - np.where(ok, d, 0)).astype(int)
    ok &= (xr >= 0) & (xr < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    zbuf = np.full((h, w), -np.inf)
    np.maximum.at(zbuf, (rows[ok], xr[ok]), d[ok])
    owner = np.full((h, w), -np.inf)
    owner[ok] = zbuf[rows[ok], xr[ok]]
    return np.where(ok & (owner > d + t), np.nan, d)


photo = build_dataset("synthetic-photo", root=None, split="test", length=50)
pairs = [photo[i] for i in range(50)]
real = load_real_scene()
for ck in sys.argv[1:] or [None]:
    est = StereoEstimator.load(ck, device="cpu")
    name = ck or "shipped"
    n_border = n_kept = 0
    errors, plain, checked = [], [], {t: [] for t in TOLERANCES}
    for i, p in enumerate(pairs):
        gt, valid = p["disparity"], p["valid"] & (p["disparity"] < 192)
        d = est.predict(p["left"], p["right"])
        border = left_border(gt, valid)
        n_border += border.sum()
        n_kept += (border & np.isfinite(d)).sum()
        errors.append(np.abs(d - gt)[valid & ~border & np.isfinite(d)])
        if i % 5 == 0:
            plain.append(disparity_metrics(d, p["disparity"], p["valid"], max_disparity=192))
            for t in TOLERANCES:
                checked[t].append(disparity_metrics(uniqueness_checked(d, t), p["disparity"], p["valid"],
                                                    max_disparity=192))
    e = np.concatenate(errors)
    print(f"{name}: photo set left border {n_border} px, kept {100 * n_kept / n_border:.1f}%; estimates outside "
          f"it EPE {e.mean():.3f}, Bad-3 {100 * (e > 3).mean():.2f}%")
    gt, valid = real["disparity"], real["valid"]
    d = est.predict(real["left"], real["right"])
    border = left_border(gt, valid)
    kept = border & np.isfinite(d)
    ys, xs = np.nonzero(kept)
    where = f" in columns {xs.min()}-{xs.max()}, rows {ys.min()}-{ys.max()}" if kept.any() else ""
    print(f"  real scene left border {border.sum()} px, kept {100 * kept.sum() / border.sum():.1f}%{where}")
    for label, real_d, photo_rows in [("plain", d, plain)] + [
            (f"uniqueness t = {t} px", uniqueness_checked(d, t), checked[t]) for t in TOLERANCES]:
        r = disparity_metrics(real_d, gt, valid)
        a = aggregate(photo_rows, "pooled")
        kept = left_border(gt, valid) & np.isfinite(real_d)
        print(f"  {label}: real EPE {r['epe']:.3f}, Bad-3 {r['bad3']:.2f}%, density {r['density']:.1f}%, border kept "
              f"{100 * kept.sum() / border.sum():.1f}%; photo pairs 0, 5, ..., 45 EPE {a['epe']:.3f}, "
              f"Bad-3 {a['bad3']:.2f}%, density {a['density']:.1f}%")
    for t in (0.2, 0.3):  # the estimator's confidence_threshold (exp(-H) confidence since 2026-12-22)
        est.confidence_threshold = t
        d = est.predict(real["left"], real["right"])
        r = disparity_metrics(d, gt, valid)
        print(f"  confidence_threshold {t}: real EPE {r['epe']:.3f}, Bad-3 {r['bad3']:.2f}%, density {r['density']:.1f}%, "
              f"border kept {100 * (border & np.isfinite(d)).sum() / border.sum():.1f}%")
