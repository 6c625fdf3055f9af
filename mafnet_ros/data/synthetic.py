"""Synthetic rectified stereo with exact ground truth, deterministic by seed.

Two families (`SyntheticStereo(family=...)`):

* ``layered``: a background of one or two slanted planes (wall, ground: their z-buffered union
  gives a crease) plus 3-12 objects, each a slanted disparity plane d = a + b x + c y with a
  shape mask (polygons, ellipses, rotated boxes, silhouettes cut from photo segments, thin poles,
  wires and fences). Textures: photo crops, fractal noise, textureless patches, repetitive
  patterns (stripes, checkers, tiled patches). Both views are rendered by inverse mapping: for a
  plane, the right pixel xr sees the left-coordinate point x = (xr + a + c y) / (1 - b), so every
  layer is sampled exactly (bicubic, sub-pixel) and a per-pixel z-buffer (largest disparity wins)
  composites the layers in each view; nearer layers occlude farther ones in both views.
* ``photo``: stereo from one real photo (the idea of Watson et al., ECCV 2020, with a
  segmentation instead of a monocular depth network). The photo's own segments (felzenszwalb at
  two scales; fine segments nested in coarse ones) get slanted planes: a coarse segment ("object")
  gets a plane whose depth mixes a random scene layout (ground-plane-like ramp) with a random
  occlusion order; some fine segments inside it get small extra offsets. Disparity edges so follow
  image edges. The right view is rendered by forward warping with a z-buffer: every left pixel is
  splatted (vectorised, `np.maximum.at` on a key of quantised disparity and segment id) to the two
  right pixels around x - d; the winning segment's plane then gives the exact sub-pixel source
  x = xr + d_R(xr), sampled bicubically. Disocclusions (right pixels no left pixel reaches) are
  filled by mirroring the adjacent background texture about one fitted axis per hole, so holes are
  neither blurry, flat nor streaky (a network must not learn "blur = occluded").

Both: the scene is built on a canvas wider than the left image by the largest disparity, so the
right view's right border shows real content (as a real right camera does). Per scene the
disparity range [lo, hi] is sampled with hi log-uniform in [8, max_disparity] and lo in
[0, 0.4 hi], so small and large disparities are both common. A camera response (gain,
per-channel gain, gamma) shared by the two views with small per-view differences, and per-view
Gaussian blur and noise, are applied unless ``photometric=False``
(the clean pair, used to check the GT by warping). Samples carry ``disparity`` (left view, px),
``valid`` (all true), ``occlusion`` (left pixels not visible in the right view, out-of-view
included) and ``noc`` (its complement).

Photos (bundled with scikit-image and matplotlib, nothing downloaded), fixed split:

* train: skimage ``astronaut.png brick.png cell.png chelsea.png clock_motion.png coins.png
  color.png grass.png hubble_deep_field.jpg ihc.png moon.png page.png retina.jpg rocket.jpg
  text.png``, matplotlib ``grace_hopper.jpg``, and this package's own ``china.jpg flower.jpg
  ascent.png`` (``mafnet_ros/data/photos/``: copies of scikit-learn's and PyWavelets' sample
  photos, licences in its README; since 2026-12-17, :data:`DATA_VERSION` 2, stage 12 of the
  shipped weights: 16 photos were few, and these add outdoor scenery and railings)
* val: skimage ``coffee.png camera.png gravel.png``
* never used: skimage ``motorcycle_left.png motorcycle_right.png motorcycle_disp.npz``, a real
  Middlebury pair held out as the real-scene test (`load_real_scene`); also synthetic drawings
  (phantom, logo, chessboard) and tiny images. ``horse.png`` is used as a silhouette mask only.

Determinism: sample ``i`` draws everything from ``np.random.default_rng([seed, split_id, i])``
(split_id 0 train, 1 val), so samples do not depend on the order they are asked for, on
DataLoader workers, or on the global RNG; val samples use other streams and only val photos.
"""

from __future__ import annotations

import hashlib
import os
import threading
import warnings
import zipfile

import cv2
import numpy as np

from ..cache import cache_dir, publish
from ..images import to_uint8

__all__ = ["SyntheticStereo", "TRAIN_PHOTOS", "VAL_PHOTOS", "HELD_OUT", "DATA_VERSION", "load_real_scene",
           "photo_path"]

TRAIN_PHOTOS = (
    "astronaut.png", "brick.png", "cell.png", "chelsea.png", "clock_motion.png", "coins.png",
    "color.png", "grass.png", "hubble_deep_field.jpg", "ihc.png", "moon.png", "page.png",
    "retina.jpg", "rocket.jpg", "text.png", "mpl:grace_hopper.jpg",
    "pkg:china.jpg", "pkg:flower.jpg", "pkg:ascent.png",
)
# The training data stream's version: what a seed renders. A run resumes only on the version it
# started with (`mafnet_ros.train`). 1: the 16 photos before 2026-12-17; 2: + the 3 ``pkg:`` photos;
# 3 (2026-12-21): photo-family holes mirrored about one axis per hole (`_fill_disocclusions`), its
# segments exactly inside [lo, hi] (`_fit_segments_to_range`), thin layers' gaps closed in the right view.
DATA_VERSION = 3
VAL_PHOTOS = ("coffee.png", "camera.png", "gravel.png")
HELD_OUT = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")
_SILHOUETTES = ("horse.png",)
_SPLITS = {"train": 0, "val": 1}
_MAX_PHOTO_SIDE = 768  # larger photos (retina, hubble) are downscaled once on load

_cache_lock = threading.Lock()
_photo_cache: dict[str, np.ndarray] = {}
_segment_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def _split_name(name: str) -> tuple[str, str]:
    prefix, _, file = name.rpartition(":")
    if prefix not in ("", "mpl", "pkg"):
        raise ValueError(f"unknown photo source {prefix!r} in {name!r}: '' (scikit-image), 'mpl' or 'pkg'")
    return prefix, file


def photo_path(name: str) -> str:
    """File path of a bundled photo: ``"x.png"`` is in skimage/data, ``"mpl:x.jpg"`` in matplotlib's
    sample_data, ``"pkg:x.jpg"`` in this package's ``data/photos`` (package data)."""
    prefix, file = _split_name(name)
    if prefix == "mpl":
        import matplotlib

        path = os.path.join(matplotlib.get_data_path(), "sample_data", file)  # Debian moves mpl-data
    elif prefix == "pkg":
        from importlib.resources import files

        path = str(files("mafnet_ros.data.photos") / file)
    else:
        import skimage

        path = os.path.join(os.path.dirname(skimage.__file__), "data", file)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"bundled photo {name} not found at {path}: "
                                "the installed scikit-image/matplotlib/mafnet_ros lack their sample data")
    return path


