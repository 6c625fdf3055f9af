"""The ``mafnet_stereo`` program (console script, ``python -m mafnet_ros.ros.entry``).

It first re-executes itself with the malloc settings of :mod:`mafnet_ros.memory` (the only way they
reach the node's inference thread), before torch, rclpy or cv2 are imported, so the second start
costs only the interpreter's; then it runs :func:`mafnet_ros.ros.node.main`. On CUDA the settings
gain nothing and cost little (one malloc lock for the node's threads); ``MAFNET_RETAIN_FREED_MEMORY=0``
skips them. Before that it limits OpenMP's spin-waiting (:mod:`mafnet_ros.openmp`).
"""
import sys

from ..memory import reexec_with_retained_memory
from ..openmp import limit_spinning


def main() -> int:
    limit_spinning()  # before torch loads libgomp (inherited by the re-executed process)
    reexec_with_retained_memory()
    from .node import main as node_main

    return node_main()


if __name__ == "__main__":
    sys.exit(main())
