"""The synthetic generator: GT checked by warping, determinism, disparity range, photo split, real scene."""

import cv2
import numpy as np
import pytest

from mafnet_ros.data import SyntheticStereo, build_dataset, load_real_scene, write_sceneflow_layout
from mafnet_ros.data.synthetic import HELD_OUT, TRAIN_PHOTOS, VAL_PHOTOS, _load_photo, photo_path


def _warp_errors(s, offsets):
    """|left - right(x - d - k)| per non-occluded pixel, for each offset k (k = 0: the GT)."""
    left, right, d = s["left"].astype(np.float32), s["right"].astype(np.float32), s["disparity"]
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    noc = s["noc"] & (xx - d - max(offsets) >= 0)
    return [np.abs(cv2.remap(right, xx - d - k, yy, cv2.INTER_LINEAR) - left).mean(2)[noc] for k in offsets]


def _best_shift(left, right, d, sel, deltas=np.arange(-0.5, 0.5001, 0.05, dtype=np.float32)):
    """Per selected pixel, the shift k minimising the 5x5 SSD between left and right(x - d - k)
    (cubic sampling, parabolic sub-step fit): 0 where the right view matches its GT exactly."""
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cost = np.stack([cv2.boxFilter((left - cv2.remap(right, xx - d - k, yy, cv2.INTER_CUBIC)) ** 2, -1, (5, 5),
                                   normalize=False)[sel] for k in deltas])
    i = np.clip(np.argmin(cost, 0), 1, len(deltas) - 2)
    c0, c1, c2 = (cost[i + o, np.arange(i.size)] for o in (-1, 0, 1))
    return deltas[i] + 0.05 * np.clip(0.5 * (c0 - c2) / np.maximum(c0 - 2 * c1 + c2, 1e-9), -1, 1)


@pytest.mark.parametrize("family", ["layered", "photo"])
def test_right_view_has_no_subpixel_bias(family):
    """The best-matching shift is 0 whatever the sub-pixel phase of the GT. Bilinear rendering of the
    right view pulled it toward whole-pixel disparity (about -0.03..+0.03 px by quarter of frac(d));
    cubic rendering: within +-0.015 px on most photos. At the training preset's size (224x384): on
    smaller canvases the photos' texture nears the sampling limit, where cubic too drifts (+0.02 at
    128x256), as it does on the sharpest photo, china.jpg (scikit-learn's, pkg:; +0.026 at quarter 2, 6
    scenes of it alone; all photos together +0.016, seed 11). The bound, 0.02, still catches bilinear's 0.03."""
    ds = SyntheticStereo(family=family, size=(224, 384), max_disparity=192, photometric=False, seed=11, length=4)
    best, frac = [], []
    for j in range(len(ds)):
        s = ds[j]
        left, right = (cv2.cvtColor(s[k], cv2.COLOR_RGB2GRAY).astype(np.float32) for k in ("left", "right"))
        d = s["disparity"]
        h, w = d.shape
        xx = np.mgrid[0:h, 0:w][1]
        k5 = np.ones((5, 5), np.uint8)
        flat = (cv2.dilate(d, k5) - cv2.erode(d, k5)) < 1.5  # no disparity edge in the window
        inside = cv2.erode((s["noc"] & (xx - d >= 2) & (xx - d <= w - 3)).astype(np.uint8), k5) > 0
        texture = np.hypot(cv2.Sobel(left, cv2.CV_32F, 1, 0), cv2.Sobel(left, cv2.CV_32F, 0, 1)) / 8 > 4
        border = np.zeros_like(flat)
        border[3:-3, 3:-3] = True
        sel = flat & inside & texture & border
        best.append(_best_shift(left, right, d, sel))
        frac.append((d - np.floor(d))[sel])
    best, quarter = np.concatenate(best), np.floor(np.concatenate(frac) * 4).astype(int)
    bias = [float(best[quarter == q].mean()) for q in range(4)]
    assert min(np.sum(quarter == q) for q in range(4)) > 500
    assert max(abs(b) for b in bias) < 0.02, f"best shift by quarter of frac(d): {bias}"