def _load_photo(name: str) -> np.ndarray:
    """RGB uint8 photo, cached per process (DataLoader workers forked later share the cache)."""
    if os.path.basename(_split_name(name)[1]) in HELD_OUT:  # "./x.png", "a/../x.png" too
        raise ValueError(f"{name} is the held-out real stereo test scene and must not be used as texture")
    with _cache_lock:
        img = _photo_cache.get(name)
    if img is not None:
        return img
    raw = cv2.imread(photo_path(name), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise OSError(f"cannot decode {photo_path(name)}")
    raw = to_uint8(raw)  # the bundled photos are 8-bit; a 16-bit one as every other image input
    if raw.ndim == 2:
        img = cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
    elif raw.shape[2] == 4:
        img = cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    s = _MAX_PHOTO_SIDE / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    with _cache_lock:
        _photo_cache[name] = img
    return img


def _pyramid_level(name: str, scale: float):
    """(image, labels, level) of a photo for drawing it at ``scale``: pre-filtered by pyrDown levels
    (cached) so that no view is sampled at less than 0.7x, as a camera's optics would band-limit it.
    """
    level = 0
    while scale * 2 ** level < 0.7 and level < 4:
        level += 1
    key = f"{name}@{level}"
    with _cache_lock:
        img = _photo_cache.get(key)
    if img is None:
        img = _load_photo(name) if level == 0 else cv2.pyrDown(_pyramid_level(name, scale * 2)[0])
        with _cache_lock:
            _photo_cache[key] = img
    return img, level


_FELZENSZWALB = {"coarse": dict(scale=600, sigma=0.8, min_size=400), "fine": dict(scale=80, sigma=0.6, min_size=60)}
"""The two felzenszwalb segmentations of a photo: objects (coarse) and their parts (fine)."""


def _segment_photo(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels HxW int32 of fine-in-coarse segments, coarse id per label int32) of an RGB photo.

    A label is one (coarse, fine) pair, so every fine label lies inside exactly one coarse segment.
    """
    from skimage.segmentation import felzenszwalb

    coarse = felzenszwalb(img, **_FELZENSZWALB["coarse"]).astype(np.int64)
    fine = felzenszwalb(img, **_FELZENSZWALB["fine"]).astype(np.int64)
    pair = coarse * (int(fine.max()) + 1) + fine
    uniq, labels = np.unique(pair, return_inverse=True)
    coarse_of = (uniq // (int(fine.max()) + 1)).astype(np.int32)
    return labels.reshape(img.shape[:2]).astype(np.int32), coarse_of


def segment_cache_path(name: str, img: np.ndarray):
    """Where :func:`_segments` keeps a photo's segmentation across processes (under
    :func:`mafnet_ros.cache.cache_dir`): named by a digest of the pixels, the felzenszwalb
    settings and scikit-image's version, so any change to one of them misses."""
    import skimage

    digest = hashlib.sha1()
    for part in (skimage.__version__, repr(sorted((k, sorted(v.items())) for k, v in _FELZENSZWALB.items())),
                 str(img.shape), str(img.dtype)):
        digest.update(part.encode() + b"\0")
    digest.update(np.ascontiguousarray(img).tobytes())
    stem = "".join(c if c.isalnum() or c in ".-_" else "_" for c in name)
    return cache_dir() / "segments" / f"{stem}-{digest.hexdigest()[:16]}.npz"


def _read_segments(path, shape) -> tuple[np.ndarray, np.ndarray] | None:
    """A cached segmentation, checked for the photo's shape and consistent labels; None when absent."""
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            labels, coarse_of = z["labels"], z["coarse_of"]
        if (labels.shape != tuple(shape) or labels.dtype != np.int32 or coarse_of.dtype != np.int32
                or coarse_of.ndim != 1 or labels.min() < 0 or labels.max() >= len(coarse_of)):
            raise ValueError(f"labels {labels.dtype} {labels.shape}, coarse_of {coarse_of.dtype} {coarse_of.shape}")
        return labels, coarse_of
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        warnings.warn(f"the cached photo segmentation {path} does not read ({e}); segmenting the photo again",
                      stacklevel=3)
        return None


