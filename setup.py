"""ament_python / pip build of neuroloc_ros."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "neuroloc_ros"
HERE = Path(__file__).parent


def _files(folder: str, pattern: str = "*") -> list[str]:
    return sorted(str(p) for p in (HERE / folder).glob(pattern) if p.is_file())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (
            f"share/{PACKAGE}/config",
            _files("config", "*.yaml") + _files("config", "*.rviz") + _files("config", "*.xml"),
        ),
        (f"share/{PACKAGE}/launch", _files("launch", "*.launch.py")),
        (f"share/{PACKAGE}/models", _files("models", "*.pt") + _files("models", "*.map")),
        (f"share/{PACKAGE}/bags/demo", _files("bags/demo")),
    ],
    package_data={PACKAGE: ["py.typed"], "msg_adapters": ["py.typed"]},
    install_requires=["setuptools", "numpy", "pyyaml"],
    zip_safe=False,
    maintainer="NeuroLoc ROS developers",
    maintainer_email="dev@neuroloc-ros.invalid",
    description="NeuroLoc learned visual localization for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "neuroloc = neuroloc_ros.cli:main",
            "neuroloc_node = neuroloc_ros.node.entry:main",
        ],
    },
)
