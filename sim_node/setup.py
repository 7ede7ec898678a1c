"""Packaging of the ROS 2 package crosshead_sim (build type ament_python).

One file serves two installs: colcon on a ROS 2 Jazzy machine, where setup.cfg puts the
executables in lib/crosshead_sim for ``ros2 run``, and ``pip install -e`` into the project's
virtual environment, where the console scripts land in .venv/bin (tools/ensure_venv.sh).
"""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'crosshead_sim'
HERE = Path(__file__).resolve().parent


def share(destination, *patterns):
    """Return data_files entries installing the files matching patterns to share/PACKAGE.

    Args:
        destination: folder below share/PACKAGE, '' for share/PACKAGE itself.
        *patterns: glob patterns relative to this folder; a missing folder matches nothing.

    Returns:
        A list with one (destination, files) pair, or an empty list when nothing matches.
        Paths stay relative to this folder, as colcon requires.
    """
    files = sorted({
        str(path.relative_to(HERE))
        for pattern in patterns
        for path in HERE.glob(pattern)
        if path.is_file()
    })
    target = f'share/{PACKAGE}/{destination}'.rstrip('/')
    return [(target, files)] if files else []


setup(
    name=PACKAGE,
    version='0.1.0',
    description='Crosshead simulator: plant, integrator, drive backends, sim node',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    # YAML and JSON inside the import package travel with the Python code (pip and colcon).
    package_data={PACKAGE: ['config/*.yaml', 'config/*.json', 'data/*.eds']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        *share('config', 'config/*.yaml', f'{PACKAGE}/config/*.yaml'),
    ],
    # Third-party dependencies are pinned in the repository's requirements.txt (pip) and
    # declared in package.xml (rosdep); sibling packages are not listed here so that pip
    # never looks them up on an index.
    install_requires=['setuptools'],
    zip_safe=False,
    entry_points={
        'console_scripts': [
            'sim_node = crosshead_sim.sim_node:main',
        ],
    },
)
