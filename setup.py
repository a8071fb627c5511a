"""ament_python package definition for lhdyn_ros.

`pip install -e .` gives the `lhdyn` command and the node scripts (`predictor_node`, `candidate_node`,
`planner_node`, `sim_node`); a colcon-style install (`setup.cfg` puts scripts in `lib/lhdyn_ros`) additionally
registers the package in the ament index so that `ros2 run lhdyn_ros predictor_node` (and the others) finds it.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lhdyn_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["pretrained/*.pt", "pretrained/*.json", "pretrained/*.md", "data/msgs/README.md",
                           "data/msgs/*/msg/*.msg", "data/msgs/*/LICENSE*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.*")),
        (f"share/{PACKAGE}/config/references", glob("config/references/*.csv")),
    ],
    python_requires=">=3.10",
    # ranges, so that an installed (e.g. CUDA) torch is kept; requirements.txt pins the tested versions
    install_requires=[
        "torch>=2.1",
        "numpy>=1.24",
        "rosbags>=0.10",
        "pyulog>=1.1",
        "mcap>=1.1",
        "tqdm>=4.60",
        "matplotlib>=3.6",
    ],
    extras_require={
        "sim": ["rotorpy>=2.0", "scipy>=1.10", "numba>=0.59"],
        "export": ["onnx>=1.15", "onnxruntime>=1.16"],
        "tensorboard": ["tensorboard>=2.10"],
        "sweep": ["ray[tune]>=2.61", "pyyaml>=6"],
        "test": ["pytest>=7", "pytest-xdist>=3.8", "pyyaml>=6", "ruff>=0.6", "onnx>=1.15", "onnxruntime>=1.16",
                 "tensorboard>=2.10", "ray[tune]>=2.61"],
    },
    zip_safe=False,
    maintainer="lhdyn_ros developers",
    description="Learned long-horizon quadrotor dynamics served as ROS 2 forecasts.",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "lhdyn = lhdyn_ros.cli:main",
            "predictor_node = lhdyn_ros.node.predictor_node:main",
            "candidate_node = lhdyn_ros.node.candidate_node:main",
            "planner_node = lhdyn_ros.node.planner_node:main",
            "sim_node = lhdyn_ros.node.sim_node:main",
        ],
    },
)
