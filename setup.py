"""ament_python package definition: works with pip (venv) and with colcon (ROS workspace)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "stereo_dic"
NODES = ("calibration_node", "tracker_node", "stereo_node", "strain_node", "gauges_node",
         "gauges_fast_node", "recorder_node")

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config",
         [*glob("config/*.yaml"), *glob("config/*.rviz"),
          f"{PACKAGE}/ros/fastdds_large_images.xml", f"{PACKAGE}/ros/fastdds_multihost.xml"]),
    ],
    # the Fast DDS profile is read from the installed package by path
    package_data={f"{PACKAGE}.ros": ["fastdds_large_images.xml", "fastdds_multihost.xml"]},
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="stereo_dic developers",
    maintainer_email="stereo-dic@example.org",
    description="Online stereo digital image correlation for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "stereo-dic = stereo_dic.cli.main:main",
            *(f"{node} = stereo_dic.nodes.main:{node}" for node in NODES),
        ],
    },
)
