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


def _entries(tree: dict, params_file, prefix: str = ""):
    """(node name, parameters) of every ``ros__parameters`` entry, nested namespaces joined."""
    for key, value in tree.items():
        name = f"{prefix}/{str(key).strip('/')}" if prefix else str(key)
        if not isinstance(value, dict):
            raise ValueError(f"params file {params_file}: entry {name!r} has no ros__parameters mapping")
        if "ros__parameters" in value:
            if not isinstance(value["ros__parameters"], dict):
                raise ValueError(f"params file {params_file}: {name!r}: ros__parameters is not a mapping")
            yield name, value["ros__parameters"]
        else:
            yield from _entries(value, params_file, name)


def node_parameters(params_file: str | Path, namespace: str = "", overrides: dict | None = None) -> dict:
    """The parameters a params file gives the node in ``namespace``, then ``overrides`` (empty
    values skipped: a launch argument left empty means "the file's").

    As rcl resolves them (``/**`` first, then the node's full name, whatever their order in the
    file; nested namespaces as in ``cam: {mafnet_stereo: {ros__parameters: ...}}`` count as
    ``/cam/mafnet_stereo``), with one addition, the reason this function exists: a bare
    ``mafnet_stereo:`` key, which rcl would match only in the root namespace, applies in any
    namespace, between the two (the shipped config/mafnet_stereo.yaml uses it). Entries for other
    nodes, or this node in other namespaces, are skipped. Raises ValueError naming the file when
    it is not a mapping of ``ros__parameters`` entries.
    """
    try:
        tree = yaml.safe_load(Path(params_file).read_text()) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"params file {params_file}: not YAML ({e})") from e
    if not isinstance(tree, dict):
        raise ValueError(f"params file {params_file}: expected a mapping of node names, got {type(tree).__name__}")
    full_name = "/" + "/".join(p for p in (namespace.strip("/"), NODE_NAME) if p)
    ranked = {0: {}, 1: {}, 2: {}}
    for name, values in _entries(tree, params_file):
        rank = (0 if name in ("/**", "**") else 1 if name == NODE_NAME
                else 2 if "/" + name.strip("/") == full_name else None)
        if rank is not None:
            ranked[rank].update(values)
    params = {**ranked[0], **ranked[1], **ranked[2]}
    params.update({k: v for k, v in (overrides or {}).items() if v not in ("", None)})
    return params


def camera_remappings(left_namespace: str = "left", right_namespace: str = "right") -> list[tuple[str, str]]:
    """Remappings of the node's ``left/...`` and ``right/...`` inputs to the camera's namespaces."""
    return [(f"{side}/{topic}", f"{ns}/{topic}") for side, ns in (("left", left_namespace), ("right", right_namespace))
            for topic in CAMERA_TOPICS]
