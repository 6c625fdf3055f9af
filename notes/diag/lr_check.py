"""A left-right consistency check on the network's output: what it keeps, and what it costs scored with holes filled.

    .venv/bin/python notes/diag/lr_check.py [CKPT]      # no CKPT: the shipped weights

D_L = predict(left, right); D_R = the left-view estimate of the mirrored, swapped pair (right, left
flipped), flipped back: the right view's disparity. A pixel keeps D_L where |D_L(x) - D_R(round(x - D_L(x)))|
<= t (SGBM's disp12MaxDiff); other pixels become invalid. Prints, for the real scene, the EPE / Bad-3 of
the kept estimates alone (what a point cloud gets), then everything scored as `mafnet eval` scores it
(metrics.disparity_metrics, holes filled as the KITTI devkit does), and the same scoring on 10 of the
photo set's 50 pairs. Twice the network's cost per frame.
"""
import sys

import numpy as np
import torch

from mafnet_ros.data import build_dataset
from mafnet_ros.data.synthetic import load_real_scene
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.metrics import aggregate, disparity_metrics

TOLERANCES = (1, 2, 3)
torch.set_num_threads(1)
est = StereoEstimator.load(sys.argv[1] if len(sys.argv) > 1 else None, device="cpu")


def checked(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, dict]:
    """D_L, and D_L with the pixels that fail the check at each tolerance made NaN."""
    dl = est.predict(left, right)
    dr = est.predict(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))[:, ::-1]
    h, w = dl.shape
    xr = np.round(np.arange(w)[None] - np.nan_to_num(dl, nan=-1e6)).astype(int)  # NaN: no match, never kept
    inside = (xr >= 0) & (xr < w)
    dr_at = np.full_like(dl, np.nan)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    dr_at[inside] = dr[rows[inside], xr[inside]]
    return dl, {t: np.where(np.abs(dl - dr_at) <= t, dl, np.nan) for t in TOLERANCES}


s = load_real_scene()
dl, kept = checked(s["left"], s["right"])
gt, valid = s["disparity"], s["valid"]
for name, d in [("plain", dl)] + [(f"t = {t} px", kept[t]) for t in TOLERANCES]:
    m = valid & np.isfinite(d)
    err = np.abs(d - gt)[m]
    r = disparity_metrics(d, gt, valid)
    print(f"real, {name}: kept estimates EPE {err.mean():.3f}, Bad-3 {100 * (err > 3).mean():.1f}%, density "
          f"{r['density']:.1f}%; holes filled EPE {r['epe']:.3f}, Bad-2 {r['bad2']:.2f}%, Bad-3 {r['bad3']:.2f}%")
ds = build_dataset("synthetic-photo", root=None, split="test", length=50)
rows = {"plain": []} | {t: [] for t in TOLERANCES}
for i in range(0, 50, 5):
    p = ds[i]
    dl, kept = checked(p["left"], p["right"])
    rows["plain"].append(disparity_metrics(dl, p["disparity"], p["valid"], max_disparity=192))
    for t in TOLERANCES:
        rows[t].append(disparity_metrics(kept[t], p["disparity"], p["valid"], max_disparity=192))
for name, scored in rows.items():
    a = aggregate(scored, "pooled")
    print(f"photo pairs 0, 5, ..., 45, {name if name == 'plain' else f't = {name} px'}: holes filled EPE {a['epe']:.3f}, "
          f"Bad-3 {a['bad3']:.2f}%, density {a['density']:.1f}%")
