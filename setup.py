"""ament_python build script for orasis_uncertainty (works under colcon and under pip)."""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "orasis_uncertainty"
HERE = Path(__file__).resolve().parent


def _requirements(name: str) -> list[str]:
    """Pins from requirements/<name>.txt, the one place versions are written."""
    lines = (HERE / "requirements" / f"{name}.txt").read_text().splitlines()
    return [ln.split("#")[0].strip() for ln in lines if ln.split("#")[0].strip()]


# The executables named in the README; tests and the demo start them by these names.
CONSOLE_SCRIPTS = [
    "estimator = orasis_uncertainty.ros.executables:estimator",
    "simulator = orasis_uncertainty.ros.executables:simulator",
    "fleet_node = orasis_uncertainty.ros.executables:fleet_node",
    "replay = orasis_uncertainty.apps.replay:main",
    "orasis-report = orasis_uncertainty.analysis.chain_report:main",
    "orasis-demo = orasis_uncertainty.apps.demo:main",
]

setup(
    name=PACKAGE,
    version="0.5.0",
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
    ],
    # rclpy and the message packages come from ROS (apt or the ros-<distro>-* wheels pinned in
    # requirements/), so they are not listed here.
    install_requires=["numpy", "threadpoolctl", "scipy", "qdldl"],
    extras_require={
        "test": ["pytest"],
        "bench": _requirements("bench"),
        "plot": _requirements("plot"),
    },
    zip_safe=True,
    maintainer="orasis team",
    maintainer_email="orasis@example.com",
    description="Uncertain relative transforms on SE(2)/SE(3) and an estimator node",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