@pytest.mark.parametrize("family,floor", [("layered", 0.0), ("photo", 0.0), ("layered", 1.0), ("photo", 1.0)])
def test_gt_reproduces_left_view_by_warping(family, floor):
    """The clean right view sampled at x - d(x) reproduces the left view, to sub-pixel accuracy:
    exact up to bilinear re-sampling, and clearly better than the GT shifted by +-0.5 px; with a
    floor composited into every scene too."""
    ds = SyntheticStereo(family=family, size=(96, 192), max_disparity=64, photometric=False, seed=5,
                         floor_fraction=floor)
    for i in range(4):
        s = ds[i]
        good, minus, plus, wrong = _warp_errors(s, (0, -0.5, 0.5, 2))
        assert good.size > 0.4 * s["disparity"].size
        assert np.median(good) < 1.5 and good.mean() < 3.0, (i, np.median(good), good.mean())
        assert good.mean() < 0.6 * min(minus.mean(), plus.mean())
        assert wrong.mean() > 3 * good.mean()


def test_occlusion_mask_is_consistent():
    ds = SyntheticStereo(family="mixed", size=(96, 192), max_disparity=64, seed=1)
    for i in range(4):
        s = ds[i]
        xx = np.arange(192)[None, :]
        assert s["occlusion"][xx - s["disparity"] < 0].all()  # out of the right view
        np.testing.assert_array_equal(s["noc"], ~s["occlusion"])
        assert s["valid"].all() and s["valid"].dtype == bool
        assert s["left"].dtype == np.uint8 and s["left"].shape == (96, 192, 3) and s["right"].shape == (96, 192, 3)
        assert s["disparity"].dtype == np.float32


def test_photo_segments_stay_exact_planes_inside_the_scene_range():
    """Every photo-family disparity lies in the scene's [lo, hi] (DATA_VERSION 2: up to 5.0 px out
    here, seed 2; it also clipped at 0, so a clipped segment no longer matched its own plane)."""
    from mafnet_ros.data.synthetic import _sample_range

    ds = SyntheticStereo(family="photo", size=(128, 256), max_disparity=96, photometric=False, seed=2, length=24)
    for i in range(len(ds)):
        lo, hi = _sample_range(ds.rng(i), ds.max_disparity)  # the scene's first draw, as __getitem__'s
        d = ds[i]["disparity"]
        assert lo <= d.min() and d.max() <= hi, (i, lo, hi, d.min(), d.max())


def test_every_visible_left_pixel_has_its_surface_in_the_right_view():
    """A non-occluded left pixel's match (the right pixels around x - d) shows its own surface, not a
    farther one: the occlusion mask and the right view agree (DATA_VERSION 2: 92 pixels of scene 35
    did not; its segments left the range by 6.5 px and were clipped at 0)."""
    from mafnet_ros.data.synthetic import _occlusion, _sample_range

    ds = SyntheticStereo(family="photo", size=(224, 384), photometric=False, seed=3, length=40)
    for i in range(28, 40):
        rng = ds.rng(i)
        lo, hi = _sample_range(rng, ds.max_disparity)
        _, _, d, d_r, hit = ds._render_photo(rng, lo, hi)
        h, w = d.shape
        xr = np.arange(w, dtype=np.float32)[None] - d
        f, rows = np.floor(xr).astype(int), np.arange(h)[:, None]
        there = np.zeros(d.shape, bool)
        for n in (np.clip(f, 0, w - 1), np.clip(f + 1, 0, w - 1)):
            there |= hit[rows, n] & (np.abs(d_r[rows, n] - d) < 0.6)
        missing = ~_occlusion(d, d_r, hit) & ~there & (xr <= w - 1)
        assert not missing.any(), (i, int(missing.sum()))


@pytest.mark.parametrize("b", [-0.2, 0.0, 0.1, 0.25])
def test_a_thin_layer_shows_in_every_right_view_row_whatever_its_slant(b):
    """A 1-px pole on a plane d = a + b x: the right pixels sample it 1 / (1 - b) px apart; at every
    sub-pixel phase each row shows it once or twice (a thin layer), never zero times (nearest
    sampling alone skips it at b > 0). A solid layer keeps exact point sampling."""
    from mafnet_ros.data.synthetic import _mask_in_right_view

    m = np.zeros((4, 40), np.uint8)
    m[:, 20] = 1
    xr = np.arange(40, dtype=np.float32)
    for phase in np.linspace(0.01, 0.98, 37, dtype=np.float32):  # no exact half-pixel ties (OpenCV rounds them to even)
        lx = np.broadcast_to(xr / np.float32(1 - b) + phase, (4, 40)).copy()
        ly = np.broadcast_to(np.arange(4, dtype=np.float32)[:, None], (4, 40)).copy()
        thin = _mask_in_right_view(m, lx, ly, b, True).sum(1)
        assert (thin >= 1).all() and (thin <= 2).all(), (b, phase, thin)
        solid = _mask_in_right_view(m, lx, ly, b, False).sum(1)
        assert (solid <= (1 if b >= 0 else 2)).all()  # a 1-px pole is 1 / (1 - b) px wide in the right view
        if b <= 0:
            np.testing.assert_array_equal(thin, solid)  # nothing widened


