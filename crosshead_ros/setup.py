"""Packaging of the ROS 2 package crosshead_ros (build type ament_python): a library, no executables.

One file serves two installs: colcon on a ROS 2 Jazzy machine, where setup.cfg puts the
executables in lib/crosshead_ros for ``ros2 run``, and ``pip install -e`` into the project's
virtual environment, where the console scripts land in .venv/bin (tools/ensure_venv.sh).
"""

from setuptools import find_packages, setup

PACKAGE = 'crosshead_ros'


setup(
    name=PACKAGE,
    version='0.1.0',
    description='Node plumbing shared by the Crosshead nodes: parameters, diagnostics, QoS, '
                'message conversions, lifecycle, main',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
    ],
    # Third-party dependencies are pinned in the repository's requirements.txt (pip) and
    # declared in package.xml (rosdep); sibling packages are not listed here so that pip
    # never looks them up on an index.
    install_requires=['setuptools'],
    zip_safe=False,
)
