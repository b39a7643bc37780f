"""One distribution installing preflow_ros, trainer and sim_bridge (ament_python layout)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "preflow_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["preflow_ros", "preflow_ros.*", "trainer", "trainer.*",
                                    "sim_bridge", "sim_bridge.*"]),
    package_data={"trainer": ["configs/*.yaml", "configs/embedded/*.yaml", "policies/*/*"],
                  "preflow_ros.graph": ["fastdds_localhost.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/observation_specs", glob("config/observation_specs/*.yaml")),
    ],
    python_requires=">=3.11",
    install_requires=[
        "torch>=2.4,<2.14",  # admits the local 2.13.0 CPU wheel, never an open-ended CUDA download
        "numpy",
        # Pinned: the generated play datasets are seeded, but another MuJoCo (or oracle) release simulates other
        # episodes from the same seed (4.0.1 and 4.2.0 differ), and a resumed grid must train on the same data.
        "mujoco==4.2.0",
        "ogbench==1.2.2",
        "gymnasium",
        "ros-jazzy-rclpy[fastrtps]",
        "ros-jazzy-common-interfaces",
        "mcap",
        # Pinned: bags are encoded with its private `_dynamic.serialize_dynamic` (no public encoder outside its
        # Writer; preflow_ros/bags/ros2msg.py). tests/test_bag_writer.py checks the function and its bytes.
        "mcap-ros2-support==0.6.0",
        "rerun-sdk",
        "safetensors",
        "pyyaml",
        "tqdm",
        "tensorboard",
        "matplotlib",
        "scipy",  # confidence intervals (trainer/intervals.py), critic diagnosis (trainer/studies/diagnose.py)
    ],
    extras_require={"test": ["pytest", "pytest-rerunfailures", "ruff>=0.8,<0.9", "rosbags", "catkin_pkg",
                             "colcon-core", "colcon-ros", "colcon-python-setup-py", "colcon-package-information",
                             "colcon-package-selection"], "sweep": ["ray"]},
    zip_safe=False,
    maintainer="preflow_ros developers",
    maintainer_email="preflow-ros@example.org",
    description="PReFlow (proposal-conditioned refinement flows) policies for ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "preflow = preflow_ros.cli:main",
            "policy_node = preflow_ros.policy_node:main",
            "sim_bridge = sim_bridge.node:main",
            "recorder_node = preflow_ros.recorder_node:main",
        ],
    },
)
