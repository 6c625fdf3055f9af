"""What ``launch/mafnet_stereo.launch.py`` computes, as plain functions (no rclpy, no launch).

The launch file needs ``launch_ros``, which this project's test machines lack; keeping its logic
here lets the tests run exactly what it runs: :func:`node_parameters` reads the params file and
applies the launch arguments, :func:`camera_remappings` points the node's camera topics at the
camera's namespaces. Light on purpose (yaml only): the launch process imports it.
"""
from __future__ import annotations

from pathlib import Path

import yaml

NODE_NAME = "mafnet_stereo"
CAMERA_TOPICS = ("image_rect", "image_rect/compressed", "camera_info")


def node_parameters(params_file: str | Path, overrides: dict | None = None) -> dict:
    """The node's parameters from a ROS 2 params file, then ``overrides`` (empty values skipped).

    Why not pass the file to the node: rcl matches a ``mafnet_stereo:`` key only against a node in
    the root namespace, and the launch file runs the node in the camera's. So every entry meant for
    this node is taken, in file order (a later entry wins, as rcl applies them): the wildcards
    ``/**`` and ``**``, and any key whose last name is ``mafnet_stereo`` (``mafnet_stereo``,
    ``/cam/mafnet_stereo``, ``/**/mafnet_stereo``). Raises ValueError naming the file when it is
    not a mapping of ``ros__parameters`` entries.
    """
    try:
        entries = yaml.safe_load(Path(params_file).read_text()) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"params file {params_file}: not YAML ({e})") from e
    if not isinstance(entries, dict):
        raise ValueError(f"params file {params_file}: expected a mapping of node names, got {type(entries).__name__}")
    params = {}
    for key, entry in entries.items():
        if str(key) in ("/**", "**") or str(key).rstrip("/").split("/")[-1] == NODE_NAME:
            values = (entry or {}).get("ros__parameters", {}) if isinstance(entry, dict) else None
            if not isinstance(values, dict):
                raise ValueError(f"params file {params_file}: entry {key!r} has no ros__parameters mapping")
            params.update(values)
    params.update({k: v for k, v in (overrides or {}).items() if v not in ("", None)})
    return params


def camera_remappings(left_namespace: str = "left", right_namespace: str = "right") -> list[tuple[str, str]]:
    """Remappings of the node's ``left/...`` and ``right/...`` inputs to the camera's namespaces."""
    return [(f"{side}/{topic}", f"{ns}/{topic}") for side, ns in (("left", left_namespace), ("right", right_namespace))
            for topic in CAMERA_TOPICS]
