"""The reference baselines we compare MAFNet with everywhere (DESIGN.md): OpenCV SGBM and StereoBM.

Both take what ``StereoEstimator.predict`` takes (HxWx3 uint8 RGB or HxW uint8 mono, left and
right of one size) and return what it returns (float32 HxW disparity in pixels, NaN invalid), so
``mafnet eval`` and ``mafnet bench`` treat every method alike.

OpenCV returns int16 fixed point (disparity x 16) and marks invalid pixels with
``(minDisparity - 1) * 16``; the ``minDisparity + numDisparities - 1`` leftmost columns, which cannot
see their whole search range in the right image, come back invalid too. Both become NaN here.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_DISP_SCALE = 16  # cv::StereoMatcher::DISP_SCALE: OpenCV disparities are fixed point with 4 fractional bits


def _check_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape:
        raise ValueError(
            f"left and right sizes differ ({left.shape[0]}x{left.shape[1]} vs "
            f"{right.shape[0]}x{right.shape[1]}, HxW): check the rectification"
        )
    if left.dtype != np.uint8 or left.ndim not in (2, 3) or (left.ndim == 3 and left.shape[2] != 3):
        raise ValueError(f"expected HxWx3 uint8 RGB or HxW uint8 mono, got {left.dtype} {left.shape}")
    return left, right


def _match(matcher, left: np.ndarray, right: np.ndarray, min_disparity: int, num_disparities: int) -> np.ndarray:
    """Run an OpenCV matcher and convert its fixed-point output to float32 pixels with NaN invalid.

    OpenCV returns nothing valid for an image no wider than its search range (the whole width lies in
    the invalid left band). Such images are padded on the left by ``num_disparities`` replicated
    columns and cropped back, so that each pixel is still searched over the full range.
    """
    pad = num_disparities if left.shape[1] <= num_disparities + min_disparity else 0
    if pad:
        left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(left, right)[:, pad:]
    disp = raw.astype(np.float32) / _DISP_SCALE
    disp[raw < min_disparity * _DISP_SCALE] = np.nan
    return disp


@dataclass(frozen=True)
class SGBMBaseline:
    """OpenCV StereoSGBM, 3-way mode, with the parameters DESIGN.md fixes.

    Fixed by DESIGN.md: MODE_SGBM_3WAY, numDisparities 192, blockSize 5, P1 = 8*3*5^2 = 600,
    P2 = 32*3*5^2 = 2400, uniquenessRatio 10, speckleWindowSize 100, speckleRange 2 (px; OpenCV
    multiplies it by 16 for its fixed-point map). Ours where DESIGN.md is silent: minDisparity 0,
    disp12MaxDiff 1 (left-right check within 1 px) and preFilterCap 63, the values of OpenCV's own
    samples/cpp/stereo_match.cpp. It matches on the three colour channels (hence the 3 in P1/P2);
    a mono input is replicated to three.
    """

    num_disparities: int = 192
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    min_disparity: int = 0
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    name: str = "OpenCV SGBM"

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"numDisparities must be a positive multiple of 16, got {self.num_disparities}")

    def matcher(self):
        """The configured ``cv2.StereoSGBM`` object."""
        p = 3 * self.block_size**2
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=8 * p,
            P2=32 * p,
            disp12MaxDiff=self.disp12_max_diff,
            preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity of the left view, float32 px, NaN invalid."""
        left, right = _check_pair(left, right)
        if left.ndim == 2:
            left, right = (np.repeat(x[..., None], 3, axis=2) for x in (left, right))
        return _match(self.matcher(), left, right, self.min_disparity, self.num_disparities)


@dataclass(frozen=True)
class BMBaseline:
    """OpenCV StereoBM with stereo_image_proc's defaults (its disparity node, ros-perception/image_pipeline).

    From disparity_node.cpp's parameter declarations: correlation_window_size 15, disparity_range 64,
    min_disparity 0, prefilter_size 9, prefilter_cap 31, uniqueness_ratio 15, speckle_size 100,
    speckle_range 4, texture threshold 10 (declared there as ``texture_ratio`` = 10, and 10 is also
    OpenCV's StereoBM default). stereo_image_proc leaves OpenCV's other BM defaults: prefilter type
    XSOBEL, disp12MaxDiff -1 (no left-right check). Matches grey images (RGB converted with
    ``cv2.COLOR_RGB2GRAY``), as stereo_image_proc converts its input to mono8.
    """

    num_disparities: int = 64
    block_size: int = 15
    pre_filter_size: int = 9
    pre_filter_cap: int = 31
    texture_threshold: int = 10
    uniqueness_ratio: int = 15
    speckle_window_size: int = 100
    speckle_range: int = 4
    min_disparity: int = 0
    name: str = "OpenCV BM"

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"numDisparities must be a positive multiple of 16, got {self.num_disparities}")

    def matcher(self):
        """The configured ``cv2.StereoBM`` object."""
        bm = cv2.StereoBM_create(numDisparities=self.num_disparities, blockSize=self.block_size)
        bm.setMinDisparity(self.min_disparity)
        bm.setPreFilterSize(self.pre_filter_size)
        bm.setPreFilterCap(self.pre_filter_cap)
        bm.setTextureThreshold(self.texture_threshold)
        bm.setUniquenessRatio(self.uniqueness_ratio)
        bm.setSpeckleWindowSize(self.speckle_window_size)
        bm.setSpeckleRange(self.speckle_range)
        return bm

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity of the left view, float32 px, NaN invalid."""
        left, right = _check_pair(left, right)
        if left.ndim == 3:
            left, right = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right))
        return _match(self.matcher(), left, right, self.min_disparity, self.num_disparities)


BASELINES = {"sgbm": SGBMBaseline, "bm": BMBaseline}


def build_baselines(spec: str) -> list:
    """Baselines from a comma-separated list of names ("sgbm,bm"); "none" or "" gives none."""
    names = [s.strip().lower() for s in spec.split(",") if s.strip()]
    if names in ([], ["none"]):
        return []
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; choose from {sorted(BASELINES)} or 'none'")
    return [BASELINES[n]() for n in names]
