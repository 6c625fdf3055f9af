"""Which confidence from Eq. (2)'s probability volume P ranks the network's pixels best by correctness.

    .venv/bin/python notes/diag/confidence.py [CKPT]     # no CKPT: the shipped weights

At 1/4 resolution (D0 against the GT sampled at each cell's centre, errors in full-resolution px), on
the real scene and on photo pairs 0, 5, ..., 45: the share of pixels whose P is bimodal (the two most
probable candidates not adjacent, the second above 0.2) and how accurate they are, which candidates are
ever the most probable, and whether pixels whose truth lies at an unused one are less accurate; then, per
candidate score, its AUC for "D0 within 1 px" and "within 3 px" and the EPE left after dropping the
lowest-scored 20% of pixels. Scores: the mass within +-k candidates of D0 (k = 1 was the shipped
confidence before 2026-12-22), the peak probability, exp(-H(P)) (shipped since:
model.upsample.regression_confidence; any monotone function of the entropy ranks alike) and
1 / (1 + the standard deviation of P). Last, at full resolution, what `confidence_threshold` t keeps of the
estimates (the node's and StereoEstimator's confidence) and their EPE / Bad-3 (no hole filling).
2026-12-22, v1.7: bimodal on 45% (real) and 43% (photo) of pixels, 69% / 72% of them within 1 px; AUC
(within 3 px) mass +-1 0.715 / 0.774, +-2 0.834 / 0.863, +-3 0.849 / 0.904, peak 0.777 / 0.841, entropy
0.865 / 0.905, 1 / (1 + std) 0.836 / 0.885. exp(-H) at t = 0.3 keeps 93.7% / 95.3% of the estimates at
1.20 / 0.82 px EPE and 5.5 / 4.1% Bad-3 (all: 1.64 / 1.10 px, 9.2 / 6.9%); the mass within +-1 at t = 0.1 kept
87.7% / 94.2% at 1.69 / 1.08 px, worse than all on the real scene (measured with it patched back in).
2026-12-25, v1.8: bimodal on 45.9% / 42.6%, 68.8% / 72.4% of them within 1 px; exp(-H) AUC (within 3 px) 0.871 /
0.908; at t = 0.3 it keeps 93.4% / 95.1% at 1.16 / 0.80 px EPE and 5.2 / 4.0% Bad-3 (all: 1.60 / 1.12 px, 8.7 / 7.0%).
"""
import sys

import numpy as np
import torch

import mafnet_ros.model.mafnet as mafnet_module
from mafnet_ros.data import build_dataset
from mafnet_ros.data.synthetic import load_real_scene
from mafnet_ros.inference import StereoEstimator

torch.set_num_threads(2)
est = StereoEstimator.load(sys.argv[1] if len(sys.argv) > 1 else None, device="cpu")
captured = {}
regression = mafnet_module.disparity_regression


def capture(cost: torch.Tensor):
    d0, prob = regression(cost)
    captured["p"], captured["d0"] = prob[0].double().numpy(), d0[0, 0].double().numpy()
    return d0, prob


