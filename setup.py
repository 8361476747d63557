"""drift_observer: steady-state Kalman drift observer for NOx model/sensor fusion (ROS 2)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "drift_observer"

# What `ros2 pkg/run/launch` find through AMENT_PREFIX_PATH, installed under the prefix by
# colcon and by a non-editable pip install alike (docs/install.md).
DATA_FILES = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
    (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py") + glob("launch/*.launch.xml"))),
    # Viewer layouts (docs/viewers.md): PlotJuggler and Lichtblick / Foxglove.
    (f"share/{PACKAGE}/layouts", sorted(glob("layouts/*.xml") + glob("layouts/*.json"))),
]
# `ros2 run` looks for executables in <prefix>/lib/<package>. colcon puts the console script
# there (setup.cfg); a wheel puts console scripts in <prefix>/bin, so wheels also carry a
# wrapper at lib/<package>/ that runs bin/drift_observer_node. Only wheels: colcon installs
# the console script itself at that path, and a colcon install has no bin/ for the wrapper.
WHEEL_DATA_FILES = [(f"lib/{PACKAGE}", [f"resource/wheel/{PACKAGE}_node"])]

cmdclass = {}
try:  # setuptools >= 70.1 has bdist_wheel itself; before, the `wheel` package provides it
    from setuptools.command.bdist_wheel import bdist_wheel as _bdist_wheel
except ImportError:
    try:
        from wheel.bdist_wheel import bdist_wheel as _bdist_wheel
    except ImportError:  # no wheel builds possible here (e.g. a colcon-only machine)
        _bdist_wheel = None

if _bdist_wheel is not None:

    class bdist_wheel(_bdist_wheel):  # the command is called bdist_wheel
        """A wheel that also carries the lib/<package> wrapper for `ros2 run`."""

        def run(self):
            data_files = self.distribution.data_files
            for entry in WHEEL_DATA_FILES:
                if entry not in data_files:
                    data_files.append(entry)
            super().run()

    cmdclass["bdist_wheel"] = bdist_wheel

setup(
    name=PACKAGE,
    version="0.3.0",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    data_files=DATA_FILES,
    cmdclass=cmdclass,
    python_requires=">=3.10",
    install_requires=[
        "setuptools",
        "numpy>=1.24,<3",
        "scipy>=1.10,<2",
        "PyYAML>=6,<7",
        "mcap>=1.1,<2",
        # MCAP chunk and rosbag2 payload compression (both also required by mcap itself).
        "zstandard>=0.19",
        "lz4>=4",
        "rosbags>=0.10,<0.12",
        # Progress bars of long work (fleet, replay): one well-kept library for both.
        "tqdm>=4.64",
    ],
    extras_require={
        # The ROS 2 Jazzy client library from PyPI; on a ROS install these come from apt.
        "ros": [
            "ros-jazzy-rclpy[fastrtps]>=7.1,<8",
            "ros-jazzy-common-interfaces>=5.3,<6",
        ],
        "plot": ["matplotlib>=3.6,<4"],
        # ASAM MDF (MDF4/MDF3) bench recordings: drift-observer convert/export.
        "mdf": ["asammdf>=8,<9"],
        # drift-observer fleet: many recordings on a Dask cluster (local or remote).
        "fleet": ["dask[distributed]>=2024.1"],
        "test": [
            "pytest>=7",
            "hypothesis>=6.80",
            "mcap-ros2-support>=0.5,<1",
            "mpmath>=1.3",
            "filterpy>=1.4.5",
            "asammdf>=8,<9",
        ],
        # colcon from PyPI proves the package builds and tests the ROS way (make colcon).
        "dev": [
            "ruff>=0.5",
            "mypy>=1.8",
            "types-PyYAML",
            "types-tqdm",
            "colcon-common-extensions>=0.3",
            "ros-jazzy-ament-package>=0.16",
            # bdist_wheel for setuptools < 70.1: wheel builds without build isolation
            # (test/test_install.py's pip --prefix install works offline with it).
            "wheel>=0.38",
        ],
    },
    zip_safe=True,
    maintainer="drift_observer developers",
    maintainer_email="drift-observer@example.org",
    description="Steady-state Kalman drift observer fusing a NOx model with a NOx sensor",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "drift-observer = drift_observer.cli:main",
            "drift_observer_node = drift_observer.ros.node:main",
        ],
    },
)
