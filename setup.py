"""ament_python package definition for lhdyn_ros.

`pip install -e .` gives the `lhdyn` command and the `predictor_node` script; a colcon-style install
(`setup.cfg` puts scripts in `lib/lhdyn_ros`) additionally registers the package in the ament index so that
`ros2 run lhdyn_ros predictor_node` finds it.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lhdyn_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["pretrained/*.pt", "pretrained/*.json", "pretrained/*.md", "config/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "torch==2.13.0",
        "numpy",
        "scipy",
        "rosbags",
        "mcap",
        "tqdm",
        "matplotlib",
        "pyyaml",
    ],
    extras_require={"sim": ["rotorpy"], "test": ["pytest"]},
    zip_safe=False,
    maintainer="lhdyn_ros developers",
    description="Learned long-horizon quadrotor dynamics served as ROS 2 forecasts.",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "lhdyn = lhdyn_ros.cli:main",
            "predictor_node = lhdyn_ros.node.predictor_node:main",
        ],
    },
)
