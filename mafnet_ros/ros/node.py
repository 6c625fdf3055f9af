"""The ``mafnet_stereo`` node: a drop-in for stereo_image_proc's disparity node (DESIGN.md "The node").

Topics: subscribes ``left/image_rect``, ``right/image_rect`` (or their ``/compressed`` with
``image_transport: compressed``), ``left/camera_info``, ``right/camera_info`` (not remapped: beside
the remapped image, as image_transport pairs them) with sensor-data QoS (overridable by
``qos_reliability``/``qos_depth``), synchronised on all four as stereo_image_proc does (exact
time, or message_filters' ApproximateTime with ``approximate_sync``); publishes ``disparity``,
``depth/image`` + ``depth/camera_info``, ``points2``, ``confidence`` reliable keep-last 1, and
``/diagnostics`` at 1 Hz. Every input and output takes rclpy's ``qos_overrides.<topic>.*``
parameters (history, depth, reliability), as image_pipeline's Jazzy nodes.

Choices:
- Lazy subscription: a 4 Hz timer polls the outputs' subscriber counts (stereo_image_proc's
  connect callback); no listener, no input subscription.
- Inference runs in one worker thread on the newest synchronised frame: a drop-oldest slot of
  one; every frame replaced before it was processed counts as dropped, and /diagnostics adds
  what the synchroniser discarded unmatched ("frames dropped" is the sum, each part has its
  own key). Callbacks only hand off.
- Parameters are validated in the on-set callback and applied in the post-set callback (the
  Jazzy ``set_parameters_callback`` demo). ``model_path``/``device``/``backend``/``precision``/
  ``cuda_graphs``/``torch_compile`` changes (and
  ``num_threads`` with onnxruntime, whose session fixes its thread count when created) are
  checked synchronously: the file must exist and be a readable, non-empty file, the device
  usable, the backend known, the precision and CUDA graphs possible there; a bad value is
  rejected by the set with a reason. Then a new estimator is built in a loader thread off the
  executor, run once at the last frame's size (before any frame, on a small pair: ``CHECK_SIZE``),
  and swapped in only once built and run; the
  worker reads the estimator once per frame and configures that one, so a frame never mixes two.
- A checkpoint that exists but fails to load, or to run, keeps the old model: the parameters are set back
  to the values of the model still running (``ros2 param get`` tells the truth; set back on the
  executor, where no other set can come between, and not if a newer set came), the reason is
  logged as an error and published in /diagnostics as ``last_model_error`` (cleared by the next
  successful load). Why the set itself cannot wait for the load and fail: rclpy's
  ParameterService calls the on-set callback synchronously inside its ``set_parameters``
  service callback and returns that call's result as the reply; there is no way to answer the
  request later from the loader thread. That service callback runs on the executor thread
  (``rclpy.spin``'s single-threaded executor), in the node's default mutually exclusive
  callback group with the image subscriptions and timers. Deciding success by loading there
  would stop image intake, /diagnostics and every other parameter request for the whole load:
  0.2 s for a 15 MB checkpoint on the CPU and about 30 s for the first ONNX export and its check (measured on
  a busy 2-core machine), plus the CUDA context's start-up on a GPU. So the set answers what
  can be checked without loading, and a load failure is reported after it.
- Bad input never stops the node: each kind gets its own throttled log line saying what to fix,
  and /diagnostics counts the frames that failed (ERROR if none was published in the period,
  else WARN), the frames without depth (WARN), and a subscription that receives nothing (WARN).
  Its timers and the connect poll run on the steady clock: with ``use_sim_time`` and no /clock
  yet they would never fire.
  A frame whose stamp is older than the last processed one, or equal to it, is dropped (WARN, or
  ERROR when nothing was published in the period: a driver that never sets its stamps), unless it
  is older by more than ``TIME_JUMP_S`` (a bag restarted or the clock was reset), which restarts
  the order; the exact synchroniser then drops the incomplete sets from before the jump.
"""
from __future__ import annotations

import copy
import importlib.util
import math
import re
import sys
import threading
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ..cli import parse_size as parse_image_size
from ..metrics import latency_stats
from ..inference import (BACKENDS, INPUT_SCALE_RANGE, PRECISIONS, StereoEstimator, default_weights_path,
                         inductor_compiler_problem, input_scale_problem, resolve_device)
from .launch_params import NODE_NAME
from .pipeline import DEPTH_ENCODINGS, DEPTH_PROBLEMS, OUTPUT_QOS, InputError, PipelineSettings, StereoPipeline
from .sync import ApproximateTimeSynchronizer, ExactTimeSynchronizer, header_stamp_ns

SWITCHED_BY = {"depth": "publish_depth", "depth_info": "publish_depth", "points": "publish_points",
               "confidence": "publish_confidence"}
