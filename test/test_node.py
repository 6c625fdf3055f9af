"""The real mafnet_stereo node over Fast DDS on this machine: a probe node publishes synthetic
stereo frames and checks the values that come back. Every wait has a timeout."""
import time

import numpy as np
import pytest
import rclpy
import torch
import yaml
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter

from mafnet_ros.checkpoint import save_checkpoint
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.model import MAFNet, MAFNetConfig
from mafnet_ros.ros.conversions import image_to_numpy
from mafnet_ros.ros.node import PARAMETERS, MafnetStereoNode
from ros_helpers import BASELINE, FX, Params, camera_infos, compressed_msg, image_msg, running, spinning, stereo_pair, wait_until

MS = 1_000_000
S = 1_000_000_000


@pytest.fixture(scope="module")
def ros():
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.fixture(scope="module")
def est(random_checkpoint):
    return StereoEstimator.load(random_checkpoint, device="cpu")


def frame(left, right, stamp, infos=None, encoding="rgb8", pad=0, bigendian=False, compressed=False):
    """One stereo frame's four messages; ``compressed``: False, True (PNG) or "jpeg"."""
    li, ri = camera_infos(**(infos or {}))
    for info in (li, ri):
        info.header.stamp.sec, info.header.stamp.nanosec = stamp // S, stamp % S
    if compressed:
        fmt = compressed if isinstance(compressed, str) else "png"
        return (compressed_msg(left, stamp, fmt=fmt), compressed_msg(right, stamp, "cam_right_optical", fmt=fmt),
                li, ri)
    return (image_msg(left, encoding, stamp, pad, bigendian),
            image_msg(right, encoding, stamp, pad, bigendian, "cam_right_optical"), li, ri)


def disp(msg):
    return np.array(image_to_numpy(msg.image))


def expected(est, left, right, off):
    raw = est.predict(left, right)
    lo, _ = est.disparity_range()
    return np.where(np.isfinite(raw), raw - np.float32(off), np.float32(lo - off - 1)).astype(np.float32)


def latest_diagnostics(got: list) -> dict | None:
    """Key/values of the node's newest "mafnet_stereo: stereo" status among the received arrays."""
    for m in reversed(got):
        for s in m.status:
            if s.name == "mafnet_stereo: stereo":
                return {kv.key: kv.value for kv in s.values}
    return None


