"""ament_python build of cvsd_ros: the ROS node package and the cvsd_model library.

Runtime requirements are read from requirements.txt (the one place versions are pinned),
minus the ROS wheels, which a ROS install provides on its own.
"""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "cvsd_ros"
HERE = Path(__file__).resolve().parent


def runtime_requirements() -> list[str]:
    reqs = []
    for line in (HERE / "requirements.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("ros-"):
            reqs.append(line)
    return reqs


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["cvsd_model", "cvsd_model.*", "cvsd_ros", "cvsd_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
        (f"share/{PACKAGE}/config/train", glob("config/train/*.yaml")),
    ],
    # nuscenes_splits.json: the official nuScenes scene splits (read at run time, no devkit).
    package_data={"cvsd_model": ["defaults/*.yaml", "defaults/train/*.yaml", "datasets/*.json"]},
    install_requires=runtime_requirements(),
    zip_safe=True,
    maintainer="cvsd_ros maintainers",
    maintainer_email="maintainers@cvsd-ros.invalid",
    description="Global LiDAR relocalization against a prior map with CVSD-Reg.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "cvsd-register = cvsd_model.cli.register:main",
            "cvsd-model = cvsd_model.cli.model:main",
            "cvsd-train = cvsd_model.cli.train:main",
            "cvsd-viz = cvsd_model.cli.viz:main",
            "cvsd-eval = cvsd_model.cli.eval:main",
            "cvsd-bag = cvsd_ros.bag:main",
            "cvsd-demo = cvsd_ros.demo:main",
            "cvsd-map = cvsd_ros.map_tool:main",
            "register_node = cvsd_ros.register_node:main",
        ],
    },
)