"""Outputs that a parameter switches off (``disparity`` is always on): their subscribers count only
while it is true."""
THROTTLE_S = 5.0
MAX_SYNC_TOLERANCE_S = 3600.0  # finite, so rclpy's range check refuses inf: the synchroniser keeps int nanoseconds
CONNECT_PERIOD_S = 0.25
TIME_JUMP_S = 1.0
CHECK_SIZE = (64, 128)  # a new model's test run before the swap when no frame has given the size yet
NO_INPUT_S = 5.0  # subscribed this long without any input: /diagnostics WARNs (discovery takes ~1 s)
INF = float("inf")


def _desc(description, *, read_only=False, int_range=None, float_range=None, constraints=""):
    d = ParameterDescriptor(description=description, read_only=read_only, additional_constraints=constraints)
    if int_range:
        d.integer_range = [IntegerRange(from_value=int_range[0], to_value=int_range[1], step=1)]
    if float_range:
        d.floating_point_range = [FloatingPointRange(from_value=float_range[0], to_value=float_range[1], step=0.0)]
    return d


# DESIGN.md's parameter table: name -> (default, descriptor). config/mafnet_stereo.yaml mirrors it.
PARAMETERS = {
    "model_path": ("", _desc("MAFNet checkpoint; empty = the shipped weights. Live: loads off the executor, "
                             "swaps when loaded, keeps the old model on failure", constraints="path to a checkpoint")),
    "device": ("auto", _desc("inference device. Live", constraints="auto, cpu, cuda, cuda:N")),
    "backend": ("torch", _desc("inference backend. Live", constraints="torch, onnxruntime")),
    "precision": ("fp32", _desc("network precision with the torch backend: fp32; bf16; fp16 (CUDA only). Live",
                                constraints="fp32, bf16, fp16")),
    "cuda_graphs": (False, _desc("replay the network as a CUDA graph per input size (CUDA, torch backend). Live")),
    "torch_compile": (False, _desc("run the network through torch.compile (Inductor, frozen weights; torch backend, "
                                   "not with cuda_graphs). Compiles per input size on first use (tens of "
                                   "seconds): set warmup_size. Live")),
    "num_threads": (0, _desc("CPU threads for inference; 0 = library default. Live (with onnxruntime or "
                             "torch_compile: a new session / compilation, built off the executor and swapped in)", int_range=(0, 256))),
    "input_scale": (1.0, _desc("run the network on the pair downscaled by this factor, disparity scaled back "
                               "(speed vs accuracy). Live", float_range=INPUT_SCALE_RANGE, constraints="[0.1, 1.0]")),
    "confidence_threshold": (0.0, _desc("pixels with confidence below this are invalid; 0 = off. Live",
                                        float_range=(0.0, 1.0))),
    "min_depth": (0.0, _desc("metres; nearer pixels are invalid; 0 = off. Live", float_range=(0.0, INF))),
    "max_depth": (0.0, _desc("metres; farther pixels are invalid; 0 = off. Live", float_range=(0.0, INF))),
    "publish_depth": (True, _desc("publish depth/image and depth/camera_info. Live")),
    "publish_points": (False, _desc("publish points2 (organised xyz + rgb). Live")),
    "publish_confidence": (False, _desc("publish confidence (32FC1 in [0, 1]). Live")),
    "depth_encoding": ("32FC1", _desc("32FC1 metres (NaN invalid) or 16UC1 millimetres (0 invalid). Live",
                                      constraints="32FC1, 16UC1")),
    "approximate_sync": (False, _desc("synchronise inputs with message_filters' ApproximateTime policy instead "
                                      "of exact stamps. Live")),
    "approximate_sync_tolerance_seconds": (0.0, _desc("largest stamp spread of an approximate set; 0 = unbounded. "
                                                      "Live", float_range=(0.0, MAX_SYNC_TOLERANCE_S))),
    "queue_size": (5, _desc("synchroniser queue size", read_only=True, int_range=(1, 100))),
    "image_transport": ("raw", _desc("raw: Image topics; compressed: <topic>/compressed CompressedImage topics",
                                     read_only=True, constraints="raw, compressed")),
    "qos_reliability": ("best_effort", _desc("input QoS reliability (best_effort also hears reliable publishers)",
                                             read_only=True, constraints="best_effort, reliable")),
    "qos_depth": (5, _desc("input QoS history depth", read_only=True, int_range=(1, 100))),
    "warmup_size": ("", _desc("HxW of the camera images (e.g. 480x640): at start the model runs twice on a "
                              "blank pair of that size off the executor, so that CUDA/cuDNN set-up, algorithm "
                              "choice, CUDA graph capture and torch_compile's compilation are not paid by the "
                              "first frame; empty = off",
                              read_only=True, constraints="empty or HxW")),
}
MODEL_PARAMETERS = ("model_path", "device", "backend", "precision", "cuda_graphs", "torch_compile")
SYNC_PARAMETERS = ("approximate_sync", "approximate_sync_tolerance_seconds")
OUTPUT_PARAMETERS = ("publish_depth", "publish_points", "publish_confidence", "depth_encoding", "min_depth",
                     "max_depth")
DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
def parse_size(text: str) -> tuple[int, int] | None:
    """(height, width) from "HxW" (warmup_size), None for ""; ValueError otherwise."""
    if not text.strip():
        return None
    try:
        return parse_image_size(text, "warmup_size")
    except ValueError:
        raise ValueError(f"warmup_size {text!r}: give the camera's image size as HxW, e.g. 480x640 "
                         f"(or empty)") from None


def model_key(values: dict) -> tuple:
    """What the running estimator is built from: model_path, device, backend and, with
    onnxruntime or torch_compile, num_threads (an InferenceSession's thread count is fixed when it
    is created, so a new count needs a new session; Dynamo guards compiled code on the thread count,
    so a new count recompiles: tens of seconds, done off the executor and warmed up before the swap,
    not on the next frame; eager torch's applies live and is None here)."""
    threads = values["num_threads"] if values["backend"] == "onnxruntime" or values["torch_compile"] else None
    return (*(values[k] for k in MODEL_PARAMETERS), threads)


def checkpoint_problem(path: str) -> str | None:
    """Why ``path`` (model_path) cannot be loaded, as far as that shows without loading it: it
    must be an existing, readable, non-empty file; "" needs the shipped weights installed."""
    if not path:
        if default_weights_path().is_file():
            return None
        return (f"model_path is empty but no default weights are installed ({default_weights_path()}): "
                f"set model_path to a checkpoint")
    p = Path(path)
    try:  # pathlib's exists() raises for a directory it may not search or a name too long
        if not p.exists():
            return f"model_path {path!r}: no such file"
        if not p.is_file():
            return f"model_path {path!r} is not a file: give the checkpoint file itself"
        with p.open("rb") as f:
            empty = not f.read(1)
    except OSError as e:
        return f"model_path {path!r} cannot be accessed ({e.strerror or e}): check its permissions"
    except ValueError as e:  # an embedded NUL
        return f"model_path {path!r} is not a usable path ({e})"
    return f"model_path {path!r} is an empty file, not a checkpoint" if empty else None