def _stripes_with_a_hole(edge, w=160):
    """Vertical stripes (the background), an occluder of value 250 left of column 30, and a hole from
    there to ``edge[y]``, the first background column of each row."""
    h = len(edge)
    xx = np.mgrid[0:h, 0:w][1].astype(np.float32)
    img = np.repeat((128 + 60 * np.sin(xx / 4))[..., None], 3, axis=2)
    hit = (xx >= edge[:, None]) | (xx < 30)
    img[xx < 30] = 250
    return np.where(hit[..., None], img, 0).astype(np.float32), hit


def test_disocclusion_fill_is_coherent_across_rows():
    """A hole whose edge is jagged (as photo segments' are) is filled with the background mirrored
    about one axis: on vertical stripes the fill stays vertical stripes. Mirroring each row about its
    own edge (DATA_VERSION 2) tore it into rows pixels apart (mean vertical step 33 here)."""
    from mafnet_ros.data.synthetic import _fill_disocclusions

    img, hit = _stripes_with_a_hole(80 + np.random.default_rng(0).integers(-3, 4, 64))
    out = _fill_disocclusions(img, hit)
    holes = ~hit
    step = np.abs(np.diff(out[..., 0], axis=0))[holes[1:] & holes[:-1]]
    assert step.mean() < 2.0, step.mean()
    np.testing.assert_array_equal(out[hit], img[hit])  # only holes are written


def test_disocclusion_fill_never_copies_the_occluder():
    """A curved edge lies pixels right of the axis fitted to it; the fill there must not read
    leftwards into the occluder (value 250), only the background's stripes (128 +- 60, cubic overshoot)."""
    from mafnet_ros.data.synthetic import _fill_disocclusions

    y = np.arange(128)
    img, hit = _stripes_with_a_hole((75 + 25 * np.sin(y / 20)).astype(int))
    out = _fill_disocclusions(img, hit)
    assert out[~hit].max() < 200, out[~hit].max()


def test_deterministic_by_seed_and_index():
    a = SyntheticStereo(family="mixed", size=(64, 128), max_disparity=48, seed=3)
    b = SyntheticStereo(family="mixed", size=(64, 128), max_disparity=48, seed=3)
    s1, s2 = a[7], b[7]
    a[2]  # order of access does not matter
    s3 = a[7]
    for k in ("left", "right", "disparity", "occlusion"):
        np.testing.assert_array_equal(s1[k], s2[k])
        np.testing.assert_array_equal(s1[k], s3[k])
    assert not np.array_equal(a[7]["disparity"], SyntheticStereo(size=(64, 128), max_disparity=48, seed=4)[7]["disparity"])
    val = SyntheticStereo(family="mixed", split="val", size=(64, 128), max_disparity=48, seed=3)
    assert not np.array_equal(val[7]["disparity"], s1["disparity"])


def test_disparity_range_covers_small_and_large():
    ds = SyntheticStereo(family="mixed", size=(128, 256), seed=0)
    maxima, minima = [], []
    for i in range(24):
        d = ds[i]["disparity"]
        assert d.min() >= 0 and d.max() <= 192
        maxima.append(d.max())
        minima.append(d.min())
    assert max(maxima) > 130 and min(maxima) < 40  # both large and small disparity scenes
    assert min(minima) < 5
    assert np.mean(np.array(maxima) - np.array(minima)) > 10  # depth varies within scenes


