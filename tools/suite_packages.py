"""The suite's package folders, their setup() arguments, and their share/ files in a venv.

Used by tools/ensure_venv.sh (run with any python3, stdlib only at import) and by
tests/test_packaging.py.

    python3 tools/suite_packages.py list             # one package folder per line
    python3 tools/suite_packages.py link-share PREFIX  # mirror data_files into PREFIX

Why link-share: ``pip install -e`` does not install setup.py's data_files, so without it
the venv's ament index knows nothing of the suite, and
``ament_index_python.get_package_share_directory('crosshead_bringup')`` fails although it
works after ``colcon build``. Linking every data file to PREFIX/<destination> gives the
venv the layout of a ``colcon build --symlink-install``: edits to launch or parameter
files show at once, and a file added to a new place shows after the next ensure_venv.
"""

import os
import runpy
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def package_folders(root=ROOT):
    """Return the folders that hold one of the suite's ament_python packages.

    A package folder has both package.xml and setup.py. The top-level folders count, and
    the real folders under ros_ws/src; the symlinks there point back at the top-level
    ones and are skipped so each package comes once.

    Args:
        root: the repository root.

    Returns:
        Sorted list of absolute Paths.
    """
    root = Path(root)
    candidates = list(root.iterdir()) + list((root / 'ros_ws' / 'src').glob('*'))
    found = [
        path.resolve() for path in candidates
        if path.is_dir() and not path.is_symlink()
        and (path / 'package.xml').is_file() and (path / 'setup.py').is_file()
    ]
    return sorted(set(found))


def read_setup(folder):
    """Run folder/setup.py with setuptools.setup replaced and return its keyword arguments.

    Nothing is built or installed. The script runs with folder as working directory,
    as pip and colcon run it, so relative globs and find_packages() see what they see.

    Args:
        folder: a package folder (Path or str).

    Returns:
        dict of the arguments setup.py passed to setuptools.setup().

    Raises:
        RuntimeError: setup.py never called setuptools.setup().
    """
    import setuptools

    folder = Path(folder).resolve()
    captured = {}
    real_setup = setuptools.setup
    old_cwd = os.getcwd()
    setuptools.setup = lambda **kwargs: captured.update(kwargs)
    try:
        os.chdir(folder)
        runpy.run_path(str(folder / 'setup.py'), run_name='__main__')
    finally:
        setuptools.setup = real_setup
        os.chdir(old_cwd)
    if not captured:
        raise RuntimeError(f'{folder / "setup.py"} did not call setuptools.setup()')
    return captured


def link_share(prefix, folders):
    """Symlink each package's data_files into prefix, as an install would place them.

    share/<package> is rebuilt from scratch each time so removed files disappear;
    files in shared destinations (the ament resource index) are replaced one by one.

    Args:
        prefix: the environment prefix, e.g. the .venv folder.
        folders: package folders as returned by package_folders().

    Returns:
        Number of links made.
    """
    prefix = Path(prefix).resolve()
    made = 0
    for folder in folders:
        kwargs = read_setup(folder)
        own_share = prefix / 'share' / kwargs['name']
        if own_share.is_symlink():
            own_share.unlink()
        elif own_share.exists():
            shutil.rmtree(own_share)
        for destination, files in kwargs.get('data_files', []):
            for name in files:
                link = prefix / destination / Path(name).name
                link.parent.mkdir(parents=True, exist_ok=True)
                if link.is_symlink() or link.exists():
                    link.unlink()
                link.symlink_to(Path(folder, name).resolve())
                made += 1
    return made


def main(argv):
    """Command line: 'list' or 'link-share PREFIX'."""
    if argv[:1] == ['list'] and len(argv) == 1:
        for folder in package_folders():
            print(folder)
        return 0
    if argv[:1] == ['link-share'] and len(argv) == 2:
        count = link_share(argv[1], package_folders())
        print(f'linked {count} share files into {argv[1]}')
        return 0
    print('usage: suite_packages.py list | link-share PREFIX', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