def test_outputs_values_over_dds(ros, random_checkpoint, est):
    left, right = stereo_pair()
    with running("/t_values", random_checkpoint) as (node, probe):
        stamp = 5 * S + 7
        probe.send(*frame(left, right, stamp, infos=dict(cx_l=66.0, cx_r=62.0)))
        d = probe.wait_for(stamp)
        z = probe.wait_for(stamp, "depth/image")
        info = probe.wait_for(stamp, "depth/camera_info")
        assert d is not None and z is not None and info is not None
        assert d.header.frame_id == "cam_left_optical" and d.image.header == d.header
        assert d.f == FX and d.t == pytest.approx(BASELINE)
        lo, hi = est.disparity_range()
        assert (d.min_disparity, d.max_disparity) == pytest.approx((lo - 4.0, hi - 4.0))
        np.testing.assert_array_equal(disp(d), expected(est, left, right, 4.0))
        dd = disp(d)
        valid = dd != np.float32(d.min_disparity - 1)
        ys, xs = np.nonzero(valid)
        w = d.valid_window
        assert (w.x_offset, w.y_offset, w.width, w.height) == (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
        depth = np.array(image_to_numpy(z))
        ok = valid & (dd > 0)
        np.testing.assert_allclose(depth[ok], d.f * d.t / dd[ok], rtol=1e-6)
        assert np.isnan(depth[~ok]).all() and z.encoding == "32FC1"
        assert info.header == d.header and info.p[2] == 66.0


def test_encodings_and_padded_steps_identical(ros, random_checkpoint, est):
    left, right = stereo_pair(seed=3)
    with running("/t_enc", random_checkpoint) as (node, probe):
        ref = expected(est, left, right, 0.0)
        cases = [("rgb8", 0, False), ("bgr8", 5, False), ("rgba8", 0, False), ("bgra8", 12, False), ("rgb8", 3, False)]
        for k, (enc, pad, big) in enumerate(cases):
            stamp = (10 + k) * S
            probe.send(*frame(left, right, stamp, encoding=enc, pad=pad, bigendian=big))
            d = probe.wait_for(stamp)
            assert d is not None, f"no answer for {enc} pad {pad}"
            np.testing.assert_array_equal(disp(d), ref, err_msg=f"{enc} pad {pad}")
        mono_ref = expected(est, left[..., 0], right[..., 0], 0.0)
        for k, (enc, pad, big) in enumerate([("mono8", 0, False), ("mono16", 2, False), ("mono16", 6, True)]):
            stamp = (20 + k) * S
            probe.send(*frame(left, right, stamp, encoding=enc, pad=pad, bigendian=big))
            d = probe.wait_for(stamp)
            assert d is not None, f"no answer for {enc} pad {pad} bigendian {big}"
            np.testing.assert_array_equal(disp(d), mono_ref, err_msg=f"{enc} pad {pad} bigendian {big}")


def test_compressed_transport_equals_raw(ros, random_checkpoint, est):
    from mafnet_ros.ros.conversions import to_rgb8

    left, right = stereo_pair(seed=4)
    with running("/t_comp", random_checkpoint, compressed=True) as (node, probe):
        assert node._subs[0].topic_name == "/t_comp/left/image_rect/compressed"
        probe.send(*frame(left, right, 3 * S, compressed=True))
        d = probe.wait_for(3 * S)
        assert d is not None
        raw = expected(est, left, right, 0.0)
        np.testing.assert_array_equal(disp(d), raw)
        # JPEG (OpenCV's default quality 95): the node decodes it as OpenCV does, bit for bit, and
        # the disparity stays close to the raw pair's: valid masks agree on >= 98 % of the pixels,
        # mean |difference| <= 0.25 px where both are valid (measured with these random weights:
        # 100 % and < 1e-4 px; the shipped-weights bound is in test_node_accuracy).
        jl, jr, li, ri = frame(left, right, 4 * S, compressed="jpeg")
        assert "jpeg" in jl.format
        probe.send(jl, jr, li, ri)
        d = probe.wait_for(4 * S)
        assert d is not None
        got = disp(d)
        np.testing.assert_array_equal(got, expected(est, to_rgb8(jl), to_rgb8(jr), 0.0))
        assert np.abs(to_rgb8(jl).astype(int) - left).mean() > 1.0, "JPEG must be lossy for this test to mean much"
        both = (got != -1) & (raw != -1)
        assert ((got != -1) == (raw != -1)).mean() >= 0.98 and both.any()
        assert np.abs(got[both] - raw[both]).mean() <= 0.25


def test_compressed_transport_follows_the_base_topic_remapping(ros, random_checkpoint, est):
    """`-r left/image_rect:=cam/left/image_rect` moves the compressed subscription too, as
    image_transport resolves the base name before appending /compressed (stereo_image_proc's
    users remap so); a driver's image_transport publisher is on <base>/compressed."""
    left, right = stereo_pair(seed=4)
    base = ["left/image_rect:=cam/left/image_rect", "right/image_rect:=cam/right/image_rect"]
    driver = ["left/image_rect/compressed:=cam/left/image_rect/compressed",
              "right/image_rect/compressed:=cam/right/image_rect/compressed",
              "left/camera_info:=cam/left/camera_info", "right/camera_info:=cam/right/camera_info"]
    with running("/t_remap", random_checkpoint, compressed=True, node_remaps=base, probe_remaps=driver) as (node, probe):
        assert [s.topic_name for s in node._subs] == ["/t_remap/cam/left/image_rect/compressed",
                                                      "/t_remap/cam/right/image_rect/compressed",
                                                      "/t_remap/cam/left/camera_info", "/t_remap/cam/right/camera_info"]
        probe.send(*frame(left, right, 5 * S, compressed=True))
        d = probe.wait_for(5 * S)
        assert d is not None
        np.testing.assert_array_equal(disp(d), expected(est, left, right, 0.0))


def test_camera_info_follows_a_remapped_image(ros, random_checkpoint, est):
    """Only the images remapped (`-r left/image_rect:=zed/left/image_rect`): camera_info is taken beside
    them (zed/left/camera_info), as image_transport pairs an image with its camera_info; a camera_info
    remapped explicitly still wins."""
    left, right = stereo_pair(seed=6)
    images = ["left/image_rect:=zed/left/image_rect", "right/image_rect:=zed/right/image_rect"]
    driver = images + ["left/camera_info:=zed/left/camera_info", "right/camera_info:=zed/right/camera_info"]
    with running("/t_ci", random_checkpoint, node_remaps=images, probe_remaps=driver) as (node, probe):
        assert [s.topic_name for s in node._subs] == [f"/t_ci/zed/{side}/{kind}" for kind in ("image_rect", "camera_info")
                                                      for side in ("left", "right")]
        probe.send(*frame(left, right, 7 * S))
        d = probe.wait_for(7 * S)
        assert d is not None
        np.testing.assert_array_equal(disp(d), expected(est, left, right, 0.0))
    calib = ["left/camera_info:=/calib/left", "right/camera_info:=/calib/right"]
    with running("/t_ci2", random_checkpoint, node_remaps=images + calib, probe_remaps=images + calib) as (node, _):
        assert [s.topic_name for s in node._subs[2:]] == ["/calib/left", "/calib/right"]
    # both images remapped into one folder: one camera_info beside both would be wrong, so each side
    # keeps its own left/camera_info, right/camera_info (as stereo_image_proc)
    siblings = ["left/image_rect:=cam/image_left", "right/image_rect:=cam/image_right"]
    with running("/t_ci3", random_checkpoint, node_remaps=siblings, probe_remaps=siblings) as (node, _):
        assert [s.topic_name for s in node._subs[2:]] == ["/t_ci3/left/camera_info", "/t_ci3/right/camera_info"]


def test_a_compiled_model_keeps_the_thread_count_it_was_compiled_for():
    """With torch_compile a new num_threads is the next estimator's (built off the executor): the
    worker does not set it on the running compiled one, whose code Dynamo guards on the count."""
    from types import SimpleNamespace

    class Est:
        def __init__(self, threads, compiled):
            self.num_threads, self.torch_compile, self.set_to = threads, compiled, []

        def set_num_threads(self, n):
            self.set_to.append(n)

        def cpu_threads(self):
            return self.num_threads

    node = SimpleNamespace(_estimator_settings={"input_scale": 1.0, "confidence_threshold": 0.0, "num_threads": 3},
                           _threads_applied=2, _cpu_threads=None)
    running_compiled, swapped_in, eager = Est(2, True), Est(3, True), Est(2, False)
    MafnetStereoNode._apply_estimator_settings(node, running_compiled)
    assert running_compiled.set_to == [] and node._threads_applied == 2
    MafnetStereoNode._apply_estimator_settings(node, swapped_in)
    assert swapped_in.set_to == [3] and node._threads_applied == 3
    node._estimator_settings["num_threads"] = 1
    MafnetStereoNode._apply_estimator_settings(node, eager)  # eager torch: live, as before
    assert eager.set_to == [1]


def test_qos_overrides_parameters_apply_to_outputs_and_inputs(ros, random_checkpoint):
    """qos_overrides.<topic>.publisher|subscription.{reliability,depth,history}, as image_pipeline's Jazzy
    nodes take them (read-only, given at launch); topics not named keep the node's defaults."""
    from rcl_interfaces.msg import ParameterType
    from rclpy.qos import ReliabilityPolicy

    over = {"qos_overrides./t_qo/points2.publisher.reliability": "best_effort",
            "qos_overrides./t_qo/points2.publisher.depth": 3,
            "qos_overrides./t_qo/left/camera_info.subscription.reliability": "reliable"}
    with running("/t_qo", random_checkpoint, **over) as (node, probe):
        def seen(kind, topic):  # the QoS other participants see over DDS discovery
            mine = [i for i in getattr(probe, f"get_{kind}_info_by_topic")(topic) if i.node_name == "mafnet_stereo"]
            assert len(mine) == 1, (topic, mine)
            return mine[0].qos_profile.reliability

        assert seen("publishers", "/t_qo/points2") == ReliabilityPolicy.BEST_EFFORT
        assert node._pubs["points"].qos_profile.depth == 3  # history depth is not sent in discovery
        assert seen("publishers", "/t_qo/disparity") == ReliabilityPolicy.RELIABLE
        assert node._pubs["disparity"].qos_profile.depth == 1
        assert seen("subscriptions", "/t_qo/left/camera_info") == ReliabilityPolicy.RELIABLE
        assert seen("subscriptions", "/t_qo/right/camera_info") == ReliabilityPolicy.BEST_EFFORT  # qos_reliability
        described = node.describe_parameter("qos_overrides./t_qo/points2.publisher.depth")
        assert described.read_only and described.type == ParameterType.PARAMETER_INTEGER


def test_use_sim_time_without_a_clock_still_subscribes(ros, random_checkpoint, est):
    """With use_sim_time and no /clock (a bag not yet playing, or paused) the node still connects
    and reports: its connect poll and /diagnostics run on the steady clock, not ROS time."""
    left, right = stereo_pair(seed=4)
    with running("/t_simtime", random_checkpoint, use_sim_time=True) as (node, probe):  # running() waits for the subscription
        assert node.get_clock().now().nanoseconds == 0  # ROS time stands still
        probe.send(*frame(left, right, 6 * S))
        assert probe.wait_for(6 * S) is not None
        assert wait_until(lambda: probe.latest_diagnostics() is not None, 5.0)


def test_approximate_sync_with_offset_stamps(ros, random_checkpoint):
    left, right = stereo_pair(seed=5)
    with running("/t_approx", random_checkpoint, approximate_sync=True,
                 approximate_sync_tolerance_seconds=0.02) as (node, probe):
        stamps = [(40 + k) * S for k in range(4)]
        for k, t in enumerate(stamps):
            l_msg, _, li, _ = frame(left, right, t)
            _, r_msg, _, ri = frame(left, right, t + 7 * MS)   # right camera 7 ms late
            probe.send(l_msg, r_msg, li, ri)
            if k:  # a set is published once a later message proves it optimal; wait so none is dropped
                assert probe.wait_for(stamps[k - 1]) is not None, f"approximate sync did not pair {t / S - 1} s"
        # With a tolerance below the offset, nothing pairs.
        node.set_parameters([Parameter("approximate_sync_tolerance_seconds", value=0.005)])
        probe.clear()
        for t in [(50 + k) * S for k in range(3)]:
            l_msg, _, li, _ = frame(left, right, t)
            _, r_msg, _, ri = frame(left, right, t + 7 * MS)
            probe.send(l_msg, r_msg, li, ri)
        time.sleep(1.0)
        assert probe.count() == 0
        # Exact sync: offset stamps never pair; equal stamps do.
        node.set_parameters([Parameter("approximate_sync", value=False)])
        l_msg, _, li, _ = frame(left, right, 60 * S)
        _, r_msg, _, ri = frame(left, right, 60 * S + 7 * MS)
        probe.send(l_msg, r_msg, li, ri)
        probe.send(*frame(left, right, 61 * S))
        assert probe.wait_for(61 * S) is not None
        assert probe.wait_for(60 * S, timeout=0.2) is None


def test_frame_drop_policy_under_fast_stream(ros, random_checkpoint):
    """A 200 Hz stream into a slower network: the newest frame is always processed, outputs
    come in stamp order, and every synchronised frame is either published or counted dropped.
    Reliable input QoS with a deep queue, so DDS itself loses (almost) nothing on a busy machine;
    the accounting is against what the node received, which DDS alone decides."""
    left, right = stereo_pair(seed=6)
    with running("/t_drop", random_checkpoint, qos_reliability="reliable", qos_depth=100) as (node, probe):
        n = 40
        stamps = [(100 * S + k * 5 * MS) for k in range(n)]  # 200 Hz, faster than inference
        t0 = time.monotonic()
        for t in stamps:
            probe.send(*frame(left, right, t))
            time.sleep(0.005)
        sent = time.monotonic() - t0
        last = probe.wait_for(stamps[-1], timeout=10.0)
        assert last is not None, "the newest frame must be processed"
        assert wait_until(lambda: node.processed + node.dropped == node.synchronised, 5.0), \
            (node.synchronised, node.processed, node.dropped)
        got = [m.header.stamp.sec * S + m.header.stamp.nanosec for m in probe.received["disparity"]]
        assert got == sorted(got), "outputs must come in stamp order"
        assert node.synchronised + node.sync_dropped <= n
        assert 1 <= node.processed < node.synchronised and node.dropped >= 1
        # Output stays fresh: after the stream ends, the newest frame is out within a few inference times.
        assert time.monotonic() - t0 < sent + 5.0


def test_lazy_subscription(ros, random_checkpoint):
    """The cameras are subscribed while an output that is on has a subscriber: one on points2 with
    publish_points false runs nothing (and /diagnostics says why) until publish_points is set."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from sensor_msgs.msg import PointCloud2
    from stereo_msgs.msg import DisparityImage

    node = MafnetStereoNode(namespace="/t_lazy", parameter_overrides=[
        Parameter("model_path", value=str(random_checkpoint)), Parameter("device", value="cpu")])
    ex = MultiThreadedExecutor(num_threads=2)
    ex.add_node(node)
    listener = rclpy.create_node("listener", namespace="/t_lazy")
    diags = []
    listener.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    ex.add_node(listener)
    try:
        with spinning(ex):
            time.sleep(0.8)
            assert not node.subscribed
            points = listener.create_subscription(PointCloud2, "points2", lambda m: None, 1)

            def says_switched_off():
                mine = [s for m in diags for s in m.status if s.name == "mafnet_stereo: stereo"]
                return bool(mine) and mine[-1].level == DiagnosticStatus.WARN and \
                    "/t_lazy/points2 (publish_points false)" in mine[-1].message
            assert wait_until(says_switched_off, 5.0)
            assert not node.subscribed
            node.set_parameters([Parameter("publish_points", value=True)])
            assert wait_until(lambda: node.subscribed, 5.0)
            node.set_parameters([Parameter("publish_points", value=False)])
            assert wait_until(lambda: not node.subscribed, 5.0)
            listener.destroy_subscription(points)
            sub = listener.create_subscription(DisparityImage, "disparity", lambda m: None, 1)
            assert wait_until(lambda: node.subscribed, 5.0)
            listener.destroy_subscription(sub)
            assert wait_until(lambda: not node.subscribed, 5.0)
    finally:
        listener.destroy_node()
        node.destroy_node()


def test_bad_inputs_then_good_frames(ros, random_checkpoint, est, monkeypatch):
    """Each bad input gets its own warning on /rosout saying what is wrong (once per THROTTLE_S
    however often it repeats) and is followed by a good frame that is answered. THROTTLE_S is
    raised to 30 s here so that a slow machine cannot take the sequence past it (1.8 s measured)."""
    from rcl_interfaces.msg import Log

    import mafnet_ros.ros.node as node_module

    monkeypatch.setattr(node_module, "THROTTLE_S", 30.0)
    THROTTLE_S = node_module.THROTTLE_S
    left, right = stereo_pair(seed=7)
    good = expected(est, left, right, 0.0)
    logger = "t_bad.mafnet_stereo"
    with running("/t_bad", random_checkpoint) as (node, probe):
        t = 200 * S
        t_start = time.monotonic()

        def warned(text):
            return probe.log_lines(logger, text, Log.WARN)

        def good_frame():
            nonlocal t
            t += S
            probe.send(*frame(left, right, t))
            d = probe.wait_for(t)
            assert d is not None, "a good frame after a bad one was not answered"
            np.testing.assert_array_equal(disp(d), good)

        def bad(msgs, warning, answered=False):
            """Send a bad frame, wait for its warning (so the good frame cannot replace it unseen)."""
            nonlocal t
            t += S
            probe.send(*msgs(t))
            assert wait_until(lambda: warned(warning), 5.0), f"no warning {warning!r} in {probe.log_lines(logger)}"
            if not answered:
                good_frame()
                assert probe.wait_for(t - S, timeout=0.1) is None
            return t

        def mismatch(s):
            return frame(left, right, s)[0], frame(left[:, :96], right[:, :96], s)[1], *frame(left, right, s)[2:]
        bad(mismatch, "frame dropped: left and right sizes differ (64x128 vs 64x96, HxW): check the rectification")
        t += S
        probe.send(*mismatch(t))  # again: dropped, not logged again
        time.sleep(0.3)
        good_frame()

        def bad_encoding(s):
            m = frame(left, right, s)
            m[0].encoding = "yuv422"
            return m
        bad(bad_encoding, "frame dropped: left image: unsupported image encoding 'yuv422': publish one of rgb8, bgr8")

        def truncated(s):
            m = frame(left, right, s)
            m[1].data = bytes(m[1].data)[:1000]
            return m
        bad(truncated, "frame dropped: right image: image data is truncated: 1000 bytes for width x height 128x64 rgb8 with step 384 "
                       "(needs 24576): check the publisher")

        def empty(s):
            m = frame(left, right, s)
            m[0].data = b""
            return m
        bad(empty, "frame dropped: left image: image data is empty (0 bytes for width x height 128x64 rgb8)")
        # zero baseline: disparity published, depth skipped
        s = bad(lambda s: frame(left, right, s, infos=dict(baseline=0.0)),
                "the stereo baseline is 0 m (right P[3]=-0, must be -fx * baseline < 0)", answered=True)
        d = probe.wait_for(s)
        assert d is not None and d.t == 0.0
        np.testing.assert_array_equal(disp(d), good)
        good_frame()
        assert probe.wait_for(s, "depth/image", timeout=0.1) is None
        # zero focal length: the same (its warning is the same kind, calibration: throttled)
        t += S
        s = t
        probe.send(*frame(left, right, s, infos=dict(fx=0.0)))
        assert probe.wait_for(s) is not None
        good_frame()
        assert probe.wait_for(s, "depth/image", timeout=0.1) is None
        # missing camera_info: the set never completes, the next good frame is processed
        t += S
        probe.send(*frame(left, right, t)[:3], None)
        good_frame()
        assert probe.wait_for(t - S, timeout=0.1) is None
        # out-of-order stamp (older than the last processed frame): dropped
        probe.send(*frame(left, right, t - S // 2))
        assert wait_until(lambda: warned("s before the last processed one arrived late: dropped (check the driver's "
                                         "timestamps, or use approximate_sync)"), 5.0)
        good_frame()
        assert probe.wait_for(t - S - S // 2, timeout=0.1) is None
        assert node.processed >= 10
        # within THROTTLE_S, one line per kind
        assert time.monotonic() - t_start < THROTTLE_S
        assert len(probe.log_lines(logger, "sizes differ")) == 1
        assert len(probe.log_lines(logger, "; depth is skipped")) == 1 and not probe.log_lines(logger, "focal")

        # images without camera_info never synchronise: the node says so once a diagnostics period saw none
        probe.clear()
        end = time.monotonic() + 10.0  # one or two 1 s diagnostics periods, then /rosout (1.5 s measured)
        while time.monotonic() < end and not warned("no synchronised frame"):
            t += S
            probe.send(*frame(left, right, t)[:2], None, None)
            time.sleep(0.05)
        lines = warned("no synchronised frame")
        assert lines and "a missing camera_info stops the node" in lines[0] and "approximate_sync" in lines[0]
        assert probe.count() == 0


def test_parameters_through_services(ros, random_checkpoint, est, tmp_path):
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import DescribeParameters, ListParameters

    left, right = stereo_pair(seed=8)
    with running("/t_params", random_checkpoint) as (node, probe):
        params = Params(probe, "/t_params/mafnet_stereo")
        call, set_one, get = params.call, params.set, params.get

        listed = call(ListParameters, "list_parameters").result.names
        assert set(PARAMETERS) <= set(listed)
        descs = {d.name: d for d in call(DescribeParameters, "describe_parameters", names=list(PARAMETERS)).descriptors}
        for name, (default, _) in PARAMETERS.items():
            assert descs[name].description, name
            read_only = ("queue_size", "image_transport", "qos_reliability", "qos_depth", "warmup_size")
            assert descs[name].read_only == (name in read_only), name
        assert descs["input_scale"].floating_point_range[0].to_value == 1.0
        assert descs["qos_depth"].integer_range[0].from_value == 1
        assert descs["num_threads"].type == ParameterType.PARAMETER_INTEGER
        assert get("device", "input_scale", "queue_size") == ["cpu", 1.0, 5]

        # rejected values, with reasons; the old values stay
        for name, value, reason in [("input_scale", 0.05, ""), ("depth_encoding", "16UC3", "depth_encoding"),
                                    ("queue_size", 9, ""), ("device", "tpu", "device"),
                                    ("model_path", str(tmp_path / "missing.pt"), "no such file"),
                                    ("max_depth", -1.0, ""), ("precision", "fp16", "needs a CUDA device"),
                                    ("precision", "int8", "use one of fp32"),
                                    ("cuda_graphs", True, "cuda_graphs needs a CUDA device"),
                                    ("device", "cuda:7", ""),
                                    # rclpy's range check lets inf through (isclose(inf, inf)); the node does not
                                    ("approximate_sync_tolerance_seconds", float("inf"), ""),
                                    ("min_depth", float("inf"), "finite")]:
            r = set_one(name, value)
            assert not r.successful, f"{name}={value!r} was accepted"
            assert reason in r.reason
        node.set_parameters([Parameter("max_depth", value=2.0)])
        r = set_one("min_depth", 5.0)
        assert not r.successful and "larger than max_depth" in r.reason
        assert set_one("max_depth", 0.0).successful
        assert get("input_scale", "depth_encoding", "queue_size") == [1.0, "32FC1", 5]
        # the range ros2 param describe shows is what the node accepts, both ends included
        assert set_one("input_scale", 0.1).successful and set_one("input_scale", 1.0).successful

        # a live change takes effect on the next frame
        assert set_one("input_scale", 0.5).successful
        probe.send(*frame(left, right, 300 * S))
        d = probe.wait_for(300 * S)
        est.input_scale = 0.5
        try:
            np.testing.assert_array_equal(disp(d), expected(est, left, right, 0.0))
            assert d.max_disparity == pytest.approx(est.disparity_range(width=left.shape[1])[1])
        finally:
            est.input_scale = 1.0
        assert set_one("input_scale", 1.0).successful

        # live model swap: loads off the executor, then the next frames use it
        torch.manual_seed(1)
        other = save_checkpoint(MAFNet(MAFNetConfig(variant="mafnet")), tmp_path / "other.pt")
        est2 = StereoEstimator.load(other, device="cpu")
        assert set_one("model_path", str(other)).successful
        assert wait_until(lambda: node._loaded[0] == str(other), 30.0), "the new model was not swapped in"
        probe.send(*frame(left, right, 301 * S))
        d = probe.wait_for(301 * S)
        np.testing.assert_array_equal(disp(d), expected(est2, left, right, 0.0))

        # live precision change: a bf16 estimator is built off the executor, warmed up, swapped in
        assert set_one("precision", "bf16").successful
        assert wait_until(lambda: node._loaded[3] == "bf16", 30.0), "the bf16 model was not swapped in"
        probe.send(*frame(left, right, 301 * S + 1))
        d = probe.wait_for(301 * S + 1)
        bf16 = StereoEstimator.load(other, device="cpu", precision="bf16")
        np.testing.assert_array_equal(disp(d), expected(bf16, left, right, 0.0))
        assert set_one("precision", "fp32").successful
        assert wait_until(lambda: node._loaded[3] == "fp32", 30.0)

        # a file that exists but does not load: the old model stays and model_path goes back
        broken = tmp_path / "broken.pt"
        broken.write_bytes(b"this is not a checkpoint")
        assert set_one("model_path", str(broken)).successful  # exists: accepted, then loaded off the executor
        assert wait_until(lambda: get("model_path") == [str(other)], 30.0), "model_path was not restored"
        probe.send(*frame(left, right, 302 * S))
        d = probe.wait_for(302 * S)
        np.testing.assert_array_equal(disp(d), expected(est2, left, right, 0.0))

        # outputs switched on live: 16UC1 depth, points, confidence
        assert set_one("depth_encoding", "16UC1").successful
        probe.send(*frame(left, right, 303 * S))
        z = probe.wait_for(303 * S, "depth/image")
        assert z is not None and z.encoding == "16UC1"


def test_config_file_lists_every_parameter_with_its_default(ros, random_checkpoint):
    from pathlib import Path

    cfg = yaml.safe_load((Path(__file__).parent.parent / "config" / "mafnet_stereo.yaml").read_text())
    values = cfg["mafnet_stereo"]["ros__parameters"]
    assert values == {name: default for name, (default, _) in PARAMETERS.items()}
    for name, (default, _) in PARAMETERS.items():
        assert type(values[name]) is type(default), name
    # and the node declares exactly those defaults
    node = MafnetStereoNode(namespace="/t_cfg", parameter_overrides=[
        Parameter("model_path", value=str(random_checkpoint))])
    try:
        declared = {n: node.get_parameter(n).value for n in PARAMETERS}
        assert declared == {**values, "model_path": str(random_checkpoint)}
    finally:
        node.destroy_node()


def test_diagnostics(ros, random_checkpoint):
    from diagnostic_msgs.msg import DiagnosticArray

    left, right = stereo_pair(seed=9)
    with running("/t_diag", random_checkpoint) as (node, probe):
        got = []
        probe.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
        for k in range(3):
            probe.send(*frame(left, right, (400 + k) * S))
            assert probe.wait_for((400 + k) * S) is not None

        def latest():
            return latest_diagnostics(got)
        assert wait_until(lambda: latest() is not None and int(latest()["frames processed"]) >= 3, 5.0)
        v = latest()
        for key in ("input rate (Hz)", "output rate (Hz)", "inference latency (ms)", "frames dropped",
                    "saturated pixels", "device"):
            assert key in v
        assert v["device"] == "cpu"


def test_diagnostics_level_says_when_frames_fail_or_depth_is_skipped(ros, random_checkpoint, monkeypatch):
    """A camera in an encoding the node cannot read is ERROR (frames arrive, none published); a
    camera_info of other images is WARN (disparity, no depth); subscribed with no input for
    NO_INPUT_S is WARN naming the topics; good frames are OK. Each with its reason, as
    rqt_robot_monitor shows it."""
    from diagnostic_msgs.msg import DiagnosticStatus

    import mafnet_ros.ros.node as node_module

    monkeypatch.setattr(node_module, "NO_INPUT_S", 2.0)
    left, right = stereo_pair(seed=9)
    with running("/t_diaglevel", random_checkpoint) as (node, probe):
        last_send = [0.0]  # when status_when last sent: the node cannot have received anything later

        def status_when(send, wanted, timeout=15.0):
            """Keep sending; the first status computed wholly after the start (a period that saw only
            what send sends) for which wanted(status) holds, else the last one."""
            with probe._lock:
                t0 = len(probe.diagnostics)
            deadline, k, fresh = time.monotonic() + timeout, 0, []
            while time.monotonic() < deadline:
                send(k)
                last_send[0] = time.monotonic()
                k += 1
                time.sleep(0.1)
                with probe._lock:
                    fresh = [st for m in probe.diagnostics[t0:] for st in m.status if st.name == "mafnet_stereo: stereo"]
                if len(fresh) >= 2 and wanted(fresh[-1]):
                    return fresh[-1]
            assert fresh, "no /diagnostics"
            return fresh[-1]

        def bad(k):
            l, r, li, ri = frame(left, right, (900 + k) * S)
            l.encoding = r.encoding = "yuv422"
            probe.send(l, r, li, ri)
        st = status_when(bad, lambda st: st.level == DiagnosticStatus.ERROR)
        assert st.level == DiagnosticStatus.ERROR and "none published" in st.message, st.message
        assert "unsupported image encoding" in st.message
        values = {kv.key: kv.value for kv in st.values}
        assert int(values["frames failed"]) > 0 and "yuv422" in values["last failure"]

        t_quiet = last_send[0]
        st = status_when(lambda k: None, lambda st: st.level == DiagnosticStatus.WARN)
        assert st.level == DiagnosticStatus.WARN and "no input for" in st.message, st.message
        assert "/t_diaglevel/left/image_rect" in st.message and time.monotonic() - t_quiet >= 2.0

        small = dict(h=32, w=64)
        st = status_when(lambda k: probe.send(*frame(left, right, (1000 + k) * S, infos=small)),
                         lambda st: "depth skipped" in st.message)
        assert st.level == DiagnosticStatus.WARN and "depth skipped" in st.message and "camera_info" in st.message

        def suspect(k):  # the right P's cy 8 px off: not one rectified pair; depth is still published
            l, r, li, ri = frame(left, right, (1060 + k) * S)
            ri.p[6] += 8.0
            probe.send(l, r, li, ri)
        st = status_when(suspect, lambda st: "suspect calibration" in st.message)
        assert st.level == DiagnosticStatus.WARN and "not one rectified pair" in st.message, st.message
        # the node keeps only the newest pending pair, so which of the suspect frames it ran is timing
        def suspect_depth():
            with probe._lock:
                return any(1060 <= m.header.stamp.sec < 1100 for m in probe.received["depth/image"])
        assert wait_until(suspect_depth, timeout=5.0), "no depth published for a suspect-calibration frame"

        st = status_when(lambda k: probe.send(*frame(left, right, (1100 + k) * S)),
                         lambda st: st.level == DiagnosticStatus.OK and st.message == "running")
        assert st.level == DiagnosticStatus.OK and st.message == "running", st.message
        # depth not asked for: a camera_info of other images is no reason to warn
        assert Params(probe, "/t_diaglevel/mafnet_stereo").set("publish_depth", False).successful
        st = status_when(lambda k: probe.send(*frame(left, right, (1200 + k) * S, infos=small)),
                         lambda st: st.level != DiagnosticStatus.OK, timeout=4.0)
        # (a loaded machine may end a 1 s period with the frame still in inference: "busy", still OK)
        assert st.level == DiagnosticStatus.OK and (st.message == "running" or st.message.startswith("busy")), st.message
        # a driver that never sets header.stamp: the first frame is published, the rest repeat its
        # stamp and are dropped, which is ERROR saying why (not "idle" at OK)
        st = status_when(lambda k: probe.send(*frame(left, right, 5000 * S)),
                         lambda st: st.level == DiagnosticStatus.ERROR)
        assert st.level == DiagnosticStatus.ERROR and "none published" in st.message, st.message
        assert "dropped for their stamps" in st.message and "repeated or unset header.stamp" in st.message
        # inference slower than the 1 s period: frames arrive, none finishes in it: OK, "busy", not "idle"
        real_predict = StereoEstimator.predict_with_confidence

        def slow_predict(self, *args):
            time.sleep(2.5)
            return real_predict(self, *args)
        with monkeypatch.context() as m:
            m.setattr(StereoEstimator, "predict_with_confidence", slow_predict)
            st = status_when(lambda k: probe.send(*frame(left, right, (6000 + k) * S)),
                             lambda st: st.message.startswith("busy"))
        assert st.level == DiagnosticStatus.OK and st.message.startswith("busy: no frame finished"), st.message


def test_model_swap_mid_stream_keeps_live_settings(ros, random_checkpoint, est, tmp_path, monkeypatch):
    """Frames keep coming while model_path swaps: each output is one estimator with the live
    input_scale (its image and its max_disparity), never the new model at its default scale; the
    new model is warmed up at that scale too (the size its network will see)."""
    warmups = []
    real_warmup = StereoEstimator.warmup

    def recording_warmup(self, *args, **kwargs):
        warmups.append(self.input_scale)
        return real_warmup(self, *args, **kwargs)
    monkeypatch.setattr(StereoEstimator, "warmup", recording_warmup)
    left, right = stereo_pair(seed=10)
    torch.manual_seed(2)
    other = save_checkpoint(MAFNet(MAFNetConfig(variant="mafnet")), tmp_path / "swap.pt")
    est2 = StereoEstimator.load(other, device="cpu")
    scale = 0.9
    refs = {}
    for name, e in (("old", est), ("new", est2)):
        for s in (scale, 1.0):
            e.input_scale = s
            refs[name, s] = (expected(e, left, right, 0.0), e.disparity_range(width=left.shape[1])[1])
        e.input_scale = 1.0
    images = [r[0] for r in refs.values()]
    assert all(not np.array_equal(a, b) for i, a in enumerate(images) for b in images[i + 1:]), \
        "the four (model, scale) outputs must differ for this test to tell them apart"
    with running("/t_swap", random_checkpoint, input_scale=scale) as (node, probe):
        probe.send(*frame(left, right, 499 * S))  # answered by the old model before the swap starts
        assert probe.wait_for(499 * S, timeout=30.0) is not None
        node.set_parameters([Parameter("model_path", value=str(other))])
        t, end = 500 * S, time.monotonic() + 30.0
        while node._loaded[0] != str(other) and time.monotonic() < end:
            t += 10 * MS
            probe.send(*frame(left, right, t))
            time.sleep(0.02)
        assert node._loaded[0] == str(other), "the new model was not swapped in within 30 s"
        assert warmups == [scale], warmups
        for _ in range(3):
            t += 10 * MS
            probe.send(*frame(left, right, t))
            assert probe.wait_for(t, timeout=10.0) is not None
        seen = []
        for m in sorted(probe.received["disparity"], key=lambda m: m.header.stamp.sec * S + m.header.stamp.nanosec):
            match = [k for k, (img, hi) in refs.items()
                     if np.array_equal(disp(m), img) and m.max_disparity == pytest.approx(hi)]
            assert len(match) == 1 and match[0][1] == scale, f"an output is not one model at input_scale {scale}"
            seen.append(match[0][0])
        assert seen[0] == "old" and seen[-1] == "new" and seen == sorted(seen, key=["old", "new"].index)


@pytest.fixture
def keep_torch_threads():
    """num_threads also sets torch's thread count (of the thread that sets it, and the default of
    threads that start later): give the other tests theirs back."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_num_threads_live_with_onnxruntime(ros, random_checkpoint, onnx_cache, monkeypatch, keep_torch_threads):
    """num_threads set through the parameter service rebuilds the onnxruntime session with that
    thread count (it is fixed when a session is created); the node answers before and after."""
    monkeypatch.setenv("MAFNET_CACHE", str(onnx_cache))  # one export a session (conftest)
    left, right = stereo_pair(seed=11)
    ref = StereoEstimator.load(random_checkpoint, device="cpu", backend="onnxruntime", num_threads=1)
    want = expected(ref, left, right, 0.0)

    def check(d):
        got = disp(d)
        both = (got != -1) & (want != -1)
        assert (got == -1).mean() == pytest.approx((want == -1).mean(), abs=0.01)
        np.testing.assert_allclose(got[both], want[both], atol=1e-3)  # ORT vs ORT, other thread counts

    def session_threads(node):
        return node._pipeline.estimator._ort.session.get_session_options().intra_op_num_threads

    with running("/t_ort", random_checkpoint, backend="onnxruntime", num_threads=1) as (node, probe):
        params = Params(probe, "/t_ort/mafnet_stereo")
        assert session_threads(node) == 1
        probe.send(*frame(left, right, 600 * S))
        check(probe.wait_for(600 * S, timeout=30.0))
        first = node._pipeline.estimator
        r = params.set("num_threads", 2)
        assert r.successful, r.reason
        assert params.get("num_threads", "backend") == [2, "onnxruntime"]
        assert wait_until(lambda: node._pipeline.estimator is not first, 60.0), "no new onnxruntime session"
        assert session_threads(node) == 2 and node._loaded[-1] == 2  # model_key: threads last
        probe.send(*frame(left, right, 601 * S))
        check(probe.wait_for(601 * S, timeout=30.0))
        assert params.get("num_threads") == [2]