def test_large_disparity_fraction_reaches_past_half_the_range():
    """Default 0: exactly DATA_VERSION 2's draw (hi log-uniform, no extra random number); 1: every
    scene's range ends in [D/2, D - 1], and its disparities get there."""
    from mafnet_ros.data.synthetic import _sample_range

    def version2(rng, m):
        hi = float(np.exp(rng.uniform(np.log(8.0), np.log(m - 1.0))))
        return (hi * rng.uniform(0.0, 0.4) if rng.random() < 0.8 else 0.0), hi

    for i in range(50):
        a, b = np.random.default_rng(i), np.random.default_rng(i)
        assert _sample_range(a, 192.0) == version2(b, 192.0) and a.random() == b.random()
    his = [_sample_range(np.random.default_rng(i), 192.0, 1.0)[1] for i in range(200)]
    assert 96 <= min(his) and max(his) <= 191 and np.median(his) > 130
    some = [_sample_range(np.random.default_rng(i), 192.0, 0.3)[1] for i in range(400)]
    assert 0.35 < np.mean(np.array(some) >= 96) < 0.6  # 0.3 + 0.7 * 0.2 (the log-uniform's share) = 0.44
    ds = SyntheticStereo(family="mixed", size=(128, 256), seed=0, max_disparity=192, large_disparity_fraction=1.0)
    assert np.median([ds[i]["disparity"].max() for i in range(8)]) > 96
    with pytest.raises(ValueError, match="large_disparity_fraction"):
        SyntheticStereo(large_disparity_fraction=1.5)


def test_floor_fraction_adds_a_ground_plane_across_the_left_border():
    """floor_fraction 1: the scenes' lower rows are a plane growing downwards that reaches the image's
    left border, where its pixels have no match (occluded), and the right view shows it where visible
    (the warping test above checks its texture). 0, the default, draws nothing: the same samples."""
    plain = SyntheticStereo(family="mixed", size=(128, 256), seed=4, max_disparity=96, photometric=False)
    np.testing.assert_array_equal(plain[0]["left"], SyntheticStereo(
        family="mixed", size=(128, 256), seed=4, max_disparity=96, photometric=False, floor_fraction=0.0)[0]["left"])
    ds = SyntheticStereo(family="mixed", size=(128, 256), seed=4, max_disparity=96, photometric=False, floor_fraction=1.0)
    floors = 0
    for i in range(12):
        s, p = ds[i], plain[i]
        d, occ = s["disparity"], s["occlusion"]
        changed = np.abs(d - p["disparity"]) > 1e-3
        if not changed.any():
            continue  # a range too narrow for a floor
        floors += 1
        ys, xs = np.nonzero(changed)
        (a, b, c), *_ = np.linalg.lstsq(np.stack([np.ones_like(xs), xs, ys], 1).astype(float), d[ys, xs], rcond=None)
        assert np.abs(a + b * xs + c * ys - d[ys, xs]).max() < 1e-3  # one plane
        assert c > 0 and abs(b) <= 0.015 + 1e-6  # nearer below, a little roll at most
        assert ys.max() == 127  # it reaches the bottom
        assert d.min() >= 0 and d.max() < 96
        border = changed & (np.arange(256)[None] < d)
        assert border.any() and occ[border].all()
        assert (changed & ~occ).sum() > 0.3 * changed.sum()  # and the right view sees a good part of it
    assert floors >= 8
    with pytest.raises(ValueError, match="floor_fraction"):
        SyntheticStereo(floor_fraction=-0.1)


def test_family_mix():
    photo = SyntheticStereo(family="mixed", size=(32, 64), max_disparity=24, photo_fraction=0.7, seed=0)
    names = [photo[i]["name"] for i in range(40)]
    n_photo = sum(n.startswith("synthetic-photo") for n in names)
    assert 18 <= n_photo <= 38
    assert all(SyntheticStereo(family="mixed", size=(32, 64), max_disparity=24, photo_fraction=0.0)[i]["name"]
               .startswith("synthetic-layered") for i in range(5))
    ds = build_dataset("synthetic-photo", size=(32, 64), length=3, max_disparity=24, split="test")
    assert len(ds) == 3 and ds.split == "val" and ds[0]["name"].startswith("synthetic-photo/val")


def test_photo_split_is_fixed_and_holds_out_the_real_scene():
    assert not set(TRAIN_PHOTOS) & set(VAL_PHOTOS)
    for name in TRAIN_PHOTOS + VAL_PHOTOS:
        assert not name.startswith("motorcycle")
    for name in HELD_OUT[:2] + ("./" + HELD_OUT[0], "sub/../" + HELD_OUT[1]):
        with pytest.raises(ValueError, match="held-out"):
            _load_photo(name)
    assert SyntheticStereo(split="val").photos == VAL_PHOTOS


