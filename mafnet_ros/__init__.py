"""mafnet_ros: MAFNet stereo disparity and metric depth for ROS 2 (core modules are ROS-free)."""
__version__ = "0.1.0"