def test_num_threads_live_with_torch_and_back_to_default(ros, random_checkpoint, monkeypatch, keep_torch_threads):
    """With torch, num_threads sets the inference worker's thread count on the next frame (torch's
    count is per thread: /diagnostics reports the worker's); 0 gives back the count torch had
    before the node changed it (its default), not the last one set."""
    monkeypatch.setattr(StereoEstimator, "_threads_before", None)
    default = torch.get_num_threads()  # what a new thread starts with: the worker's default too
    left, right = stereo_pair(seed=13)
    with running("/t_threads", random_checkpoint) as (node, probe):
        params = Params(probe, "/t_threads/mafnet_stereo")
        for stamp, n, want in ((610, default + 1, default + 1), (611, 0, default), (612, default + 2, default + 2),
                               (613, 0, default)):
            assert params.set("num_threads", n).successful
            probe.send(*frame(left, right, stamp * S))
            assert probe.wait_for(stamp * S, timeout=30.0) is not None
            assert wait_until(lambda: (probe.latest_diagnostics() or {}).get("cpu threads") == str(want),
                              timeout=10.0), (n, probe.latest_diagnostics())


def test_unmatched_left_images_count_as_dropped(ros, random_checkpoint):
    """Left images (with camera_infos) whose right image never comes are discarded by the
    synchroniser once a newer set completes: /diagnostics counts them, on their own and in the total."""
    left, right = stereo_pair(seed=12)
    with running("/t_unmatched", random_checkpoint) as (node, probe):
        for k in range(3):
            l_msg, _, li, ri = frame(left, right, (700 + k) * S)
            probe.send(l_msg, None, li, ri)
        probe.send(*frame(left, right, 710 * S))
        assert probe.wait_for(710 * S) is not None
        assert wait_until(lambda: node.sync_dropped == 3, 5.0), f"synchroniser dropped {node.sync_dropped}"

        def counted():
            v = probe.latest_diagnostics()
            return v is not None and v["frames dropped (unsynchronised)"] == "3" and v["frames processed"] == "1"
        assert wait_until(counted, 5.0), probe.latest_diagnostics()
        v = probe.latest_diagnostics()
        assert v["frames dropped (newer frame or out of order)"] == "0" and v["frames dropped"] == "3"
        # a live sync change swaps the synchroniser; its count carries over
        node.set_parameters([Parameter("approximate_sync", value=True)])
        assert node.sync_dropped == 3


