"""
What a Jazzy install's tools read off the package.

``rosdep install`` reads package.xml only: a module imported but not declared fails
there at run time, far from its cause; requirements.txt pins the same modules here.
``colcon test`` runs pytest only for a package whose setup.py names it.
"""

import os
import re
import sys
import xml.etree.ElementTree as ET

import pytest
from test_layers import _imports, ROOT

INSTALLED = ('itrs_ros', 'sim_bridge', 'launch')   # what colcon installs and runs
TESTS = ('test',)
BENCH = ('bench',)

# Python modules -> (rosdep key, pip distribution pinned in requirements.txt). The keys
# are those of rosdistro's rosdep/python.yaml; a ROS package's key is its own name.
# No key (None): pip only, benchmark anchors and statistics, which tests that import
# them skip without (pytest.importorskip).
PYTHON = {
    'numpy': ('python3-numpy', 'numpy'),
    'yaml': ('python3-yaml', 'pyyaml'),
    'matplotlib': ('python3-matplotlib', 'matplotlib'),
    'PIL': ('python3-pil', 'pillow'),
    'torch': ('python3-torch', 'torch'),
    'pybullet': ('python3-pybullet-pip', 'pybullet'),
    'rosbags': ('python3-rosbags-pip', 'rosbags'),
    'pytest': ('python3-pytest', 'pytest'),
    # Foxglove's reader: the mcap module comes with mcap-ros2-support's pip package
    'mcap': ('mcap-ros2-support', 'mcap'),
    'mcap_ros2': ('mcap-ros2-support', 'mcap-ros2-support'),
    'pystreed': (None, 'pystreed'),
    'gosdt': (None, 'gosdt'),
    'scipy': (None, 'scipy'),
}
OPTIONAL = {m for m, (key, _) in PYTHON.items() if key is None}
# The source tree's own modules (pytest.ini puts the root and test/ros on the path).
LOCAL = {'itrs_ros', 'sim_bridge', 'bench', 'test_layers', 'ros_harness',
         'test_decision_recorder', 'test_executables', 'test_lifecycle'}


def _declared(*tags: str) -> set[str]:
    root = ET.parse(ROOT / 'package.xml').getroot()
    return {e.text.strip() for tag in tags for e in root.iter(tag)}


def _third_party(dirs: tuple[str, ...]) -> dict[str, str]:
    """Top-level module -> the first place it is imported, outside stdlib and project."""
    found: dict[str, str] = {}
    for d in dirs:
        for path in sorted((ROOT / d).rglob('*.py')):
            for line, mod in _imports(path):
                top = mod.split('.')[0]
                if top not in sys.stdlib_module_names and top not in LOCAL:
                    found.setdefault(top, f'{path.relative_to(ROOT)}:{line}')
    return found


def _key(module: str) -> str:
    return PYTHON[module][0] if module in PYTHON else module


def test_every_import_of_the_installed_code_is_a_run_dependency() -> None:
    run = _declared('depend', 'exec_depend')
    missing = [f'{where} imports {m}: add <exec_depend>{_key(m)}</exec_depend>'
               for m, where in _third_party(INSTALLED).items() if _key(m) not in run]
    assert not missing, '\n'.join(missing)


def test_every_run_dependency_is_imported() -> None:
    used = {_key(m) for m in _third_party(INSTALLED)}
    stale = sorted(_declared('depend', 'exec_depend') - used)
    assert not stale, f'declared in package.xml, imported nowhere: {stale}'


def test_every_import_of_the_tests_is_a_dependency() -> None:
    declared = _declared('depend', 'exec_depend', 'test_depend')
    missing = [f'{where} imports {m}: add <test_depend>{_key(m)}</test_depend>'
               for m, where in _third_party(TESTS).items()
               if m not in OPTIONAL and _key(m) not in declared]
    assert not missing, '\n'.join(missing)


def test_the_timeout_that_pytest_ini_sets_has_its_plugin_declared() -> None:
    assert re.search(r'^timeout\s*=', (ROOT / 'pytest.ini').read_text(), re.M)
    assert 'python3-pytest-timeout' in _declared('test_depend')


def _pinned() -> set[str]:
    text = (ROOT / 'requirements.txt').read_text()
    return {m.group(1).lower() for m in re.finditer(r'^([A-Za-z0-9_.-]+)==', text, re.M)}


@pytest.mark.parametrize('dirs', [INSTALLED, TESTS, BENCH], ids=['installed', 'tests', 'bench'])
def test_every_python_import_is_pinned_directly(dirs: tuple[str, ...]) -> None:
    pinned = _pinned()
    modules = [m for m in _third_party(dirs) if m in PYTHON]
    assert modules
    loose = [m for m in modules if PYTHON[m][1] not in pinned]
    assert not loose, f'imported but only pinned transitively, if at all: {loose}'


def test_every_third_party_python_module_is_in_this_tests_tables() -> None:
    ros = _declared('depend', 'exec_depend', 'test_depend')
    unknown = [f'{where} imports {m}' for m, where in
               _third_party(INSTALLED + TESTS + BENCH).items()
               if m not in PYTHON and m not in ros]
    assert not unknown, ('neither a declared ROS package nor in PYTHON:\n'
                         + '\n'.join(unknown))


def test_colcon_test_runs_the_suite_with_pytest() -> None:
    # Without it colcon falls back to unittest, which finds no test here and passes.
    identify = pytest.importorskip(
        'colcon_python_setup_py.package_identification.python_setup_py')
    testing = pytest.importorskip('colcon_core.task.python.test')
    data = identify.get_setup_information(ROOT / 'setup.py', env=dict(os.environ))
    assert testing.has_test_dependency(data, 'pytest')


@pytest.mark.parametrize('where', ['.', 'itrs_msgs'])
def test_the_manifest_is_one_that_rosdep_and_colcon_accept(where: str) -> None:
    catkin_pkg = pytest.importorskip('catkin_pkg.package')
    said: list[str] = []
    package = catkin_pkg.parse_package(ROOT / where, warnings=said)
    package.validate(warnings=said)
    assert package.name == {'.': 'itrs_ros', 'itrs_msgs': 'itrs_msgs'}[where]
    assert not said
