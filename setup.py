"""ament_python package ``airloop_ros``: builds with ``colcon build`` on a ROS 2
Jazzy install and with ``pip install -e .`` inside the project's .venv."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "airloop_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["airloop_core*", "airloop_ros*", "bags_tools*", "airloop_bench*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("airloop_ros/config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    package_data={"airloop_ros": ["config/*.yaml"], "airloop_bench": ["presets/*.yaml"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="AirLoop maintainers",
    maintainer_email="airloop@example.com",
    description="Lifelong loop-closure detection (AirLoop, ICRA 2022) as a ROS 2 node.",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "airloop_node = airloop_ros.loop_node.main:main",
            "airloop_pose_graph = airloop_ros.backend.pose_graph_node:main",
            "airloop-bags = bags_tools.cli:main",
            "airloop-bench = airloop_bench.cli:main",
            "airloop-train = airloop_ros.pipeline.training.train_cli:main",
        ],
    },
)
