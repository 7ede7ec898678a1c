"""Packaging of the suite: manifests, setup files, declared dependencies, colcon and pip installs.

Each package folder must work both as a ROS 2 ament_python package (colcon build,
``ros2 run <pkg> <exe>``) and as an editable pip install in .venv (DESIGN §2).
The colcon build runs in pytest's tmp_path so the work tree stays clean.

What colcon needs here: colcon-core and colcon-ros (requirements.txt) and setuptools
below 80 (pinned at 68.1.2, as on Ubuntu 24.04). Neither AMENT_PREFIX_PATH nor
ament_package: colcon-ros reads package.xml with catkin_pkg and builds ament_python
packages with plain setuptools (setup.py egg_info/build/install). Dependencies that are
not in the workspace (rclpy, message packages) are not checked at build time.
"""

import ast
import configparser
import importlib.metadata
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

import suite_packages

ROOT = Path(__file__).resolve().parent.parent

# ROS package name -> folder (DESIGN §2, plus crosshead_ros: the node plumbing every node shares).
FOLDERS = {
    'crosshead_model': 'crosshead_model',
    'crosshead_ros': 'crosshead_ros',
    'crosshead_sim': 'sim_node',
    'crosshead_planner': 'planner_node',
    'crosshead_controller': 'controller_node',
    'crosshead_calibration': 'calibration_node',
    'crosshead_bringup': 'ros_ws/src/crosshead_bringup',
}
# Executables per package and their entry points (DESIGN §2).
EXECUTABLES = {
    'crosshead_model': {},
    'crosshead_ros': {},
    'crosshead_sim': {'sim_node': 'crosshead_sim.sim_node:main'},
    'crosshead_planner': {'planner_node': 'crosshead_planner.planner_node:main'},
    'crosshead_controller': {'controller_node': 'crosshead_controller.controller_node:main'},
    'crosshead_calibration': {
        'calibration_node': 'crosshead_calibration.calibration_node:main'},
    'crosshead_bringup': {
        'recorder_node': 'crosshead_bringup.recorder_node:main',
        'crosshead': 'crosshead_bringup.cli:console_main',
    },
}
NODE_PACKAGES = {'crosshead_sim', 'crosshead_planner', 'crosshead_controller',
                 'crosshead_calibration'}
# ROS Python packages that are not message packages and may be missing from the venv.
ROS_RUNTIME = {'rclpy', 'launch', 'launch_ros', 'launch_xml', 'ament_index_python',
               'rosidl_runtime_py', 'rosbag2_py', 'tf2_ros', 'message_filters',
               'diagnostic_updater', 'ros2cli'}
# Python imports with a rosdep key (package.xml) besides their pin in requirements.txt.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml', 'can': 'python3-can',
               'canopen': 'python3-canopen'}

PACKAGES = sorted(FOLDERS)


def folder(pkg):
    return ROOT / FOLDERS[pkg]


def manifest(pkg):
    return parse_package(str(folder(pkg) / 'package.xml'))


def exec_depends(pkg):
    return {dep.name for dep in manifest(pkg).exec_depends}


def python_sources(pkg):
    """The package's Python modules (its import package; not setup.py, not tests)."""
    return sorted((folder(pkg) / pkg).rglob('*.py'))


def imported_modules(path):
    """Map each top-level module imported anywhere in path to its imported submodules.

    Lazy imports inside functions count; relative imports do not.
    """
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    found = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            top, _, rest = name.partition('.')
            found.setdefault(top, set()).add(rest)
    return found


def package_imports(pkg):
    merged = {}
    for path in python_sources(pkg):
        for top, subs in imported_modules(path).items():
            merged.setdefault(top, set()).update(subs)
    return merged


def is_ros_package(module, submodules):
    if module in ROS_RUNTIME:
        return True
    if any(sub.split('.')[0] in ('msg', 'srv', 'action') for sub in submodules):
        return True
    return (Path(sys.prefix) / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / module).is_file()


def requirement_names():
    names = set()
    for line in (ROOT / 'requirements.txt').read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            name = re.split(r'[\[<>=!~; ]', line, maxsplit=1)[0]
            names.add(re.sub(r'[-_.]+', '-', name).lower())
    return names


def test_the_suite_has_exactly_the_packages_of_the_design():
    found = {path.relative_to(ROOT).as_posix() for path in suite_packages.package_folders()}
    assert found == set(FOLDERS.values())


@pytest.mark.parametrize('pkg', sorted(set(PACKAGES) - {'crosshead_bringup'}))
def test_ros_ws_src_links_each_package_folder(pkg):
    link = ROOT / 'ros_ws' / 'src' / pkg
    assert link.is_symlink(), f'{link} should be a symlink to ../../{FOLDERS[pkg]}'
    assert os.readlink(link) == f'../../{FOLDERS[pkg]}', 'the link must stay relative'
    assert link.resolve() == folder(pkg).resolve()