def validate(values: dict, changed=None) -> str | None:
    """Why this full set of parameter values is unacceptable, or None (used on launch and on set).

    ``changed``: the names being set (None: all, at launch); the checkpoint file is checked only
    when model_path is among them, so a loaded model whose file went away blocks no other set.
    """
    if changed is None or "model_path" in changed:
        if why := checkpoint_problem(values["model_path"]):
            return why
    if not DEVICE_RE.match(values["device"]):
        return f"device {values['device']!r}: use auto, cpu, cuda or cuda:N"
    try:
        device = resolve_device(values["device"])
    except (ValueError, RuntimeError) as e:
        return str(e)
    if values["backend"] not in BACKENDS:
        return f"backend {values['backend']!r}: use one of {', '.join(BACKENDS)}"
    if values["backend"] == "onnxruntime" and importlib.util.find_spec("onnxruntime") is None:
        return "backend onnxruntime: onnxruntime is not installed (pip install onnxruntime, or onnxruntime-gpu)"
    if values["precision"] not in PRECISIONS:
        return f"precision {values['precision']!r}: use one of {', '.join(PRECISIONS)}"
    if values["precision"] == "fp16" and device.type != "cuda":
        return f"precision fp16 needs a CUDA device (device {values['device']!r} is {device}): use fp32 or bf16"
    if values["precision"] != "fp32" and values["backend"] != "torch":
        return f"precision {values['precision']} is available with backend torch only"
    if values["torch_compile"] and (values["backend"] != "torch" or values["cuda_graphs"]):
        return "torch_compile needs backend torch and excludes cuda_graphs (choose one)"
    if values["torch_compile"] and (why := inductor_compiler_problem(device)):
        return why
    if values["cuda_graphs"] and (device.type != "cuda" or values["backend"] != "torch"):
        return f"cuda_graphs needs a CUDA device and backend torch (device is {device}, backend {values['backend']})"
    if why := input_scale_problem(values["input_scale"]):
        return f"input_scale {why}"
    if values["depth_encoding"] not in DEPTH_ENCODINGS:
        return f"depth_encoding {values['depth_encoding']!r}: use one of {', '.join(DEPTH_ENCODINGS)}"
    lo, hi = values["min_depth"], values["max_depth"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"min_depth {lo} and max_depth {hi} must be finite metres (0 = off)"
    if hi > 0 and lo > hi:
        return f"min_depth {lo} is larger than max_depth {hi}"
    if values["image_transport"] not in ("raw", "compressed"):
        return f"image_transport {values['image_transport']!r}: use raw or compressed"
    if values["qos_reliability"] not in ("best_effort", "reliable"):
        return f"qos_reliability {values['qos_reliability']!r}: use best_effort or reliable"
    try:
        parse_size(values["warmup_size"])
    except ValueError as e:
        return str(e)
    return None


def empty_period() -> dict:
    """What /diagnostics counts between two of its messages: messages per input, synchronised
    pairs, published frames, latencies, saturated pixels, failed frames (and the last reason),
    frames whose depth was skipped (and why), frames dropped for a stamp at or before the last
    processed one (and the last such stamp's story), and a suspect calibration's reason."""
    return {"inputs": [0, 0, 0, 0], "pairs": 0, "outputs": 0, "latency": [], "saturated": None,
            "failed": 0, "failure": "", "no_depth": 0, "no_depth_why": "", "late": 0, "late_why": "",
            "suspect_calibration": ""}


class MafnetStereoNode(Node):
    """See the module docstring. ``synchronised`` counts the frames the synchroniser completed;
    ``processed`` frames published; ``dropped`` frames the worker never published (replaced in
    the slot by a newer one, or out of order); ``sync_dropped`` what the synchroniser discarded
    unmatched (tests read them). Once idle, with good input, synchronised = processed + dropped."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc) in PARAMETERS.items():
            self.declare_parameter(name, default, desc)
        values = self._values()
        if why := validate(values):
            raise ValueError(f"invalid parameters: {why}")
        self._throttled = {}
        self._lock = threading.Lock()       # frame slot, counters, synchroniser swap
        self._wake = threading.Condition(self._lock)
        self._slot = None
        self._running = True
        self.synchronised = 0
        self.dropped = 0
        self.processed = 0
        self.failed = 0  # synchronised frames that produced no output (bad input, or an internal error)
        self._subscribed_t = self._last_input_t = 0.0  # time.monotonic() of subscribing, of the last input
        self._last_stamp = None
        # (height, width) of the last processed frame, at start warmup_size: a new model warms up at it
        self._last_size = parse_size(values["warmup_size"])
        self.warmup_s = None  # seconds the start-up warm-up took, once done
        self._warmup_status = "off" if self._last_size is None else "running"
        self._period = empty_period()
        self._loaded = self._requested = model_key(values)  # running / last asked for
        self._last_model_error = ""
        self._load_generation = 0
        self._load_lock = threading.Lock()     # one model load at a time
        self._request_lock = threading.Lock()  # _requested, _load_generation, _pending_revert
        self._pending_revert = None  # the generation whose load failed, until the executor sets it back
        self._reverting = False
        est = StereoEstimator.load(values["model_path"] or None, values["device"], values["backend"],
                                   values["num_threads"], precision=values["precision"],
                                   cuda_graphs=values["cuda_graphs"], torch_compile=values["torch_compile"])
        self._pipeline = StereoPipeline(est, self._pipeline_settings(values))
        self._estimator_settings = self._est_settings(values)
        self._threads_applied = values["num_threads"]
        self._cpu_threads = None  # what the inference worker computes with, once it has run
        self._sync = self._make_sync(values)
        self._sync_dropped_before = 0  # drops of synchronisers replaced by a live sync change

        self._switched_off_subscribed: list[str] = []  # "topic (flag false)" of outputs heard but off
        # qos_overrides.<topic>.publisher.{history,depth,reliability} parameters apply, as in
        # image_pipeline's Jazzy nodes (read-only, given at launch); OUTPUT_QOS is their default
        self._pubs = {
            key: self.create_publisher(msg_type, topic, copy.copy(OUTPUT_QOS),  # overrides write into the copy
                                       qos_overriding_options=QoSOverridingOptions.with_default_policies())
            for key, msg_type, topic in (("disparity", DisparityImage, "disparity"), ("depth", Image, "depth/image"),
                                         ("depth_info", CameraInfo, "depth/camera_info"),
                                         ("points", PointCloud2, "points2"), ("confidence", Image, "confidence"))
        }
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._subs = []
        self._revert_guard = self.create_guard_condition(self._revert_failed_load)
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._after_set)
        self._worker = threading.Thread(target=self._work, name="mafnet_inference", daemon=True)
        self._worker.start()
        if self._last_size is not None:
            threading.Thread(target=self._warmup, args=(est, self._last_size, values["input_scale"]),
                             name="mafnet_warmup", daemon=True).start()
        # wall-clock timers: with use_sim_time and no /clock yet (or a paused bag) a ROS-time timer never
        # fires, and the node would neither subscribe nor say why in /diagnostics
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._connect_timer = self.create_timer(CONNECT_PERIOD_S, self._connect, clock=steady)
        self._diag_timer = self.create_timer(1.0, self._diagnostics, clock=steady)
        self._diag_t = time.monotonic()
        self.get_logger().info(
            f"ready: model {est.metadata.get('path', '?')} on {est.device} ({values['backend']}); "
            f"waiting for a subscriber to an output before subscribing to the cameras")

    # --- parameters -----------------------------------------------------------------------------
    def _values(self) -> dict:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    @staticmethod
    def _pipeline_settings(v: dict) -> PipelineSettings:
        return PipelineSettings(**{k: v[k] for k in OUTPUT_PARAMETERS})

    @staticmethod
    def _est_settings(v: dict) -> dict:
        return {k: v[k] for k in ("input_scale", "confidence_threshold", "num_threads")}

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        try:
            values = self._values()
            for p in params:
                if p.name in values:
                    values[p.name] = p.value
            # setting back the running model's values after a failed load: its file was checked
            # when it loaded, and may since have gone away (the model runs from memory)
            changed = {p.name for p in params} - ({"model_path"} if self._reverting else set())
            why = validate(values, changed)
        except Exception as e:  # noqa: BLE001 - a check that raises must not stop the executor
            why = f"could not check the new values: {type(e).__name__}: {e}"
        return SetParametersResult(successful=why is None, reason=why or "")

    def _after_set(self, params: list[Parameter]) -> None:
        names = {p.name for p in params}
        v = self._values()
        for p in params:  # post-set sees the new values; get_parameter may lag inside set_parameters
            v[p.name] = p.value
        if names & set(OUTPUT_PARAMETERS):
            self._pipeline.settings = self._pipeline_settings(v)
        self._estimator_settings = self._est_settings(v)
        if names & set(SYNC_PARAMETERS):
            with self._lock:
                self._sync_dropped_before += self._sync.dropped
                self._sync = self._make_sync(v)
        wanted = model_key(v)
        with self._request_lock:
            if wanted == self._requested:
                return
            self._requested = wanted
            self._load_generation += 1
            generation = self._load_generation
        threading.Thread(target=self._load, args=(wanted, generation, v["num_threads"]),
                         name="mafnet_model_loader", daemon=True).start()

    def _load(self, wanted: tuple, generation: int, num_threads: int) -> None:
        """Build an estimator off the executor; swap only on success and if no newer request came.

        On failure the parameters go back to the running model's values, the reason is logged
        and kept for /diagnostics (``last_model_error``); see the module docstring for why the
        set itself cannot wait for this.
        """
        path, device, backend, precision, cuda_graphs, torch_compile, _ = wanted
        with self._load_lock:
            if generation != self._load_generation:
                return
            t0 = time.monotonic()
            try:
                est = StereoEstimator.load(path or None, device, backend, num_threads, precision=precision,
                                           cuda_graphs=cuda_graphs, torch_compile=torch_compile)
                # one run before the swap: at the frames' size, so the first frame on the new model is
                # not the slow one; before any frame on a small pair, so a model that loads but cannot
                # run (a precision or provider the device lacks, out of memory) is refused here
                est.input_scale = self._estimator_settings["input_scale"]  # the network's size is the scaled one
                est.warmup(*(self._last_size or CHECK_SIZE), runs=1)
            except Exception as e:  # noqa: BLE001 - any load failure keeps the old model
                old_path, old_device, old_backend, *_ = self._loaded
                why = (f"could not load model {path or '(shipped weights)'} on {device} with {backend} "
                       f"(num_threads {num_threads}): {type(e).__name__}: {e}; "
                       f"keeping {old_path or '(shipped weights)'} on {old_device} with {old_backend}")
                self._last_model_error = why
                self.get_logger().error(why + "; the parameters are set back to it")
                with self._request_lock:
                    self._pending_revert = generation
                self._revert_guard.trigger()  # the executor sets them back (_revert_failed_load)
                return
            if generation != self._load_generation:
                return
            self._pipeline.estimator = est
            self._loaded = wanted
            self._last_model_error = ""
        self.get_logger().info(
            f"model swapped in: {path or '(shipped weights)'} on {est.device} ({backend}, {precision}, "
            f"cuda_graphs {cuda_graphs}, torch_compile {torch_compile}, num_threads {num_threads}), "
            f"loaded in {time.monotonic() - t0:.2f} s")

    def _revert_failed_load(self) -> None:
        """On the executor, after a load failed: set the model parameters back to the running
        model's values, unless a newer set came meanwhile (its own load decides then). Here, not
        in the loader thread: the executor serves ``ros2 param set`` too, so no set can land
        between this check and the revert, and rclpy's parameter store is not shared across threads."""
        with self._request_lock:
            generation, self._pending_revert = self._pending_revert, None
            if generation is None or generation != self._load_generation:
                return
            self._requested = self._loaded
        old = [Parameter(k, value=val) for k, val in zip(MODEL_PARAMETERS, self._loaded)]
        if self._loaded[-1] is not None:
            old.append(Parameter("num_threads", value=self._loaded[-1]))
        # all at once: one by one, each set would see the others' failed values and queue loads
        self._reverting = True
        try:
            result = self.set_parameters_atomically(old)
        finally:
            self._reverting = False
        if not result.successful:
            with self._request_lock:  # the parameters keep the failed values: so does _requested, so that
                self._requested = model_key(self._values())  # an unrelated set does not load them again
            self.get_logger().error(f"could not set the model parameters back to the running model's values "
                                    f"({result.reason}): `ros2 param get` shows the failed values")

    def _warmup(self, est, size: tuple[int, int], input_scale: float) -> None:
        """Start-up warm-up (warmup_size) off the executor; a frame arriving meanwhile waits for
        the estimator's lock, as it would for the first-frame set-up anyway."""
        try:
            est.input_scale = input_scale
            self.warmup_s = est.warmup(*size, runs=2)
            self._warmup_status = f"{size[0]}x{size[1]} in {self.warmup_s:.2f} s"
            self.get_logger().info(f"warmed up at {size[0]}x{size[1]} (input_scale {input_scale}) "
                                   f"in {self.warmup_s:.2f} s")
        except Exception as e:  # noqa: BLE001 - a failed warm-up leaves the node as it would be without one
            self._warmup_status = f"failed: {type(e).__name__}: {e}"
            self._warn("warmup", f"warm-up at {size[0]}x{size[1]} {self._warmup_status}")

    # --- inputs ---------------------------------------------------------------------------------
    def _make_sync(self, v: dict):
        n, q = 4, v["queue_size"]
        if v["approximate_sync"]:
            return ApproximateTimeSynchronizer(n, q, self._on_frame, max_interval=v["approximate_sync_tolerance_seconds"])
        return ExactTimeSynchronizer(n, q, self._on_frame, time_jump_ns=int(TIME_JUMP_S * 1e9))

    def _connect(self) -> None:
        """Subscribe to the cameras while an output that is switched on has a subscriber (a
        subscriber on points2 with publish_points false, RViz left open, runs nothing)."""
        settings = self._pipeline.settings
        counts = {key: pub.get_subscription_count() for key, pub in self._pubs.items()}
        off = {key for key, flag in SWITCHED_BY.items() if not getattr(settings, flag)}
        listening = any(n > 0 for key, n in counts.items() if key not in off)
        self._switched_off_subscribed = [f"{self._pubs[key].topic_name} ({SWITCHED_BY[key]} false)"
                                         for key in sorted(off) if counts[key] > 0]
        if listening and not self._subs:
            v = self._values()
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=v["qos_depth"],
                reliability=ReliabilityPolicy.BEST_EFFORT if v["qos_reliability"] == "best_effort"
                else ReliabilityPolicy.RELIABLE)
            if v["image_transport"] == "compressed":
                # as image_transport names a transport's topic: the base name resolved (remapped) first,
                # then the suffix, so `-r left/image_rect:=/cam/left` reaches /cam/left/compressed too
                images = [(CompressedImage, self.resolve_topic_name(f"{side}/image_rect") + "/compressed")
                          for side in ("left", "right")]
            else:
                images = [(Image, "left/image_rect"), (Image, "right/image_rect")]
            topics = images + [(CameraInfo, self._camera_info_topic(side)) for side in ("left", "right")]
            # qos_overrides.<topic>.subscription.* parameters apply over qos_reliability/qos_depth
            self._subs = [self.create_subscription(t, name, lambda m, i=i: self._on_input(i, m), copy.copy(qos),
                                                   qos_overriding_options=QoSOverridingOptions.with_default_policies())
                          for i, (t, name) in enumerate(topics)]
            self._subscribed_t = time.monotonic()
            self.get_logger().info("an output has a subscriber: subscribing to " +
                                   ", ".join(s.topic_name for s in self._subs))
        elif not listening and self._subs:
            for s in self._subs:
                self.destroy_subscription(s)
            self._subs = []
            self.get_logger().info("no output subscriber left: unsubscribed from the cameras")

    def _sync_description(self) -> str:
        v = self._values()
        if not v["approximate_sync"]:
            return f"exact time, queue {v['queue_size']}"
        tol = v["approximate_sync_tolerance_seconds"]
        return f"approximate time, queue {v['queue_size']}, " + (f"tolerance {tol:g} s" if tol > 0 else "no tolerance bound")

    def _camera_info_topic(self, side: str) -> str:
        """``<side>/camera_info``, or where it was remapped to; not remapped, the camera_info beside the
        (remapped) image, as image_transport's getCameraInfoTopic pairs them: with only
        ``-r left/image_rect:=/zed/left/image_rect`` given, /zed/left/camera_info."""
        name = f"{side}/camera_info"
        remapped = self.resolve_topic_name(name)
        if remapped != self.resolve_topic_name(name, only_expand=True):
            return remapped
        beside = {s: self.resolve_topic_name(f"{s}/image_rect").rsplit("/", 1)[0] + "/camera_info"
                  for s in ("left", "right")}
        if beside["left"] == beside["right"]:  # images remapped into one folder: one camera_info for both
            self._warn("camera_info_topic", (
                f"left and right images are remapped into one namespace, so their camera_infos cannot be "
                f"found beside them ({beside['left']}): subscribing to {remapped}; remap left/camera_info "
                f"and right/camera_info explicitly"))
            return remapped
        return beside[side]

    @property
    def sync_dropped(self) -> int:
        """Inputs the synchronisers discarded without a match: stamps (exact time: a stamp whose set
        never completed) or messages (approximate time), as message_filters' policies drop them."""
        with self._lock:
            return self._sync_dropped_before + self._sync.dropped

    @property
    def subscribed(self) -> bool:
        return bool(self._subs)

    def _on_input(self, i: int, msg) -> None:
        with self._lock:
            self._period["inputs"][i] += 1
            self._last_input_t = time.monotonic()
            sync = self._sync
        sync.add(i, msg)

    def _on_frame(self, left, right, left_info, right_info) -> None:
        with self._wake:
            self._period["pairs"] += 1
            self.synchronised += 1
            if self._slot is not None:
                self.dropped += 1
            self._slot = (left, right, left_info, right_info)
            self._wake.notify()

    # --- inference worker -----------------------------------------------------------------------
    def _apply_estimator_settings(self, est) -> None:
        s = self._estimator_settings
        est.input_scale = s["input_scale"]
        est.confidence_threshold = s["confidence_threshold"]
        # a torch_compile estimator runs at the count it was compiled for (Dynamo guards its code on
        # it): a new count is the next estimator's, built off the executor, not a recompile here
        wanted = est.num_threads if getattr(est, "torch_compile", False) else s["num_threads"]
        if wanted != self._threads_applied:
            est.set_num_threads(wanted)
            self._threads_applied = wanted
        self._cpu_threads = est.cpu_threads()  # in the worker: torch's count is per thread

    def _work(self) -> None:
        while True:
            with self._wake:
                while self._slot is None and self._running:
                    self._wake.wait(0.5)
                if not self._running:
                    return
                frame, self._slot = self._slot, None
            try:
                self._process(*frame)
            except Exception as e:  # noqa: BLE001 - bad input must never stop the worker
                self._failed("internal", f"frame failed: {type(e).__name__}: {e}")

    def _process(self, left, right, left_info, right_info) -> None:
        stamp = header_stamp_ns(left)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            back = (self._last_stamp - stamp) / 1e9
            if back <= TIME_JUMP_S:
                why = (f"frame stamped {back:.3f} s before the last processed one arrived late: dropped "
                       if back > 0 else "frame with the last processed one's stamp (a repeated or unset "
                       "header.stamp?): dropped ")
                why += "(check the driver's timestamps, or use approximate_sync)"
                self._warn("out_of_order", why)
                with self._lock:
                    self.dropped += 1
                    self._period["late"] += 1
                    self._period["late_why"] = why
                return
            self._warn("time_jump", f"input stamps jumped back {back:.1f} s (bag restarted or clock reset): "
                                    f"restarting from this frame")
        est = self._pipeline.estimator  # read once: a swap in the loader thread takes effect next frame
        self._apply_estimator_settings(est)
        try:
            result = self._pipeline.process(left, right, left_info, right_info, estimator=est)
        except InputError as e:
            self._failed(e.key, f"frame dropped: {e}")
            return
        self._last_stamp = stamp
        self._last_size = (result.disparity.image.height, result.disparity.image.width)
        for key, why in result.problems:
            self._warn(key, why)
        wants_depth = self._pipeline.settings.publish_depth or self._pipeline.settings.publish_points
        no_depth = [why for key, why in result.problems if key in DEPTH_PROBLEMS] if wants_depth else []
        suspect = [why for key, why in result.problems if key == "rectification"]
        self._pubs["disparity"].publish(result.disparity)
        for key in ("depth", "depth_info", "points", "confidence"):
            msg = getattr(result, key)
            if msg is not None:
                self._pubs[key].publish(msg)
        with self._lock:
            self.processed += 1
            self._period["outputs"] += 1
            self._period["latency"].append(result.inference_s)
            if result.saturated_pixels is not None:
                self._period["saturated"] = (self._period["saturated"] or 0) + result.saturated_pixels
            if no_depth:
                self._period["no_depth"] += 1
                self._period["no_depth_why"] = no_depth[0]
            if suspect:
                self._period["suspect_calibration"] = suspect[-1]

    def _failed(self, key: str, message: str) -> None:
        """A frame that produced no output: logged (throttled per kind) and counted for /diagnostics."""
        self._warn(key, message)
        with self._lock:
            self.failed += 1
            self._period["failed"] += 1
            self._period["failure"] = message

    def _warn(self, key: str, message: str) -> None:
        """A per-kind throttled warning (rclpy throttles per logger object and call site)."""
        logger = self._throttled.get(key)
        if logger is None:
            logger = self._throttled[key] = rclpy.logging.get_logger(self.get_logger().name)
        logger.warning(message, throttle_duration_sec=THROTTLE_S)

    # --- diagnostics ----------------------------------------------------------------------------
    def _diagnostics(self) -> None:
        now = time.monotonic()
        dt, self._diag_t = max(now - self._diag_t, 1e-3), now
        with self._lock:
            p = self._period
            self._period = empty_period()
            dropped = self.dropped
        sync_dropped = self.sync_dropped
        est = self._pipeline.estimator
        latency = latency_stats(p["latency"]).get("mean_ms", float("nan"))
        level = DiagnosticStatus.OK
        if p["outputs"]:
            message = "running"
        elif p["pairs"]:  # frames synchronised, but the one in inference did not finish in this period
            message = f"busy: no frame finished in the last {dt:.1f} s (inference slower than that)"
        else:
            message = "idle"
        if p["suspect_calibration"]:  # depth is computed, but from a calibration that looks wrong
            level, message = DiagnosticStatus.WARN, f"suspect calibration: {p['suspect_calibration']}"
        if p["no_depth"]:
            level, message = DiagnosticStatus.WARN, f"depth skipped on {p['no_depth']} frames: {p['no_depth_why']}"
        if p["late"]:  # a driver that repeats or never sets its stamps: frames arrive, (almost) none published
            level = DiagnosticStatus.ERROR if not p["outputs"] else DiagnosticStatus.WARN
            message = (f"{p['late']} frames dropped for their stamps" + (", none published" if not p["outputs"] else "")
                       + f": {p['late_why']}")
        if p["failed"]:
            level = DiagnosticStatus.ERROR if not p["outputs"] else DiagnosticStatus.WARN
            message = (f"{p['failed']} frames failed" + (", none published" if not p["outputs"] else "")
                       + f": {p['failure']}")
        quiet_s = now - max(self._subscribed_t, self._last_input_t)
        if self._subs and not any(p["inputs"]) and quiet_s > NO_INPUT_S:
            level, message = DiagnosticStatus.WARN, (
                f"subscribed, but no input for {quiet_s:.0f} s: check the camera topics (and remappings): "
                + ", ".join(s.topic_name for s in self._subs))
        elif self._subs and any(p["inputs"][:2]) and p["pairs"] == 0:
            names = ["left image", "right image", "left camera_info", "right camera_info"]
            counts = ", ".join(f"{n} {c}" for n, c in zip(names, p["inputs"]))
            message = "inputs arrive but no synchronised frame"
            level = DiagnosticStatus.WARN
            self._warn("unsynchronised", (
                f"received in the last {dt:.1f} s: {counts}, but no synchronised frame: every topic needs a message "
                f"with the same stamp (a missing camera_info stops the node); publish all four, or set "
                f"approximate_sync true"))
        if not self._subs and self._switched_off_subscribed:
            level, message = DiagnosticStatus.WARN, (
                "not running: the only subscribers are on outputs switched off: "
                + ", ".join(self._switched_off_subscribed))
        values = {
            "input rate (Hz)": p["pairs"] / dt, "output rate (Hz)": p["outputs"] / dt,
            "inference latency (ms)": latency, "frames dropped": dropped + sync_dropped,
            "frames dropped (newer frame or out of order)": dropped,
            "frames dropped (unsynchronised)": sync_dropped, "frames processed": self.processed,
            "frames failed": self.failed, "last failure": p["failure"] or "none",
            "saturated pixels": "n/a (the estimator does not report it)" if p["saturated"] is None else p["saturated"],
            "device": str(est.device), "backend": est.backend,
            "cpu threads": ("n/a (no frame yet)" if self._cpu_threads is None
                            else "default (0)" if self._cpu_threads == 0 else self._cpu_threads),
            "model": str(est.metadata.get("path", "")), "last_model_error": self._last_model_error or "none",
            "subscribed": bool(self._subs), "synchronisation": self._sync_description(),
            "subscribers on switched-off outputs": ", ".join(self._switched_off_subscribed) or "none",
            "warm-up": self._warmup_status,
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: stereo", message=message,
                                  hardware_id=str(est.device),
                                  values=[KeyValue(key=k, value=f"{v:.2f}" if isinstance(v, float) else str(v))
                                          for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def destroy_node(self):
        with self._wake:
            self._running = False
            self._wake.notify_all()
        self._worker.join(timeout=5.0)
        return super().destroy_node()


def main(args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = MafnetStereoNode()
        except (ValueError, OSError, RuntimeError, ImportError, ParameterException) as e:
            # bad or out-of-range parameters, missing/bad checkpoint, a backend's library missing
            rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {type(e).__name__}: {e}")
            return 1
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":  # the program is mafnet_ros.ros.entry (malloc settings first); this is the same, slower
    from ..memory import reexec_with_retained_memory

    reexec_with_retained_memory()
    sys.exit(main())
