"""mafnet_ros: MAFNet stereo disparity and metric depth for ROS 2 (core modules are ROS-free)."""
from .openmp import limit_spinning as _limit_spinning

__version__ = "0.1.0"
_limit_spinning()  # before torch loads libgomp: see mafnet_ros/openmp.py