@pytest.mark.parametrize('pkg', PACKAGES)
def test_manifest_is_format_3_ament_python_and_agrees_with_setup_py(pkg):
    package = manifest(pkg)
    setup_args = suite_packages.read_setup(folder(pkg))
    assert package.package_format == 3
    assert package.name == pkg
    assert setup_args['name'] == pkg, 'setup.py name must equal the package.xml name'
    assert setup_args['version'] == package.version
    assert package.get_build_type() == 'ament_python'
    assert 'python3-pytest' in {dep.name for dep in package.test_depends}
    assert package.description.strip()
    assert (folder(pkg) / pkg / '__init__.py').is_file(), 'import name = ROS package name'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_setup_installs_marker_manifest_and_the_design_executables(pkg):
    setup_args = suite_packages.read_setup(folder(pkg))
    data_files = [(dest, list(files)) for dest, files in setup_args['data_files']]
    assert (folder(pkg) / 'resource' / pkg).is_file(), f'resource/{pkg} marker missing'
    assert ('share/ament_index/resource_index/packages', [f'resource/{pkg}']) in data_files
    assert (f'share/{pkg}', ['package.xml']) in data_files
    for _dest, files in data_files:
        for name in files:
            assert not os.path.isabs(name), f'{name}: colcon needs relative data_files'
            assert (folder(pkg) / name).is_file(), f'data_files names missing {name}'
    scripts = setup_args.get('entry_points', {}).get('console_scripts', [])
    declared = dict(re.split(r'\s*=\s*', entry, maxsplit=1) for entry in scripts)
    assert declared == EXECUTABLES[pkg]
    assert pkg in setup_args['packages'], f'find_packages() does not find {pkg}'
    assert not any(p.split('.')[0] in ('test', 'tests') for p in setup_args['packages'])

    cfg = configparser.ConfigParser()
    cfg.read(folder(pkg) / 'setup.cfg')
    assert cfg.get('develop', 'script_dir') == f'$base/lib/{pkg}'
    assert cfg.get('install', 'install_scripts') == f'$base/lib/{pkg}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_every_ros_and_suite_import_is_an_exec_depend(pkg):
    declared = exec_depends(pkg)
    missing = []
    for module, subs in sorted(package_imports(pkg).items()):
        if module == pkg:
            continue
        if module.startswith('crosshead_') or is_ros_package(module, subs):
            if module not in declared:
                missing.append(module)
        elif module in ROSDEP_KEYS and ROSDEP_KEYS[module] not in declared:
            missing.append(ROSDEP_KEYS[module])
    assert not missing, (
        f'{pkg} imports these but its package.xml lacks <exec_depend>: {missing}')