def test_every_training_photo_loads_as_rgb():
    """scikit-image's, matplotlib's and this package's own photos (package data, `pkg:`)."""
    assert {n.rpartition(":")[0] for n in TRAIN_PHOTOS} == {"", "mpl", "pkg"}
    for name in TRAIN_PHOTOS:
        img = _load_photo(name)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and min(img.shape[:2]) >= 150, name  # page.png: 191 rows
        assert img.std() > 10, name  # a photo, not a blank or a wrong decode (moon.png, the flattest: 13)
    gray = _load_photo("pkg:ascent.png")
    assert gray.shape == (512, 512, 3) and np.array_equal(gray[..., 0], gray[..., 2])
    assert _load_photo("pkg:china.jpg").shape == (427, 640, 3)
    with pytest.raises(ValueError, match="unknown photo source"):
        photo_path("flickr:x.jpg")
    with pytest.raises(FileNotFoundError, match="not found"):
        photo_path("pkg:nope.jpg")


def test_photo_segmentations_are_cached_on_disk(tmp_path, monkeypatch):
    """A photo is segmented once per cache: a new process reads the same labels from
    $MAFNET_CACHE without segmenting; a damaged file is segmented again with a warning; a cache
    that cannot be written only warns; other pixels are another entry."""
    from mafnet_ros.data import synthetic as syn

    real_segment_photo = syn._segment_photo
    monkeypatch.setenv("MAFNET_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(syn, "_segment_cache", {})
    name = "coffee.png"
    img = _load_photo(name)
    expected = real_segment_photo(img)
    path = syn.segment_cache_path(name, img)

    def same(seg):
        return len(seg) == 2 and all(np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(seg, expected))

    assert not path.exists()
    assert same(syn._segments(name))
    assert path.is_file() and path.parent == tmp_path / "cache" / "segments"
    assert not list(path.parent.glob("*.tmp"))

    monkeypatch.setattr(syn, "_segment_cache", {})  # a new process: nothing in memory, the file is read
    monkeypatch.setattr(syn, "_segment_photo", lambda img: pytest.fail("segmented a cached photo again"))
    assert same(syn._segments(name))

    monkeypatch.setattr(syn, "_segment_photo", real_segment_photo)
    for damage in (b"not an npz", None):
        if damage is None:  # a readable file whose labels do not fit the photo
            np.savez_compressed(path, labels=expected[0][:10], coarse_of=expected[1])
        else:
            path.write_bytes(damage)
        monkeypatch.setattr(syn, "_segment_cache", {})
        with pytest.warns(UserWarning, match="does not read .*segmenting the photo again"):
            assert same(syn._segments(name))
        monkeypatch.setattr(syn, "_segment_cache", {})
        monkeypatch.setattr(syn, "_segment_photo", lambda img: pytest.fail("the damaged entry was not rewritten"))
        assert same(syn._segments(name))
        monkeypatch.setattr(syn, "_segment_photo", real_segment_photo)

    (tmp_path / "a_file").write_text("not a folder")
    monkeypatch.setenv("MAFNET_CACHE", str(tmp_path / "a_file"))
    monkeypatch.setattr(syn, "_segment_cache", {})
    with pytest.warns(UserWarning, match="could not cache the segmentation of coffee.png"):
        assert same(syn._segments(name))
    assert syn.segment_cache_path(name, img[::-1]) != syn.segment_cache_path(name, img)


def test_real_scene():
    s = load_real_scene()
    assert s["left"].shape == s["right"].shape == (500, 741, 3) and s["disparity"].shape == (500, 741)
    assert 0.85 < s["valid"].mean() < 0.99
    d = s["disparity"][s["valid"]]
    assert d.min() > 0 and d.max() < 80
    # the left-view GT matches the right image at x - d (Middlebury exposure differs: medians)
    left, right = s["left"].astype(np.float32), s["right"].astype(np.float32)
    yy, xx = np.mgrid[0:500, 0:741].astype(np.float32)
    err = [np.median(np.abs(cv2.remap(right, xx - k * s["disparity"], yy, cv2.INTER_LINEAR) - left).mean(2)
                     [s["valid"]]) for k in (1.0, 1.1)]
    assert err[0] < 5 and err[1] > 1.5 * err[0]


def test_sceneflow_layout_roundtrip(tmp_path):
    ds = SyntheticStereo(family="layered", split="val", size=(32, 64), max_disparity=24, length=12)
    write_sceneflow_layout(ds, tmp_path, count=12)
    back = build_dataset("synthetic-layered", root=tmp_path, split="val")
    assert len(back) == 12
    for i in (0, 11):
        s, t = ds[i], back[i]
        np.testing.assert_array_equal(t["left"], s["left"])
        np.testing.assert_array_equal(t["right"], s["right"])
        np.testing.assert_array_equal(t["disparity"], s["disparity"])
    assert len(build_dataset("sceneflow", tmp_path, split="test")) == 12