def test_bag_loop_restarts_the_exact_synchroniser(ros, random_checkpoint):
    """A bag that loops after sets that never completed (images without camera_info): the jump back
    in time drops those stale sets, which ExactTime alone would keep, each new set evicted as the
    oldest once queue_size (5) of them are pending; the node restarts from the first frame after it."""
    left, right = stereo_pair(seed=13)
    with running("/t_loop", random_checkpoint) as (node, probe):
        probe.send(*frame(left, right, 1999 * S))
        assert probe.wait_for(1999 * S) is not None
        for k in range(5):
            probe.send(*frame(left, right, (2000 + k) * S)[:2], None, None)
        assert wait_until(lambda: len(node._sync._tuples) == 5, 5.0)
        for t in (10 * S, 11 * S):
            probe.send(*frame(left, right, t))
        assert probe.wait_for(11 * S, timeout=30.0) is not None


def test_model_that_fails_to_load_is_rejected_visibly(ros, random_checkpoint, est, tmp_path):
    """What can be checked without loading is rejected by the set with a reason; a file that exists
    but does not load is accepted, then model_path goes back, the reason is in /diagnostics
    (last_model_error) and in the log, and the old model keeps answering."""
    import shutil

    from rcl_interfaces.msg import Log

    left, right = stereo_pair(seed=13)
    ckpt = tmp_path / "copy.pt"
    shutil.copy(random_checkpoint, ckpt)
    with running("/t_load", ckpt) as (node, probe):
        params = Params(probe, "/t_load/mafnet_stereo")
        (tmp_path / "empty.pt").write_bytes(b"")
        for path, reason in [(tmp_path / "missing.pt", "no such file"), (tmp_path, "is not a file"),
                             (tmp_path / "empty.pt", "is an empty file"),
                             (tmp_path / ("x" * 5000), "cannot be accessed")]:  # exists() raises ENAMETOOLONG
            r = params.set("model_path", str(path))
            assert not r.successful and reason in r.reason, (path, r.reason)
            assert params.get("model_path") == [str(ckpt)]
        assert probe.latest_diagnostics() is None or probe.latest_diagnostics()["last_model_error"] == "none"

        broken = tmp_path / "broken.pt"
        broken.write_bytes(b"this is not a checkpoint")
        r = params.set("model_path", str(broken))
        assert r.successful, r.reason  # exists and reads: only loading can tell, off the executor
        assert wait_until(lambda: params.get("model_path") == [str(ckpt)], 30.0), "model_path was not set back"

        def reported():
            v = probe.latest_diagnostics()
            return v is not None and v["last_model_error"] != "none"
        assert wait_until(reported, 5.0)
        error = probe.latest_diagnostics()["last_model_error"]
        assert f"could not load model {broken}" in error and f"keeping {ckpt}" in error
        assert wait_until(lambda: probe.log_lines("t_load.mafnet_stereo", f"could not load model {broken}",
                                                  Log.ERROR), 5.0)

        # several model parameters in one set (ros2 param load, set_parameters_atomically): they go back
        # together, and going back loads nothing (one at a time, each step saw the others' failed values,
        # queued loads, and the one that succeeded wiped last_model_error)
        from rcl_interfaces.srv import SetParametersAtomically

        running_est = node._pipeline.estimator
        both = [Parameter("model_path", value=str(broken)).to_parameter_msg(),
                Parameter("backend", value="onnxruntime").to_parameter_msg()]
        generation = node._load_generation
        assert params.call(SetParametersAtomically, "set_parameters_atomically", parameters=both).result.successful
        assert wait_until(lambda: params.get("model_path", "backend") == [str(ckpt), "torch"], 30.0)
        assert wait_until(lambda: node._requested == node._loaded, 5.0)
        assert node._load_generation == generation + 1, "setting the parameters back queued loads"
        assert node._pipeline.estimator is running_est
        assert f"could not load model {broken}" in probe.latest_diagnostics()["last_model_error"]
        probe.send(*frame(left, right, 800 * S))
        d = probe.wait_for(800 * S)
        assert d is not None
        np.testing.assert_array_equal(disp(d), expected(est, left, right, 0.0))

        # the running model's file may go away: other parameters still set, a failed load still goes
        # back to it (the model runs from memory), a good load clears the error
        ckpt.unlink()
        assert params.set("input_scale", 1.0).successful
        assert params.set("model_path", str(broken)).successful
        assert wait_until(lambda: params.get("model_path") == [str(ckpt)], 30.0), "model_path was not set back"
        assert params.set("model_path", str(random_checkpoint)).successful
        assert wait_until(lambda: node._loaded[0] == str(random_checkpoint), 30.0)
        assert wait_until(lambda: probe.latest_diagnostics()["last_model_error"] == "none", 5.0)