@pytest.mark.parametrize('pkg', PACKAGES)
def test_every_third_party_import_is_pinned_in_requirements(pkg):
    pinned = requirement_names()
    distributions = importlib.metadata.packages_distributions()
    problems = []
    for module, subs in sorted(package_imports(pkg).items()):
        if (module == pkg or module.startswith('crosshead_') or module in sys.stdlib_module_names
                or is_ros_package(module, subs)):
            continue
        dists = {re.sub(r'[-_.]+', '-', d).lower() for d in distributions.get(module, [])}
        if not dists:
            problems.append(f'{module} (not installed)')
        elif not dists & pinned:
            problems.append(f'{module} (from {sorted(dists)})')
    assert not problems, f'{pkg} imports modules not pinned in requirements.txt: {problems}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_layering_model_is_ros_free_and_nodes_do_not_import_each_other(pkg):
    imports = set(package_imports(pkg))
    suite = set(FOLDERS) - {pkg}
    if pkg == 'crosshead_model':
        assert 'rclpy' not in imports, 'crosshead_model must not import rclpy'
        assert not imports & suite, 'crosshead_model must not import other suite packages'
    elif pkg == 'crosshead_ros':
        assert not imports & (suite - {'crosshead_model'}), (
            f'crosshead_ros imports {sorted(imports & suite)}; the node plumbing knows no node')
    elif pkg in NODE_PACKAGES:
        assert not imports & (suite - {'crosshead_model', 'crosshead_ros'}), (
            f'{pkg} imports {sorted(imports & suite)}; a node package may only use '
            'crosshead_model and crosshead_ros (only crosshead_bringup knows them all)')


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build ros_ws with colcon into a temporary folder; return its install base."""
    base = tmp_path_factory.mktemp('colcon')
    env = dict(os.environ)
    env['COLCON_HOME'] = str(base / 'colcon_home')  # no user defaults or mixins
    command = [
        sys.executable, '-m', 'colcon', '--log-base', str(base / 'log'),
        'build', '--base-paths', str(ROOT / 'ros_ws' / 'src'),
        '--build-base', str(base / 'build'), '--install-base', str(base / 'install'),
    ]
    result = subprocess.run(command, cwd=base, env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, (
        f'colcon build failed ({result.returncode}):\n{result.stdout[-4000:]}\n'
        f'{result.stderr[-4000:]}')
    return base / 'install'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_colcon_build_installs_executables_where_ros2_run_looks(colcon_install, pkg):
    prefix = colcon_install / pkg
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg).is_file()
    assert (prefix / 'share' / pkg / 'package.xml').is_file()
    for exe in EXECUTABLES[pkg]:
        path = prefix / 'lib' / pkg / exe
        assert path.is_file(), f'{path} missing'
        assert os.access(path, os.X_OK), f'{path} not executable'
    egg_infos = list(prefix.glob(f'lib/python3*/site-packages/{pkg}-*.egg-info'))
    assert len(egg_infos) == 1, egg_infos
    entry_points = configparser.ConfigParser(delimiters=('=',))
    entry_points.read(egg_infos[0] / 'entry_points.txt')
    installed = (dict(entry_points.items('console_scripts'))
                 if entry_points.has_section('console_scripts') else {})
    assert installed == EXECUTABLES[pkg]


@pytest.mark.parametrize('pkg', PACKAGES)
def test_colcon_build_installs_config_yaml_with_the_python_code(colcon_install, pkg):
    sources = sorted((folder(pkg) / pkg / 'config').glob('*.yaml'))
    site = list((colcon_install / pkg).glob('lib/python3*/site-packages'))
    assert len(site) == 1
    for source in sources:
        installed = site[0] / pkg / 'config' / source.name
        assert installed.read_bytes() == source.read_bytes(), f'{installed} not installed'
        shared = colcon_install / pkg / 'share' / pkg / 'config' / source.name
        assert shared.read_bytes() == source.read_bytes(), f'{shared} not installed'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_venv_has_console_scripts_in_bin_and_the_package_in_the_ament_index(
        pkg, monkeypatch):
    from ament_index_python.packages import get_package_share_directory

    venv = Path(sys.prefix)
    hint = 'run tools/ensure_venv.sh (test.sh does) to install the suite into .venv'
    for exe, target in EXECUTABLES[pkg].items():
        script = venv / 'bin' / exe
        assert script.is_file() and os.access(script, os.X_OK), f'{script} missing; {hint}'
        module, func = target.split(':')
        text = script.read_text()
        assert f'from {module} import {func}' in text, f'{script} does not run {target}'
        assert not (venv / 'lib' / pkg / exe).exists(), (
            'legacy `setup.py develop` put scripts in .venv/lib/<pkg>; pip needs --use-pep517')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(venv))
    share = Path(get_package_share_directory(pkg))
    assert (share / 'package.xml').samefile(folder(pkg) / 'package.xml'), hint


def test_venv_imports_the_real_packages_from_the_repository_root():
    # From the root, the folder crosshead_model/ (no __init__.py) could pass for a
    # namespace package and hide the editable install; ensure_venv's compat mode avoids it.
    code = ('import importlib, sys\n'
            'for name in sys.argv[1:]:\n'
            '    print(name, importlib.import_module(name).__file__)\n')
    result = subprocess.run([sys.executable, '-c', code, *PACKAGES], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    files = dict(line.split(' ', 1) for line in result.stdout.splitlines())
    for pkg in PACKAGES:
        assert Path(files[pkg]) == folder(pkg).resolve() / pkg / '__init__.py', files[pkg]


def _install_env(install, domain_id):
    """The environment `source install/setup.bash` gives: each package's site-packages on
    PYTHONPATH and its prefix on AMENT_PREFIX_PATH (the venv's behind, for the message packages)."""
    from ros_helpers import ros_env
    env = ros_env(domain_id)
    sites = [str(p) for p in sorted(install.glob('*/lib/python3*/site-packages'))]
    env['PYTHONPATH'] = os.pathsep.join(sites + [env.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    prefixes = [str(install / pkg) for pkg in PACKAGES] + [sys.prefix]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    return env


@pytest.mark.parametrize('pkg, exe', [(p, e) for p in PACKAGES for e in EXECUTABLES[p] if e != 'crosshead'])
def test_each_colcon_installed_node_starts_and_stops_cleanly(colcon_install, pkg, exe, tmp_path):
    """What `ros2 run <pkg> <exe>` starts: the node comes up, logs, and stops on SIGINT."""
    import signal
    import time

    from ros_helpers import next_domain_id
    path = colcon_install / pkg / 'lib' / pkg / exe
    args = [str(path), '--ros-args', '-r', '__ns:=/packaging']
    if exe == 'recorder_node':
        args += ['-p', f'output:={tmp_path / "bag"}']
    log = tmp_path / 'out.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT,
                                env=_install_env(colcon_install, next_domain_id()))
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and '[INFO]' not in log.read_text():
                assert proc.poll() is None, f'{exe} exited early:\n{log.read_text()}'
                time.sleep(0.2)
            assert '[INFO]' in log.read_text(), f'{exe} did not come up:\n{log.read_text()}'
            proc.send_signal(signal.SIGINT)
            assert proc.wait(30) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()


def test_colcon_installed_cli_answers(colcon_install):
    from ros_helpers import next_domain_id
    path = colcon_install / 'crosshead_bringup' / 'lib' / 'crosshead_bringup' / 'crosshead'
    result = subprocess.run([str(path), '--help'], capture_output=True, text=True, timeout=120,
                            env=_install_env(colcon_install, next_domain_id()))
    assert result.returncode == 0, result.stderr
    for command in ('run', 'report', 'play', 'compare', 'workspace'):
        assert command in result.stdout
