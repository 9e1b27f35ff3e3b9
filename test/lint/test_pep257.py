"""ament_pep257 (docstring conventions) over the package's Python."""

from pathlib import Path

from ament_pep257.main import main
import pytest

ROOT = Path(__file__).resolve().parents[2]
PATHS = ['itrs_ros', 'sim_bridge', 'bench', 'test', 'setup.py', 'launch']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257() -> None:
    paths = [str(ROOT / p) for p in PATHS if (ROOT / p).exists()]
    assert main(argv=paths) == 0, 'Found code style errors / warnings'