def _segments(name: str) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_segment_photo` of a photo, cached in this process and on disk (~1-3 s per photo
    saved at every start of a process that renders photo scenes: training, its DataLoader
    workers' parent, `mafnet eval`). A cache folder that cannot be written only warns."""
    with _cache_lock:
        seg = _segment_cache.get(name)
    if seg is not None:
        return seg
    img = _load_photo(name)
    path = segment_cache_path(name, img)
    seg = _read_segments(path, img.shape[:2])
    if seg is None:
        seg = _segment_photo(img)

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez_compressed(f, labels=seg[0], coarse_of=seg[1])
        try:
            publish(path, write)
        except OSError as e:
            warnings.warn(f"could not cache the segmentation of {name} in {path.parent} ({e}); "
                          f"set MAFNET_CACHE to a writable folder", stacklevel=2)
    with _cache_lock:
        _segment_cache[name] = seg
    return seg


def load_real_scene() -> dict:
    """The held-out real stereo pair: Middlebury 2014 "Motorcycle" as bundled with scikit-image.

    Returns a sample dict (``left``, ``right`` 500x741x3 uint8 RGB, ``disparity`` float32 px of
    the left view, ``valid``, ``name``). The npz stores positive left-view disparities; non-finite
    or <= 0 values are unknown: ``valid`` false and ``disparity`` 0 there. No occlusion mask.
    """
    import skimage

    base = os.path.join(os.path.dirname(skimage.__file__), "data")
    left = cv2.cvtColor(cv2.imread(os.path.join(base, "motorcycle_left.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(os.path.join(base, "motorcycle_right.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    with np.load(os.path.join(base, "motorcycle_disp.npz")) as z:
        disp = np.asarray(z["arr_0"], dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    return {"left": left, "right": right, "disparity": np.where(valid, disp, 0).astype(np.float32),
            "valid": valid, "name": "middlebury2014-motorcycle"}


# ----------------------------------------------------------------------------------------------
# textures, shapes, planes


def _fractal_noise(rng, h, w, channels=1, base=None, octaves=5, persistence=0.55):
    """Multi-octave value noise in [0, 1], HxWxC float32 (bicubic-upsampled random grids)."""
    base = base or int(rng.integers(4, 40))
    out = np.zeros((h, w, channels), np.float32)
    amp, total = 1.0, 0.0
    cell = max(h, w) / base
    for _ in range(octaves):
        gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
        grid = rng.random((gh, gw, channels), dtype=np.float32)
        up = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        out += amp * up.reshape(h, w, channels)
        total += amp
        amp *= persistence
        cell /= 2
        if cell < 1.5:
            break
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _random_color(rng):
    return rng.uniform(0, 255, 3).astype(np.float32)


def _photo_texture(rng, photos, h, w, scale_range=(0.35, 2.0), allow_vflip=True):
    """A random affine view (scale, rotation, flips, channel permutation, tint) of a photo, HxWx3 float32."""
    name = photos[int(rng.integers(len(photos)))]
    pw, ph = _load_photo(name).shape[1::-1]
    s = float(np.exp(rng.uniform(*np.log(scale_range))))
    s = max(s, 1.05 * max(w / pw, h / ph) * 0.5)  # at most 2x upsampling beyond cover
    img, level = _pyramid_level(name, s)
    s *= 2 ** level
    ph, pw = img.shape[:2]
    ang = rng.uniform(-25, 25) if rng.random() < 0.4 else 0.0
    M = cv2.getRotationMatrix2D((pw / 2, ph / 2), ang, s)
    M[:, 2] += (w / 2 - pw / 2, h / 2 - ph / 2)
    M[:, 2] += rng.uniform(-0.5, 0.5, 2) * (pw * s, ph * s) * 0.5
    if rng.random() < 0.5:
        M[0] = -M[0]
        M[0, 2] += w - 1
    if allow_vflip and rng.random() < 0.2:
        M[1] = -M[1]
        M[1, 2] += h - 1
    tex = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    tex = tex.astype(np.float32)
    if rng.random() < 0.3:
        tex = tex[:, :, rng.permutation(3)]
    if rng.random() < 0.3:
        tex = tex * rng.uniform(0.6, 1.25, 3).astype(np.float32)
    return np.ascontiguousarray(tex)


def _procedural_texture(rng, h, w):
    """Fractal noise mapped between two random colours (sometimes three-channel noise)."""
    if rng.random() < 0.3:
        n = _fractal_noise(rng, h, w, 3)
        return n * rng.uniform(80, 255) + rng.uniform(0, 60)
    n = _fractal_noise(rng, h, w, 1, persistence=rng.uniform(0.4, 0.7))
    c1, c2 = _random_color(rng), _random_color(rng)
    return c1 + (c2 - c1) * n


def _textureless(rng, h, w):
    """A flat colour with a faint smooth gradient (a few grey levels): matching must propagate."""
    c = _random_color(rng)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    g = rng.uniform(-1, 1, 2) * rng.uniform(0, 6) / max(h, w)
    return np.broadcast_to(c, (h, w, 3)) + ((xx * g[0] + yy * g[1])[..., None])


def _repetitive(rng, h, w, photos):
    """Periodic patterns: smooth or hard stripes, checkers, or a small photo patch tiled.

    Hard-edged patterns are blurred (sigma 0.7) as a lens would: unfiltered edges alias differently
    in the two views, which no camera produces.
    """
    kind = rng.integers(3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    c1, c2 = _random_color(rng), _random_color(rng)
    if kind == 0:
        period = rng.uniform(4, 40)
        th = rng.uniform(0, np.pi)
        v = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * np.cos(th) + yy * np.sin(th)) / period)
        if rng.random() < 0.5:
            v = cv2.GaussianBlur((v > 0.5).astype(np.float32), (0, 0), 0.7)
        return c1 + (c2 - c1) * v[..., None]
    if kind == 1:
        p = rng.uniform(4, 32)
        v = cv2.GaussianBlur(((np.floor(xx / p) + np.floor(yy / p)) % 2).astype(np.float32), (0, 0), 0.7)
        return c1 + (c2 - c1) * v[..., None]
    patch = _photo_texture(rng, photos, int(rng.integers(8, 40)), int(rng.integers(8, 40)))
    reps = (h // patch.shape[0] + 1, w // patch.shape[1] + 1, 1)
    return np.ascontiguousarray(np.tile(patch, reps)[:h, :w])


def _texture(rng, h, w, photos, weights=(0.5, 0.22, 0.13, 0.15)):
    kind = rng.choice(4, p=np.asarray(weights) / np.sum(weights))
    if kind == 0:
        return _photo_texture(rng, photos, h, w)
    if kind == 1:
        return _procedural_texture(rng, h, w)
    if kind == 2:
        return _textureless(rng, h, w)
    return _repetitive(rng, h, w, photos)


def _shape_mask(rng, h, w, photos, size):
    """One object mask (uint8 0/1) on the HxW canvas, with a characteristic size in px."""
    m = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(-0.05 * w, 1.05 * w), rng.uniform(-0.05 * h, 1.05 * h)
    kind = rng.choice(5, p=[0.3, 0.15, 0.15, 0.25, 0.15])
    if kind == 0:  # star-convex polygon
        n = int(rng.integers(3, 14))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = size * rng.uniform(0.35, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
        cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    elif kind == 1:
        axes = (max(1, int(size * rng.uniform(0.3, 1))), max(1, int(size * rng.uniform(0.3, 1))))
        cv2.ellipse(m, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, 1, -1)
    elif kind == 2:  # rotated box
        box = cv2.boxPoints(((cx, cy), (size * rng.uniform(0.4, 2), size * rng.uniform(0.4, 2)),
                             rng.uniform(0, 90)))
        cv2.fillPoly(m, [np.round(box * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    else:  # natural contour: a coarse segment of a photo, or a silhouette
        if kind == 3:
            name = photos[int(rng.integers(len(photos)))]
            labels, coarse_of = _segments(name)
            coarse = coarse_of[labels]
            ids, counts = np.unique(coarse[::4, ::4], return_counts=True)
            ok = ids[(counts > 30)]
            src = (coarse == (ok[rng.integers(len(ok))] if len(ok) else ids[0])).astype(np.uint8)
        else:
            sil = cv2.imread(photo_path(_SILHOUETTES[0]), cv2.IMREAD_UNCHANGED)
            g = sil[..., 3] if sil.ndim == 3 and sil.shape[2] == 4 else (sil if sil.ndim == 2 else sil[..., 0])
            src = (g < 128).astype(np.uint8) if g.mean() > 128 else (g >= 128).astype(np.uint8)
        ys, xs = np.nonzero(src)
        if len(xs) == 0:
            return m
        src = src[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
        s = 2 * size / max(src.shape)
        M = cv2.getRotationMatrix2D((src.shape[1] / 2, src.shape[0] / 2), rng.uniform(-30, 30), s)
        M[:, 2] += (cx - src.shape[1] / 2, cy - src.shape[0] / 2)
        if rng.random() < 0.5:
            M[0] = -M[0]
            M[0, 2] += 2 * cx
        m = cv2.warpAffine(src, M, (w, h), flags=cv2.INTER_NEAREST)
    return m


def _thin_mask(rng, h, w):
    """Thin structures: a pole, a sagging wire, or a fence of parallel bars (1-4 px wide)."""
    m = np.zeros((h, w), np.uint8)
    kind = rng.integers(3)
    t = int(rng.integers(1, 5))
    if kind == 0:
        x0 = rng.uniform(0, w)
        cv2.line(m, (int(x0), int(rng.uniform(-h, 0.5 * h))),
                 (int(x0 + rng.uniform(-0.3, 0.3) * h), int(rng.uniform(0.5 * h, 2 * h))), 1, t)
    elif kind == 1:
        xs = np.linspace(-0.1 * w, 1.1 * w, 40)
        y0, sag = rng.uniform(0, h), rng.uniform(-0.3, 0.3) * h
        ys = y0 + sag * (1 - ((xs - w / 2) / (0.6 * w)) ** 2) + rng.uniform(-0.2, 0.2) * (xs - w / 2)
        cv2.polylines(m, [np.stack([xs, ys], 1).astype(np.int32)], False, 1, t)
    else:
        period = rng.uniform(6, 30)
        x0, x1 = sorted(rng.uniform(-0.1 * w, 1.1 * w, 2))
        y0, y1 = sorted(rng.uniform(0, h, 2))
        y0, y1 = min(y0, h * 0.6), max(y1, y0 + 0.25 * h)
        for x in np.arange(x0, x1, period):
            cv2.line(m, (int(x), int(y0)), (int(x), int(y1)), 1, t)
        if rng.random() < 0.7:
            cv2.line(m, (int(x0), int(y0)), (int(x1), int(y0)), 1, t)
            cv2.line(m, (int(x0), int(y1)), (int(x1), int(y1)), 1, t)
    return m


def _floor_texture(rng, h, w, photos):
    """A weakly textured floor in its own (world) coordinates, HxWx3 float32: a grey-ish base colour,
    fine grain of a few grey levels, low-frequency stains and shading, sometimes a photo at low contrast
    (concrete, linoleum, asphalt: what the real scene's floor is, and where matching finds spurious minima)."""
    base = rng.uniform(50, 210) * (1 + rng.uniform(-0.12, 0.12, 3)).astype(np.float32)
    grain = _fractal_noise(rng, h, w, 1, base=int(rng.integers(max(h, w) // 6, max(h, w) // 2 + 2)),
                           persistence=rng.uniform(0.5, 0.8)) - 0.5
    stains = _fractal_noise(rng, h, w, 1, base=int(rng.integers(2, 7))) - 0.5
    tex = base + rng.uniform(4, 24) * grain + rng.uniform(0, 50) * stains
    if rng.random() < 0.3:
        photo = _photo_texture(rng, photos, h, w)
        tex = tex + rng.uniform(0.05, 0.3) * (photo - photo.mean((0, 1)))
    return tex.astype(np.float32)


def _add_floor(rng, left, right, disp, disp_r, hit_r, lo, hi, photos):
    """Composite a ground plane into a rendered scene, z-buffered in both views (in place).

    The floor covers rows y >= y_top of the whole canvas, so it crosses the left border, where its
    pixels have no match, as the real scene's floor does (the pixels the shipped weights' candidates
    lose: `notes/diag/border.py`). Its disparity is a plane d = a + b x + c y growing downwards (c > 0;
    |b| <= 0.015: a little camera roll). Its texture is perspective-mapped from world coordinates
    (u, v) = (s_u (x - x0) / d, s_v / d), so it is foreshortened towards the top as a real floor is, and the
    right pixel xr shows the world point of the left pixel x = (xr + a + c y) / (1 - b): both views
    sample one surface (cubic, as the families do). s_v = f s_u (f: a focal length of 0.6-1.2 W) makes
    the texture isotropic on the floor; s_u puts about one texel per pixel on the nearest rows, and the
    farther rows read a mip level of the texture by their footprint, so nothing aliases. The floor
    wins a pixel where it is nearer than the scene (right view: than what the scene shows there,
    disocclusion fills included, which hide nothing nearer). Our choice, not the paper's.
    """
    h, w = disp.shape
    wc = w + int(np.ceil(hi)) + 2
    y_top = int(rng.uniform(0.25, 0.8) * h)
    d_bot = rng.uniform(lo + 0.3 * (hi - lo), hi)
    d_top = min(max(lo + (d_bot - lo) * rng.uniform(0.0, 0.6), 1.0, lo), (d_bot - 1) / 1.3)
    if d_top < max(lo, 0.5):  # the range is too narrow for a floor (it needs d_bot >= 1.3 d_top + 1)
        return
    c = (d_bot - d_top) / (h - 1 - y_top)
    b = rng.uniform(-1, 1) * min(0.015, min(0.25 * (d_top - lo), hi - d_bot) / (wc / 2))
    a = d_top - c * y_top - b * wc / 2
    d_min, d_max = d_top - abs(b) * wc / 2, d_bot + abs(b) * wc / 2  # inside [lo, hi]
    yy, xx = np.mgrid[y_top:h, 0:w].astype(np.float64)
    f = rng.uniform(0.6, 1.2) * w  # the camera's focal length, px: the world texture is isotropic in (X, Z)
    s_u = rng.uniform(0.5, 1.5) * d_max ** 2 / (f * c)  # about one texel per pixel at the nearest row
    s_v, x0 = f * s_u, wc / 2
    u0, v0 = -s_u * x0 / d_min - 4, s_v / d_max - 4
    size = (int(s_v / d_min - v0) + 5, int(2 * s_u * x0 / d_min) + 9)
    if max(size) > 4096:  # a floor seen almost edge-on over a wide range: skip rather than build it
        return
    levels = [_floor_texture(rng, *size, photos)]
    while min(levels[-1].shape[:2]) > 16 and len(levels) < 8:
        levels.append(cv2.pyrDown(levels[-1]))
    for view, x, depth, hit in ((left, xx, disp, None), (right, (xx + a + c * yy) / (1 - b), disp_r, hit_r)):
        d = a + b * x + c * yy
        u, v = s_u * (x - x0) / d - u0, s_v / d - v0
        # mip level from the footprint (texels per pixel: u grows as 1 / d across, v as 1 / d^2 down)
        lvl = np.clip(np.log2(np.maximum(np.maximum(s_u / d, s_v * c / d ** 2), 1.0)), 0, len(levels) - 1)
        below = np.floor(lvl).astype(int)
        above, t = np.minimum(below + 1, len(levels) - 1), (lvl - below)[..., None].astype(np.float32)
        samp = np.zeros(d.shape + (3,), np.float32)
        for l in np.unique(np.concatenate([below.ravel(), above.ravel()])):  # blend the two levels around lvl
            at = cv2.remap(levels[l], (u / 2 ** l).astype(np.float32), (v / 2 ** l).astype(np.float32),
                           cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
            samp += np.where((below == l)[..., None], 1 - t, 0) * at + np.where((above == l)[..., None], t, 0) * at
        d = d.astype(np.float32)
        win = d > (depth[y_top:] if hit is None else np.where(hit[y_top:], depth[y_top:], -np.inf))
        np.copyto(view[y_top:], samp, where=win[..., None])
        np.copyto(depth[y_top:], d, where=win)
        if hit is not None:
            hit[y_top:] |= win


def _fit_plane(rng, d_center, cx, cy, extent, lo, hi, slope):
    """Plane (a, b, c) with d = a + b x + c y, random slants |b|, |c| <= slope, inside [lo, hi] over the extent.

    ``extent`` = (half width, half height) of the region the plane must cover without leaving the
    range: slopes are scaled down and the centre moved so that d stays in [lo, hi] there.
    """
    b, c = rng.uniform(-slope, slope), rng.uniform(-slope, slope)
    span = abs(b) * extent[0] + abs(c) * extent[1]
    half = 0.5 * (hi - lo)
    if span > half:
        b, c = b * half / span, c * half / span
        span = half
    d_center = float(np.clip(d_center, lo + span, hi - span))
    return d_center - b * cx - c * cy, b, c


def _fit_segments_to_range(lab, a, b, c, xx, yy, cnt, sx, sy, lo, hi):
    """Disparity of the photo family's segments, each plane d = a + b x + c y moved into [lo, hi].

    Per segment, over all its pixels: a plane whose span exceeds hi - lo is flattened about its
    centroid (slopes scaled, the mean kept); then it is shifted, not clipped, into the range, so
    every segment stays an exact plane. ``a``, ``b``, ``c`` are per label and are updated in place.
    (DATA_VERSION <= 2 measured the extremes on every other pixel and did not flatten: 0.5 px out
    of range in 1 scene of 10, up to 4.2 px, seed 3.)
    """
    n = len(a)
    flat = lab.ravel()
    d = (a[lab] + b[lab] * xx + c[lab] * yy).ravel()
    dmin, dmax = np.full(n, np.inf), np.full(n, -np.inf)
    np.minimum.at(dmin, flat, d)
    np.maximum.at(dmax, flat, d)
    have = cnt > 0
    cx, cy = sx / np.maximum(cnt, 1), sy / np.maximum(cnt, 1)
    dc = a + b * cx + c * cy  # the segment's mean disparity (planar: its value at the centroid)
    span = np.where(have, dmax - dmin, 0)
    f = np.where(span > hi - lo, (hi - lo) / np.maximum(span, 1e-12), 1.0)
    a += (1 - f) * (b * cx + c * cy)
    b *= f
    c *= f
    dmin, dmax = dc + f * (dmin - dc), dc + f * (dmax - dc)
    a += np.where(have, np.maximum(0, lo - dmin) - np.maximum(0, dmax - hi), 0)
    return np.clip(a[lab] + b[lab] * xx + c[lab] * yy, lo, hi).astype(np.float32)  # clip: float rounding only


def _sample_range(rng, max_disparity, large_fraction=0.0):
    """The scene's disparity range [lo, hi]: hi log-uniform in [8, max_disparity - 1]; with
    ``large_fraction`` > 0, that share of scenes draws hi uniformly in [max_disparity / 2,
    max_disparity - 1] instead (no extra draw when it is 0: the default stream is unchanged)."""
    if large_fraction > 0 and rng.random() < large_fraction:
        hi = float(rng.uniform(0.5 * max_disparity, max_disparity - 1.0))
    else:
        hi = float(np.exp(rng.uniform(np.log(8.0), np.log(max_disparity - 1.0))))
    lo = hi * rng.uniform(0.0, 0.4) if rng.random() < 0.8 else 0.0
    return lo, hi


def _mask_in_right_view(m, lx, ly, b, thin):
    """Where a layer's mask ``m`` (uint8, its box) covers the right pixels that see the box's ``lx, ly``.

    Nearest sampling, not a thresholded bilinear one, so a 1-px line at a half-pixel offset does not
    vanish. A plane with slope b > 0 shrinks by (1 - b) in the right view: its right pixels sample it
    1 / (1 - b) px apart and so skipped a 1-px pole or wire in some rows, while its left pixels
    counted as visible (DATA_VERSION <= 2). For ``thin`` layers, sampling +-(0.5 / (1 - b) - 0.5) px
    more closes those gaps and widens nothing at b <= 0; solid shapes keep exact point sampling.
    """
    def at(x):
        return cv2.remap(m, x, ly, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    hit = at(lx)
    if thin and b > 0:
        h = np.float32(0.5 / (1.0 - b) - 0.5)
        hit |= at(lx - h) | at(lx + h)
    return hit > 0


def _occlusion(disp_left, disp_right, right_hit):
    """Left pixels not visible in the right view.

    A left pixel with disparity d is visible if x - d >= 0 and both right pixels around x - d show
    a surface no nearer than d + 0.5 px (0.5: neighbours on the same slanted plane differ by less).
    """
    h, w = disp_left.shape
    xr = np.arange(w, dtype=np.float32)[None, :] - disp_left
    f = np.floor(xr).astype(np.int64)
    out = xr < 0
    rows = np.arange(h)[:, None]
    for n in (np.clip(f, 0, w - 1), np.clip(f + 1, 0, w - 1)):
        dr = np.where(right_hit[rows, n], disp_right[rows, n], -np.inf)
        out |= dr > disp_left + 0.5
    return out


# ----------------------------------------------------------------------------------------------
# photometric model


def _camera_pair(rng) -> list[dict]:
    """Photometric responses of a stereo rig's two cameras: one shared response, small differences.

    Shared: gain in [0.8, 1.2], white balance within 5% per channel, gamma in [0.85, 1.18]. Per
    camera: gain within 3% and gamma within 2% of the shared ones (rigs run matched sensors with
    synchronised exposure; the augmentation's asymmetric colour jitter adds stronger differences
    on a fraction of the samples), and independent blur and sensor noise.
    """
    gain = rng.uniform(0.8, 1.2) * rng.uniform(0.95, 1.05, 3)
    gamma = rng.uniform(0.85, 1.18)
    return [{"gain": (gain * rng.uniform(0.97, 1.03)).astype(np.float32), "gamma": np.float32(gamma * rng.uniform(0.98, 1.02)),
             "blur": rng.uniform(0.3, 1.0) if rng.random() < 0.5 else 0.0,
             "noise": rng.uniform(0.5, 4.0) if rng.random() < 0.8 else 0.0} for _ in range(2)]


def _photometric(rng, img, cam: dict):
    """One camera's photometric response on a float RGB image: gain, white balance, gamma, blur, noise."""
    x = np.clip(img * cam["gain"], 0, 255)
    x = np.float32(255.0) * (x * np.float32(1 / 255.0)) ** cam["gamma"]
    if cam["blur"] > 0:
        x = cv2.GaussianBlur(x, (0, 0), cam["blur"])
    if cam["noise"] > 0:
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(cam["noise"])
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def _to_uint8(img):
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------


class SyntheticStereo:
    """Indexable synthetic stereo dataset (see the module docstring for what it renders and why).

    ``SyntheticStereo(family="layered"|"photo"|"mixed", split="train"|"val", seed=0,
    size=(H, W), length=N, photo_fraction=0.7, max_disparity=192, photometric=True)``;
    ``ds[i]`` returns the sample dict of the data contract. In ``mixed``, sample i is a photo-family
    scene with probability ``photo_fraction`` (drawn from its own RNG, so deterministic too).

    ``large_disparity_fraction`` (default 0) is the share of scenes whose range reaches past
    ``max_disparity / 2`` (`_sample_range`). Our choice, not the paper's: MAFNet aggregates the
    cost volume with 2D convolutions, each of the D/4 candidates in channels of its own, so the
    weights for candidates near D learn only from pixels that reach them, with their match in the
    crop. With hi log-uniform, 9% of scenes reach 144 px at all, and v1.0 fails every visible pixel
    beyond it (`notes/diag/bins.py CKPT synthetic-photo eval`: gt 144-192 px EPE 36, Bad-3 100%).

    ``floor_fraction`` (default 0, no extra draw: the default streams are unchanged) is the share of
    scenes, of either family, given a weakly textured ground plane across the image's lower rows and
    its left border (`_add_floor`). Our choice, not the paper's: on the real scene, the candidates
    after v1.7 lost all they lost at the floor's left border, where they take spurious matches.
    """

    def __init__(self, family="mixed", split="train", seed=0, size=(256, 512), length=10000,
                 photo_fraction=0.7, max_disparity=192.0, photometric=True, large_disparity_fraction=0.0,
                 floor_fraction=0.0):
        if family not in ("layered", "photo", "mixed"):
            raise ValueError(f"family must be 'layered', 'photo' or 'mixed', got {family!r}")
        if split not in _SPLITS:
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        h, w = int(size[0]), int(size[1])
        if h < 16 or w < 32:
            raise ValueError(f"size {size} too small (at least 16x32)")
        if not 8 < max_disparity < w:
            raise ValueError(f"max_disparity {max_disparity} must be in (8, width {w})")
        self.family, self.split, self.seed = family, split, int(seed)
        self.size, self.length = (h, w), int(length)
        self.photo_fraction = float(photo_fraction)
        if not 0 <= large_disparity_fraction <= 1:
            raise ValueError(f"large_disparity_fraction {large_disparity_fraction} must be in [0, 1]")
        self.large_disparity_fraction = float(large_disparity_fraction)
        if not 0 <= floor_fraction <= 1:
            raise ValueError(f"floor_fraction {floor_fraction} must be in [0, 1]")
        self.floor_fraction = float(floor_fraction)
        self.max_disparity = float(max_disparity)
        self.photometric = bool(photometric)
        self.photos = TRAIN_PHOTOS if split == "train" else VAL_PHOTOS

    def __len__(self):
        return self.length

    def preload(self) -> "SyntheticStereo":
        """Load and segment this split's photos now (1-3 s per photo the first time, then read from
        the disk cache, :func:`segment_cache_path`).

        Call it before creating DataLoader workers: forked workers then share the cache instead
        of each segmenting every photo again.
        """
        for name in self.photos:
            _segments(name)
        return self

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, _SPLITS[self.split], int(index)])

    def __getitem__(self, index):
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} samples")
        index = int(index) % self.length
        rng = self.rng(index)
        family = self.family
        if family == "mixed":
            family = "photo" if rng.random() < self.photo_fraction else "layered"
        lo, hi = _sample_range(rng, self.max_disparity, self.large_disparity_fraction)
        render = self._render_photo if family == "photo" else self._render_layered
        left, right, disp, disp_r, hit_r = render(rng, lo, hi)
        if self.floor_fraction > 0 and rng.random() < self.floor_fraction:  # no draw at 0: streams unchanged
            _add_floor(rng, left, right, disp, disp_r, hit_r, lo, hi, self.photos)
        occ = _occlusion(disp, disp_r, hit_r)
        if self.photometric:
            cam_l, cam_r = _camera_pair(rng)
            left, right = _photometric(rng, left, cam_l), _photometric(rng, right, cam_r)
        else:
            left, right = _to_uint8(left), _to_uint8(right)
        return {"left": left, "right": right, "disparity": disp.astype(np.float32),
                "valid": np.ones(disp.shape, bool), "occlusion": occ, "noc": ~occ,
                "name": f"synthetic-{family}/{self.split}/seed{self.seed}/{index:07d}"}

    # canvas: x in [0, W + pad), the left image is its first W columns
    def _canvas(self):
        h, w = self.size
        return h, w, w + int(np.ceil(self.max_disparity)) + 2

    def _render_layered(self, rng, lo, hi):
        h, w, wc = self._canvas()
        photos = self.photos
        layers = []  # (plane (a, b, c), mask over the box or None, texture over the box, box x, y, w, h, thin)
        # background: one plane, or a wall and a ground plane (their max is a crease)
        for k in range(1 if rng.random() < 0.5 else 2):
            if k == 0:  # far wall
                dc = lo + (hi - lo) * rng.uniform(0, 0.35)
                a, b, c = _fit_plane(rng, dc, wc / 2, h / 2, (wc / 2, h / 2), lo, hi, 0.1)
            else:  # ground: disparity grows downwards, horizon anywhere above the middle
                d_top = lo + (hi - lo) * rng.uniform(-0.6, 0.3)
                d_bottom = lo + (hi - lo) * rng.uniform(0.4, 1.0)
                c = (d_bottom - d_top) / h
                b = rng.uniform(-1, 1) * min(0.05, 2 * (hi - d_bottom) / wc)
                a = d_top - b * wc / 2
            tex = _texture(rng, h, wc, photos, (0.55, 0.25, 0.08, 0.12)).astype(np.float32)
            layers.append(((a, b, c), None, tex, (0, 0, wc, h), False))
        n_obj = int(rng.integers(3, 13))
        for _ in range(n_obj):
            thin = rng.random() < 0.18
            size = float(np.exp(rng.uniform(np.log(0.04), np.log(0.45)))) * w
            m = _thin_mask(rng, h, wc) if thin else _shape_mask(rng, h, wc, photos, size)
            if not m.any():
                continue
            bx, by, bw, bh = cv2.boundingRect(m)
            dc = rng.uniform(lo, hi)
            plane = _fit_plane(rng, dc, bx + bw / 2, by + bh / 2, (bw / 2 + 2, bh / 2 + 2), lo, hi,
                               0.25 if rng.random() < 0.7 else 0.0)
            tex = _texture(rng, bh, bw, photos).astype(np.float32)  # only the box is textured: fast
            layers.append((plane, np.ascontiguousarray(m[by:by + bh, bx:bx + bw]), tex, (bx, by, bw, bh), thin))
        # left view: z-buffer over the layers on the pixel grid, each layer within its box
        best = np.full((h, w), -np.inf, np.float32)
        left = np.zeros((h, w, 3), np.float32)
        for (a, b, c), m, tex, (bx, by, bw, bh), _ in layers:
            x1 = min(bx + bw, w)
            if x1 <= bx:
                continue
            yy, xx = np.mgrid[by:by + bh, bx:x1].astype(np.float32)
            d = (a + b * xx + c * yy).astype(np.float32)
            cur = best[by:by + bh, bx:x1]
            win = d > cur if m is None else (m[:, :x1 - bx] > 0) & (d > cur)
            np.copyto(cur, d, where=win)
            np.copyto(left[by:by + bh, bx:x1], tex[:, :x1 - bx], where=win[..., None])
        # right view: layer k seen at right pixel xr comes from x = (xr + a + c y) / (1 - b)
        best_r = np.full((h, w), -np.inf, np.float32)
        right = np.zeros((h, w, 3), np.float32)
        for (a, b, c), m, tex, (bx, by, bw, bh), thin in layers:
            corners = [a + b * x + c * y for x in (bx, bx + bw) for y in (by, by + bh)]
            xr0 = max(0, int(np.floor(bx - max(corners))) - 1)
            xr1 = min(w, int(np.ceil(bx + bw - min(corners))) + 1)
            if xr1 <= xr0:
                continue
            yy, xx = np.mgrid[by:by + bh, xr0:xr1].astype(np.float32)
            xs = ((xx + a + c * yy) / (1.0 - b)).astype(np.float32)
            d = xs - xx
            lx, ly = xs - np.float32(bx), yy - np.float32(by)
            inside = (lx >= -0.5) & (lx <= bw - 0.5)
            if m is not None:
                inside &= _mask_in_right_view(m, lx, ly, b, thin)
            cur = best_r[by:by + bh, xr0:xr1]
            win = inside & (d > cur)
            if not win.any():
                continue
            np.copyto(cur, d, where=win)
            # cubic, not bilinear: bilinear's phase error pulled the right view toward whole-pixel
            # disparities (best-matching shift -0.035..+0.037 px by frac(d), and a phase-dependent blur of
            # the right view only); cubic: within +-0.008 px. Overshoot is clipped by the camera model.
            samp = cv2.remap(tex, lx, ly, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
            np.copyto(right[by:by + bh, xr0:xr1], samp, where=win[..., None])
        return left, right, best, best_r, np.isfinite(best_r)

    def _render_photo(self, rng, lo, hi):
        h, w, wc = self._canvas()
        name = self.photos[int(rng.integers(len(self.photos)))]
        labels_src, coarse_of = _segments(name)
        ph, pw = labels_src.shape
        # an affine view of the photo covering the canvas (scale up to 1.6x beyond cover)
        cover = max(wc / pw, h / ph)
        s = cover * float(np.exp(rng.uniform(0, np.log(1.6))))
        img, level = _pyramid_level(name, s)
        labels_src = labels_src[::2 ** level, ::2 ** level]
        s *= 2 ** level
        ph, pw = img.shape[:2]
        ang = rng.uniform(-8, 8) if rng.random() < 0.3 else 0.0
        M = cv2.getRotationMatrix2D((pw / 2, ph / 2), ang, s)
        M[:, 2] += (wc / 2 - pw / 2, h / 2 - ph / 2)
        slack = np.maximum(0, np.array([pw * s - wc, ph * s - h]) / 2)
        M[:, 2] += rng.uniform(-1, 1, 2) * slack
        if rng.random() < 0.5:
            M[0] = -M[0]
            M[0, 2] += wc - 1
        canvas = cv2.warpAffine(img, M, (wc, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        canvas = canvas.astype(np.float32)
        if rng.random() < 0.25:
            canvas = canvas[:, :, rng.permutation(3)]
        if np.ptp(canvas.reshape(-1, 3).mean(0)) < 2 and rng.random() < 0.5:  # grey photo: tint it
            canvas = canvas * rng.uniform(0.7, 1.2, 3).astype(np.float32)
        lab = cv2.warpAffine(labels_src, M, (wc, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101)
        n_lab = len(coarse_of)
        n_coarse = int(coarse_of.max()) + 1

        # planes: per coarse segment, a depth mixing a scene layout with a random occlusion order
        yy, xx = np.mgrid[0:h, 0:wc].astype(np.float32)
        flat = lab.ravel()
        cnt = np.bincount(flat, minlength=n_lab).astype(np.float64)
        sx = np.bincount(flat, weights=xx.ravel(), minlength=n_lab)
        sy = np.bincount(flat, weights=yy.ravel(), minlength=n_lab)
        ccnt = np.bincount(coarse_of, weights=cnt, minlength=n_coarse)
        ccx = np.bincount(coarse_of, weights=sx, minlength=n_coarse) / np.maximum(ccnt, 1)
        ccy = np.bincount(coarse_of, weights=sy, minlength=n_coarse) / np.maximum(ccnt, 1)
        ramp = rng.uniform(0.3, 1.0) if rng.random() < 0.7 else 0.0  # ground-plane-like: nearer below
        tilt = rng.uniform(-0.3, 0.3)
        layout = lo + (hi - lo) * np.clip(ramp * (ccy / h) + tilt * (ccx / wc - 0.5) + (1 - ramp) * 0.3, 0, 1)
        mix = rng.uniform(0.2, 0.9)
        dc = (1 - mix) * layout + mix * rng.uniform(lo, hi, n_coarse)
        ext = np.sqrt(np.maximum(ccnt, 1)) * 0.9 + 4  # rough half-extent of a segment
        pa, pb, pc = np.zeros(n_coarse), np.zeros(n_coarse), np.zeros(n_coarse)  # absent segments: unused
        slope = 0.15 if rng.random() < 0.8 else 0.02
        for g in np.nonzero(ccnt)[0]:
            pa[g], pb[g], pc[g] = _fit_plane(rng, dc[g], ccx[g], ccy[g], (ext[g], ext[g]), lo, hi, slope)
        a, b, c = pa[coarse_of], pb[coarse_of], pc[coarse_of]
        # some parts (fine segments) stand out of their object by a small step
        step = (rng.random(n_lab) < 0.25) * rng.uniform(-0.08, 0.08, n_lab) * (hi - lo)
        a = a + step
        disp = _fit_segments_to_range(lab, a, b, c, xx, yy, cnt, sx, sy, lo, hi)

        # forward warp, z-buffered: splat each canvas pixel to floor/ceil of x - d
        xr = xx - disp
        f = np.floor(xr).astype(np.int64)
        q = np.round(disp.astype(np.float64) * 256).astype(np.int64)
        key = (q * n_lab + lab).ravel()
        rows = np.broadcast_to(np.arange(h)[:, None] * w, (h, wc)).ravel()
        zbuf = np.full(h * w, -1, np.int64)
        for t in (f.ravel(), f.ravel() + 1):
            ok = (t >= 0) & (t < w)
            np.maximum.at(zbuf, rows[ok] + t[ok], key[ok])
        hit = zbuf >= 0
        lab_r = np.where(hit, zbuf % n_lab, 0).reshape(h, w)
        hit = hit.reshape(h, w)
        xg = xx[:, :w]
        yg = yy[:, :w]
        la = a[lab_r]
        lb = b[lab_r]
        lc = c[lab_r]
        xs = ((xg + la + lc * yg) / (1 - lb)).astype(np.float32)
        disp_r = np.where(hit, xs - xg, -np.inf).astype(np.float32)
        right = cv2.remap(canvas, np.where(hit, xs, 0).astype(np.float32), yg, cv2.INTER_CUBIC,  # as layered
                          borderMode=cv2.BORDER_REFLECT_101)
        right = _fill_disocclusions(right, hit)
        return canvas[:, :w].copy(), right, disp[:, :w].copy(), disp_r, hit


def _fill_disocclusions(img, hit):
    """Fill right-view holes with the background texture beside them, mirrored, coherent across rows.

    In the right view, the surface uncovered to the right of a foreground object is the background
    there, so a hole is mirrored from the background on its right. Each hole (8-connected component)
    is mirrored about one axis, a line x = p + q y fitted to the columns where its rows meet the
    background, and sampled bicubically, as the rest of the right view is. Our choice, not Watson et
    al.'s (they paste another photo): mirroring each row about its own seam (DATA_VERSION <= 2) kept
    each row continuous there, but segment boundaries are jagged, so neighbouring rows came from
    columns pixels apart and the fill tore into horizontal streaks. A mirrored source that is itself
    a hole is read once that hole is filled (two passes). Where the axis would read a hole, outside
    the image, or left of the row's own seam (a curved seam lies right of its line: the mirror would
    copy the occluder beside itself), and for holes with no background on their right (the image's
    right border), the per-row mirror (:func:`_mirror_rows`) stays. Measured on `SyntheticStereo(family="photo",
    split="val", seed=10020)` scenes 0-39 at 224x384, the vertical / horizontal gradient inside
    holes, 1.02 elsewhere in the right view: per-row mirror 1.21, this fill 1.06, with 26% of hole
    pixels left to the per-row mirror (one line without the guard against leftward reads: 1.015; a
    seam averaged over +-4 rows instead of a line: 1.05, over +-8: 0.96).
    """
    if hit.all():
        return img
    out = _mirror_rows(img, hit)
    h, w = hit.shape
    holes = ~hit
    n, comp = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    yy, xx = np.mgrid[0:h, 0:w]
    # seams: the last hole pixel of each run with background to its right; least squares e = p + q y per hole
    seam = np.zeros_like(holes)
    seam[:, :-1] = holes[:, :-1] & hit[:, 1:]
    c, ys, es = comp[seam], yy[seam].astype(np.float64), xx[seam] + 1.0
    s0 = np.bincount(c, minlength=n)
    sy, se = np.bincount(c, ys, n), np.bincount(c, es, n)
    syy, sey = np.bincount(c, ys * ys, n), np.bincount(c, es * ys, n)
    den = s0 * syy - sy * sy
    q = np.clip(np.where(den > 0, (s0 * sey - sy * se) / np.where(den > 0, den, 1), 0.0), -2, 2)
    p = (se - q * sy) / np.maximum(s0, 1)
    src = 2 * (p[comp] + q[comp] * yy) - xx
    # read only on the background side of the row's own seam: where a curved seam lies right of the
    # line, the mirror would read leftwards, into the occluder, and copy it beside itself
    nxt = np.minimum.accumulate(np.where(hit, xx, w)[:, ::-1], axis=1)[:, ::-1]
    inside = holes & (s0[comp] > 0) & (src >= nxt) & (src <= w - 1)
    src_px = np.clip(np.rint(src), 0, w - 1).astype(np.int64)
    mapx, mapy = np.where(inside, src, xx).astype(np.float32), yy.astype(np.float32)
    done = hit.copy()
    for _ in range(2):
        ok = inside & ~done & done[yy, src_px]
        if not ok.any():
            break
        mirrored = cv2.remap(out, mapx, mapy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
        out[ok] = mirrored[ok]
        done |= ok
    return out


def _mirror_rows(img, hit):
    """Fill right-view holes by mirroring each row's texture about the hole's edge (the background side).

    A hole run in a row is mirrored from the first covered pixel to its right; at the image's right
    border the run is mirrored from its left side instead. Vectorised per image.
    """
    h, w = hit.shape
    cols = np.arange(w)
    big = np.where(hit, cols[None, :], w)
    nxt = np.minimum.accumulate(big[:, ::-1], axis=1)[:, ::-1]  # next covered column at or right of x
    prv = np.maximum.accumulate(np.where(hit, cols[None, :], -1), axis=1)  # previous covered column
    src = 2 * nxt - cols[None, :]
    use_prev = (nxt >= w) | (src >= w)
    src_prev = 2 * prv - cols[None, :]
    src = np.where(use_prev, src_prev, src)
    src = np.clip(src, 0, w - 1)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    out = img.copy()
    holes = ~hit
    out[holes] = img[rows[holes], src[holes]]
    # a mirrored source may itself be a hole (narrow gaps between holes): take the nearest covered pixel
    still = holes & ~hit[rows, src]
    if still.any():
        near = np.where(nxt < w, nxt, np.maximum(prv, 0))
        out[still] = img[rows[still], near[still]]
    return out
