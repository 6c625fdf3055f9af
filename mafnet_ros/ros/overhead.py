"""The node's own cost per frame, for ``mafnet bench``: what the node does besides the network."""
from __future__ import annotations

import numpy as np

from ..bench import timed_runs
from ..metrics import latency_stats
from .bag import message_class
from .conversions import numpy_to_image
from .pipeline import PipelineSettings, StereoPipeline


def node_overhead(est, left: np.ndarray, right: np.ndarray, runs: int, warmup: int, max_seconds: float) -> dict:
    """``StereoPipeline.process`` on rgb8 Image messages with camera_info (depth on), minus the network.

    Covers what the node does per frame besides the network: Image -> numpy, the estimator's
    padding, NaN marking and copies, depth, DisparityImage/depth Image filling. Not covered: rclpy
    serialisation, DDS transport and the sync queue hand-off.
    """
    h, w = left.shape[:2]
    CameraInfo = message_class("sensor_msgs/msg/CameraInfo")
    f, cx, cy, baseline = 0.8 * w, w / 2.0, h / 2.0, 0.12

    def info(tx: float):
        return CameraInfo(width=w, height=h, k=[f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
                          p=[f, 0.0, cx, tx, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0])

    linfo, rinfo = info(0.0), info(-f * baseline)
    lmsg, rmsg = numpy_to_image(left, "rgb8"), numpy_to_image(right, "rgb8")
    pipeline = StereoPipeline(est, PipelineSettings(publish_depth=True))

    def frame():
        r = pipeline.process(lmsg, rmsg, linfo, rinfo)
        return r.total_s, est.last_network_s

    samples = timed_runs(frame, runs, warmup, max_seconds)
    total = latency_stats(s[0] for s in samples)
    network = latency_stats(s[1] for s in samples)
    overhead = latency_stats(s[0] - s[1] for s in samples)
    return {"pipeline_median_ms": total["median_ms"], "model_median_ms": network["median_ms"],
            "overhead_median_ms": overhead["median_ms"], "overhead_p95_ms": overhead["p95_ms"],
            "overhead_fraction": overhead["median_ms"] / network["median_ms"], "frames": total["frames"]}
