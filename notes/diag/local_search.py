"""Where the real scene's Bad-1 comes from: the network's full-resolution output D1 against D1
refined by a plain local search on the full-resolution images (no learning).

D1 is a convex mix of the 1/4-resolution D0 (Sec. 2.4: superpixel weights over D0), so nothing at
full resolution looks at the images again. If D1 is 1-3 px off on smooth, textured surfaces, a
ZNCC search of +-3 px around it (0.25 px steps, parabola fit) should take those pixels below 1 px;
if the errors were noise or a bug in the disparity path, it would not. Scored with the package's
own metrics (holes filled as `mafnet eval` does). Run from the repo root:

    .venv/bin/python notes/diag/local_search.py [CKPT|-] [real-motorcycle|synthetic-photo|synthetic-layered [N]]
"""
import sys

import cv2
import numpy as np

from mafnet_ros.baselines import SGBMBaseline
from mafnet_ros.data import load_real_scene
from mafnet_ros.evaluate import score_sample
from mafnet_ros.inference import StereoEstimator


def zncc(a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
    """Zero-mean normalised cross-correlation of a and b over k x k windows."""
    def box(x):
        return cv2.boxFilter(x, -1, (k, k))
    ma, mb = box(a), box(b)
    return (box(a * b) - ma * mb) / np.sqrt(np.maximum((box(a * a) - ma * ma) * (box(b * b) - mb * mb), 1e-6))


def local_search(left, right, d, radius=3.0, step=0.25, k=7):
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (left, right))
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.nan_to_num(d, nan=0.0).astype(np.float32)
    deltas = np.arange(-radius, radius + 1e-6, step, dtype=np.float32)
    c = np.stack([zncc(gl, cv2.remap(gr, xx - base - dl, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), k)
                  for dl in deltas])
    i = np.clip(c.argmax(0), 1, len(deltas) - 2)
    c0, c1, c2 = (np.take_along_axis(c, (i + o)[None], 0)[0] for o in (-1, 0, 1))
    den = c0 - 2 * c1 + c2
    sub = np.where(den < -1e-6, 0.5 * (c0 - c2) / np.where(den < -1e-6, den, -1.0), 0.0) * step
    out = d + deltas[i] + sub
    return np.where(np.isfinite(d) & (xx - out >= 0), out, np.nan).astype(np.float32)


def main() -> None:
    """[CKPT] [DATASET [N]]: DATASET real-motorcycle (default) or a `mafnet eval` synthetic set (its
    first N pairs, default 10; per-image metrics averaged)."""
    from argparse import Namespace

    from mafnet_ros.evaluate import load_dataset
    from mafnet_ros.metrics import aggregate

    ckpt = sys.argv[1] if len(sys.argv) > 1 and sys.argv[1] != "-" else None
    name = sys.argv[2] if len(sys.argv) > 2 else "real-motorcycle"
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 10
    if name == "real-motorcycle":
        samples = [load_real_scene()]
    else:
        ds = load_dataset(Namespace(dataset=name, root=None, split=None, length=50, size=None, seed=None))
        samples = [ds[i] for i in range(min(n, len(ds)))]
    est = StereoEstimator.load(ckpt, device="cpu")
    rows = {"MAFNet D1": [], "MAFNet D1 + ZNCC7 +-3 px": [], "OpenCV SGBM": []}
    for s in samples:
        d1 = est.predict(s["left"], s["right"])
        for key, pred in zip(rows, (d1, local_search(s["left"], s["right"], d1),
                                    SGBMBaseline().predict(s["left"], s["right"]))):
            rows[key].append(score_sample(s, pred, None))
    print(f"{name}: {len(samples)} pair(s), {samples[0]['left'].shape[1]}x{samples[0]['left'].shape[0]} (width x height)")
    for key, ms in rows.items():
        m = aggregate(ms, "mean")
        print(f"{key:26s} EPE {m['epe']:.2f}  Bad-1 {m['bad1']:.1f}  Bad-2 {m['bad2']:.1f}  Bad-3 {m['bad3']:.1f}")


if __name__ == "__main__":
    main()
