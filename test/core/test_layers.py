"""
The three floors, arrows only pointing down.

``itrs_ros.core`` (no ROS), ``sim_bridge`` (on the core only), and ``itrs_ros.nodes`` /
``itrs_ros.tools`` on top.
"""

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[2]

# What each layer may import from the project (module prefixes).
ALLOWED = {
    'itrs_ros/core': ('itrs_ros.core',),
    'sim_bridge': ('itrs_ros.core', 'sim_bridge'),
    'itrs_ros/nodes': ('itrs_ros.core', 'itrs_ros.nodes', 'sim_bridge', 'itrs_msgs'),
    'itrs_ros/tools': ('itrs_ros',  'sim_bridge', 'itrs_msgs'),
}
PROJECT = ('itrs_ros', 'sim_bridge', 'itrs_msgs')
ROS = ('rclpy', 'itrs_msgs', 'std_msgs', 'std_srvs', 'sensor_msgs', 'visualization_msgs',
       'geometry_msgs', 'builtin_interfaces', 'rcl_interfaces')


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module a file imports, at any depth (lazy imports count)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f'{node.module}.{a.name}') for a in node.names]
    return found


def _modules(layer: str) -> list[Path]:
    return sorted((ROOT / layer).rglob('*.py'))


@pytest.mark.parametrize('layer', sorted(ALLOWED))
def test_imports_point_down_only(layer: str) -> None:
    allowed = ALLOWED[layer]
    wrong = []
    for path in _modules(layer):
        for line, mod in _imports(path):
            if mod.startswith(PROJECT) and not mod.startswith(allowed):
                wrong.append(f'{path.relative_to(ROOT)}:{line} imports {mod}')
            if layer in ('itrs_ros/core', 'sim_bridge') and mod.split('.')[0] in ROS:
                wrong.append(f'{path.relative_to(ROOT)}:{line} imports ROS ({mod})')
    assert not wrong, '\n'.join(wrong)


def test_only_the_encoder_imports_torch_in_the_core() -> None:
    users = sorted(str(p.relative_to(ROOT)) for p in _modules('itrs_ros/core')
                   if any(m.split('.')[0] == 'torch' for _, m in _imports(p)))
    assert users == ['itrs_ros/core/encoder.py']


def _python(code: str) -> str:
    """Run ``code`` in a fresh interpreter at the repository root; return its output."""
    res = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                         text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout.strip()


def test_core_and_sim_bridge_import_with_rclpy_unimportable() -> None:
    modules = [
        '.'.join(p.relative_to(ROOT).with_suffix('').parts).removesuffix('.__init__')
        for layer in ('itrs_ros/core', 'sim_bridge') for p in _modules(layer)]
    code = (
        'import importlib, sys\n'
        'class Block:\n'
        '    def find_spec(self, name, path=None, target=None):\n'
        f'        if name.split(".")[0] in {ROS!r}:\n'
        '            raise ImportError(f"{name} is blocked in this test")\n'
        'sys.meta_path.insert(0, Block())\n'
        f'for m in {modules!r}:\n'
        '    importlib.import_module(m)\n')
    _python(code)
    assert len(modules) > 20


def test_the_core_without_the_encoder_does_not_load_torch() -> None:
    code = ('import sys\n'
            'import itrs_ros.core.itrs, itrs_ros.core.tree, itrs_ros.core.binarisers\n'
            'import itrs_ros.core.policy, itrs_ros.core.store, itrs_ros.core.synthetic\n'
            'import itrs_ros.core.perception\n'
            'print("torch" in sys.modules)\n')
    assert _python(code) == 'False'
