"""OpenCV baselines: DESIGN.md's parameters, and a known constant disparity recovered on a shifted pair."""
import cv2
import numpy as np
import pytest

from mafnet_ros.baselines import BMBaseline, SGBMBaseline, build_baselines


def shifted_pair(h=64, w=320, d=7, seed=0):
    """Random texture; right(x) = left(x + d), i.e. the left view sees every point d px further right."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur((rng.random((h, w + d)) * 255).astype(np.uint8), (3, 3), 0)
    tex = np.repeat(tex[:, :, None], 3, axis=2)
    return np.ascontiguousarray(tex[:, :w]), np.ascontiguousarray(tex[:, d:d + w])


def test_sgbm_parameters_are_design_md():
    m = SGBMBaseline().matcher()
    assert m.getMode() == cv2.STEREO_SGBM_MODE_SGBM_3WAY
    assert (m.getNumDisparities(), m.getBlockSize(), m.getMinDisparity()) == (192, 5, 0)
    assert (m.getP1(), m.getP2()) == (8 * 3 * 25, 32 * 3 * 25)
    assert (m.getUniquenessRatio(), m.getSpeckleWindowSize(), m.getSpeckleRange()) == (10, 100, 2)


def test_bm_parameters_are_stereo_image_proc_defaults():
    m = BMBaseline().matcher()
    assert (m.getBlockSize(), m.getNumDisparities(), m.getMinDisparity()) == (15, 64, 0)
    assert (m.getPreFilterSize(), m.getPreFilterCap(), m.getTextureThreshold()) == (9, 31, 10)
    assert (m.getUniquenessRatio(), m.getSpeckleWindowSize(), m.getSpeckleRange()) == (15, 100, 4)


@pytest.mark.parametrize("baseline", [SGBMBaseline(), BMBaseline()], ids=["sgbm", "bm"])
def test_recovers_constant_disparity(baseline):
    left, right = shifted_pair(d=7)
    disp = baseline.predict(left, right)
    assert disp.dtype == np.float32 and disp.shape == left.shape[:2]
    valid = np.isfinite(disp)
    # the left band that cannot see its whole search range is invalid (NaN), as OpenCV marks it
    assert not valid[:, : baseline.num_disparities - 1].any()
    assert valid.mean() > 0.2
    assert np.abs(disp[valid] - 7.0).max() <= 0.5
    assert np.median(disp[valid]) == pytest.approx(7.0, abs=0.1)


def test_mono_input_and_narrow_image():
    left, right = shifted_pair(w=100, d=5)
    # 100 px is narrower than SGBM's 192 disparities: padded, still searched, cropped back
    disp = SGBMBaseline().predict(left[:, :, 0], right[:, :, 0])
    assert disp.shape == (64, 100)
    assert np.nanmedian(disp[:, 20:]) == pytest.approx(5.0, abs=0.1)


def test_size_mismatch_and_names():
    left, right = shifted_pair()
    with pytest.raises(ValueError, match="64x320 vs 64x300, HxW"):
        SGBMBaseline().predict(left, right[:, :300])
    assert [b.name for b in build_baselines("sgbm,bm")] == ["OpenCV SGBM", "OpenCV BM"]
    assert build_baselines("none") == []
    with pytest.raises(ValueError, match="unknown baseline"):
        build_baselines("sgbm,elas")
    with pytest.raises(ValueError, match="multiple of 16"):
        SGBMBaseline(num_disparities=100)