def test_model_that_loads_but_cannot_run_is_rejected(ros, random_checkpoint, est, tmp_path, monkeypatch):
    """A model that loads but fails on its first run (a precision or provider the device lacks), set
    before any frame gave the node its size: the test run on a small pair refuses it, model_path goes
    back, and the old model keeps answering (it used to be swapped in, and every frame then failed)."""
    import shutil

    runs_not = tmp_path / "runs_not.pt"
    shutil.copy(random_checkpoint, runs_not)
    real_load = StereoEstimator.load.__func__

    def load(cls, path=None, *args, **kwargs):
        loaded = real_load(cls, path, *args, **kwargs)
        if path == str(runs_not):
            def fail(*_a, **_k):
                raise RuntimeError("no kernel image is available for execution on the device")
            loaded.predict_with_confidence = fail
        return loaded
    monkeypatch.setattr(StereoEstimator, "load", classmethod(load))
    left, right = stereo_pair(seed=15)
    with running("/t_norun", random_checkpoint) as (node, probe):
        params = Params(probe, "/t_norun/mafnet_stereo")
        running_est = node._pipeline.estimator
        assert params.set("model_path", str(runs_not)).successful
        assert wait_until(lambda: params.get("model_path") == [str(random_checkpoint)], 30.0), "not set back"
        assert node._pipeline.estimator is running_est
        assert wait_until(lambda: (probe.latest_diagnostics() or {}).get("last_model_error", "none") != "none", 5.0)
        assert "no kernel image" in probe.latest_diagnostics()["last_model_error"]
        probe.send(*frame(left, right, 900 * S))
        d = probe.wait_for(900 * S)
        assert d is not None
        np.testing.assert_array_equal(disp(d), expected(est, left, right, 0.0))


