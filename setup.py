from glob import glob

from setuptools import find_packages, setup

package_name = "mafnet_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["weights/*.pt", "weights/README.md", "weights/HISTORY.md"], package_name + ".data.photos": ["*.jpg", "*.png", "README.md"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy",
        "torch>=2.3",
        "opencv-python-headless",
        "scikit-image",
        "pyyaml",
        "tqdm",
        "matplotlib",
        "mcap",
        "zstandard",  # rosbag2's file/message compression (mcap needs it too)
    ],
    extras_require={
        "onnx": ["onnx", "onnxscript", "onnxruntime"],
        "train": ["tensorboard"],
        "test": [
            "pytest",
            "onnx",
            "onnxscript",
            "onnxruntime",
            "tensorboard",
            "rosbags",
            "mcap-ros2-support",
        ],
    },
    zip_safe=False,  # the weights and training photos are opened by file path (str(importlib.resources.files(...)))
    maintainer="mafnet_ros maintainers",
    maintainer_email="maintainers@mafnet-ros.invalid",
    description="MAFNet stereo disparity and depth for ROS 2",
    license="Apache-2.0 (code, weights); CC BY 2.0 (two training photos, credited in mafnet_ros/data/photos/README.md)",
    entry_points={
        "console_scripts": [
            "mafnet_stereo = mafnet_ros.ros.entry:main",
            "mafnet = mafnet_ros.cli:main",
        ],
    },
)