mafnet_module.disparity_regression = capture


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Mann-Whitney AUC: the chance that a random positive scores above a random negative."""
    ranks = np.empty(len(score))
    ranks[np.argsort(score, kind="stable")] = np.arange(len(score))
    n1 = positive.sum()
    return float((ranks[positive].sum() - n1 * (n1 - 1) / 2) / (n1 * (len(score) - n1)))


def scores(p: np.ndarray, d0: np.ndarray) -> dict:
    c = np.arange(p.shape[0])[:, None, None]
    out = {f"mass +-{k}": (p * (np.abs(c - d0) <= k)).sum(0) for k in (1, 2, 3)}
    out["peak"] = p.max(0)
    out["exp(-H)"] = np.exp((p * np.log(np.maximum(p, 1e-300))).sum(0))
    out["1 / (1 + std)"] = 1 / (1 + np.sqrt((p * (c - d0) ** 2).sum(0)))
    return out


def study(name: str, pairs) -> None:
    per_score, errors, bimodal, full_res, argmax, truth, d1_errors = {}, [], [], [], [], [], []
    for left, right, gt, valid in pairs:
        d, c = est.predict_with_confidence(left, right)
        full_res.append((d, c, gt, valid))
        h, w = gt.shape
        hh, ww = (h + 3) // 4, (w + 3) // 4
        ys, xs = np.minimum(np.arange(hh) * 4 + 2, h - 1), np.minimum(np.arange(ww) * 4 + 2, w - 1)
        v = valid[np.ix_(ys, xs)]
        p, d0 = captured["p"][:, :hh, :ww], captured["d0"][:hh, :ww]
        for k, s in scores(p, d0).items():
            per_score.setdefault(k, []).append(s[v])
        errors.append(4 * np.abs(d0 - gt[np.ix_(ys, xs)] / 4)[v])
        top2, p2 = np.sort(np.argsort(p, 0)[-2:], 0), np.sort(p, 0)[-2]
        bimodal.append(((top2[1] - top2[0] > 1) & (p2 > 0.2))[v])
        argmax.append(p.argmax(0)[v])
        truth.append(gt[np.ix_(ys, xs)][v] / 4)
        d1_errors.append(np.abs(d - gt)[np.ix_(ys, xs)][v])
    e, bi = np.concatenate(errors), np.concatenate(bimodal)
    n_estimates = sum((valid & np.isfinite(d)).sum() for d, _, _, valid in full_res)
    print(f"{name}: {len(e)} 1/4-resolution pixels, within 1 px {(e <= 1).mean():.1%}; bimodal {bi.mean():.1%}, "
          f"{(e[bi] <= 1).mean():.1%} of them within 1 px")
    # which candidates P uses at all, and whether the truth lying at an unused one costs accuracy
    share = np.bincount(np.concatenate(argmax), minlength=captured["p"].shape[0]) / len(e)
    g, e1 = np.concatenate(truth), np.concatenate(d1_errors)
    nearest = np.minimum(np.round(g).astype(int), len(share) - 1)
    band = (g >= 1) & (g < 30)
    print(f"  candidates that are the argmax of >= 1% of pixels: {(share >= 0.01).sum()} of {len(share)}; of < 0.2%: "
          f"{np.flatnonzero(share < 0.002)[:24].tolist()}...")
    for label, m in (("an active", band & (share[nearest] >= 0.01)), ("an unused", band & (share[nearest] < 0.002))):
        if m.any():
            print(f"  truth (4-120 px) nearest {label} candidate: {m.sum()} px, D1 error median {np.nanmedian(e1[m]):.3f} "
                  f"px, within 1 px {np.nanmean(e1[m] <= 1):.1%}")
    for t in (0.0, 0.1, 0.2, 0.3, 0.5):
        kept_e = np.concatenate([np.abs(d - gt)[valid & np.isfinite(d) & (c >= t)] for d, c, gt, valid in full_res])
        print(f"  full resolution, confidence >= {t}: {len(kept_e) / n_estimates:.1%} of the estimates kept, EPE "
              f"{kept_e.mean():.2f} px, Bad-3 {100 * (kept_e > 3).mean():.1f}%")
    for k, s in per_score.items():
        s = np.concatenate(s)
        kept = s >= np.quantile(s, 0.2)
        print(f"  {k:13s} AUC (within 1 px) {auc(s, e <= 1):.3f}, (within 3 px) {auc(s, e <= 3):.3f}; "
              f"lowest 20% dropped: EPE {e[kept].mean():.2f} px (all {e.mean():.2f})")


real = load_real_scene()
study("real scene", [(real["left"], real["right"], real["disparity"], real["valid"])])
photo = build_dataset("synthetic-photo", root=None, split="test", length=50)
study("photo pairs 0, 5, ..., 45", [(p["left"], p["right"], p["disparity"], p["valid"] & (p["disparity"] < 192))
                                    for p in (photo[i] for i in range(0, 50, 5))])