def test_points_confidence_and_threshold_over_dds(ros, random_checkpoint, est):
    """points2 (organised xyz + rgb, NaN invalid, is_dense false, image-sized), confidence (32FC1
    in [0, 1], the estimator's), delta_d = 1/256, and confidence_threshold set live through the
    parameter service invalidating exactly the low-confidence pixels in disparity and depth."""
    from sensor_msgs.msg import PointField

    left, right = stereo_pair(seed=14)
    h, w = left.shape[:2]
    outputs = ("disparity", "depth/image", "points2", "confidence")
    with running("/t_points", random_checkpoint, outputs=outputs, publish_points=True,
                 publish_confidence=True) as (node, probe):
        probe.send(*frame(left, right, 900 * S))
        d, z, pc, c = (probe.wait_for(900 * S, name) for name in outputs)
        assert None not in (d, z, pc, c)
        assert d.delta_d == 1.0 / 256.0
        dd, depth = disp(d), np.array(image_to_numpy(z))
        ref_disp, ref_conf = est.predict_with_confidence(left, right)

        assert c.encoding == "32FC1" and (c.height, c.width) == (h, w) and c.header == d.header
        conf = np.array(image_to_numpy(c))
        assert conf.min() >= 0.0 and conf.max() <= 1.0
        np.testing.assert_array_equal(conf, ref_conf)

        assert (pc.height, pc.width, pc.is_dense, pc.point_step, pc.row_step) == (h, w, False, 16, 16 * w)
        assert pc.header == d.header and not pc.is_bigendian
        assert [(f.name, f.offset, f.datatype, f.count) for f in pc.fields] == [
            (n, 4 * i, PointField.FLOAT32, 1) for i, n in enumerate(("x", "y", "z", "rgb"))]
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")]
        pts = np.frombuffer(bytes(pc.data), dtype=fields).reshape(h, w)
        ok = np.isfinite(depth)
        assert ok.any() and (~ok).any()
        v, u = np.mgrid[0:h, 0:w]
        np.testing.assert_allclose(pts["z"][ok], depth[ok], rtol=1e-6)
        np.testing.assert_allclose(pts["x"][ok], ((u - w / 2) * depth / FX)[ok], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(pts["y"][ok], ((v - h / 2) * depth / FX)[ok], rtol=1e-5, atol=1e-6)
        for k in ("x", "y", "z"):
            assert np.isnan(pts[k][~ok]).all(), k
        rgb = left.astype(np.uint32)
        np.testing.assert_array_equal(pts["rgb"], (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2])

        # confidence_threshold live: between two confidence values of valid pixels
        vals = np.unique(ref_conf[np.isfinite(ref_disp)])
        assert vals.size >= 2
        thr = float(vals[vals.size // 2])
        params = Params(probe, "/t_points/mafnet_stereo")
        assert params.set("confidence_threshold", thr).successful
        probe.send(*frame(left, right, 901 * S))
        d2, z2 = probe.wait_for(901 * S), probe.wait_for(901 * S, "depth/image")
        assert d2 is not None and z2 is not None
        est.confidence_threshold = thr
        try:
            np.testing.assert_array_equal(disp(d2), expected(est, left, right, 0.0))
        finally:
            est.confidence_threshold = 0.0
        inv1, inv2 = dd == np.float32(d.min_disparity - 1), disp(d2) == np.float32(d2.min_disparity - 1)
        low = ref_conf < np.float32(thr)
        np.testing.assert_array_equal(inv2, inv1 | low)
        assert inv2.sum() > inv1.sum()
        depth2 = np.array(image_to_numpy(z2))
        assert np.isnan(depth2).sum() > np.isnan(depth).sum() and np.isnan(depth2[low]).all()
        np.testing.assert_array_equal(depth2[~inv2], depth[~inv2])


def test_reliable_input_qos_override(ros, random_checkpoint):
    """qos_reliability: reliable subscribes reliable: a reliable publisher is answered, a best-effort
    one is not (incompatible QoS, as DDS has it)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    left, right = stereo_pair(seed=15)
    with running("/t_rel", random_checkpoint, qos_reliability="reliable") as (node, probe):
        infos = probe.get_subscriptions_info_by_topic("/t_rel/left/image_rect")
        mine = [i for i in infos if i.node_name == "mafnet_stereo"]
        assert len(mine) == 1 and mine[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
        probe.send(*frame(left, right, 1000 * S))
        assert probe.wait_for(1000 * S) is not None
        be = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        pubs = [probe.create_publisher(t, n, be) for t, n in ((Image, "left/image_rect"), (Image, "right/image_rect"),
                                                             (CameraInfo, "left/camera_info"),
                                                             (CameraInfo, "right/camera_info"))]
        time.sleep(0.5)
        for pub, msg in zip(pubs, frame(left, right, 1001 * S)):
            pub.publish(msg)
        assert probe.wait_for(1001 * S, timeout=1.5) is None


def test_warmup_at_start_compiles(ros, random_checkpoint, est):
    """warmup_size runs the model at start (off the executor: the node answers meanwhile) and is
    reported in /diagnostics; with torch_compile that is where the compilation happens, and the
    first frame then gets the compiled network's disparity (the eager one's within 2e-3 px). A
    malformed size stops the start with the reason; torch_compile with cuda_graphs or onnxruntime
    is refused."""
    from diagnostic_msgs.msg import DiagnosticArray

    from mafnet_ros.ros.node import validate

    defaults = {name: default for name, (default, _) in PARAMETERS.items()}
    for other in ({"backend": "onnxruntime"}, {"cuda_graphs": True}):
        assert "torch_compile" in validate({**defaults, **other, "torch_compile": True}, changed=set(other))

    with pytest.raises(ValueError, match="warmup_size '640': give the camera's image size as HxW"):
        MafnetStereoNode(namespace="/t_warm_bad", parameter_overrides=[
            Parameter("model_path", value=str(random_checkpoint)), Parameter("warmup_size", value="640")])
    left, right = stereo_pair(seed=3)
    with running("/t_warm", random_checkpoint, warmup_size="64x128", torch_compile=True) as (node, probe):
        got = []
        probe.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
        # a cold Inductor cache compiles from scratch: minutes on 2 cores (9 s when warm)
        assert wait_until(lambda: node.warmup_s is not None, 300.0), "the warm-up did not finish"
        assert node.warmup_s > 0

        def warm_value():
            return (latest_diagnostics(got) or {}).get("warm-up")
        assert wait_until(lambda: (warm_value() or "").startswith("64x128 in "), 5.0), warm_value()
        assert node._pipeline.estimator.torch_compile
        probe.send(*frame(left, right, 900 * S))
        d = probe.wait_for(900 * S)
        assert d is not None and node.processed == 1
        a, b = disp(d), expected(est, left, right, 0.0)
        invalid = np.float32(est.disparity_range()[0] - 1)
        both = (a != invalid) & (b != invalid)
        # as test_inference's comparison: compiled kernels may move a pixel across the validity rule
        assert both.mean() > 0.1 and ((a == invalid) != (b == invalid)).mean() < 0.01
        np.testing.assert_allclose(a[both], b[both], atol=2e-3)
